"""Z-buffer visibility: the nearest surface at every sample, in one atomic pass.

Each covered sample proposes the key  (depth bits << 32) | triangle  and the
buffer keeps the minimum: a visibility buffer holding the nearest triangle per
sample. Small triangles go through (triangle, pixel) candidates and an atomic
``scatter_reduce(Min)``; big ones (BIG_TRIANGLE) through tiles, as hardware and
llvmpipe bin them: each 8 x 8 tile lists the big triangles not trivially outside it,
marking those it lies wholly inside (trivial accept: no edge test there), and one lane per
pixel keeps its samples' minimum in registers, with no atomics. Both passes compute the same
key for a sample, so the buffer is the same either way. Depth is the view-space depth
w = -z_camera, interpolated perspective-correctly: 1/w is affine on the screen (a plane through
the snapped vertices' 1/w_i, evaluated in Float64), and w = 1 / that; positive floats
order like their bit patterns, so the 32-bit float's bits sort by depth. w keeps
float32's relative precision at every distance (no 1/z compression of NDC depth),
and equal depths fall to the lower triangle index, in an order fixed by the
triangles' content (geometry.canonical_order): deterministic, whatever the
submission order.
"""
from __future__ import annotations

import functools

import drjit as dr
import numpy as np

from . import backend, coverage, setup
from .backend import Types
from .setup import ScreenTriangles

EMPTY = 0xFFFFFFFFFFFFFFFF


def view_depth(st: ScreenTriangles, lam):
    """w at a sample of the (gathered) triangles st from its screen barycentrics: 1 / sum(lambda_i / w_i)."""
    return dr.rcp(dr.fma(lam[0], st.iw0, dr.fma(lam[1], st.iw1, lam[2] * st.iw2)))


# The z-buffer's per-triangle inputs read as packed rows (coverage.rows, plane_rows): one packet
# gather each instead of ten gathers.
PACKED = True


def plane(T: Types, x0, y0, x1, y1, x2, y2, iw0, iw1, iw2, area):
    """1/w over the screen, the plane through the snapped vertices (Int32 fixed point) and their 1/w:

        1/w(X, Y) = iw0 + a (X - x0) + b (Y - y0),   a = -sum_i iw_i dy_i / (2 area),  b = sum_i iw_i dx_i / (2 area)

    over the edges (dx_i, dy_i) opposite each vertex (dE_i/dX = -dy_i, dE_i/dY = dx_i, and
    lambda_i = E_i / (2 area)). a and b are Float64, returned split as Float32 hi + lo (a table row
    holds Float32; hi + lo keeps 48 bits): (iw0, a_hi, a_lo, b_hi, b_lo), iw0 Float32."""
    F64 = dr.float64_array_t(T.Float)
    x = [F64(x0), F64(x1), F64(x2)]
    y = [F64(y0), F64(y1), F64(y2)]
    iw = [F64(T.Float32(v)) for v in (iw0, iw1, iw2)]          # the Float32 1/w the row keeps
    inv = 1.0 / F64(area)
    a = -(iw[0] * (y[2] - y[1]) + iw[1] * (y[0] - y[2]) + iw[2] * (y[1] - y[0])) * inv
    b = (iw[0] * (x[2] - x[1]) + iw[1] * (x[0] - x[2]) + iw[2] * (x[1] - x[0])) * inv
    out = [T.Float32(iw0)]
    for c in (a, b):
        hi = T.Float32(c)
        out += [hi, T.Float32(c - F64(hi))]
    return out


def _join(hi, lo):
    F64 = dr.float64_array_t(type(hi))
    return F64(hi) + F64(lo)


def plane_columns(T: Types, st: ScreenTriangles) -> list:
    """The columns of the depth rows (plane_rows): x0, y0 (Int32 bits) and the plane."""
    bits = lambda v: dr.reinterpret_array(T.Float32, T.Int32(v))
    return [bits(st.x0), bits(st.y0), *plane(T, st.x0, st.y0, st.x1, st.y1, st.x2, st.y2, st.iw0, st.iw1, st.iw2,
                                             st.area)]


def plane_rows(T: Types, st: ScreenTriangles, tri):
    """(x0, y0, iw0, a, b) of the screen triangles ``tri``, the plane of 1/w (a, b Float64), from one
    packed row each; ``tri`` None only builds the table (outside the symbolic loops that read it)."""
    r = setup.packed_rows(T, st, "depth", lambda: plane_columns(T, st), tri)
    if tri is None:
        return None
    i32 = lambda k: dr.reinterpret_array(T.Int32, r[k])
    return i32(0), i32(1), r[2], _join(r[3], r[4]), _join(r[5], r[6])


