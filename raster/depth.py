"""Z-buffer visibility: the nearest surface at every sample, in one atomic pass.

Each covered sample proposes the key  (depth bits << 32) | triangle  and the
buffer keeps the minimum: a visibility buffer holding the nearest triangle per
sample. Small triangles go through (triangle, pixel) candidates and an atomic
``scatter_reduce(Min)``; big ones (BIG_TRIANGLE) through tiles, as hardware and
llvmpipe bin them: each 8 x 8 tile lists the big triangles not trivially outside it,
and one lane per pixel keeps its samples' minimum in registers, with no atomics.
Both passes compute the same key for a sample, so the buffer is the same either way. Depth is the view-space depth w = -z_camera,
interpolated perspective-correctly as 1 / sum(lambda_i / w_i); positive floats
order like their bit patterns, so the 32-bit float's bits sort by depth. w keeps
float32's relative precision at every distance (no 1/z compression of NDC depth),
and equal depths fall to the lower triangle index, in an order fixed by the
triangles' content (geometry.canonical_order): deterministic, whatever the
submission order.
"""
from __future__ import annotations

import drjit as dr
import numpy as np

from . import coverage
from .backend import Types
from .coverage import ScreenTriangles

EMPTY = 0xFFFFFFFFFFFFFFFF


def view_depth(st: ScreenTriangles, lam, iw=None):
    """w at a sample of the (gathered) triangles st from its screen barycentrics: 1 / sum(lambda_i / w_i)
    (``iw``: the three 1/w_i, where they were read apart from st)."""
    iw0, iw1, iw2 = iw or (st.iw0, st.iw1, st.iw2)
    return dr.rcp(dr.fma(lam[0], iw0, dr.fma(lam[1], iw1, lam[2] * iw2)))


# The z-buffer's per-triangle inputs read as one packed row (coverage.rows): one packet gather
# instead of ten.
PACKED = True


def triangle_inputs(T: Types, st: ScreenTriangles, tri):
    """What sample_key reads of the screen triangles ``tri``: their edges (coverage.edge_setup),
    1 / (2 area) and 1/w at the vertices; computed once per lane, outside a loop over its samples."""
    x0, y0, x1, y1, x2, y2, inv_area, iw0, iw1, iw2 = coverage.rows(T, st, tri)[:10]
    return coverage.edge_setup(x0, y0, x1, y1, x2, y2), inv_area, iw0, iw1, iw2


def sample_key(T: Types, st: ScreenTriangles, tri, X, Y, near: float, far: float, inputs=None):
    """(key, covered) of fixed-point sample (X, Y) against screen triangles ``tri`` of st
    (``inputs``: their triangle_inputs, if already read)."""
    if PACKED:
        edges, inv_area, iw0, iw1, iw2 = inputs or triangle_inputs(T, st, tri)
        e, covered = coverage.edges_at(edges, X, Y)
    else:
        sti = st.gather(tri)
        e, covered = coverage.edge_functions(sti, X, Y)
        inv_area, iw0, iw1, iw2 = dr.rcp(T.Float(sti.area)), sti.iw0, sti.iw1, sti.iw2
    # The test's depth from the exact edge functions, lambda_i = E_i / (2 area), in the working
    # precision: ~1e-7 relative, enough to order surfaces (the shading pass recomputes w from the
    # unsnapped Float64 positions), and cheaper than those in this hottest kernel.
    w = view_depth(None, [T.Float(ei) * inv_area for ei in e], (iw0, iw1, iw2))
    # The depth test's range: nothing nearer than the near plane or beyond the far one.
    covered &= (w <= far) & (w >= near * (1 - 1e-6))
    return (T.UInt64(dr.reinterpret_array(T.UInt32, T.Float32(w))) << 32) | T.UInt64(tri), covered


# Triangles whose bounding box holds at least this many pixels take the tiled pass (TILE x TILE
# pixel bins, each pixel's lane keeping its own minimum: no atomics); the rest go through
# per-(triangle, pixel) candidates and an atomic minimum. The z-buffer's atomics were most of the
# coverage kernel (4.1 of 8.4 ms for the full-screen quad at 1024^2).
BIG_TRIANGLE = 32 * 32
TILE = 8
TILED_SLOTS = 17            # the tiled pass keeps a lane's S keys in registers: up to 16 spp + the centre


