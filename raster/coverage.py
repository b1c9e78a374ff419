"""Coverage: which samples does each triangle cover? (sample pattern, candidates, edge functions)

Triangle setup (setup.py) snapped the screen positions to a fixed-point grid of 2^-SUBPIXEL_BITS
pixel; the edge functions are evaluated exactly in sign and zero:

    E_ab(p) = (b.x - a.x)(p.y - a.y) - (b.y - a.y)(p.x - a.x)

in 64-bit integers (edge_functions, the definition) or, as the z-buffer does, in Float64 with an
FMA (edge_functions_f64: the same signs and zeros, tested against exact integers); the candidate
pass does so in Float32 for the triangles narrow enough that every difference is exact in Float32
(edge_setup, narrow).

Exact arithmetic makes E_ba = -E_ab for every sample, so two triangles sharing an
edge never both claim a sample strictly beside it; a sample exactly on an edge
(E = 0) goes to one side only by the top-left fill rule. Setup reordered triangles
to one winding (twice their signed area, E_01(v2), positive: clockwise on the
y-down screen), for which "top" edges run in +x with dy = 0 and "left" edges run
upwards (dy < 0). The guard band (clip.py) keeps |coordinates| < 2^14 pixels, so
with 16 subpixel bits |E| < 2^63 never overflows, and vertices move by at most
2^-17 pixel when snapped.

Work is spread over (triangle, pixel) candidates of each triangle's bounding box,
times the samples of each pixel: no Python loop over triangles, pixels or samples.
"""
from __future__ import annotations

import functools
import math

import drjit as dr
import numpy as np

from . import backend
from .backend import Types
from .errors import RasterError
from .resources import check_candidates
from .setup import ONE, SUBPIXEL_BITS, ScreenTriangles, _hi, _lo, packed_rows


# Sample offsets from the pixel centre in 1/16 pixel, y down: Direct3D's standard patterns.
_D3D = {
    1: [(0, 0)],
    2: [(4, 4), (-4, -4)],
    4: [(-2, -6), (6, -2), (-6, 2), (2, 6)],
    8: [(1, -3), (-1, 3), (5, 1), (-3, -5), (-5, 5), (-7, -1), (3, 7), (7, -7)],
    16: [(1, 1), (-1, -3), (-3, 2), (4, -1), (-5, -2), (2, 5), (5, 3), (3, -5),
         (-2, 6), (0, -7), (-4, -6), (-6, 4), (-8, 0), (7, -4), (6, 7), (-7, -8)],
}


def sample_pattern(spp: int) -> np.ndarray:
    """(spp, 2) sample positions inside the unit pixel, in [0, 1)^2 (x right, y down).

    (Computed once per spp: a copy of the cached pattern.)

    1, 2, 4, 8, 16: Direct3D's fixed patterns; other squares n = k^2: the k x k grid of
    cell centres. All are snapped to the fixed-point grid and centred on the pixel centre:
    Direct3D's 16-sample pattern has its mean at -1/32 pixel in x and y, which shifted the
    whole image by that much and showed as a 0.2% bias against Mitsuba's area averages on
    the Spot check; it is moved by +1/32 (which also takes its sample off the pixel's edge).
    """
    return _sample_pattern(int(spp)).copy()