def edge_inputs(T: Types, st: ScreenTriangles, tri, float32: bool = False):
    """The edges (coverage.edge_setup) of the screen triangles ``tri``, from their packed coverage row
    (``float32``: in Float32, for triangles that coverage.narrow holds)."""
    return coverage.edge_setup(*coverage.rows(T, st, tri)[:6], float32=float32)


def triangle_inputs(T: Types, st: ScreenTriangles, tri, float32: bool = False):
    """What sample_key reads of the screen triangles ``tri``: their edges and their plane of 1/w;
    read once per lane, outside a loop over its samples."""
    return edge_inputs(T, st, tri, float32), plane_rows(T, st, tri)


def plane_key(T: Types, p, tri, X, Y, near: float, far: float):
    """(key, in range) at fixed-point samples (X, Y) of triangles ``tri`` with 1/w plane p.

    1/w is evaluated in Float64 from the exact offsets X - x0, Y - y0 (~1e-15 relative even where a
    plane reaching the horizon cancels most of iw0), then w in Float32, the key's precision."""
    x0, y0, iw0, a, b = p
    F64 = type(a)
    iw = dr.fma(a, F64(X) - F64(x0), dr.fma(b, F64(Y) - F64(y0), F64(iw0)))
    w = dr.rcp(T.Float32(iw))
    # The depth test's range: nothing nearer than the near plane or beyond the far one.
    in_range = (w <= far) & (w >= near * (1 - 1e-6))
    return (T.UInt64(dr.reinterpret_array(T.UInt32, w)) << 32) | T.UInt64(tri), in_range


def sample_key(T: Types, st: ScreenTriangles, tri, X, Y, near: float, far: float, inputs=None):
    """(key, covered) of fixed-point sample (X, Y) against screen triangles ``tri`` of st
    (``inputs``: their triangle_inputs, if already read)."""
    if PACKED:
        edges, p = inputs or triangle_inputs(T, st, tri)
        covered = coverage.edges_at(edges, X, Y)[1]
    else:
        sti = st.gather(tri)
        covered = coverage.edge_functions(sti, X, Y)[1]
        iw0, ah, al, bh, bl = plane(T, sti.x0, sti.y0, sti.x1, sti.y1, sti.x2, sti.y2, sti.iw0, sti.iw1, sti.iw2,
                                    sti.area)
        p = (sti.x0, sti.y0, iw0, _join(ah, al), _join(bh, bl))
    key, in_range = plane_key(T, p, tri, X, Y, near, far)
    return key, covered & in_range


# The candidate pass's edge functions in Float32, every triangle too wide for them (coverage.narrow)
# sent to the tiled pass (off: Float64, as the tiled pass's; for bench.experiments toggle)
FLOAT32_EDGES = True


# Triangles whose bounding box holds at least this many pixels take the tiled pass (TILE x TILE
# pixel bins, each pixel's lane keeping its own minimum: no atomics); the rest go through
# per-(triangle, pixel) candidates and an atomic minimum. The z-buffer's atomics were most of the
# coverage kernel (4.1 of 8.4 ms for the full-screen quad at 1024^2).
BIG_TRIANGLE = 32 * 32
TILE = 8
TILED_SLOTS = 17            # the tiled pass keeps a lane's S keys in registers: up to 16 spp + the centre
WHOLE = 1 << 31             # the flag of a tile wholly inside its triangle, in its bin entry (triangle index < 2^31)
TRIVIAL_ACCEPT = True       # flag such tiles (off: every tile tests edges; for bench.experiments toggle)
# The bins as a (tile, triangle) matrix where it has at most this many cells per (triangle, tile) pair
# of the triangles' boxes (0: always the counting sort; for bench.experiments toggle)
MATRIX_BINS = 16
# At most this many big triangles (a full-screen quad's two): the matrix's rows are the bins as they
# are, with no compress (0: never; for bench.experiments toggle). Each pixel then visits all of its
# tile's row: with four big triangles that cost more than it saved (two overlapping quads: 1.025 at
# 1024^2, 1.065 at 1080p)
DIRECT_BINS = 2
# and a pixel reads its tile's two cells as one packet of two, where it made a gather per cell (off:
# for bench.experiments toggle)
PAIR_CELLS = True
# and the matrix is made with one lane per cell, in its layout: no (triangle, tile) pairs expanded
# from the triangles' boxes, so no read-back of their count, no prefix sums and no scatter (off: the
# pairs, as for more triangles; for bench.experiments toggle)
DIRECT_LANES = True
# At 1 spp, on a film whose width is a multiple of it, a lane of the tiled pass covers this many
# pixels of a tile's row (0: one pixel a lane; for bench.experiments toggle). 2 and 4 were slower
ROW_PIXELS = 8
# At 1 spp a lane of the candidate pass covers up to this many pixels of a triangle's span, where
# the spans are long enough (coverage.SPAN_MIN_AVERAGE; 0: one pixel a lane, for bench.experiments
# toggle). Spot's frame at 1024^2: 14.09 ms with one, 13.26 with 2, 12.73 with 4, 12.84 with 8
SPAN_PIXELS = 4
# The big triangles' mask and the candidate pass's row counts evaluated in the packed tables' kernel
# (off: two kernels of their own; for bench.experiments toggle)
COUNTS_WITH_TABLES = True

