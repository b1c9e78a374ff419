"""Coverage masks: coverage apart from shading ([render] coverage_samples = N).

The z-buffer decides coverage and depth at N samples a pixel (the exact fixed-point edge functions
and the top-left rule); a pixel's samples that show one triangle are that triangle's fragment in the
pixel, its mask m (bit k: sample k), of N <= 64 bits. The shader then runs once a fragment, not once a
sample, and the resolve weights each fragment by its share of the pixel:

    colour(pixel) = sum_f popcount(m_f) colour_f / N,    A = popcount(m_1 | ... | m_K) / N

visibility finds the fragments without a key a sample where it can: a (triangle, pixel) candidate's
mask is computed in registers, and where a pixel's front faces have disjoint masks and lie wholly in
front of everything else there (a mesh's inside, a pixel inside one triangle) those masks are its
fragments. The other pixels (silhouettes over other surfaces) keep MSAA's z-buffer, a 64-bit key a
sample, in a buffer of theirs alone, and their fragments are found in it in K + 1 passes over its N
keys (pixel_fragments: the first sample no found mask holds leads the next). A fragment shades at the
centroid of its samples (the pixel centre where one triangle covers the pixel, the pattern being
centred), with the sums of fragment.pixel_rate in its order, so the image is MSAA's at spp = N and
shading_rate = "pixel", bit for bit (tests/test_coverage_samples.py).
"""
from __future__ import annotations

import dataclasses

import drjit as dr
import numpy as np

from . import backend, coverage, depth, setup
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


def resolve(T, weighted, first, K, covered, N: int):
    """Each pixel's colour, sum_f weighted_f / N over its K fragments in order (first .. first + K - 1),
    weighted_f = count_f colour_f (or, with shading samples, its cells' sum of them: cell_sums), and A =
    popcount(covered) / N. The sums are resolve.box's over MSAA's leader slots: Float32 up to
    FLOAT64_PAST samples, Float64 past them."""
    dr.eval(weighted)           # one kernel: the loop's gathers evaluated each channel in a kernel of its own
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


# ---------------------------------------------------------------------------------------------------
# The z-buffer of coverage samples: fragments from the candidates themselves where a pixel's nearest
# layer is plain, a key a sample only in the other pixels.

FULL_64 = (1 << 64) - 1
EMPTY32 = 0xFFFFFFFF
# the bounds of a candidate's depth over its pixel, widened by this many ulps of Float32 w: the keys
# at its samples (1/w from the Float64 plane, rounded to Float32, its reciprocal) lie inside them
ULPS = 4
# A fragment's count and centroid from popcounts of its mask, on a pattern's grid (_centroids; off: a
# select a sample, the same bits; for bench.experiments toggle)
CENTROID_POPCOUNTS = True
# The plain pixels' fragments placed in a branch on whether a candidate has one (off: masked gathers
# and scatters; the same bits)
PLACE_BRANCH = True
# Where no triangle faces away, no depth reductions (the unsafe candidates' pixels failing the sums'
# test instead; off: the depths' reductions everywhere; the same bits)
ALL_FRONT = True
# The candidates' reductions into per-pixel buffers: Dr.Jit's choice, a copy of the buffer a core and
# plain read-modify-writes (Expand) on LLVM up to dr.expand_threshold() entries (2^20, a 1024^2 film;
# its copies' memory grows with the cores), else atomics. Expand was 1.5-3.5x faster than the atomics
# (Direct) in that kernel here. The keyed pixels' keys: atomics (Direct)
REDUCE = dr.ReduceMode.Auto
SAMPLE_REDUCE = dr.ReduceMode.Direct
# ... and Expand past that threshold while the copies (a buffer a core) hold at most this many entries
# in all (1080p on 2 cores: 0.72-0.76 of the atomics' frame; 0 for Dr.Jit's threshold alone)
EXPAND_ENTRIES = 1 << 23