@functools.lru_cache(maxsize=32)
def _sample_pattern(spp: int) -> np.ndarray:
    if spp in _D3D:
        pts = np.array(_D3D[spp], dtype=np.float64) / 16.0
        pts = 0.5 + pts - pts.mean(axis=0)
    elif math.isqrt(spp) ** 2 == spp:
        k = math.isqrt(spp)
        g = (np.arange(k) + 0.5) / k
        pts = np.stack(np.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    else:
        raise RasterError(f"spp = {spp} has no sample pattern (use 1, 2, 4, 8, 16 or a square such as 64)")
    return np.round(pts * ONE) / ONE


def lane_count(T: Types, count):
    """``count`` (lanes per item) evaluated as UInt64, and its sum read on the host: the sum and
    expand's prefix sum are then reductions of the evaluated array alone, where each of them
    converted ``count`` in a kernel of its own (64 bits: the total is checked before it overflows)."""
    count = T.UInt64(count)
    dr.eval(count)
    return count, int(dr.sum(count)[0])


def expand(T: Types, count, total: int, carry: tuple = (), keep=None, reader: bool = False):
    """Lanes 0 .. total-1 for items with count_i > 0 lanes each: (owner item, index within the item).

    An exclusive prefix sum gives each item's first lane; marking those and an inclusive scan
    gives every lane its owner. ``count``: UInt64, evaluated (lane_count).

    ``carry``: up to three 32-bit arrays of the items, evaluated; each lane then reads its item's
    values and first lane as one packet of four (bits in a Float32 table, as the packed rows are),
    where a gather per value was a branch and a load per lane here, and gets (those values, index
    within the item) instead of the owner.

    ``keep`` (with ``carry``): the items with lanes, indices from a compress; ``count`` and
    ``carry`` are then of every item (0 lanes for the others), and the items are ``keep``'s: their
    offsets and values are gathered in the kernel that scatters them, where gathering them before
    was a kernel of its own.

    ``reader`` (with ``carry``): also a function of lane indices giving the same values at those lanes
    alone, so that a later pass over a few of them does not evaluate every lane's.
    """
    offset = dr.prefix_sum(count)
    if keep is not None:                        # (from the evaluated sum: a conversion first is a kernel)
        offset = dr.gather(T.UInt64, offset, keep)
        carry = tuple(dr.gather(type(c), c, keep) for c in carry)
    offset = T.UInt32(offset)                   # (UInt32 offsets: the lanes' gather below reads 32 bits)
    start = dr.zeros(T.UInt32, total)
    dr.scatter(start, T.UInt32(1), offset, offset > 0)
    table = None
    if carry:
        bits = lambda v: dr.reinterpret_array(T.Float32, v)
        zero = dr.zeros(T.UInt32, dr.width(offset))
        columns = [bits(c) for c in carry] + [bits(zero)] * (3 - len(carry)) + [bits(offset)]
        table = dr.empty(T.Float32, 4 * dr.width(offset))
        dr.scatter(table, dr.float32_array_t(T.Array4f)(*columns), dr.arange(T.UInt32, dr.width(offset)))
    dr.eval(offset, start, *([table] if carry else []))     # one kernel: the conversion and the scatters
    owner = dr.cumsum(start)
    dr.eval(owner)
    lane = dr.arange(T.UInt32, total)
    if not carry:
        return owner, lane - dr.gather(T.UInt32, offset, owner)

    def read(lane, owner):
        r = dr.gather(T.ArrayXf, table, owner, shape=(4, dr.width(lane)))
        return [dr.reinterpret_array(type(c), r[k]) for k, c in enumerate(carry)], \
            lane - dr.reinterpret_array(T.UInt32, r[3])
    if reader:
        return read(lane, owner), lambda lane: read(lane, dr.gather(T.UInt32, owner, lane))
    return read(lane, owner)


def rows(T: Types, st: ScreenTriangles, tri=None):
    """(x0, y0, x1, y1, x2, y2, bx0, bx1) of the screen triangles ``tri`` (Int32), from one packed row
    each (setup.packed_rows: one packet gather of 8); ``tri`` None only builds the table (outside
    the symbolic loops that read it)."""
    r = packed_rows(T, st, "coverage", lambda: row_columns(T, st), tri)
    if tri is None:
        return None
    return [dr.reinterpret_array(T.Int32, r[k]) for k in range(8)]


def row_columns(T: Types, st: ScreenTriangles) -> list:
    """The columns of the coverage rows (rows)."""
    bits = lambda v: dr.reinterpret_array(T.Float32, T.Int32(v))
    return [bits(v) for v in (st.x0, st.y0, st.x1, st.y1, st.x2, st.y2, st.bx0, st.bx1)]


def row_spans(T: Types, st: ScreenTriangles, tri, py, band=(0, ONE - 1), reach=(0, ONE - 1)):
    """The pixels [x0, x1] of row py that triangle ``tri`` can cover: the x-extent of the triangle
    cut to the row's band of sample heights (its vertices in the band, its edges' crossings of the
    band's top and bottom), a few fixed-point units wider than exact, clamped to the bounding box.

    ``band``: the lowest and highest sample offset in y inside the pixel, fixed point (the
    pattern's: at 1 spp the single line y = py + 1/2, where the whole row [py, py + 1) would let a
    small triangle's candidates span pixels no sample of which it can reach); ``reach``: the same
    for the offsets in x.

    In single precision (FLOAT32_SPANS) in Float32, from the vertices' offsets to the box's left edge
    and the row's top, with the band and the slack widened in proportion to the offsets (_extent);
    else in Float64, from the vertices themselves.
    """
    x0_, y0_, x1_, y1_, x2_, y2_, bx0, bx1 = rows(T, st, tri)
    xs, ys = (x0_, x1_, x2_), (y0_, y1_, y2_)
    row = T.Int32(py) << SUBPIXEL_BITS
    if FLOAT32_SPANS and T.precision == "single":
        left = bx0 << SUBPIXEL_BITS
        # exact in Int32: the guard band keeps |x|, |y| < 2^30, and the box and row are on the film
        dx, dy = [T.Float32(v - left) for v in xs], [T.Float32(v - row) for v in ys]
        x0, x1 = _extent(dx, dy, T.Float32(0), band, reach, float32=True)
        x0, x1 = x0 + bx0, x1 + bx0
    else:
        F64 = dr.float64_array_t(T.Float)
        x0, x1 = _extent([F64(v) for v in xs], [F64(v) for v in ys], F64(row), band, reach)
    return dr.maximum(x0, bx0), dr.minimum(x1, bx1)


def _extent(vx, vy, row, band, reach, float32: bool = False):
    """row_spans' pixels [x0, x1] before the clamp to the box, in the type of vx (the fixed-point x
    and y of the three vertices; ``row`` the row's top): the exact extent, 4 units of slack either
    side for the rounding of the crossings (Float64: some 1e-6 units).

    ``float32``: vx, vy are Float32 offsets of magnitude at most M (the largest of them). Below 2^23
    units they are the exact integers, and the extent is found to within 14 M 2^-24 units: the edge's
    differences are exact, its slope one rounding, the crossing's product two (at most |vx[b] -
    vx[a]| < 2M where the edge crosses the line), the sum one. Above 2^23 the offsets are rounded, by
    at most d = M 2^-24 each: they are the vertices of a triangle within d of the true one, whose
    points on a line of the band lie within d (in x and y) of this one's points in the band widened
    by d; the band is so widened, by M 2^-22 + 1, and the slack is 4 + M 2^-19 units (under 20 units,
    1/3,000 pixel, below 128 pixels' offsets: a wider span only where the extent ends that close to
    a pixel's samples, and the same coverage, which the edge functions decide)."""
    F = type(vx[0])
    lo_band, hi_band, slack = row + band[0], row + band[1], 4
    if float32:
        m = dr.maximum(dr.maximum(dr.maximum(dr.abs(vx[0]), dr.abs(vx[1])), dr.abs(vx[2])),
                       dr.maximum(dr.maximum(dr.abs(vy[0]), dr.abs(vy[1])), dr.abs(vy[2])))
        widen = dr.fma(m, 2.0 ** -22, 1.0)
        lo_band, hi_band, slack = lo_band - widen, hi_band + widen, dr.fma(m, 2.0 ** -19, 4.0)
    lo, hi = F(math.inf), F(-math.inf)
    for k in range(3):
        inside = (vy[k] >= lo_band) & (vy[k] <= hi_band)
        lo = dr.select(inside, dr.minimum(lo, vx[k]), lo)
        hi = dr.select(inside, dr.maximum(hi, vx[k]), hi)
        a, b = k, (k + 1) % 3
        dy = vy[b] - vy[a]
        # the edge's slope, one division for both crossings
        slope = (vx[b] - vx[a]) / dr.select(dy != 0, dy, 1.0)
        for yl in (lo_band, hi_band):
            crosses = (dy != 0) & (dr.minimum(vy[a], vy[b]) <= yl) & (dr.maximum(vy[a], vy[b]) >= yl)
            x = vx[a] + (yl - vy[a]) * slope
            lo = dr.select(crosses, dr.minimum(lo, x), lo)
            hi = dr.select(crosses, dr.maximum(hi, x), hi)
    # pixel px holds samples at px ONE + reach: the pixels with one in [lo, hi] widened by the slack
    I = dr.int32_array_t(F)
    return I(dr.ceil((lo - reach[1] - slack) * (1.0 / ONE))), I(dr.floor((hi - reach[0] + slack) * (1.0 / ONE)))


# The row spans in Float32 in single precision, from offsets within the triangle's box (row_spans:
# a Float64 operation is half as wide on AVX2, and 1/64 as fast on a consumer GPU); off: Float64,
# as in double precision, for bench.experiments toggle
FLOAT32_SPANS = True


def band_rows(T: Types, st: ScreenTriangles, pattern: np.ndarray | None = None):
    """(first, count): each triangle's first row (Int32) and how many rows (UInt64, at least 1) of its
    bounding box can hold a covered sample: with the sample ``pattern`` (BAND_ROWS), the rows py whose
    band of sample heights [py ONE + lo, py ONE + hi] meets the triangle's extent [y_min, y_max] in y,

        ceil((y_min - hi) / ONE) <= py <= floor((y_max - lo) / ONE),

    in Int32 (an arithmetic shift floors); at 1 spp the band is the pixel centres' line, which 14-25%
    of a small triangle's box rows miss (the spheres', the Bunny's at 1024^2). A triangle whose box
    holds no such row keeps one row of it, whose span is empty, since expand takes no item of 0."""
    if pattern is None or not BAND_ROWS:
        return st.by0, T.UInt64(st.by1 - st.by0 + 1)
    fixed = fixed_pattern(pattern)
    lo, hi = int(fixed[:, 1].min()), int(fixed[:, 1].max())
    y_min, y_max = _lo(st.y0, st.y1, st.y2), _hi(st.y0, st.y1, st.y2)
    first = dr.minimum(dr.maximum(-((hi - y_min) >> SUBPIXEL_BITS), st.by0), st.by1)
    last = dr.minimum((y_max - lo) >> SUBPIXEL_BITS, st.by1)
    return first, T.UInt64(dr.maximum(last - first + 1, 1))


# candidates' rows cut to the band of the pattern's sample heights (band_rows; off: every row of the
# box, for bench.experiments toggle)
BAND_ROWS = True


def candidates(T: Types, st: ScreenTriangles, samples: int, allocated: int = 0, samples_per_pixel: int | None = None,
               pattern: np.ndarray | None = None, subset=None, rows=None, per_lane: int = 1, reader: bool = False):
    """Expand every triangle (of ``subset``, indices into st, if given) into (triangle, pixel, sample)
    lanes: per row of its bounding box that its samples can reach (band_rows), the span of pixels it
    can reach (row_spans), so that a large triangle does not test its whole box.

    Returns (tri: UInt32 index into st, px: Int32, py: Int32, s: UInt32), one lane per sample of every
    pixel of every span. With the sample ``pattern``, rows and spans are cut to the band of its
    samples' heights. ``rows``: band_rows(T, st, pattern), evaluated by the caller (else made here).
    ``per_lane`` P > 1 (at one sample a lane): where the spans average at least SPAN_MIN_AVERAGE
    pixels, one lane per P pixels of a span instead, and the fourth value is how many of px .. px + P
    - 1 the lane holds (1 .. P; a span's last lane may hold fewer); elsewhere one lane a pixel, and
    the fourth value None. ``reader``: a fifth value, a function of lane indices giving (tri, px, py)
    at those lanes alone (at one sample a lane, without per_lane).
    """
    n = len(st) if subset is None else dr.width(subset)
    if n == 0:
        z = dr.zeros(T.UInt32, 0)
        return _gathered(T, (z, T.Int32(z), T.Int32(z), z), reader)
    if rows is None:
        rows = band_rows(T, st, pattern)
        dr.eval(*rows)                  # one kernel (the rows' first row is gathered below)
    first, count = rows
    if subset is None:
        bh, n_rows = count, int(dr.sum(count)[0])
    else:
        bh, n_rows = lane_count(T, dr.gather(T.UInt64, count, subset))
    owner, ly = expand(T, bh, n_rows)
    tri_r = owner if subset is None else dr.gather(T.UInt32, subset, owner)
    py_r = dr.gather(T.Int32, first, tri_r) + T.Int32(ly)
    if pattern is None:
        x0, x1 = row_spans(T, st, tri_r, py_r)
    else:
        fixed = fixed_pattern(pattern)
        x0, x1 = row_spans(T, st, tri_r, py_r, band=(int(fixed[:, 1].min()), int(fixed[:, 1].max())),
                           reach=(int(fixed[:, 0].min()), int(fixed[:, 0].max())))
    spans = x1 >= x0            # (evaluated with them: compress would evaluate it in a kernel of its own)
    items = None                # (expand's keep)
    if samples == 1 and ROW_PACKETS and EXPAND_GATHERS:
        # every span's count (0 for an empty one; in 64 bits, as an empty span's x1 may be Int32's
        # least), so that expand gathers the kept spans' values itself: no kernel gathering them first
        width = T.UInt64(dr.maximum(T.Int64(x1) - T.Int64(x0) + 1, 0))      # expand's count (lane_count)
        with backend.wide(T):
            dr.eval(tri_r, py_r, x0, width, spans)              # one kernel: the spans
        keep = items = dr.compress(spans)
    else:
        dr.eval(py_r, x0, x1, spans)    # one kernel: the gathers below would evaluate each of them apart (3 x the spans)
        keep = dr.compress(spans)
        tri_r, py_r, x0, x1 = (dr.gather(type(v), v, keep) for v in (tri_r, py_r, x0, x1))
        width = T.UInt64(x1 - x0 + 1) if dr.width(keep) else dr.zeros(T.UInt64, 0)   # expand's count (lane_count)
        dr.eval(tri_r, py_r, x0, width)
    total = int(dr.sum(width)[0]) if dr.width(keep) else 0   # 64-bit: checked before any overflow
    lanes = total * samples
    check_candidates(total, allocated, T.name)
    if total * (samples_per_pixel or samples) >= 2 ** 32:
        raise RasterError(f"this render needs {total * (samples_per_pixel or samples):,} coverage tests, past the "
                          f"2^32 limit of one pass: lower the film size or spp")
    if total == 0:
        z = dr.zeros(T.UInt32, 0)
        return _gathered(T, (z, T.Int32(z), T.Int32(z), z), reader)
    if per_lane > 1 and items is not None and total >= SPAN_MIN_AVERAGE * dr.width(items):
        # long spans: a lane per P pixels of a span, with its triangle, first pixel, and row and the
        # span's last pixel in one 32-bit value (both under 2^16), read as expand's packet
        count = (width + (per_lane - 1)) // per_lane
        ends = T.UInt32(py_r) | (T.UInt32(x0 + T.Int32(width) - 1) << 16)
        dr.eval(count, ends)                                 # one kernel
        (tri, first, ends), lx = expand(T, count, int(dr.sum(count)[0]), carry=(tri_r, x0, ends), keep=items)
        px = first + T.Int32(lx * per_lane)
        return tri, px, T.Int32(ends & 0xFFFF), T.UInt32(dr.minimum(T.Int32(ends >> 16) - px + 1, per_lane))
    if samples == 1 and ROW_PACKETS:
        out = expand(T, width, total, carry=(tri_r, x0, py_r), keep=items, reader=reader)
        ((tri, first, py), lx), read = out if reader else (out, None)
        res = tri, first + T.Int32(lx), py, None if per_lane > 1 else dr.zeros(T.UInt32, total)
        if not reader:
            return res

        def at(lane):
            (t, f, y), x = read(lane)
            return t, f + T.Int32(x), y
        return (*res, at)
    row, lx = expand(T, width, total)
    if samples > 1:
        lane = dr.arange(T.UInt32, lanes)
        cand = lane // samples
        s = lane - cand * samples
        row, lx = dr.gather(T.UInt32, row, cand), dr.gather(T.UInt32, lx, cand)
    else:
        s = dr.zeros(T.UInt32, total)
    tri = dr.gather(T.UInt32, tri_r, row)
    px = dr.gather(T.Int32, x0, row) + T.Int32(lx)
    py = dr.gather(T.Int32, py_r, row)
    return _gathered(T, (tri, px, py, s), reader)


def _gathered(T: Types, res: tuple, reader: bool) -> tuple:
    """candidates' result, with its reader (gathers from the lanes' values) where asked for."""
    if not reader:
        return res
    tri, px, py = res[:3]
    return (*res, lambda lane: (dr.gather(T.UInt32, tri, lane), dr.gather(T.Int32, px, lane),
                                dr.gather(T.Int32, py, lane)))


# candidates with per_lane: the spans' average width (pixels) from which a lane takes several
# pixels of a span. Spot's spans average 6.6 pixels at 1024^2 (0.91-0.97 of its frame with 4 a
# lane); with 4 a lane the 81,920 sphere's, of 2.9, gave 1.00, the Bunny's (2.2) 1.02, the 327,680
# sphere's (1.7) 1.08
SPAN_MIN_AVERAGE = 4.0
# candidates' lanes read their span's values as one packet (expand's carry; off: four gathers a
# lane, for bench.experiments toggle)
ROW_PACKETS = True
# and expand gathers the kept spans' values itself (off: a kernel gathers them first; for
# bench.experiments toggle)
EXPAND_GATHERS = True


def sample_offset(F, pattern: np.ndarray, s):
    """(ox, oy), of type F: the offset of sample s inside its pixel (exact in Float32 and Float64)."""
    # from lists: Dr.Jit's own (aligned) memory, so the kernel stays the same frame to frame
    return tuple(dr.gather(F, F(pattern[:, k].tolist()), s) for k in (0, 1))


def sample_position_float(T: Types, pattern: np.ndarray, px, py, s):
    """Float64 screen position of sample s of pixel (px, py) (the same point as sample_position)."""
    F64 = dr.float64_array_t(T.Float)
    ox, oy = sample_offset(F64, pattern, s)
    return F64(px) + ox, F64(py) + oy


def screen_barycentrics(T: Types, st: ScreenTriangles, sx, sy):
    """lambda_i = E_i / sum_j E_j at Float64 screen points, from the unsnapped vertices.

    The fixed-point edge functions decide coverage; these carry the full precision of
    the vertex positions for interpolation. A covered sample within rounding of an
    edge can see a tiny negative E_i: it is clamped to 0, so lambda lies in [0, 1]
    and sums to 1 on every covered sample.
    """
    def e(ax, ay, bx, by):
        return dr.maximum((bx - ax) * (sy - ay) - (by - ay) * (sx - ax), 0.0)
    e0 = e(st.fx1, st.fy1, st.fx2, st.fy2)
    e1 = e(st.fx2, st.fy2, st.fx0, st.fy0)
    e2 = e(st.fx0, st.fy0, st.fx1, st.fy1)
    total = e0 + e1 + e2
    inv = dr.select(total > 0, dr.rcp(total), 0.0)
    third = dr.select(total > 0, 0.0, 1.0 / 3.0)        # a sample of a sliver below rounding: its centroid
    return [T.Float(e0 * inv + third), T.Float(e1 * inv + third), T.Float(e2 * inv + third)]


def _divided_by_sum(lam):
    """The clamped lambdas divided by their sum (at least 1 where the planes are exact: they sum to 1)."""
    inv = dr.rcp(lam[0] + lam[1] + lam[2])
    return [v * inv for v in lam]


def plane_barycentrics(T: Types, plane, sx, sy, normalise: bool = True):
    """lambda_i at Float64 screen points (sx, sy) from barycentric_plane's (x0, y0, b1, c1, b2, c2, a).

    As in screen_barycentrics, a covered sample within rounding of an edge can see a tiny negative
    lambda_i: it is clamped to 0 and the three divided by their sum (the planes sum to 1, so the
    clamped ones to at least 1), so lambda lies in [0, 1] and sums to 1 (to rounding) on every
    covered sample. That division is in T.Float: lambda_i is rounded to it anyway. ``normalise=False``
    returns the clamped lambdas undivided (interpolate.ONE_DIVISION divides once, later).
    """
    x0, y0, b1, c1, b2, c2, a = plane[:7]
    dx, dy = sx - x0, sy - y0
    l1 = dr.fma(b1, dx, dr.fma(c1, dy, a))
    l2 = dr.fma(b2, dx, dr.fma(c2, dy, a))
    l0 = 1.0 - l1 - l2
    lam = [T.Float(dr.maximum(v, 0.0)) for v in (l0, l1, l2)]
    return _divided_by_sum(lam) if normalise else lam


def plane_barycentrics32(T: Types, plane, px, py, ox, oy, normalise: bool = True):
    """lambda_i, Float32, at the points (px + ox, py + oy) of integer pixel coordinates px, py (Float32)
    and offsets ox, oy inside the pixel, from barycentric_plane32's (X0, Y0, a1, a2, b1, c1, b2, c2)
    rounded to Float32; clamped and divided by their sum as in plane_barycentrics (``normalise``).

    The error before the clamp stays within 2^-22 (|a_i| + |b_i dx| + |c_i dy| + 1)
    (tests/test_coverage.py, against exact rational barycentrics): absolute, where the Float64
    planes' is relative to lambda_i after its rounding to Float32, so a triangle whose small lambda
    can carry a large 1/w takes those instead (needs_float64)."""
    X0, Y0, a1, a2, b1, c1, b2, c2 = plane[:8]
    dx, dy = (px - X0) + ox, (py - Y0) + oy
    l1 = dr.fma(b1, dx, dr.fma(c1, dy, a1))
    l2 = dr.fma(b2, dx, dr.fma(c2, dy, a2))
    lam = [dr.maximum(v, 0.0) for v in (1.0 - l1 - l2, l1, l2)]
    return _divided_by_sum(lam) if normalise else lam


def fixed_pattern(pattern: np.ndarray) -> np.ndarray:
    """(S, 2) int64: the pattern's sample offsets inside the pixel in fixed point (x, y)."""
    return np.round(np.asarray(pattern) * ONE).astype(np.int64)


def pattern_offsets(T: Types, pattern: np.ndarray, I=None):
    """The pattern's sample offsets inside the pixel, fixed point (x, y, one per sample), as Int64
    or as the integer type ``I`` (made from the values: a conversion was a kernel of its own)."""
    fixed = fixed_pattern(pattern)
    return tuple((I or T.Int64)(fixed[:, k].tolist()) for k in (0, 1))


def sample_position(T: Types, pattern: np.ndarray, px, py, s):
    """Fixed-point screen position of sample s of pixel (px, py)."""
    ox, oy = pattern_offsets(T, pattern)
    return ((T.Int64(px) << SUBPIXEL_BITS) + dr.gather(T.Int64, ox, s),
            (T.Int64(py) << SUBPIXEL_BITS) + dr.gather(T.Int64, oy, s))


def fixed_vertices(st: ScreenTriangles):
    """x0, y0, x1, y1, x2, y2 of the (gathered) triangles as Int64: their products need 64 bits."""
    I = dr.int64_array_t(type(st.x0))
    return [I(v) for v in (st.x0, st.y0, st.x1, st.y1, st.x2, st.y2)]


def top_left(dx, dy):
    """Whether the edge (dx, dy) is a top or a left edge, whose samples at E = 0 the triangle takes."""
    return (dy < 0) | ((dy == 0) & (dx > 0))


def _edge(ax, ay, bx, by, px, py):
    """E_ab(p) and whether a sample with E = 0 belongs to the triangle (top-left rule)."""
    dx, dy = bx - ax, by - ay
    e = dx * (py - ay) - dy * (px - ax)
    return e, (e > 0) | ((e == 0) & top_left(dx, dy))


def edge_functions_f64(x0, y0, x1, y1, x2, y2, px, py):
    """The same (E_12, E_20, E_01) and inside test as edge_functions, in Float64 from Int32 vertices and
    sample positions: every difference is an integer below 2^31, so exact in Float64, and each
    E = dx dy' - dy dx' is Kahan's 2 x 2 determinant with an FMA (w = dy dx'; err = fma(dy, dx', -w)
    = dy dx' - w exactly; E = fma(dx, dy', -w) - err), whose error is at most 2 ulp of E itself
    (Jeannerod, Louvet and Muller 2013): the sign, and E = 0, are exact, as in 64-bit integers.

    Why not Int64: this CPU's vector units (AVX2) have no 64-bit integer multiply nor conversion to
    float, which LLVM emulates or does lane by lane; Float64 multiplies and FMAs are native, here and
    on a GPU. The values are E to within 2 ulp of Float64, for the depth.
    """
    return edges_at(edge_setup(x0, y0, x1, y1, x2, y2), px, py)


def edge_setup(x0, y0, x1, y1, x2, y2, float32: bool = False):
    """What edge_functions_f64 needs of a triangle, once per lane: per edge (a, dx, dy, top-left) in
    Float64, opposite vertices 0, 1, 2. (Outside a loop over samples it is not recomputed per sample.)

    ``float32``: the same edges in Float32 (a kept Int32, dx and dy Float32), for triangles narrow
    enough (narrow) that every difference edges_at forms is an integer of at most 2^24 units, exact in
    Float32: Kahan's determinant keeps its 2 ulp bound in any binary precision, so the signs and zeros
    are exact as in Float64, with twice the lanes of a Float64 vector on AVX2 (and no Float64 on a GPU)."""
    F = (dr.float32_array_t if float32 else dr.float64_array_t)(type(x0))
    # (in Float32 the vertices stay Int32: edges_at takes the samples' offsets to them in Int32)
    v = [(x0, y0), (x1, y1), (x2, y2)] if float32 else [(F(x0), F(y0)), (F(x1), F(y1)), (F(x2), F(y2))]
    out = []
    for a, b in ((1, 2), (2, 0), (0, 1)):
        (ax, ay), (bx, by) = v[a], v[b]
        dx, dy = bx - ax, by - ay
        out.append((ax, ay, F(dx), F(dy), top_left(dx, dy)))
    return out


# The widest triangle, in fixed-point units in x and in y, whose edge functions edge_setup(float32=True)
# may evaluate: a sample of its pixel box lies less than one pixel beyond its vertices, so each
# difference edges_at forms is at most NARROW + ONE - 1 < 2^24 units, an integer exact in Float32
NARROW = (1 << 24) - ONE


def narrow(T: Types, st: ScreenTriangles):
    """Whether the triangles st are at most NARROW units wide and high (their vertices' extents, in
    UInt32: the guard band keeps a difference of two vertices under 2^31)."""
    ex = T.UInt32(_hi(st.x0, st.x1, st.x2)) - T.UInt32(_lo(st.x0, st.x1, st.x2))
    ey = T.UInt32(_hi(st.y0, st.y1, st.y2)) - T.UInt32(_lo(st.y0, st.y1, st.y2))
    return (ex <= NARROW) & (ey <= NARROW)


def edges_at(setup, px, py):
    """(E_12, E_20, E_01) and the inside test at Int32 fixed-point samples (px, py), from edge_setup
    (Float64 or Float32: in Float32 the offsets to the edge's first vertex are taken in Int32, then
    converted, where a Float32 sample position would be rounded)."""
    F = type(setup[0][2])
    float32 = dr.type_v(F) == dr.VarType.Float32
    if not float32:
        X, Y = F(px), F(py)
    es, inside = [], True
    for ax, ay, dx, dy, tl in setup:
        rx, ry = (F(px - ax), F(py - ay)) if float32 else (X - ax, Y - ay)
        w = dy * rx
        err = dr.fma(dy, rx, -w)
        e = dr.fma(dx, ry, -w) - err
        es.append(e)
        inside = inside & ((e > 0) | ((e == 0) & tl))
    return es, inside


def edge_functions(st: ScreenTriangles, px, py):
    """(E_12, E_20, E_01) at fixed-point sample positions, and whether all three pass.

    E_12 weighs vertex 0 (it is twice the area of the sub-triangle opposite v0), etc.;
    their sum is twice the triangle's area.
    """
    x0, y0, x1, y1, x2, y2 = fixed_vertices(st)
    e0, in0 = _edge(x1, y1, x2, y2, px, py)
    e1, in1 = _edge(x2, y2, x0, y0, px, py)
    e2, in2 = _edge(x0, y0, x1, y1, px, py)
    return (e0, e1, e2), in0 & in1 & in2
