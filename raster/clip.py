"""Clipping in homogeneous clip space, frustum rejection and back-face culling.

Triangles are clipped before the perspective divide, so no vertex with w <= 0 is
ever divided by. Each plane is a linear function d(c) = a.c of the clip-space
position c = (x, y, z, w); the kept side is d >= 0:

- near plane: d = z + w (NDC z >= -1);
- guard band: d = g w -+ x and g w -+ y, far outside the viewport, so that screen
  coordinates stay small enough for exact fixed-point edge functions (coverage.py).

Each triangle is clipped as a polygon against every plane the batch crosses, one
plane after the other (Sutherland-Hodgman), then fanned into triangles from its
first vertex: a convex polygon of k vertices, k - 2 triangles. A new vertex on the
edge from an inside vertex a to an outside vertex b is a + t (b - a) with
t = d(a) / (d(a) - d(b)), always computed from the inside end, so two triangles
sharing that edge make the identical vertex (no crack). Every clipped vertex
carries its barycentric weights q over the original triangle's three vertices,
so attributes are always interpolated from the original vertices.
"""
from __future__ import annotations

import dataclasses
import functools

import drjit as dr
import numpy as np

from . import backend
from .backend import Batch, Types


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
    keep, mask = _cull_test(T, t, cull_backfaces, width, height)
    t = t.compact(keep, mask)
    return t, _or(mask)


def _cull_test(T: Types, t: Triangles, cull_backfaces, width: int, height: int):
    """cull's test: (keep, mask), whether a triangle is inside every frustum plane's half-space at some
    vertex and not culled as facing away, and where kept, the planes of clip_planes it crosses."""
    keep = T.Bool(True)
    for plane in range(6):
        keep &= ~(_outside(t.c0, plane) & _outside(t.c1, plane) & _outside(t.c2, plane))
    if cull_backfaces is True:
        keep &= orientation(t) > 0
    elif cull_backfaces is not False:
        keep &= ~cull_backfaces | (orientation(t) > 0)
    return keep, dr.select(keep, crossings(T, t, clip_planes(width, height)), 0)


def assembled(T: Types, clip, faces, cull_backfaces, width: int, height: int, rows=None) -> tuple[Triangles, int]:
    """assemble then cull (cull's result). Where the vertices' rows are given and ``cull_backfaces`` is
    True or False, cull's test is one kernel recorded once and replayed (FROZEN_CULL), and the kept
    triangles' vertices are left as gathers from the rows, for the next kernel to read (the same
    values; not written out and read back)."""
    if dr.width(faces[0]) == 0:                   # (no triangle: nothing to cull, nor to record)
        return assemble(T, clip, faces, rows), 0
    if not (FROZEN_CULL and rows is not None and isinstance(cull_backfaces, bool)):
        return cull(T, assemble(T, clip, faces, rows), cull_backfaces, width, height)
    ones, mask = _frozen_culled(T.name, T.precision, cull_backfaces, width, height, rows, *faces)
    n = dr.width(ones)
    if int(dr.sum(ones)[0]) == n:
        return assemble(T, clip, faces, rows), _or(mask)
    kept = dr.compress(ones != 0)
    t = assemble(T, clip, tuple(dr.gather(T.UInt32, f, kept) for f in faces), rows)
    return dataclasses.replace(t, prim=kept), _or(mask)


def _culled(name: str, precision: str, cull_backfaces: bool, width: int, height: int, rows, f0, f1, f2):
    """cull's test as dr.freeze records it: each triangle's kept flag (0/1) and the planes it crosses,
    one kernel. (Dr.Jit's packets of twice its width, backend.wide, are not used in a recording: a
    replay of such a kernel on Float64 corrupted the heap.)"""
    T = backend.get(name, precision)
    t = assemble(T, None, (f0, f1, f2), rows)
    keep, mask = _cull_test(T, t, cull_backfaces, width, height)
    ones = t.flags(keep)
    dr.eval(ones, mask)
    return ones, mask


def _dist(plane, c):
    return plane[0] * c.x + plane[1] * c.y + plane[2] * c.z + plane[3] * c.w


def _plane_dist(plane, c):
    """_dist for a plane of Python numbers, its zero terms left out and its unit ones not multiplied:
    the same sum where c is finite (z + w for the near plane), a third of the trace (the crossings of
    every frame's cull; of five planes 184 variables, 60 so)."""
    out = None
    for a, x in zip(plane, (c.x, c.y, c.z, c.w)):
        if a == 0:
            continue
        term = x if a == 1 else -x if a == -1 else a * x
        out = term if out is None else out + term
    return out if out is not None else dr.zeros(type(c.x), dr.width(c.x))