# The candidate pass's samples of a pixel unrolled, each at its pattern offset as a constant, up to
# this many samples (0: always Dr.Jit's loop, each iteration gathering the offsets; for
# bench.experiments toggle). The same bits either way; raster render's one small render keeps the
# loop, which compiles faster (LLVM's compile of scenes/spot.toml, 4 spp and Z: +30 ms unrolled)
UNROLLED_SAMPLES = 17

# _tiled with every triangle big reads the screen triangles' boxes as they are, where it gathered them
# by big_idx (off: for bench.experiments toggle)
ALL_BIG_AS_IS = True


def visibility(T: Types, st: ScreenTriangles, width: int, height: int, pattern: np.ndarray,
               near: float, far: float, allocated: int = 0, rows=None):
    """The visibility buffer: UInt64 keys, one per sample (index (py W + px) S + s), EMPTY where none.

    ``rows``: st -> more packed tables (prepare_rows specs), built in the kernel of the z-buffer's
    own (the fragments' normals and UVs: a kernel, and two switches of LLVM's target, fewer)."""
    S = len(pattern)
    if len(st) == 0:
        return dr.full(T.UInt64, EMPTY, width * height * S)
    # the candidate pass's edge functions in Float32 (coverage.edge_setup): a triangle too wide for
    # them, rare in a small box (a sliver, or one with a vertex far off the film), takes the tiled pass
    f32_edges = FLOAT32_EDGES and PACKED and S <= TILED_SLOTS
    # the big triangles' mask (compress's input) and each triangle's first row and row count (the
    # candidate pass's, coverage.band_rows), evaluated with the packed tables below: each was a
    # kernel of its own, to launch every frame and to compile on a cold start
    counts = functools.partial(_counts, T, st, tuple(map(tuple, pattern.tolist())), f32_edges)
    if PACKED:
        # the z-buffer's rows, and the fragments' core rows of the same triangles, in one kernel
        specs = {"coverage": functools.partial(coverage.row_columns, T, st),
                 "depth": functools.partial(plane_columns, T, st)}
        if setup.packed(T):
            specs["core"] = functools.partial(setup.core_columns, T, st)
            if setup.SCREEN_ROWS:
                specs["screen"] = functools.partial(setup.screen_columns, T, st)
        big, *band = setup.prepare_rows(T, st, {**specs, **(rows(st) if rows else {})},
                                        counts if COUNTS_WITH_TABLES else (counts()[0],), flags=_counts_flags())
    else:
        big, *band = counts()
        if COUNTS_WITH_TABLES:
            dr.eval(big, *band)
    band = band if COUNTS_WITH_TABLES else None
    big_idx = dr.compress(big)
    n_big = dr.width(big_idx)
    # (no second compress where all are of one kind: a kernel less)
    small_idx = dr.arange(T.UInt32, len(st)) if n_big == 0 else \
        dr.zeros(T.UInt32, 0) if n_big == len(st) else dr.compress(~big)
    # the tiled pass writes every sample (EMPTY where none of its triangles is): no clearing first
    # (1.2 ms of the full-screen quad's 4.9 at 1024^2)
    vis = _tiled(T, st, big_idx, width, height, pattern, near, far) if dr.width(big_idx) else \
        dr.full(T.UInt64, EMPTY, width * height * S)
    if dr.width(small_idx) == 0:
        return vis
    P = SPAN_PIXELS if SPAN_PIXELS and S == 1 and PACKED else 1
    # One lane per (triangle, pixel) candidate, or at 1 spp per P pixels of a span; a pixel's samples
    # unrolled (UNROLLED_SAMPLES) or in a symbolic Dr.Jit loop, so that the triangle's data is
    # gathered once per pixel (once per lane's P pixels), not once per sample.
    tri, px, py, held = coverage.candidates(T, st, 1, allocated, samples_per_pixel=S, pattern=pattern,
                                            subset=small_idx if n_big else None,
                                            rows=band,      # (None: COUNTS_WITH_TABLES off)
                                            per_lane=P)
    if dr.width(tri) == 0:
        return vis
    if P > 1 and held is not None:
        fixed = coverage.fixed_pattern(pattern)
        base = T.UInt32(py) * width + T.UInt32(px)
        inputs = triangle_inputs(T, st, tri, f32_edges)
        for j, (X, Y) in enumerate(_row_samples(T.Int32(px), T.Int32(py), fixed, P)):
            key, covered = sample_key(T, st, tri, X, Y, near, far, inputs)
            dr.scatter_reduce(dr.ReduceOp.Min, vis, key, base + j, covered & (held > j), mode=dr.ReduceMode.Direct)
        dr.eval(vis)
        return vis
    base = (T.UInt32(py) * width + T.UInt32(px)) * S
    # fixed-point sample positions fit Int32 (the guard band keeps them under 2^30)
    I = T.Int32 if PACKED else T.Int64
    X0, Y0 = I(px) << setup.SUBPIXEL_BITS, I(py) << setup.SUBPIXEL_BITS
    inputs = triangle_inputs(T, st, tri, f32_edges) if PACKED else None       # loop-invariant: read once

    def propose(s, ox, oy):
        """Sample s, at fixed-point offset (ox, oy) in the pixel, into the buffer."""
        key, covered = sample_key(T, st, tri, X0 + ox, Y0 + oy, near, far, inputs)
        dr.scatter_reduce(dr.ReduceOp.Min, vis, key, base + s, covered, mode=dr.ReduceMode.Direct)

    if S <= UNROLLED_SAMPLES and not backend.one_render():
        fixed = coverage.fixed_pattern(pattern)
        for s in range(S):
            propose(s, int(fixed[s, 0]), int(fixed[s, 1]))
    else:
        OX, OY = coverage.pattern_offsets(T, pattern, I)

        def body(s):
            propose(s, dr.gather(I, OX, s), dr.gather(I, OY, s))
            return (s + 1,)

        dr.while_loop(state=(dr.zeros(T.UInt32, dr.width(tri)),), cond=lambda s: s < S, body=body)
    dr.eval(vis)
    return vis


