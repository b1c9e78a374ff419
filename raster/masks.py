"""Coverage masks: coverage apart from shading ([render] coverage_samples = N).

The z-buffer decided coverage and depth at N samples a pixel (the exact fixed-point edge functions
and the top-left rule, depth.py); a pixel's samples that show one triangle are that triangle's
fragment in the pixel, its mask m (bit k: sample k), of N <= 64 bits. The shader then runs once a
fragment, not once a sample, and the resolve weights each fragment by its share of the pixel:

    colour(pixel) = sum_f popcount(m_f) colour_f / N,    A = popcount(m_1 | ... | m_K) / N

Finding a pixel's K fragments takes K + 1 passes over its N keys (pixel_fragments: the first
uncovered-by-a-found-mask sample leads the next one), where comparing every sample with every
earlier one (fragment.pixel_rate, MSAA's rate) takes N(N-1)/2 comparisons a pixel. A fragment
shades where fragment.pixel_rate's leader does: at the centroid of its samples (the pixel centre
where one triangle covers the pixel, the pattern being centred), with the same sums in the same
order, so the image is MSAA's at spp = N and shading_rate = "pixel", bit for bit
(tests/test_coverage_samples.py).
"""
from __future__ import annotations

import drjit as dr
import numpy as np

from . import backend, coverage
from .depth import EMPTY
from .resources import FLOAT64_PAST


def _triangle(key):
    """The triangle bits of visibility keys (EMPTY's are 0xFFFFFFFF, which no triangle has)."""
    return key & 0xFFFFFFFF


def _mask_of(T, tris, tri):
    """The mask of the samples whose triangles ``tris`` (a pixel's N, in registers) are ``tri`` (UInt64)."""
    m = dr.zeros(T.UInt64, dr.width(tri))
    for k, t in enumerate(tris):
        m |= dr.select(t == tri, T.UInt64(1 << k), T.UInt64(0))
    return m


def _keys(T, vis, pixel, S: int, N: int) -> list:
    """The N coverage samples' keys of each of ``pixel`` (S slots a pixel), read once into registers:
    as packets of 16 where a pixel's slots are whole packets (no centre slot), else one gather each."""
    if S == N and N % 16 == 0 and PACKETS:
        q = N // 16
        rows = [backend.packets(vis, pixel * q + j, 16) for j in range(q)] if q > 1 else \
            [backend.packets(vis, pixel, 16)]
        return [r[k] for r in rows for k in range(16)]
    if S == N and N in (2, 4, 8) and PACKETS:
        r = backend.packets(vis, pixel, N)
        return [r[k] for k in range(N)]
    base = pixel * S
    return [dr.gather(T.UInt64, vis, base + k) for k in range(N)]


# A pixel's keys read as packets where its slots are whole packets, as in the frame without Z (off, and
# with Z's centre slot: a gather a key; the same bits, tests/test_coverage_samples.py)
PACKETS = True


def pixel_fragments(T, vis, S: int, N: int, pixels: int):
    """Per pixel of the visibility buffer ``vis`` (S slots a pixel, the first N its coverage samples):
    (covered, leaders), UInt64 masks: the covered samples, and the first sample of each visible
    triangle (a fragment's leader; popcount(leaders) = K, the pixel's fragment count)."""
    keys = _keys(T, vis, dr.arange(T.UInt32, pixels), S, N)
    tris = [_triangle(key) for key in keys]
    covered, m0 = dr.zeros(T.UInt64, pixels), dr.zeros(T.UInt64, pixels)
    for k, key in enumerate(keys):           # one pass: what is covered, and sample 0's fragment
        bit = T.UInt64(1 << k)
        covered |= dr.select(key != EMPTY, bit, T.UInt64(0))
        m0 |= dr.select(tris[k] == tris[0], bit, T.UInt64(0))
    m0 &= covered
    leaders = m0 & T.UInt64(1)

    def next_fragment(rest, leaders):
        j = dr.tzcnt(rest)                   # the first sample no fragment found so far holds
        tri = tris[0]
        for k in range(1, N):                # (the keys stay in registers: no gather by j)
            tri = dr.select(j == k, tris[k], tri)
        return rest & ~_mask_of(T, tris, tri), leaders | (T.UInt64(1) << j)

    # interior pixels (one triangle) leave the loop at once: their first pass found everything
    _, leaders = dr.while_loop(state=(covered & ~m0, leaders), cond=lambda rest, _: rest != 0,
                               body=next_fragment)
    return covered, leaders