def _lerp(a, b, t):
    return dr.fma(b - a, t, a)


# vertices a lane's polygon holds: a triangle clipped by 5 planes has at most 8 (a convex polygon gains
# one a plane); rounding may add a sign change or two, and a write past the end is dropped
MAX_VERTICES = 16


def _polygons(T: Types, t: Triangles, planes, first, coeff, emit=None):
    """Each triangle of t clipped as a polygon against ``planes`` (Sutherland-Hodgman), in local memory:
    the planes one after the other, the input in one half of the buffers and the output in the other.
    ``first``: the first plane a lane's triangle crosses (len(planes) for none: its polygon is itself);
    ``coeff``: the planes' coefficients, 4 arrays of len(planes) (_coefficients).
    Returns the vertex count a lane; ``emit(P, Q, count, base)``, where given, runs in the same kernel
    with the polygons (positions P, weights Q, from index ``base``).

    One symbolic loop over the planes, one over a polygon's edges: the trace is the same for any number
    of planes and triangles (a pass of selects, gathers and two compresses a plane was ~1 ms of host
    time each, five passes for the horizon)."""
    n, U, M = len(t), T.UInt32, MAX_VERTICES
    P = dr.alloc_local(T.Array4f, 2 * M, dr.zeros(T.Array4f))
    Q = dr.alloc_local(T.Array3f, 2 * M, dr.zeros(T.Array3f))
    for k, (c, q) in enumerate(((t.c0, t.q0), (t.c1, t.q1), (t.c2, t.q2))):
        P[k], Q[k] = c, q

    # (the loops' state as wide as the batch: where every index into local memory started from width-1
    # values, Dr.Jit 1.5 wrote each lane's vertices where the first lane's went; the test of the
    # polygons against float64 clipping fails so)
    def plane_pass(p, count, base, P, Q):
        a = [dr.gather(T.Float, coeff[j], p) for j in range(4)]
        out = M - base

        def edge(i, k, P, Q):
            j = dr.select(i + 1 == count, 0, i + 1)
            u, v, qu, qv = P.read(base + i), P.read(base + j), Q.read(base + i), Q.read(base + j)
            du, dv = _dist(a, u), _dist(a, v)
            u_in, v_in = du >= 0, dv >= 0
            P.write(u, out + k, u_in & (k < M))
            Q.write(qu, out + k, u_in & (k < M))
            k = dr.select(u_in, k + 1, k)
            # the new vertex from the inside end of the edge, whichever way the polygon runs along it
            p_in, p_out = T.Array4f(dr.select(u_in, u, v)), T.Array4f(dr.select(u_in, v, u))
            q_in, q_out = T.Array3f(dr.select(u_in, qu, qv)), T.Array3f(dr.select(u_in, qv, qu))
            d_in, d_out = dr.select(u_in, du, dv), dr.select(u_in, dv, du)
            s = d_in / (d_in - d_out)
            s = dr.select(dr.isfinite(s), s, 0)
            cut = u_in != v_in
            P.write(_lerp(p_in, p_out, s), out + k, cut & (k < M))
            Q.write(_lerp(q_in, q_out, s), out + k, cut & (k < M))
            return i + 1, dr.select(cut, k + 1, k), P, Q
        _, k, P, Q = dr.while_loop((dr.zeros(U, n), dr.zeros(U, n), P, Q), lambda i, k, P, Q: i < count, edge)
        return p + 1, dr.minimum(k, M), out, P, Q

    _, count, base, P, Q = dr.while_loop((U(first), dr.full(U, 3, n), dr.zeros(U, n), P, Q),
                                         lambda p, *_: p < len(planes), plane_pass)
    if emit is not None:
        emit(P, Q, count, base)
    return count


def _pieces(count):
    return dr.select(count >= 3, count - 2, 0)


def _first(T: Types, t: Triangles, planes):
    # a triangle inside every plane starts past the last one: its polygon is itself, and a SIMD packet
    # of such triangles skips the loops (most of a mesh that one plane cuts)
    return dr.select(crossings(T, t, planes) != 0, 0, len(planes))