def _counts(T: Types, st: ScreenTriangles, pattern: tuple, f32_edges: bool):
    """(big, first, count): which triangles take the tiled pass (a box of BIG_TRIANGLE pixels or
    more, or, with ``f32_edges``, too wide for the Float32 edge functions), and coverage.band_rows."""
    S = len(pattern)
    area = (T.Int64(st.bx1 - st.bx0) + 1) * (T.Int64(st.by1 - st.by0) + 1)
    big = (area >= BIG_TRIANGLE) if S <= TILED_SLOTS else dr.full(T.Bool, False, len(st))
    if f32_edges:
        big = big | ~coverage.narrow(T, st)
    return (big, *coverage.band_rows(T, st, np.array(pattern, dtype=np.float64)))


def _counts_flags() -> tuple:
    """The module flags _counts and the z-buffer's columns read (a recording's key: setup.prepare_rows)."""
    return BIG_TRIANGLE, TILED_SLOTS, coverage.BAND_ROWS, coverage.NARROW, coverage.ONE


def _tiled(T: Types, st: ScreenTriangles, big_idx, width: int, height: int, pattern, near, far):
    """The big triangles' z-buffer: each is binned to the TILE x TILE tiles its bounding box overlaps
    and does not trivially miss, flagged where the tile lies wholly inside it (_bins); one lane per
    pixel, or at 1 spp per ROW_PIXELS of a tile's row (_lanes; a SIMD packet shares its tile's
    triangles), runs through its tile's bin keeping the nearest key of each sample in registers,
    testing edges only in the tiles not wholly inside, and writes it once.

    Returns a new visibility buffer with every sample written (EMPTY where no triangle covers it).
    """
    S = len(pattern)
    fixed = coverage.fixed_pattern(pattern)
    B = dr.width(big_idx)
    frozen = FROZEN_PASS and PACKED
    if frozen:
        tables = setup._tables(st)                       # (setup.prepare_rows built them)
        # what both recordings read after their own inputs: the two tables and the plain values
        # that key a recording
        keyed = (tables["depth"], tables["coverage"], width, height, tuple(map(tuple, fixed.tolist())), B,
                 float(near), float(far))
    if frozen and FROZEN_DIRECT and _direct_lanes(B, width, height):
        # the bins made in place and the pass, both replayed: nothing between them is read back
        return _frozen_direct(T.name, T.precision, big_idx, *[getattr(st, k) for k in _DIRECT_FIELDS], *keyed)
    binned = _bins(T, st, big_idx, width, height, fixed)
    if binned is None:
        return dr.full(T.UInt64, EMPTY, width * height * S)
    bins, start, size, B = binned
    if frozen:
        # replayed: the pass's trace (two nested branches a cell, each sample's key) took 0.6-0.8 ms
        # of the host's time before its kernel's launch, every frame
        return _frozen_pass(T.name, T.precision, bins, start, size, *keyed)
    return _pass(T, st, bins, start, size, B, width, height, fixed, near, far)