def _reduce_mode(T, pixels: int):
    """The candidates' reductions' mode for a film of ``pixels``: REDUCE, or Expand where its copies
    stay within EXPAND_ENTRIES (LLVM only: the copies are per core)."""
    if REDUCE == dr.ReduceMode.Auto and T.name == "llvm" and pixels * dr.thread_count() <= EXPAND_ENTRIES:
        return dr.ReduceMode.Expand
    return REDUCE

# Fragments from the candidates where a pixel's nearest layer is plain (off: every pixel through the
# per-sample keys, as MSAA's z-buffer; for bench.experiments toggle and the test of the two paths)
LAYERS = True


@dataclasses.dataclass
class Visibility:
    """visibility's result: the fragments, the plain pixels' pixel after pixel, then the keyed pixels'
    likewise (a pixel's at first .. first + K - 1), each pixel's in the order of their
    leaders (the lowest sample of their masks), as fragments' (keys: their triangles, as
    depth.triangle_at reads them; sx, sy: the centroids of their samples; count: their number; per
    pixel first, K and covered) and ``centre``: the pixel centres' keys (None without a centre slot);
    masks and pixel: the fragments' masks and pixels (for cells)."""
    keys: object
    sx: object
    sy: object
    count: object
    first: object
    K: object
    covered: object
    centre: object
    masks: object = None
    pixel: object = None


def _mask(T, st, tri, X0, Y0, fixed: np.ndarray, f32: bool):
    """The mask of the samples ``fixed`` of pixels (X0, Y0) (fixed point) that triangles ``tri`` cover:
    the edge functions at each (coverage.edges_at: exact in sign and zero, the top-left rule)."""
    edges = depth.edge_inputs(T, st, tri, f32)
    m = dr.zeros(T.UInt64, dr.width(tri))
    for k in range(len(fixed)):
        inside = coverage.edges_at(edges, X0 + int(fixed[k, 0]), Y0 + int(fixed[k, 1]))[1]
        m |= dr.select(inside, T.UInt64(1 << k), T.UInt64(0))
    return m


def _grid(fixed: np.ndarray):
    """The pattern's grid g: the largest power of two, at most 2^12 and at least 2^10, of which every
    offset is a multiple (2^11 for Direct3D's centred 16 and the 8 x 8 grid's 64), or None."""
    for g in (1 << 12, 1 << 11, 1 << 10):
        if not np.any(fixed % g):
            return g
    return None


def _mask_grid(T, st, tri, X0, Y0, fixed: np.ndarray, g: int):
    """_mask's bits in Int32, for triangles coverage.narrow holds and offsets on the grid g:

        E(X0 + g i, Y0 + g j) = E0 + g d,   d = dx j - dy i,   E0 = dx (Y0 - ay) - dy (X0 - ax),

    E0 exact in Float64 (products under 2^49), d exact in Int32 (|dx| < 2^24, |i|, |j| <= 2^16 / g), so
    E > 0 iff d > floor(-E0 / g) and E = 0 iff d = -E0 / g: per sample and edge two integer products
    and a comparison, where edges_at's exact determinant took seven floating-point operations."""
    edges = depth.edge_inputs(T, st, tri, True)
    F64 = dr.float64_array_t(T.Float)
    tests = []
    for ax, ay, dx, dy, tl in edges:
        e0 = dr.fma(F64(dx), F64(Y0 - ay), -(F64(dy) * F64(X0 - ax)))
        t = -e0 * (1.0 / g)
        q = dr.floor(t)
        # inside iff d > q, or d = q where E = 0 counts (t an integer, a top or left edge): then d > q - 1
        q = dr.select((t == q) & tl, q - 1, q)
        q = T.Int32(dr.clip(q, -(2.0 ** 31), 2.0 ** 31 - 1))      # (beyond: every d, or none, passes)
        tests.append((T.Int32(dx), T.Int32(dy), q))
    # the bits in 32-bit words (twice the lanes of a 64-bit one on AVX2), joined at the end
    words = []
    for w0 in range(0, len(fixed), 32):
        word = dr.zeros(T.UInt32, dr.width(tri))
        for k in range(w0, min(w0 + 32, len(fixed))):
            i, j = int(fixed[k, 0]) // g, int(fixed[k, 1]) // g
            inside = T.Bool(True)
            for dx, dy, q in tests:
                inside &= dx * j - dy * i > q
            word |= dr.select(inside, T.UInt32(1 << (k - w0)), T.UInt32(0))
        words.append(T.UInt64(word))
    return words[0] if len(words) == 1 else words[0] | (words[1] << 32)


