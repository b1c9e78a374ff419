"""Clipping in homogeneous clip space, frustum rejection and back-face culling.

Triangles are clipped before the perspective divide, so no vertex with w <= 0 is
ever divided by. Each plane is a linear function d(c) = a.c of the clip-space
position c = (x, y, z, w); the kept side is d >= 0:

- near plane: d = z + w (NDC z >= -1);
- guard band: d = g w -+ x and g w -+ y, far outside the viewport, so that screen
  coordinates stay small enough for exact fixed-point edge functions (coverage.py).

A triangle clipped by one plane becomes 0, 1 or 2 triangles. A new vertex on the
edge from an inside vertex a to an outside vertex b is a + t (b - a) with
t = d(a) / (d(a) - d(b)), always computed from the inside end, so two triangles
sharing that edge make the identical vertex (no crack). Every clipped vertex
carries its barycentric weights q over the original triangle's three vertices,
so attributes are always interpolated from the original vertices.
"""
from __future__ import annotations

import dataclasses

import drjit as dr
import numpy as np

from .backend import Batch, Types, cat


@dataclasses.dataclass
class Triangles(Batch):
    """A batch of (possibly clipped) triangles, one lane each.

    c0, c1, c2: Array4f clip-space vertices; q0, q1, q2: Array3f weights of each
    vertex over the original triangle's vertices; prim: UInt32 original triangle index.
    """
    c0: object
    c1: object
    c2: object
    q0: object
    q1: object
    q2: object
    prim: object



def vertex_rows(T: Types, *parts):
    """The clip-space vertices side by side (x y z w x y z w ...), so that assembly reads each as one
    packet gather, not four: scattered, not evaluated (the vertex stage evaluates it with the
    vertices, in its kernels). ``parts``: Array4f, one after the other (the objects' vertices: the
    vertex stage's concatenation of them is a pending scatter, which Dr.Jit cannot read in the kernel
    that writes it)."""
    flat = dr.empty(T.Float, 4 * sum(dr.width(c.x) for c in parts))
    base = 0
    for c in parts:
        n = dr.width(c.x)
        dr.scatter(flat, c, dr.arange(T.UInt32, n) + base if base else dr.arange(T.UInt32, n))
        base += n
    return flat


def assemble(T: Types, clip, faces, rows=None) -> Triangles:
    """Primitive assembly: gather the three clip-space vertices of every triangle.

    clip: Array4f per vertex; faces: (UInt32, UInt32, UInt32) vertex indices; rows: clip's
    vertex_rows where the caller has them (else they are made here, a kernel of their own).
    """
    f0, f1, f2 = faces
    n = dr.width(f0)
    one, zero = dr.full(T.Float, 1.0, n), dr.zeros(T.Float, n)
    flat = vertex_rows(T, clip) if rows is None else rows
    dr.eval(flat)
    return Triangles(dr.gather(T.Array4f, flat, f0), dr.gather(T.Array4f, flat, f1),
                     dr.gather(T.Array4f, flat, f2),
                     T.Array3f(one, zero, zero), T.Array3f(zero, one, zero), T.Array3f(zero, zero, one),
                     dr.arange(T.UInt32, n))


def _outside(c, plane: int):
    """Outside test of one frustum plane: 0..5 = x<-w, x>w, y<-w, y>w, z<-w (near), z>w (far)."""
    coord = (c.x, c.x, c.y, c.y, c.z, c.z)[plane]
    return coord < -c.w if plane % 2 == 0 else coord > c.w


def orientation(t: Triangles):
    """det [x y w] of the three clip-space vertices: > 0 when the triangle is counter-clockwise
    in NDC (front-facing), valid whatever the signs of w (homogeneous rasterization)."""
    a, b, c = t.c0, t.c1, t.c2
    return (a.x * (b.y * c.w - c.y * b.w) - b.x * (a.y * c.w - c.y * a.w)
            + c.x * (a.y * b.w - b.y * a.w))


def cull(T: Types, t: Triangles, cull_backfaces, width: int, height: int) -> tuple[Triangles, int]:
    """Drop triangles wholly outside one frustum plane and, if asked, those facing away: every one
    (``cull_backfaces`` True) or, a Bool per triangle, those it marks.

    Also returns which of clip's planes (for the film's ``width`` and ``height``) the kept triangles
    cross (clip's ``crossed``), from their flags evaluated in the same kernel as the triangles (it was
    a kernel of its own in clip)."""
    keep = T.Bool(True)
    for plane in range(6):
        keep &= ~(_outside(t.c0, plane) & _outside(t.c1, plane) & _outside(t.c2, plane))
    if cull_backfaces is True:
        keep &= orientation(t) > 0
    elif cull_backfaces is not False:
        keep &= ~cull_backfaces | (orientation(t) > 0)
    mask = dr.select(keep, crossings(T, t, clip_planes(width, height)), 0)
    t = t.compact(keep, mask)
    return t, _or(mask)


def _dist(plane, c):
    return plane[0] * c.x + plane[1] * c.y + plane[2] * c.z + plane[3] * c.w


def _lerp(a, b, t):
    return dr.fma(b - a, t, a)