class _Tables:
    """Stands for the screen triangles in the frozen pass: their packed tables, where plane_rows and
    edge_inputs find them (setup._tables)."""

    def __init__(self, **tables):
        self._tables = tables


def _replayed(backend_name, precision, bins, start, size, depth_rows, coverage_rows, width, height, fixed, B,
              near, far):
    """_pass as dr.freeze records it: Dr.Jit arrays and the plain values that key a recording."""
    return _pass(backend.get(backend_name, precision), _Tables(depth=depth_rows, coverage=coverage_rows), bins, start,
                 size, B, width, height, np.array(fixed, dtype=np.int64), near, far)


_DIRECT_FIELDS = ("bx0", "by0", "bx1", "by1", "x0", "y0", "x1", "y1", "x2", "y2")    # what _bins reads of st there


def _replayed_direct(backend_name, precision, big_idx, *args):
    """_bins (its cells made in place, DIRECT_LANES) and _pass as one recording: the screen triangles'
    fields _DIRECT_FIELDS, their two tables, and the plain values that key a recording."""
    n = len(_DIRECT_FIELDS)
    (depth_rows, coverage_rows, width, height, fixed, B, near, far), fields = args[n:], args[:n]
    T = backend.get(backend_name, precision)
    st = _Tables(depth=depth_rows, coverage=coverage_rows)
    st.__dict__.update(zip(_DIRECT_FIELDS, fields))
    fixed = np.array(fixed, dtype=np.int64)
    cells, _, _, _ = _bins(T, st, big_idx, width, height, fixed)
    return _pass(T, st, cells, None, None, B, width, height, fixed, near, far)


