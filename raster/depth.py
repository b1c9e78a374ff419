"""Z-buffer visibility: the nearest surface at every sample, in one atomic pass.

Each covered sample proposes the key  (depth bits << 32) | triangle  and the
buffer keeps the minimum (``scatter_reduce(Min)``): a visibility buffer holding
the nearest triangle per sample. Depth is the view-space depth w = -z_camera,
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


def view_depth(st: ScreenTriangles, lam):
    """w at a sample of the (gathered) triangles st from its screen barycentrics: 1 / sum(lambda_i / w_i)."""
    return dr.rcp(dr.fma(lam[0], st.iw0, dr.fma(lam[1], st.iw1, lam[2] * st.iw2)))


def visibility(T: Types, st: ScreenTriangles, width: int, height: int, pattern: np.ndarray,
               near: float, far: float, allocated: int = 0):
    """The visibility buffer: UInt64 keys, one per sample (index (py W + px) S + s), EMPTY where none."""
    S = len(pattern)
    vis = dr.full(T.UInt64, EMPTY, width * height * S)
    if len(st) == 0:
        return vis
    # One lane per (triangle, pixel) candidate; its samples in a symbolic Dr.Jit loop, so that the
    # triangle's data is gathered once per pixel, not once per sample.
    tri, px, py, _ = coverage.candidates(T, st, 1, allocated, samples_per_pixel=S, pattern=pattern)
    if dr.width(tri) == 0:
        return vis
    sti = st.gather(tri)
    inv_area = dr.rcp(T.Float(sti.area))
    base = (T.UInt32(py) * width + T.UInt32(px)) * S
    X0, Y0 = T.Int64(px) << coverage.SUBPIXEL_BITS, T.Int64(py) << coverage.SUBPIXEL_BITS
    OX, OY = coverage.pattern_offsets(T, pattern)

    def body(s):
        X = X0 + dr.gather(T.Int64, OX, s)
        Y = Y0 + dr.gather(T.Int64, OY, s)
        e, covered = coverage.edge_functions(sti, X, Y)
        # The test's depth from the exact integer edge functions, lambda_i = E_i / (2 area), in the
        # working precision: ~1e-7 relative, enough to order surfaces (the shading pass recomputes w
        # from the unsnapped Float64 positions), and cheaper than those in this hottest kernel.
        w = view_depth(sti, [T.Float(ei) * inv_area for ei in e])
        # The depth test's range: nothing nearer than the near plane or beyond the far one.
        covered &= (w <= far) & (w >= near * (1 - 1e-6))
        key = (T.UInt64(dr.reinterpret_array(T.UInt32, T.Float32(w))) << 32) | T.UInt64(tri)
        dr.scatter_reduce(dr.ReduceOp.Min, vis, key, base + s, covered, mode=dr.ReduceMode.Direct)
        return (s + 1,)

    dr.while_loop(state=(dr.zeros(T.UInt32, dr.width(tri)),), cond=lambda s: s < S, body=body)
    dr.eval(vis)
    return vis


def decode(T: Types, vis):
    """(covered: Bool, tri: UInt32) of every sample of a visibility buffer."""
    covered = vis != EMPTY
    return covered, T.UInt32(vis & 0xFFFFFFFF)