@functools.lru_cache(maxsize=32)
def _coefficients(name: str, precision: str, planes: tuple) -> list:
    """The planes' coefficients as 4 arrays, coefficient j of each plane in array j (made outside the
    recordings: a frozen function may not copy host memory in)."""
    T = backend.get(name, precision)
    out = [T.Float([p[j] for p in planes]) for j in range(4)]
    dr.eval(out)
    return out


def _counted(name: str, precision: str, planes: tuple, coeff: list, *fields):
    """The pieces each triangle's polygon fans into (the first kernel)."""
    T, t = backend.get(name, precision), Triangles(*fields)
    return _pieces(_polygons(T, t, planes, _first(T, t, planes), coeff))


def _written(name: str, precision: str, planes: tuple, coeff: list, start, out: list, *fields):
    """The pieces written from ``start`` into ``out`` (c0, c1, c2, q0, q1, q2, prim; the second kernel)."""
    T, t = backend.get(name, precision), Triangles(*fields)

    def emit(P, Q, count, base):
        def fan(j, P, Q):
            at = start + j
            for k, v in enumerate((base, base + j + 1, base + j + 2)):
                dr.scatter(out[k], P.read(v), at)
                dr.scatter(out[3 + k], Q.read(v), at)
            dr.scatter(out[6], t.prim, at)
            return j + 1, P, Q
        dr.while_loop((dr.zeros(T.UInt32, len(t)), P, Q), lambda j, P, Q: j < _pieces(count), fan)
    _polygons(T, t, planes, _first(T, t, planes), coeff, emit)
    return out


# The two kernels' traces are recorded once per backend, precision and planes (the film's guard band,
# the planes crossed) and replayed (dr.freeze): they were 1,276 of the horizon's 3,867 traced variables
# a frame, half of rasterize.triangles' host time (`bench.experiments trace-count`, `host-stages
# --toggle raster.clip.FROZEN_CLIP`). Off: traced every frame (for the tests, and for a patched stage:
# references/mistakes.py)
FROZEN_CLIP = True


def _target(*_, **__):
    """The LLVM target the kernels compile for (backend.llvm_target: a replay launches the kernels it
    recorded), also a recording's key."""
    return backend._target.get("set"), backend._target.get("set_width")


_frozen_counted = dr.freeze(_counted, limit=32, warn_after=1000, state_fn=_target)
_frozen_written = dr.freeze(_written, limit=32, warn_after=1000, state_fn=_target)
# assembly and cull's test too (assembled), recorded once per backend, film, culling and LLVM target:
# their trace was some 300 of a mesh frame's traced variables. Off: traced every frame (as FROZEN_CLIP)
FROZEN_CULL = True
_frozen_culled = dr.freeze(_culled, limit=32, warn_after=1000, state_fn=_target)


def clip_polygons(T: Types, t: Triangles, planes: list) -> Triangles:
    """Every triangle of t clipped against the half-spaces plane . c >= 0 (each plane: 4 floats), its
    polygon fanned into triangles from its first vertex, in t's order.

    Two kernels run the clipping (the same trace, the same bits): the first counts each polygon's
    triangles, whose prefix sum places them; the second writes them there."""
    if len(t) == 0:
        return t
    key = (T.name, T.precision, tuple(tuple(float(a) for a in p) for p in planes))
    key += (_coefficients(*key),)
    counted, written = (_frozen_counted, _frozen_written) if FROZEN_CLIP else (_counted, _written)
    count = counted(*key, *t.fields())
    start = dr.prefix_sum(count)                 # (exclusive)
    dr.eval(start, count)
    total = int(dr.sum(count)[0])
    out = [dr.empty(T.Array4f, total) for _ in range(3)] + [dr.empty(T.Array3f, total) for _ in range(3)] + \
        [dr.empty(T.UInt32, total)]
    if total == 0:            # every polygon empty (every triangle outside a plane): nothing to write
        return Triangles(*out)
    out = written(*key, start, out, *t.fields())
    dr.eval(*out)
    return Triangles(*out)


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
        crosses = (_plane_dist(plane, t.c0) < 0) | (_plane_dist(plane, t.c1) < 0) | (_plane_dist(plane, t.c2) < 0)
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
    if len(t) == 0:
        return t, False
    # which planes any triangle crosses is one reduction (one read back, not one per plane); a
    # polygon clipped by one plane lies inside the others' half-spaces if it did before (its new
    # vertices are on its edges), so the set does not grow while clipping
    planes = [p for k, p in enumerate(clip_planes(width, height)) if crossed >> k & 1]
    if not planes:
        return t, False
    return clip_polygons(T, t, planes), True