def _direct_lanes(B: int, width: int, height: int) -> bool:
    """Whether _bins makes B big triangles' matrix with a lane per cell (DIRECT_LANES)."""
    return 0 < B <= DIRECT_BINS and DIRECT_LANES and -(-width // TILE) * -(-height // TILE) * B < 2**31


def _recording_key(*_, **__):
    """What else decides the frozen pass's kernels: the flags it reads, and the LLVM target its
    kernels compile for (backend.llvm_target: a replay launches the kernels it recorded)."""
    return ROW_PIXELS, PAIR_CELLS, TILE, setup.SUBPIXEL_BITS, backend._target.get("set"), \
        backend._target.get("set_width")


# The tiled pass is recorded once per (backend, film, pattern, big-triangle count, depth range) and
# _recording_key, and replayed (dr.freeze), so that a test (or a toggle) that changes a flag records
# anew (off: traced every frame; for bench.experiments toggle)
FROZEN_PASS = True
_frozen_pass = dr.freeze(_replayed, limit=32, warn_after=1000, state_fn=_recording_key)
# and for at most DIRECT_BINS big triangles the binning too, whose trace was 0.2-0.3 ms of the host's
# time a frame (off: the binning traced, the pass replayed; for bench.experiments toggle)
FROZEN_DIRECT = True
_frozen_direct = dr.freeze(_replayed_direct, limit=32, warn_after=1000,
                           state_fn=lambda *a, **k: (_recording_key(), TRIVIAL_ACCEPT, DIRECT_LANES))


def _pass(T: Types, st, bins, start, size, B: int, width: int, height: int, fixed: np.ndarray, near, far):
    """The tiled pass over _bins' (bins, start, size, B): a new visibility buffer."""
    S = len(fixed)
    direct = start is None
    lane, t, px, py, alive, samples, P = _lanes(T, width, height, fixed)
    if direct:
        first = t * B                           # (the row's B cells: unrolled below, no loop bound)
    else:
        first = dr.gather(T.UInt32, start, t)
        end = first + dr.gather(T.UInt32, size, t)

    def edge_test(tri):
        edges = edge_inputs(T, st, tri)                             # once for the lane's samples
        return tuple(coverage.edges_at(edges, X, Y)[1] for X, Y in samples)

    def nearer(entry, *keys):
        tri = entry & (WHOLE - 1)
        if not PACKED:
            proposed = [sample_key(T, st, tri, X, Y, near, far) for X, Y in samples]     # (key, covered)
        else:
            p = plane_rows(T, st, tri)                               # once for the lane's samples
            proposed = [plane_key(T, p, tri, X, Y, near, far) for X, Y in samples]      # (key, in range)
            # the edge test only in tiles not wholly inside the triangle: the 8 lanes of a SIMD packet
            # share a tile, and Dr.Jit's branch skips the block when none of them needs it
            inside = dr.if_stmt(args=(tri,), cond=entry < WHOLE, true_fn=edge_test,
                                false_fn=lambda tri: tuple(dr.full(T.Bool, True, dr.width(tri)) for _ in samples))
            proposed = [(key, c & ins) for (key, c), ins in zip(proposed, inside)]
        return tuple(dr.select(c & (key < keys[s]), key, keys[s]) for s, (key, c) in enumerate(proposed))

    def cell(entry, *keys):
        # a miss (0) leaves the keys as they are; the packet's lanes share a tile, so Dr.Jit's branch
        # skips the block for a whole packet
        return dr.if_stmt(args=(entry - 1, *keys), cond=entry != 0, true_fn=nearer,
                          false_fn=lambda entry, *keys: keys)

    def body(i, *keys):
        return (i + 1, *nearer(dr.gather(T.UInt32, bins, i), *keys))

    n = dr.width(lane)
    if direct:
        # the B cells of the pixel's tile in turn, unrolled (B is known here): no loop; two cells read
        # as one packet
        keys = [dr.full(T.UInt64, EMPTY, n) for _ in samples]
        cells = dr.gather(T.ArrayXu, bins, t, shape=(2, n)) if B == 2 and PAIR_CELLS else \
            [dr.gather(T.UInt32, bins, first + j) for j in range(B)]
        for j in range(B):
            keys = list(cell(cells[j], *keys))
    else:
        state = (first, *[dr.full(T.UInt64, EMPTY, n) for _ in samples])
        _, *keys = dr.while_loop(state=state, cond=lambda i, *_: i < end, body=body)
    if P > 1:
        vis = dr.empty(T.UInt64, width * height)
        dr.scatter(vis, T.ArrayXu64(*keys), T.UInt32(py) * (width // P) + T.UInt32(px) // P, alive)
    elif S == 1:
        vis = keys[0]
    else:
        vis = dr.empty(T.UInt64, width * height * S)
        for s in range(S):
            dr.scatter(vis, keys[s], lane * S + s)
    dr.eval(vis)
    return vis


def _bins(T: Types, st: ScreenTriangles, big_idx, width: int, height: int, fixed: np.ndarray):
    """The tiled pass's bins: (bins, start, size, B) with B the number of big triangles, each tile's
    bin bins[start[t]:start[t] + size[t]], an entry the triangle with bit 31 (WHOLE) set where the tile
    lies wholly inside it; or, for at most DIRECT_BINS big triangles, (matrix, None, None, B): tile t's
    cells matrix[B t:B t + B], 0 where the triangle misses the tile, else its entry + 1. None where
    no tile has a triangle."""
    tx, ty = -(-width // TILE), -(-height // TILE)
    B = dr.width(big_idx)
    direct = B <= DIRECT_BINS
    if _direct_lanes(B, width, height):
        # lane = tile B + triangle, the matrix's own layout: a cell, kept where its tile lies in the
        # triangle's box (read from st's evaluated fields: a gather from an expression of them would
        # evaluate it in a kernel of its own)
        lane = dr.arange(T.UInt32, tx * ty * B)
        owner, tile = lane % B, lane // B
        cx, cy = tile % tx, tile // tx
        tri = dr.gather(T.UInt32, big_idx, owner)
        b = [dr.gather(T.Int32, v, tri) // TILE for v in (st.bx0, st.by0, st.bx1, st.by1)]
        inside = (T.Int32(cx) >= b[0]) & (T.Int32(cx) <= b[2]) & (T.Int32(cy) >= b[1]) & (T.Int32(cy) <= b[3])
        total = None
    else:
        # only the fields the binning reads (a Batch's gather traces every one), and none where every
        # triangle is big (a full-screen quad: big_idx is then 0 .. n-1)
        box = [st.bx0, st.by0, st.bx1, st.by1]
        if not (ALL_BIG_AS_IS and B == len(st)):
            box = [dr.gather(type(v), v, big_idx) for v in box]
        bx0, by0, bx1, by1 = box
        t0x, t0y = bx0 // TILE, by0 // TILE
        ntx, nty = bx1 // TILE - t0x + 1, by1 // TILE - t0y + 1
        count, total = coverage.lane_count(T, ntx * nty)
        owner, k = coverage.expand(T, count, total)             # one lane per (triangle, tile) pair
        w = dr.maximum(dr.gather(T.UInt32, T.UInt32(ntx), owner), 1)     # (masked tail lanes gather 0: no SIGFPE)
        cx = dr.gather(T.UInt32, T.UInt32(t0x), owner) + k % w
        cy = dr.gather(T.UInt32, T.UInt32(t0y), owner) + k // w
        tri = dr.gather(T.UInt32, big_idx, owner)             # each pair's screen triangle
        inside = None
    # trivial reject (as llvmpipe's and nvdiffrast's binners do): a tile whose samples all lie
    # strictly outside one edge, judged exactly at the corners of its samples' extent
    xs = [(T.Int32(cx * TILE) << setup.SUBPIXEL_BITS) + int(fixed[:, 0].min()),
          (T.Int32(cx * TILE + TILE - 1) << setup.SUBPIXEL_BITS) + int(fixed[:, 0].max())]
    ys = [(T.Int32(cy * TILE) << setup.SUBPIXEL_BITS) + int(fixed[:, 1].min()),
          (T.Int32(cy * TILE + TILE - 1) << setup.SUBPIXEL_BITS) + int(fixed[:, 1].max())]
    keep, whole = T.Bool(True), T.Bool(True)
    # the edge functions at the four corners (exact in sign, as everywhere: coverage.edges_at)
    edges = coverage.edge_setup(*[dr.gather(type(v), v, tri) for v in (st.x0, st.y0, st.x1, st.y1, st.x2, st.y2)])
    corners = [coverage.edges_at(edges, X, Y)[0] for X in xs for Y in ys]
    for k in range(3):
        reach, low = corners[0][k], corners[0][k]
        for c in corners[1:]:
            reach, low = dr.maximum(reach, c[k]), dr.minimum(low, c[k])
        keep &= reach >= 0
        # trivial accept: every sample of the tile strictly inside all three edges (E is affine, so
        # its least value over the samples' extent is at a corner): no edge test in the tile
        whole &= (low > 0) & TRIVIAL_ACCEPT
    tile = cy * tx + cx
    # a bin entry: the triangle, with bit 31 set where the tile lies wholly inside it
    entry = tri | dr.select(whole, T.UInt32(WHOLE), 0)
    if inside is not None:
        # each tile's row of the matrix is its bin, read in place: nothing read back (see below)
        cells = dr.select(keep & inside, entry + 1, 0)                 # 0: the triangle misses the tile
        dr.eval(cells)
        return cells, None, None, B
    if tx * ty * B < 2**31 and (direct or MATRIX_BINS and tx * ty * B <= MATRIX_BINS * total):
        # few big triangles over many tiles: the bins as a tiles x triangles matrix, and no counting
        # sort (Dr.Jit's scatter_inc took 34 ns a pair here: 0.8-1.1 ms of the quad's 1024^2 frame,
        # 1.3 ms at 1080p, before the direct bins)
        cells = dr.zeros(T.UInt32, tx * ty * B)
        dr.scatter(cells, entry + 1, tile * B + owner, keep)           # 0: the triangle misses the tile
        if direct:
            # at most DIRECT_BINS big triangles (a full-screen quad): each tile's row of the matrix is
            # its bin, read in place. No compress, no prefix sum and nothing read back: the pass is
            # traced while the binning's kernel runs
            dr.eval(cells)
            return cells, None, None, B
        # else compressed in tile-major order
        size = dr.zeros(T.UInt32, tx * ty)
        dr.scatter_reduce(dr.ReduceOp.Add, size, 1, tile, keep, mode=dr.ReduceMode.Direct)
        dr.eval(cells, size)                                             # one kernel
        taken = dr.compress(cells != 0)
        if dr.width(taken) == 0:
            return None
        bins = dr.gather(T.UInt32, cells, taken) - 1
        start = dr.prefix_sum(size)
    else:
        dr.eval(keep, entry, tile)      # one kernel (the gathers below would compute each again)
        kept = dr.compress(keep)
        total = dr.width(kept)
        if total == 0:
            return None
        entry, tile = dr.gather(T.UInt32, entry, kept), dr.gather(T.UInt32, tile, kept)
        # counting sort of the pairs by tile: the bins' sizes, their starts, each pair's slot in its bin
        size = dr.zeros(T.UInt32, tx * ty)
        slot = dr.scatter_inc(size, tile)
        with backend.wide(T):                                  # (2160 pairs of Spot's: 0.13 -> 0.04 ms)
            dr.eval(slot, size)                                # (scatter_inc's result is evaluated once)
        start = dr.prefix_sum(size)
        bins = dr.empty(T.UInt32, total)
        dr.scatter(bins, entry, dr.gather(T.UInt32, start, tile) + slot)
    dr.eval(bins, start, size)
    return bins, start, size, B


def _lanes(T: Types, width: int, height: int, fixed: np.ndarray):
    """The tiled pass's lanes: (lane, tile, px, py, alive, samples, P), a lane's first pixel (px, py)
    in its tile ``tile``, ``alive`` where that pixel's row is on the film, and the fixed-point positions
    (X, Y) of the lane's samples: those of its one pixel (P = 1), or at 1 spp the centres of P pixels
    of a row, px .. px + P - 1 (ROW_PIXELS, on a film whose width is a multiple of it)."""
    S = len(fixed)
    tx, ty = -(-width // TILE), -(-height // TILE)
    I = T.Int32 if PACKED else T.Int64
    P = ROW_PIXELS if ROW_PIXELS and S == 1 and PACKED and width % ROW_PIXELS == 0 and TILE % ROW_PIXELS == 0 else 1
    if P > 1:
        # one lane per P pixels of a tile's row, a tile's lanes together (a SIMD packet of 8: the 8
        # rows of one tile at P = 8): a lane reads its tile's bin and each triangle's plane once for
        # its P pixels, where a lane per pixel read them for each, and writes their keys as one
        # packet. The quad's pass 3.09 -> 1.40 ms, Spot's 1.41 -> 0.54 at 1024^2
        per = TILE // P                         # lanes per row of a tile
        lane = dr.arange(T.UInt32, tx * ty * TILE * per)
        t = lane // (TILE * per)
        k = lane - t * (TILE * per)
        cy = t // tx
        py = cy * TILE + k // per
        px = (t - cy * tx) * TILE + (k % per) * P
        alive = py < height
        px, py = T.Int32(px), T.Int32(py)
        return lane, t, px, py, alive, _row_samples(I(px), I(py), fixed, P), P
    # one lane per pixel in the image's order: 8 neighbours in a row share a tile (TILE = 8, the SIMD
    # width of AVX2; a wider packet spans two tiles), and at 1 spp the lanes' keys are the buffer
    # itself, with no scatter (a tile-major order needed one: 0.5-1 ms of the quad at 1024^2)
    lane = dr.arange(T.UInt32, width * height)
    py = lane // width
    px = lane - py * width
    t = (py // TILE) * tx + px // TILE
    px, py = T.Int32(px), T.Int32(py)
    X0, Y0 = I(px) << setup.SUBPIXEL_BITS, I(py) << setup.SUBPIXEL_BITS
    return lane, t, px, py, True, [(X0 + int(fixed[s, 0]), Y0 + int(fixed[s, 1])) for s in range(S)], 1


def _row_samples(px, py, fixed: np.ndarray, P: int) -> list:
    """The fixed-point positions (X, Y) of the one sample (the pattern ``fixed``'s, at 1 spp) of
    pixels px .. px + P - 1 of row py: a lane's pixels in the tiled pass's row lanes and the candidate
    pass's span lanes."""
    X0, Y0 = px << setup.SUBPIXEL_BITS, py << setup.SUBPIXEL_BITS
    return [(X0 + ((j << setup.SUBPIXEL_BITS) + int(fixed[0, 0])), Y0 + int(fixed[0, 1])) for j in range(P)]


def triangle_at(T: Types, vis, idx):
    """The screen triangle of samples ``idx`` of the visibility buffer, 0 (a safe index) where none:
    read from the keys in the kernel that uses it (a decoded buffer of triangles would be a pass over
    every sample of the image of its own)."""
    key = dr.gather(T.UInt64, vis, idx)
    return dr.select(key != EMPTY, T.UInt32(key & 0xFFFFFFFF), 0)


def decode(T: Types, vis):
    """(covered: Bool, tri: UInt32) of every sample of a visibility buffer."""
    covered = vis != EMPTY
    return covered, T.UInt32(vis & 0xFFFFFFFF)
