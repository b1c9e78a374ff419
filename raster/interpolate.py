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


def barycentrics(st: ScreenTriangles, lam):
    """Perspective-correct barycentrics (Array3f) over the original triangles of the (gathered) st."""
    b = [lam[0] * st.iw0, lam[1] * st.iw1, lam[2] * st.iw2]
    inv = dr.rcp(b[0] + b[1] + b[2])
    return (b[0] * inv) * st.q0 + (b[1] * inv) * st.q1 + (b[2] * inv) * st.q2


def attribute(T: Types, values, faces, prim, beta, kind=None):
    """sum_k beta_k a_k for the vertex attribute ``values`` (one entry per vertex) of triangle ``prim``."""
    kind = kind or type(values)
    f = [dr.gather(T.UInt32, fi, prim) for fi in faces]
    a = [dr.gather(kind, values, fi) for fi in f]
    return beta.x * a[0] + beta.y * a[1] + beta.z * a[2]