def _bits_w(T, w):
    return dr.reinterpret_array(T.UInt32, T.Float32(w))


def visibility(T, st, width: int, height: int, pattern: np.ndarray, N: int, near: float, far: float,
               allocated: int = 0, rows=None) -> Visibility:
    """Coverage and depth at the N samples of ``pattern`` (its first N rows; a last, N + 1st row the
    pixel centre, for Z and the AOVs), a pixel's visible triangles as fragments with N-bit masks.

    One lane per (triangle, pixel) candidate (coverage.candidates) bounds the triangle's w over the
    samples' extent (1/w is affine: its middle's value +- |a| hx + |b| hy), widened by ULPS, tests the
    extent against the edges ("alive": some sample may be inside; "whole": every one is), and computes
    its mask of the N samples in registers (the exact edge functions, _mask_grid or _mask). Where a
    pixel's front faces G (the nearest layer's guess) have disjoint masks, and either nothing else
    reaches the pixel or G covers all N samples and every other candidate lies wholly behind all of
    G, G's masks are the pixel's fragments: each sample's nearest triangle, as a key a sample would
    find, with no key written. A closed mesh's inside is such a pixel (its front triangles share the
    pixel's samples, the back faces lie behind), and so is a pixel inside one triangle. The others
    (silhouettes over other surfaces, crossings, a back face in front, a w near the depth range's
    ends) take MSAA's z-buffer, a key a sample and an atomic minimum, in a buffer of theirs alone;
    their fragments are found in it as pixel_fragments does. Either way a fragment's mask is the
    samples where its triangle holds the nearest key, so the fragments are MSAA's at spp = N."""
    S = len(pattern)
    centre = S > N
    fixed = coverage.fixed_pattern(pattern)
    pixels = width * height
    if len(st) == 0:
        return _empty(T, pixels, centre)
    band = coverage.band_rows(T, st, pattern)
    wide = ~coverage.narrow(T, st)
    specs = {"coverage": lambda: coverage.row_columns(T, st), "depth": lambda: depth.plane_columns(T, st)}
    if setup.packed(T):
        specs["core"] = lambda: setup.core_columns(T, st)
        if setup.SCREEN_ROWS:
            specs["screen"] = lambda: setup.screen_columns(T, st)
    n_wide, n_back = dr.count(wide), dr.count(~st.flip)
    setup.prepare_rows(T, st, {**specs, **(rows(st) if rows else {})}, (*band, n_wide, n_back))
    f32 = int(n_wide[0]) == 0 if dr.width(n_wide) else True
    # no triangle facing away (a plane, a quad): every candidate is a front face's but for those unsafe in depth
    all_front = ALL_FRONT and (int(n_back[0]) == 0 if dr.width(n_back) else True)
    # (at: the candidates' triangle and pixel at a few lanes, where gathering them would evaluate every lane's)
    tri, px, py, _, at = coverage.candidates(T, st, 1, allocated, samples_per_pixel=S, pattern=pattern, rows=band,
                                             reader=True)
    if dr.width(tri) == 0:
        return _empty(T, pixels, centre)
    pixel = T.UInt32(py) * width + T.UInt32(px)
    X0, Y0 = T.Int32(px) << setup.SUBPIXEL_BITS, T.Int32(py) << setup.SUBPIXEL_BITS
    edges, plane = depth.triangle_inputs(T, st, tri, f32)
    x0, y0, iw0, a, b = plane
    F64 = type(a)

    # the samples' extent in the pixel: its middle (xm, ym) and half-sizes (hx, hy), fixed point
    xs, ys = fixed[:N, 0], fixed[:N, 1]
    xm, ym = int(xs.min() + xs.max()) // 2, int(ys.min() + ys.max()) // 2
    hx, hy = max(int(xs.max()) - xm, xm - int(xs.min())), max(int(ys.max()) - ym, ym - int(ys.min()))
    # 1/w is affine: over the extent it lies within its middle's value +- |a| hx + |b| hy (Float64, to
    # ~1e-16 relative, far inside the ULPS of Float32 w that the bounds are widened by)
    iw = dr.fma(a, F64(X0 + xm) - F64(x0), dr.fma(b, F64(Y0 + ym) - F64(y0), F64(iw0)))
    spread = dr.abs(a) * hx + dr.abs(b) * hy
    iw_near, iw_far = iw + spread, iw - spread
    lo = _bits_w(T, dr.rcp(T.Float32(iw_near)))
    hi = _bits_w(T, dr.rcp(T.Float32(iw_far)))
    lo = dr.select(lo > ULPS, lo - ULPS, 0)
    hi = dr.minimum(hi, 0x7F7FFFFF - ULPS) + ULPS
    # "safe": 1/w positive over the extent and every sample's w (between the bounds) in the depth range
    limit = lambda v: int(np.float32(v).view(np.uint32))
    safe = (iw_far > 0) & (hi <= limit(far)) & (lo >= limit(near * (1 - 1e-6)))
    # the edge functions over the extent likewise: E(middle) +- |dy| hx + |dx| hy, with a tolerance for
    # the roundings (E's own 2 ulp, the spread's): "alive" unless every sample lies outside an edge,
    # "whole" only where every sample lies strictly inside all three
    es = coverage.edges_at(edges, X0 + xm, Y0 + ym)[0]
    alive, whole = T.Bool(True), T.Bool(True)
    for e, (_, _, dx, dy, _) in zip(es, edges):
        r = dr.abs(dy) * hx + dr.abs(dx) * hy
        tol = (dr.abs(e) + r) * 2.0 ** -18
        alive &= e + r >= -tol
        whole &= e - r > tol
    cbuf, reduce = None, _reduce_mode(T, pixels)
    if centre:                                  # the pixel centre's key, for Z and the AOVs
        cbuf = dr.full(T.UInt64, EMPTY, pixels)
        key, cov = depth.sample_key(T, st, tri, X0 + int(fixed[N, 0]), Y0 + int(fixed[N, 1]), near, far,
                                    (edges, plane))
        dr.scatter_reduce(dr.ReduceOp.Min, cbuf, key, pixel, cov, mode=reduce)
    full = T.UInt64(FULL_64 if N == 64 else (1 << N) - 1)
    if LAYERS:
        # the nearest layer's guess: the front faces (a closed mesh's visible side; counter-clockwise in
        # NDC, so flipped by setup, whose winding is the y-down screen's clockwise), judged below
        front = alive & safe & (True if all_front else dr.gather(T.Bool, st.flip, tri))
        grid = _grid(fixed[:N]) if f32 else None
        mask = (lambda tri, X0, Y0: _mask_grid(T, st, tri, X0, Y0, fixed[:N], grid)) if grid else \
            (lambda tri, X0, Y0: _mask(T, st, tri, X0, Y0, fixed[:N], f32))
        # the samples' edge tests only where the pixel is neither wholly inside nor behind: Dr.Jit's
        # branch skips them for a SIMD packet (a triangle's neighbouring pixels) with none to test
        m = dr.if_stmt(args=(tri, X0, Y0), cond=front & ~whole, true_fn=mask,
                       false_fn=lambda tri, X0, Y0: dr.zeros(T.UInt64, dr.width(tri)))
        m = dr.select(front, dr.select(whole, full, m), 0)
        shown = front & (m != 0)
        lead = m & (~m + 1)                                 # each mask's lowest sample: its leader
        count = T.UInt64(dr.popcnt(m))
        # Per pixel, the front masks' integer sum, their leaders' and their popcounts': popcnt(a + b) =
        # popcnt(a) + popcnt(b) less the carries, so the popcounts agree exactly where the masks are
        # disjoint, and the sums are then the unions (disjoint masks have distinct leaders). Up to 16
        # samples the three sums are one 64-bit word (count << 32 | leaders << 16 | mask), one atomic
        # addition: a sum that carries past its 16 bits was carried, so its pixel fails the test
        packed = N <= 16
        # With every triangle facing front the rest are the unsafe candidates alone, which would make their
        # pixels take the keys: each adds N + 1 to the counts instead (so that they exceed any union's
        # popcount), with no depths to compare and two reductions fewer
        add = shown | (alive & ~front) if all_front else shown
        if all_front:
            count = dr.select(shown, count, N + 1)
        sums = dr.zeros(T.UInt64, pixels)
        dr.scatter_reduce(dr.ReduceOp.Add, sums, (count << 32) | (lead << 16) | m if packed else m, pixel, add,
                          mode=reduce)
        if not packed:
            counts, firsts = dr.zeros(T.UInt32, pixels), dr.zeros(T.UInt64, pixels)
            dr.scatter_reduce(dr.ReduceOp.Add, counts, T.UInt32(count), pixel, add, mode=reduce)
            dr.scatter_reduce(dr.ReduceOp.Add, firsts, lead, pixel, shown, mode=reduce)
        # the front's farthest w, and the nearest of the rest; a candidate some of whose samples may be
        # out of the depth range (or whose 1/w nears 0) counts as at w = 0: its pixel takes the keys
        # (the nearest as the greatest complement: Max's copies start at 0, a plain memset, where Min's
        # are filled with EMPTY32)
        depths = []
        if not all_front:
            far_g, near_c = dr.zeros(T.UInt32, pixels), dr.zeros(T.UInt32, pixels)
            dr.scatter_reduce(dr.ReduceOp.Max, far_g, hi, pixel, shown, mode=reduce)
            dr.scatter_reduce(dr.ReduceOp.Max, near_c, ~dr.select(safe, lo, 0), pixel, alive & ~front, mode=reduce)
            depths = [far_g, near_c]
        dr.eval(alive, m, shown, sums, *([] if packed else [counts, firsts]), *depths,
                *([cbuf] if centre else []))                 # one kernel
        if packed:
            union, firsts, total = sums & 0xFFFF, (sums >> 16) & 0xFFFF, T.UInt32(sums >> 32)
        else:
            union, total = sums, counts
        plain = total == T.UInt32(dr.popcnt(union))
        if not all_front:
            near_r = ~near_c
            plain &= (near_r == EMPTY32) | ((union == full) & (far_g < near_r))
        covered, leaders = dr.select(plain, union, 0), dr.select(plain, firsts, 0)
    else:
        dr.eval(alive, *([cbuf] if centre else []))
        plain = dr.full(T.Bool, False, pixels)
        covered, leaders = dr.zeros(T.UInt64, pixels), dr.zeros(T.UInt64, pixels)
    # per pixel its plain fragments' count K; in one sum their total and the other pixels' number
    K = T.UInt32(dr.popcnt(leaders))
    tally = T.UInt64(K) | dr.select(plain, T.UInt64(0), T.UInt64(1 << 40))
    dr.eval(plain, covered, leaders, K, tally)              # one kernel
    tally = int(dr.sum(tally)[0])
    total_p, C = tally & ((1 << 40) - 1), tally >> 40
    # The plain pixels' fragments first, pixel after pixel, each pixel's in the order of their leaders
    # (a fragment's place: its pixel's first plus the number of its pixel's leaders before its own), then
    # the other pixels', likewise: one pass over the candidates places the plain pixels' fragments and
    # marks the other pixels' candidates, with no count of the others' fragments needed first
    first = dr.prefix_sum(K)
    others, vis = dr.compress(~plain) if C else None, None
    dr.eval(first)
    keyed = alive
    o_tp = o_m = None
    if LAYERS:
        at_plain = dr.gather(T.Bool, plain, pixel)
        keyed = alive & ~at_plain
        if total_p:
            # (triangle and pixel as one word: two scatters a fragment, not three)
            o_tp, o_m = dr.empty(T.UInt64, total_p), dr.empty(T.UInt64, total_p)
            ok = shown & at_plain

            def place(tri, pixel, m, ok):
                at = dr.gather(T.UInt32, first, pixel, ok) + \
                    T.UInt32(dr.popcnt(dr.gather(T.UInt64, leaders, pixel, ok) & ((m & (~m + 1)) - 1)))
                dr.scatter(o_tp, T.UInt64(tri) | (T.UInt64(pixel) << 32), at, ok)
                dr.scatter(o_m, m, at, ok)
            # in a branch: Dr.Jit skips its gathers and scatters for a SIMD packet with none to place (a
            # back face's span, a keyed pixel's; with no back faces nearly every packet has some)
            if PLACE_BRANCH and not all_front:
                dr.if_stmt(args=(tri, pixel, m, ok), cond=ok, true_fn=place, false_fn=lambda *a: None)
            else:
                place(tri, pixel, m, ok)
        dr.eval(*([o_tp, o_m] if total_p else []), *([keyed] if C else []))     # one kernel
    total = total_p
    # the other pixels: MSAA's z-buffer, in a buffer of their own
    if C:
        slot = dr.zeros(T.UInt32, pixels)
        dr.scatter(slot, dr.arange(T.UInt32, C), others)
        lanes = dr.compress(keyed)
        vis = dr.full(T.UInt64, EMPTY, C * N)
        if dr.width(lanes):
            ctri, cpx, cpy = at(lanes)
            dr.eval(ctri, cpx, cpy)             # one kernel (the mask's and keys' gathers read them)
            base = dr.gather(T.UInt32, slot, T.UInt32(cpy) * width + T.UInt32(cpx)) * N
            cX, cY = cpx << setup.SUBPIXEL_BITS, cpy << setup.SUBPIXEL_BITS
            # the coverage as a mask (the bits of the keys' own edge test, coverage.edges_at), then a key a
            # covered sample
            grid = _grid(fixed[:N]) if f32 else None
            cm = _mask_grid(T, st, ctri, cX, cY, fixed[:N], grid) if grid else \
                _mask(T, st, ctri, cX, cY, fixed[:N], f32)
            p = depth.plane_rows(T, st, ctri)
            for k in range(N):
                key, in_range = depth.plane_key(T, p, ctri, cX + int(fixed[k, 0]), cY + int(fixed[k, 1]), near, far)
                cov = in_range & ((cm & T.UInt64(1 << k)) != 0)
                dr.scatter_reduce(dr.ReduceOp.Min, vis, key, base + k, cov, mode=SAMPLE_REDUCE)
        c_cov, c_lead = pixel_fragments(T, vis, N, N, C)
        dr.scatter(covered, c_cov, others)
        c_K, total_o = coverage.lane_count(T, dr.popcnt(c_lead))
        c_K = T.UInt32(c_K)
        dr.scatter(K, c_K, others)
        # (the count read back enters the kernels opaque: a literal made a new kernel for every count)
        split = dr.opaque(T.UInt32, total_p)
        dr.scatter(first, split + T.UInt32(dr.prefix_sum(c_K)), others)
        if total_o:
            # _sample_fragments' fragments are the others' in order (pixel after pixel, by rank)
            ftri, fpixel, fm, _ = _sample_fragments(T, vis, N, c_lead, others)
            f_tp = T.UInt64(ftri) | (T.UInt64(fpixel) << 32)
            dr.eval(f_tp, fm)
            if o_tp is None:
                o_tp, o_m = f_tp, fm
            else:                               # (concatenated in the centroids' kernel: no copy)
                i = dr.arange(T.UInt32, total_p + total_o)
                mine = i < split
                o_tp = dr.select(mine, dr.gather(T.UInt64, o_tp, i, mine), dr.gather(T.UInt64, f_tp, i - split, ~mine))
                o_m = dr.select(mine, dr.gather(T.UInt64, o_m, i, mine), dr.gather(T.UInt64, fm, i - split, ~mine))
            total += total_o
    dr.eval(K, first, covered)
    if total == 0:
        return dataclasses.replace(_empty(T, pixels, False), first=first, K=K, covered=covered, centre=cbuf)
    return _centroids(T, T.UInt32(o_tp & 0xFFFFFFFF), o_m, T.UInt32(o_tp >> 32), first, K, covered, width, N,
                      pattern, cbuf)