def clip_plane(T: Types, t: Triangles, plane) -> Triangles:
    """Clip every triangle against the half-space plane . c >= 0 (plane: 4 floats)."""
    v = [t.c0, t.c1, t.c2]
    q = [t.q0, t.q1, t.q2]
    d = [_dist(plane, c) for c in v]
    inside = [di >= 0 for di in d]
    n_in = T.UInt32(0)
    for m in inside:
        n_in += dr.select(m, T.UInt32(1), T.UInt32(0))

    # Rotate (cyclically, keeping the winding) so that the odd vertex out comes first:
    # the outside one when 2 are inside, the inside one when 1 is.
    lone_in = n_in == 1
    odd = [dr.select(lone_in, m, ~m) for m in inside]
    r1, r2 = odd[1], odd[2] & ~odd[1]

    def rot(x):
        a = dr.select(r1, x[1], dr.select(r2, x[2], x[0]))
        b = dr.select(r1, x[2], dr.select(r2, x[0], x[1]))
        c = dr.select(r1, x[0], dr.select(r2, x[1], x[2]))
        return a, b, c

    (a, b, c), (qa, qb, qc), (da, db, dc) = rot(v), rot(q), rot(d)

    # New vertices on edges a-b and a-c, always interpolated from the inside end.
    def cut(p_in, q_in, d_in, p_out, q_out, d_out):
        s = d_in / (d_in - d_out)
        s = dr.select(dr.isfinite(s), s, 0)
        return _lerp(p_in, p_out, s), _lerp(q_in, q_out, s)

    # 1 inside (a): triangle (a, Pab, Pac); 2 inside (b, c): (Pab, b, c) and (Pab, c, Pac)
    pab_1, qab_1 = cut(a, qa, da, b, qb, db)
    pac_1, qac_1 = cut(a, qa, da, c, qc, dc)
    pab_2, qab_2 = cut(b, qb, db, a, qa, da)
    pac_2, qac_2 = cut(c, qc, dc, a, qa, da)

    all_in, two_in = n_in == 3, n_in == 2
    sel = dr.select
    # slot 0
    s0 = Triangles(
        sel(all_in, t.c0, sel(lone_in, a, pab_2)), sel(all_in, t.c1, sel(lone_in, pab_1, b)),
        sel(all_in, t.c2, sel(lone_in, pac_1, c)),
        sel(all_in, t.q0, sel(lone_in, qa, qab_2)), sel(all_in, t.q1, sel(lone_in, qab_1, qb)),
        sel(all_in, t.q2, sel(lone_in, qac_1, qc)), t.prim)
    # slot 1 (only for two inside)
    s1 = Triangles(pab_2, c, pac_2, qab_2, qc, qac_2, t.prim)
    keep0 = n_in > 0
    idx0 = dr.compress(keep0)
    idx1 = dr.compress(two_in)
    out0, out1 = s0.gather(idx0), s1.gather(idx1)
    return concat(T, out0, out1)


def concat(T: Types, a: Triangles, b: Triangles) -> Triangles:
    """The triangles of a, then those of b."""
    return Triangles(*[cat([va, vb]) for va, vb in zip(a.fields(), b.fields())])


def guard_band(width: int, height: int) -> tuple[float, float]:
    """NDC half-extent g of the guard band: screen coordinates stay within +-2^13 pixels of the centre
    (inside coverage.py's exact fixed-point range of +-2^14 pixels)."""
    return 2.0 ** 14 / width, 2.0 ** 14 / height


def clip_planes(width: int, height: int) -> list:
    """The planes clip clips against: the near plane and the guard band."""
    gx, gy = guard_band(width, height)
    return [(0.0, 0.0, 1.0, 1.0),                     # near: z + w >= 0
            (1.0, 0.0, 0.0, gx), (-1.0, 0.0, 0.0, gx),  # guard band, x
            (0.0, 1.0, 0.0, gy), (0.0, -1.0, 0.0, gy)]  # guard band, y


def crossings(T: Types, t: Triangles, planes: list):
    """Per triangle, bit k set where it has a vertex outside plane k."""
    mask = T.UInt32(0)
    for k, plane in enumerate(planes):
        crosses = (_dist(plane, t.c0) < 0) | (_dist(plane, t.c1) < 0) | (_dist(plane, t.c2) < 0)
        mask |= dr.select(crosses, T.UInt32(1 << k), T.UInt32(0))
    return mask


def _or(mask) -> int:
    """The OR of evaluated masks (numpy's: Dr.Jit 1.5's reduce(Or) is not a reduction)."""
    return int(np.bitwise_or.reduce(mask.numpy())) if dr.width(mask) else 0


def clip(T: Types, t: Triangles, width: int, height: int, crossed: int) -> tuple[Triangles, bool]:
    """Clip against the near plane and the guard band, skipping planes no triangle crosses
    (``crossed``, bit k for plane k of clip_planes, as cull gives it).

    Returns the triangles and whether any was clipped (if none, every q is a unit vector).
    """
    planes = clip_planes(width, height)
    if len(t) == 0:
        return t, False
    # which planes any triangle crosses is one reduction (one read back, not one per plane); a
    # triangle clipped by one plane lies inside the others' half-spaces if it did before (its new
    # vertices are on its edges), so the set does not grow while clipping
    for k, plane in enumerate(planes):
        if crossed >> k & 1 and len(t):
            t = clip_plane(T, t, plane)
    return t, crossed != 0
