"""Interpolation: perspective-correct barycentrics and vertex attributes at samples.

Screen-space barycentrics lambda_i = E_i / (2 area) are affine on the screen but
not on the surface. Attributes are affine in 1/w, so the surface barycentrics are

    b_i = (lambda_i / w_i) / sum_j (lambda_j / w_j).

For a triangle made by clipping, b is over its clipped vertices; each of those
carries weights q over the original triangle (clip.py), so the original
triangle's barycentrics are sum_i b_i q_i and every attribute is interpolated from
the original vertices: a = sum_k beta_k a_k.

fragments() puts it together for the visible samples: their barycentrics, the surface point
rebuilt from the camera ray and the depth, and the interpolated, re-normalized normal and uv.
"""
from __future__ import annotations

import math

import drjit as dr

from . import coverage, depth, shade, vertex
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


def camera_ray(T, scene, sx, sy):
    """The camera ray through screen point (sx, sy) (Float64 pixels), world axes, scaled to unit view depth."""
    cam, W, H = scene.camera, scene.film.width, scene.film.height
    t = math.tan(math.radians(cam.fov) / 2)
    R = vertex.look_at(cam.eye, cam.target, cam.up)[:3, :3]           # rows: right, up, -forward
    x = T.Float((sx * (2.0 / W) - 1.0) * (t * W / H))
    y = T.Float((1.0 - sy * (2.0 / H)) * t)
    r, u, b = (T.Array3f(*[float(v) for v in R[i]]) for i in range(3))
    return r * x + u * y - b


def ray_length(T, scene, px, py):
    """|d| of the camera ray through pixel centre (px, py) with d scaled to unit view depth."""
    W, H = scene.film.width, scene.film.height
    t = math.tan(math.radians(scene.camera.fov) / 2)
    x = ((T.Float(px) + 0.5) * (2.0 / W) - 1.0) * (t * W / H)
    y = (1.0 - (T.Float(py) + 0.5) * (2.0 / H)) * t
    return dr.sqrt(dr.fma(x, x, dr.fma(y, y, 1.0)))


def fragments(T, scene, g, st, pattern, S: int, vis_tri, idx, at=None):
    """Interpolate the fragments of the visible samples ``idx`` (indices into the sample buffer),
    at the samples' own positions or, with ``at`` = (sx, sy), at those Float64 screen points.

    Returns (Fragment, prim, beta): prim is each fragment's original triangle and beta
    its perspective-correct barycentrics over that triangle's vertices.
    """
    W = scene.film.width
    tri = dr.gather(T.UInt32, vis_tri, idx)
    sti = st.gather(tri)
    if at is None:
        pixel = idx // S
        s = idx - pixel * S
        py = pixel // W
        px = pixel - py * W
        sx, sy = coverage.sample_position_float(T, pattern, px, py, s)
    else:
        sx, sy = at
    lam = coverage.screen_barycentrics(T, sti, sx, sy)
    w = depth.view_depth(sti, lam)
    beta = barycentrics(sti, lam, g.clipped)
    prim = sti.prim
    # The surface point is where the sample's camera ray meets depth w: exact for any triangle,
    # where sum(beta_k p_k) loses everything to cancellation on a huge one (vertices at 1e7).
    position = w * camera_ray(T, scene, sx, sy)
    uv = attribute(T, g.uv, g.faces, prim, beta)
    view = shade.safe_normalize(-position, T.Array3f(0, 0, 1))   # camera-relative: the eye is at the origin
    # interpolated normals can cancel (opposite vertex normals): then face the viewer, never NaN
    normal = shade.safe_normalize(attribute(T, g.normal, g.faces, prim, beta), view)
    obj = dr.gather(T.UInt32, g.obj, prim)
    return shade.Fragment(position, normal, uv, view, w, obj), prim, beta