def _empty(T, pixels: int, centre: bool) -> Visibility:
    z = dr.zeros(T.UInt32, 0)
    F64 = dr.float64_array_t(T.Float)
    return Visibility(T.UInt64(z), F64(z), F64(z), z, dr.zeros(T.UInt32, pixels), dr.zeros(T.UInt32, pixels),
                      dr.zeros(T.UInt64, pixels), dr.full(T.UInt64, EMPTY, pixels) if centre else None,
                      T.UInt64(z), z)


def _sample_fragments(T, vis, N: int, leaders, pixel_of):
    """(triangle, pixel, mask, rank) of the fragments of the pixels ``pixel_of`` whose N keys ``vis``
    holds, from their ``leaders`` (pixel_fragments'): rank is the fragment's among its pixel's leaders."""
    K, total = coverage.lane_count(T, dr.popcnt(leaders))
    if total == 0:
        z = dr.zeros(T.UInt32, 0)
        return z, z, T.UInt64(z), z
    shown = dr.compress(K > 0)
    count = T.UInt64(dr.gather(T.UInt64, K, shown))
    dr.eval(count)
    owner, i = coverage.expand(T, count, total)
    local = dr.gather(T.UInt32, shown, owner)

    def drop_lowest(n, bits):
        return n + 1, bits & (bits - 1)

    _, bits = dr.while_loop(state=(dr.zeros(T.UInt32, total), dr.gather(T.UInt64, leaders, local)),
                            cond=lambda n, _: n < i, body=drop_lowest)
    tri = _triangle(dr.gather(T.UInt64, vis, local * N + T.UInt32(dr.tzcnt(bits))))
    m = dr.zeros(T.UInt64, total)
    for k, key in enumerate(_keys(T, vis, local, N, N)):
        m |= dr.select(_triangle(key) == tri, T.UInt64(1 << k), T.UInt64(0))
    return T.UInt32(tri), dr.gather(T.UInt32, pixel_of, local), m, T.UInt32(i)


