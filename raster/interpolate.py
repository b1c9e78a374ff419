"""Interpolation: perspective-correct barycentrics and vertex attributes at samples.

Screen-space barycentrics lambda_i = E_i / (2 area) are affine on the screen but
not on the surface. Attributes are affine in 1/w, so the surface barycentrics are

    b_i = (lambda_i / w_i) / sum_j (lambda_j / w_j).

For a triangle made by clipping, b is over its clipped vertices; each of those
carries weights q over the original triangle (clip.py), so the original
triangle's barycentrics are sum_i b_i q_i and every attribute is interpolated from
the original vertices: a = sum_k beta_k a_k.
"""
from __future__ import annotations

import drjit as dr

from .backend import Types
from .coverage import ScreenTriangles


def barycentrics(st: ScreenTriangles, lam, clipped: bool = True):
    """Perspective-correct barycentrics (Array3f) over the original triangles of the (gathered) st.

    ``clipped=False`` (no triangle of the frame was clipped): every q is a unit vector, vertices 1
    and 2 swapped where setup flipped the winding, so beta is b itself in the original order (9 fewer
    gathers per fragment, 13-19% of Spot's shading).
    """
    b = [lam[0] * st.iw0, lam[1] * st.iw1, lam[2] * st.iw2]
    inv = dr.rcp(b[0] + b[1] + b[2])
    b = [bk * inv for bk in b]
    if not clipped:
        return type(st.q0)(b[0], dr.select(st.flip, b[2], b[1]), dr.select(st.flip, b[1], b[2]))
    return b[0] * st.q0 + b[1] * st.q1 + b[2] * st.q2


def attribute(T: Types, values, faces, prim, beta, kind=None):
    """sum_k beta_k a_k for the vertex attribute ``values`` (one entry per vertex) of triangle ``prim``."""
    kind = kind or type(values)
    f = [dr.gather(T.UInt32, fi, prim) for fi in faces]
    a = [dr.gather(kind, values, fi) for fi in f]
    return beta.x * a[0] + beta.y * a[1] + beta.z * a[2]