def visibility(T: Types, st: ScreenTriangles, width: int, height: int, pattern: np.ndarray,
               near: float, far: float, allocated: int = 0):
    """The visibility buffer: UInt64 keys, one per sample (index (py W + px) S + s), EMPTY where none."""
    S = len(pattern)
    if len(st) == 0:
        return dr.full(T.UInt64, EMPTY, width * height * S)
    area = (T.Int64(st.bx1 - st.bx0) + 1) * (T.Int64(st.by1 - st.by0) + 1)
    big = (area >= BIG_TRIANGLE) if S <= TILED_SLOTS else dr.full(T.Bool, False, len(st))
    big_idx, small_idx = dr.compress(big), dr.compress(~big)
    if PACKED:
        coverage.rows(T, st)
    # the tiled pass writes every sample (EMPTY where none of its triangles is): no clearing first
    # (1.2 ms of the full-screen quad's 4.9 at 1024^2)
    vis = _tiled(T, st, big_idx, width, height, pattern, near, far) if dr.width(big_idx) else \
        dr.full(T.UInt64, EMPTY, width * height * S)
    if dr.width(small_idx) == 0:
        return vis
    # One lane per (triangle, pixel) candidate; its samples in a symbolic Dr.Jit loop, so that the
    # triangle's data is gathered once per pixel, not once per sample.
    tri, px, py, _ = coverage.candidates(T, st, 1, allocated, samples_per_pixel=S, pattern=pattern,
                                         subset=small_idx if dr.width(big_idx) else None)
    if dr.width(tri) == 0:
        return vis
    base = (T.UInt32(py) * width + T.UInt32(px)) * S
    # fixed-point sample positions fit Int32 (the guard band keeps them under 2^30)
    I = T.Int32 if PACKED else T.Int64
    X0, Y0 = I(px) << coverage.SUBPIXEL_BITS, I(py) << coverage.SUBPIXEL_BITS
    OX, OY = (I(o) for o in coverage.pattern_offsets(T, pattern))

    inputs = triangle_inputs(T, st, tri) if PACKED else None       # loop-invariant: read once

    def body(s):
        key, covered = sample_key(T, st, tri, X0 + dr.gather(I, OX, s), Y0 + dr.gather(I, OY, s),
                                  near, far, inputs)
        dr.scatter_reduce(dr.ReduceOp.Min, vis, key, base + s, covered, mode=dr.ReduceMode.Direct)
        return (s + 1,)

    dr.while_loop(state=(dr.zeros(T.UInt32, dr.width(tri)),), cond=lambda s: s < S, body=body)
    dr.eval(vis)
    return vis