def _offset_sums(T, m, pattern, N: int):
    """(count, cx, cy) of masks ``m`` over the first N samples of ``pattern``: how many samples each holds
    and the sums of their offsets (Float64, pixels), in fragment.pixel_rate's order (the same bits)."""
    n = dr.width(m)
    F64 = dr.float64_array_t(T.Float)
    fixed = coverage.fixed_pattern(pattern[:N])
    g = _grid(fixed)
    if g and CENTROID_POPCOUNTS:
        # the offsets are multiples of 2^-16 pixel under 1, so every partial sum of them is exact in Float64
        # and the sum is the same in any order: here sum_b 2^b g popcnt(m & M_b) / 2^16, M_b the samples whose
        # offset / g has bit b set (one popcount a bit of the offsets, where a select a sample)
        count = T.UInt32(dr.popcnt(m))
        sums = []
        for axis in (0, 1):
            units = fixed[:, axis] // g
            total = dr.zeros(T.UInt32, n)
            for b in range(int(units.max()).bit_length()):
                M = sum(1 << k for k in range(N) if (int(units[k]) >> b) & 1)
                total += T.UInt32(dr.popcnt(m & T.UInt64(M))) << b
            sums.append(F64(total) * (g / float(setup.ONE)))
        return count, sums[0], sums[1]
    count, cx, cy = dr.zeros(T.UInt32, n), dr.zeros(F64, n), dr.zeros(F64, n)
    for k in range(N):
        same = (m & T.UInt64(1 << k)) != 0
        count += dr.select(same, 1, 0)
        cx += dr.select(same, F64(float(pattern[k, 0])), 0.0)
        cy += dr.select(same, F64(float(pattern[k, 1])), 0.0)
    return count, cx, cy