def fragments(T, vis, S: int, N: int, width: int, height: int, pattern: np.ndarray):
    """The fragments of every pixel, pixel after pixel, each pixel's in the order of their leaders.

    Returns (lead, sx, sy, count, first, K, covered): each fragment's leading sample (an index into
    ``vis``, as fragment.shade_samples takes), the centroid of its samples (Float64 screen position)
    and their number; per pixel its first fragment's index, its fragment count K and covered mask."""
    pixels = width * height
    covered, leaders = pixel_fragments(T, vis, S, N, pixels)
    dr.eval(covered, leaders)                # one kernel (lane_count's alone would run the search again)
    K, total = coverage.lane_count(T, dr.popcnt(leaders))
    first = T.UInt32(dr.prefix_sum(K))
    dr.eval(first)
    if total == 0:
        z = dr.zeros(T.UInt32, 0)
        F64 = dr.float64_array_t(T.Float)
        return z, F64(z), F64(z), z, first, T.UInt32(K), covered
    # (expand takes items of at least one lane: the pixels with fragments, their K gathered)
    shown = dr.compress(K > 0)
    count = T.UInt64(dr.gather(T.UInt64, K, shown))
    dr.eval(count)
    owner, i = coverage.expand(T, count, total)
    pixel = dr.gather(T.UInt32, shown, owner)

    def drop_lowest(n, bits):
        return n + 1, bits & (bits - 1)

    _, bits = dr.while_loop(state=(dr.zeros(T.UInt32, total), dr.gather(T.UInt64, leaders, pixel)),
                            cond=lambda n, _: n < i, body=drop_lowest)
    lead = pixel * S + T.UInt32(dr.tzcnt(bits))              # the fragment's i-th leader
    tri = _triangle(dr.gather(T.UInt64, vis, lead))
    # its count and centroid: fragment.pixel_rate's sums, in its order (the same bits)
    F64 = dr.float64_array_t(T.Float)
    count, cx, cy = dr.zeros(T.UInt32, total), dr.zeros(F64, total), dr.zeros(F64, total)
    for k, key in enumerate(_keys(T, vis, pixel, S, N)):
        same = _triangle(key) == tri
        count += dr.select(same, 1, 0)
        cx += dr.select(same, F64(float(pattern[k, 0])), 0.0)
        cy += dr.select(same, F64(float(pattern[k, 1])), 0.0)
    c = F64(count)
    py = pixel // width
    return lead, F64(pixel - py * width) + cx / c, F64(py) + cy / c, count, first, T.UInt32(K), covered


def resolve(T, colour, count, first, K, covered, N: int):
    """Each pixel's colour, sum_f count_f colour_f / N over its K fragments in order (first .. first +
    K - 1), and A = popcount(covered) / N. The sums are resolve.box's over MSAA's leader slots: Float32
    up to FLOAT64_PAST samples, Float64 past them."""
    weighted = colour * T.Float(count)
    wide = N > FLOAT64_PAST
    Acc = dr.float64_array_t(T.Array3f) if wide else T.Array3f
    pixels = dr.width(first)

    def add(n, total):
        c = dr.gather(type(weighted), weighted, first + n, n < K)
        return n + 1, total + (Acc(c) if wide else c)

    _, total = dr.while_loop(state=(dr.zeros(T.UInt32, pixels), dr.zeros(Acc, pixels)),
                             cond=lambda n, _: n < K, body=add)
    rgb = T.Array3f(total * (1.0 / N))
    alpha = T.Float(dr.popcnt(covered)) * (1.0 / N)
    return rgb, alpha