def _tiled(T: Types, st: ScreenTriangles, big_idx, width: int, height: int, pattern, near, far):
    """The big triangles' z-buffer: each is binned to the TILE x TILE tiles its bounding box overlaps;
    one lane per pixel (tile by tile, so that a SIMD packet shares its tile's triangles) runs through
    its tile's bin keeping the nearest key of each sample in registers, and writes it once.

    Returns a new visibility buffer with every sample written (EMPTY where no triangle covers it).
    """
    S = len(pattern)
    tx, ty = -(-width // TILE), -(-height // TILE)
    b = st.gather(big_idx)
    t0x, t0y = b.bx0 // TILE, b.by0 // TILE
    ntx, nty = b.bx1 // TILE - t0x + 1, b.by1 // TILE - t0y + 1
    count = T.UInt32(ntx * nty)
    total = int(dr.sum(T.UInt64(count))[0])
    owner, k = coverage.expand(T, count, total)             # one lane per (triangle, tile) pair
    w = dr.maximum(dr.gather(T.UInt32, T.UInt32(ntx), owner), 1)     # (masked tail lanes gather 0: no SIGFPE)
    cx = dr.gather(T.UInt32, T.UInt32(t0x), owner) + k % w
    cy = dr.gather(T.UInt32, T.UInt32(t0y), owner) + k // w
    # trivial reject (as llvmpipe's and nvdiffrast's binners do): a tile whose samples all lie
    # strictly outside one edge, judged exactly at the corners of its samples' extent
    fixed = coverage.fixed_pattern(pattern)
    xs = [(T.Int64(cx * TILE) << coverage.SUBPIXEL_BITS) + int(fixed[:, 0].min()),
          (T.Int64(cx * TILE + TILE - 1) << coverage.SUBPIXEL_BITS) + int(fixed[:, 0].max())]
    ys = [(T.Int64(cy * TILE) << coverage.SUBPIXEL_BITS) + int(fixed[:, 1].min()),
          (T.Int64(cy * TILE + TILE - 1) << coverage.SUBPIXEL_BITS) + int(fixed[:, 1].max())]
    bt = b.gather(owner)
    keep = T.Bool(True)
    vx0, vy0, vx1, vy1, vx2, vy2 = coverage.fixed_vertices(bt)
    for ax, ay, bx, by in ((vx1, vy1, vx2, vy2), (vx2, vy2, vx0, vy0), (vx0, vy0, vx1, vy1)):
        reach = None
        for X in xs:
            for Y in ys:
                e = (bx - ax) * (Y - ay) - (by - ay) * (X - ax)
                reach = e if reach is None else dr.maximum(reach, e)
        keep &= reach >= 0
    kept = dr.compress(keep)
    total = dr.width(kept)
    if total == 0:
        return dr.full(T.UInt64, EMPTY, width * height * S)
    owner = dr.gather(T.UInt32, owner, kept)
    tile = dr.gather(T.UInt32, cy, kept) * tx + dr.gather(T.UInt32, cx, kept)
    # counting sort of the pairs by tile: the bins' sizes, their starts, each pair's slot in its bin
    size = dr.zeros(T.UInt32, tx * ty)
    slot = dr.scatter_inc(size, tile)
    dr.eval(slot, size)                                    # (scatter_inc's result is evaluated once)
    start = dr.prefix_sum(size)
    bins = dr.empty(T.UInt32, total)
    dr.scatter(bins, dr.gather(T.UInt32, big_idx, owner), dr.gather(T.UInt32, start, tile) + slot)
    dr.eval(bins, start, size)
    # one lane per pixel in the image's order: 8 neighbours in a row share a tile (TILE = 8, the SIMD
    # width of AVX2; a wider packet spans two tiles), and at 1 spp the lanes' keys are the buffer
    # itself, with no scatter (a tile-major order needed one: 0.5-1 ms of the quad at 1024^2)
    lane = dr.arange(T.UInt32, width * height)
    py = lane // width
    px = lane - py * width
    t = (py // TILE) * tx + px // TILE
    px, py = T.Int32(px), T.Int32(py)
    I = T.Int32 if PACKED else T.Int64
    X0, Y0 = I(px) << coverage.SUBPIXEL_BITS, I(py) << coverage.SUBPIXEL_BITS
    first = dr.gather(T.UInt32, start, t)
    end = first + dr.gather(T.UInt32, size, t)

    def body(i, *keys):
        tri = dr.gather(T.UInt32, bins, i)
        inputs = triangle_inputs(T, st, tri) if PACKED else None    # once for the S samples
        out = []
        for s in range(S):
            key, covered = sample_key(T, st, tri, X0 + int(fixed[s, 0]), Y0 + int(fixed[s, 1]), near, far,
                                      inputs)
            out.append(dr.select(covered & (key < keys[s]), key, keys[s]))
        return (i + 1, *out)

    n = dr.width(lane)
    state = (first, *[dr.full(T.UInt64, EMPTY, n) for _ in range(S)])
    _, *keys = dr.while_loop(state=state, cond=lambda i, *_: i < end, body=body)
    if S == 1:
        vis = keys[0]
    else:
        vis = dr.empty(T.UInt64, width * height * S)
        for s in range(S):
            dr.scatter(vis, keys[s], lane * S + s)
    dr.eval(vis)
    return vis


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