def _centroid(T, m, pixel, width: int, pattern, N: int):
    """(count, sx, sy): how many of the samples of masks ``m`` there are, and their centroid (Float64
    screen position) in pixels ``pixel`` of a film ``width`` wide."""
    F64 = dr.float64_array_t(T.Float)
    count, cx, cy = _offset_sums(T, m, pattern, N)
    c = F64(count)
    py = pixel // width
    return count, F64(pixel - py * width) + cx / c, F64(py) + cy / c


def _centroids(T, o_tri, o_m, o_pixel, first, K, covered, width: int, N: int, pattern, cbuf) -> Visibility:
    """The Visibility of the ordered fragments (triangle, mask, pixel): their counts and centroids
    (fragment.pixel_rate's sums, in its order: the same bits)."""
    keys = T.UInt64(o_tri)
    count, sx, sy = _centroid(T, o_m, o_pixel, width, pattern, N)
    dr.eval(keys, sx, sy, count)            # one kernel (the shading's kernels would each compute them)
    return Visibility(keys, sx, sy, count, first, K, covered, cbuf, o_m, o_pixel)


# ---------------------------------------------------------------------------------------------------
# Shading samples ([render] shading_samples = S): a fragment shades once per cell of a k x k grid over
# the pixel (S = k^2) that its mask touches, at the centroid of its samples in the cell.

def cell_masks(pattern, N: int, S: int) -> list:
    """The masks of the N coverage samples in each of the S = k x k cells of the pixel (row after row)."""
    k = int(round(S ** 0.5))
    cell = np.floor(pattern[:N, 1] * k).astype(int) * k + np.floor(pattern[:N, 0] * k).astype(int)
    return [sum(1 << i for i in range(N) if cell[i] == q) for q in range(S)]


def cells_fit(N: int, S: int) -> bool:
    """Whether each of the pixel's S cells holds some of the N coverage samples' pattern (what
    scene.cells_fit says without the patterns; a test keeps the two equal)."""
    return all(cell_masks(coverage.sample_pattern(N), N, S))


def cells(T, vis: Visibility, pattern, N: int, S: int, width: int):
    """The shading samples of the fragments ``vis``: (fragment, sx, sy, count, lane) of each (fragment, cell)
    whose mask holds some of the cell's samples, in fragment then cell order; ``lane`` = fragment S + cell,
    its slot in a fragment-major table of S a fragment. (sx, sy): the centroid of those samples, count their
    number. A fragment covering a whole cell shades at that cell's centroid of the pattern."""
    n = dr.width(vis.keys)
    table = T.UInt64(cell_masks(pattern, N, S))
    i = dr.arange(T.UInt32, n * S)
    f = i // S
    m = dr.gather(T.UInt64, vis.masks, f) & dr.gather(T.UInt64, table, i - f * S)
    lane = dr.compress(m != 0)
    f, m = dr.gather(T.UInt32, f, lane), dr.gather(T.UInt64, m, lane)
    count, sx, sy = _centroid(T, m, dr.gather(T.UInt32, vis.pixel, f), width, pattern, N)
    dr.eval(f, sx, sy, count)                # one kernel
    return f, sx, sy, count, lane


def cell_sums(T, colour, count, lane, n: int, S: int):
    """Per fragment (n of them), sum over its cells in order of count x colour: the shading samples'
    ``colour`` at table slots ``lane`` (cells), weighted by the samples each stands for."""
    table = dr.zeros(T.Array3f, n * S)
    dr.scatter(table, colour * T.Float(count), lane)
    base = dr.arange(T.UInt32, n) * S
    total = dr.gather(T.Array3f, table, base)
    for q in range(1, S):
        total = total + dr.gather(T.Array3f, table, base + q)
    return total
