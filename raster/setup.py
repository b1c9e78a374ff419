"""Triangle setup: the screen triangles, and the per-triangle tables the later stages read.

setup() divides by w, maps to the viewport, snaps the vertices to a fixed-point grid of
2^-SUBPIXEL_BITS pixel, winds every triangle one way (positive area: clockwise on the y-down
screen) and boxes it. What coverage, the z-buffer and interpolation read of a triangle at every
sample is computed here once per triangle:

- the planes of the screen barycentrics lambda_1, lambda_2 (barycentric_plane, Float64;
  barycentric_plane32, Float32 where float32_error allows), which interpolation evaluates;
- packed rows: a triangle's values side by side in one row of a flat table (packed_rows), read with
  one packet gather a lane instead of a gather a value. The tables are built together, in one kernel
  (prepare_rows), and kept with the screen triangles for the frame: coverage's vertices and box
  (coverage.rows), the z-buffer's plane of 1/w (depth.plane_rows), the fragments' core and screen
  rows (core_rows, screen_columns) and their vertex attributes (interpolate.vertex_rows).
"""
from __future__ import annotations

import dataclasses
import functools

import drjit as dr

from . import backend
from .backend import Batch, Types
from .clip import Triangles
from .vertex import viewport


SUBPIXEL_BITS = 16
ONE = 1 << SUBPIXEL_BITS


@dataclasses.dataclass
class ScreenTriangles(Batch):
    """Triangles after setup, one lane each, wound with positive area.

    x0..y2: fixed-point screen vertices (coverage), Int32 (the guard band keeps them under 2^23;
    gathered at half the cost of Int64, and widened to Int64 for the edge functions); fx0..fy2: Float64 unsnapped
    screen vertices (interpolation); iw0..iw2: 1/w_clip per vertex;
    q0..q2, prim: as in clip.Triangles; area: Int64 twice the signed area;
    bx0, by0, bx1, by1: Int32 inclusive pixel bounding box, clamped to the film;
    flip: Bool, vertices 1 and 2 swapped to make the area positive.
    """
    x0: object
    y0: object
    x1: object
    y1: object
    x2: object
    y2: object
    fx0: object
    fy0: object
    fx1: object
    fy1: object
    fx2: object
    fy2: object
    iw0: object
    iw1: object
    iw2: object
    q0: object
    q1: object
    q2: object
    prim: object
    area: object
    bx0: object
    by0: object
    bx1: object
    by1: object
    flip: object


def setup(T: Types, t: Triangles, width: int, height: int) -> ScreenTriangles:
    """Perspective divide, viewport, fixed-point snap, winding, bounding box; drops empty triangles."""
    if len(t) == 0:
        I, F, V = T.Int64, T.Float, T.Array3f
        F64 = dr.float64_array_t(T.Float)
        types = [T.Int32] * 6 + [F64] * 6 + [F] * 3 + [V] * 3 + [T.UInt32, I] + [T.Int32] * 4 + [T.Bool]
        return ScreenTriangles(*[dr.zeros(k, 0) for k in types])
    F64 = dr.float64_array_t(T.Float)
    xs, ys, fxs, fys, iws = [], [], [], [], []
    for c in (t.c0, t.c1, t.c2):
        w = F64(c.w)
        iw = dr.rcp(w)
        sx, sy = viewport(F64(c.x) * iw, F64(c.y) * iw, width, height)
        fxs.append(sx)
        fys.append(sy)
        # Int32: the guard band keeps |fixed point| under 2^30 (Float64 to Int64 is lane by lane on AVX2)
        xs.append(T.Int32(dr.round(sx * ONE)))
        ys.append(T.Int32(dr.round(sy * ONE)))
        iws.append(T.Float(iw))
    X, Y = [T.Int64(v) for v in xs], [T.Int64(v) for v in ys]
    area = (X[1] - X[0]) * (Y[2] - Y[0]) - (Y[1] - Y[0]) * (X[2] - X[0])
    flip = area < 0
    sel = dr.select
    fx1, fx2 = sel(flip, fxs[2], fxs[1]), sel(flip, fxs[1], fxs[2])
    fy1, fy2 = sel(flip, fys[2], fys[1]), sel(flip, fys[1], fys[2])
    x1, x2 = sel(flip, xs[2], xs[1]), sel(flip, xs[1], xs[2])
    y1, y2 = sel(flip, ys[2], ys[1]), sel(flip, ys[1], ys[2])
    iw1, iw2 = sel(flip, iws[2], iws[1]), sel(flip, iws[1], iws[2])
    q1, q2 = sel(flip, t.q2, t.q1), sel(flip, t.q1, t.q2)
    area = dr.abs(area)
    x0, y0 = xs[0], ys[0]
    # Pixel i holds samples in [i, i + 1): the box of pixels that can hold a covered sample.
    bx0 = dr.maximum(_lo(x0, x1, x2) >> SUBPIXEL_BITS, 0)
    by0 = dr.maximum(_lo(y0, y1, y2) >> SUBPIXEL_BITS, 0)
    bx1 = dr.minimum(_hi(x0, x1, x2) >> SUBPIXEL_BITS, width - 1)
    by1 = dr.minimum(_hi(y0, y1, y2) >> SUBPIXEL_BITS, height - 1)
    st = ScreenTriangles(x0, y0, x1, y1, x2, y2, fxs[0], fys[0], fx1, fy1, fx2, fy2, iws[0], iw1, iw2, t.q0, q1, q2, t.prim, area,
                         bx0, by0, bx1, by1, flip)
    keep = (area > 0) & (bx0 <= bx1) & (by0 <= by1)
    return st.compact(keep)


def _lo(a, b, c):
    """The least of three per-vertex values (a box's corner, an extent's end)."""
    return dr.minimum(dr.minimum(a, b), c)


def _hi(a, b, c):
    """The greatest of three per-vertex values."""
    return dr.maximum(dr.maximum(a, b), c)


# The fragments' screen barycentrics from each triangle's planes of lambda_1 and lambda_2 through
# vertex 0 (barycentric_plane, one row of 8 Float64 a triangle; four FMAs a sample), where three edge
# functions and a Float64 division a sample were (off: coverage.screen_barycentrics; for
# bench.experiments toggle)
PLANE_BARYCENTRICS = True


def barycentric_plane(st: ScreenTriangles) -> list:
    """lambda_1 and lambda_2 of the unsnapped screen triangles as planes through vertex 0, Float64:

        lambda_i(x, y) = a + b_i (x - x0) + c_i (y - y0),   i = 1, 2,   lambda_0 = 1 - lambda_1 - lambda_2

    with (b_i, c_i) = (dE_i/dx, dE_i/dy) / E (E twice the area, E_i as in screen_barycentrics), and
    a = 0, or 1/3 for a triangle of zero area (every sample its centroid). Returns (x0, y0, b1, c1,
    b2, c2, a). From vertex 0, |b_i (x - x0)| stays about 1 over the triangle: its Float64 rounding
    is far below Float32's, where a plane from the screen's origin would lose the digits that |x|
    has beyond the triangle's size (tests/test_coverage.py: against exact rational barycentrics)."""
    x0, y0, x1, y1, x2, y2 = st.fx0, st.fy0, st.fx1, st.fy1, st.fx2, st.fy2
    E = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    inv = dr.select(E != 0, dr.rcp(E), 0.0)
    a = dr.select(E != 0, 0.0, 1.0 / 3.0)
    # E_1 = (v0 - v2) x (p - v2), E_2 = (v1 - v0) x (p - v0)
    return [x0, y0, (y2 - y0) * inv, (x0 - x2) * inv, (y0 - y1) * inv, (x1 - x0) * inv, a]


# In single precision the fragments' screen barycentrics are Float32, from planes anchored at an
# integer point next to vertex 0 (barycentric_plane32: one row of 8 Float32 a triangle), where the
# Float64 planes of barycentric_plane and Float64 sample positions were, for every triangle whose
# bound (float32_error) allows it: on AVX2 a Float64 operation is half as wide, and on a consumer GPU
# 1/64 as fast (off: Float64, as in double precision; for bench.experiments toggle)
FLOAT32_PLANES = True


def barycentric_plane32(st: ScreenTriangles) -> list:
    """barycentric_plane's lambda_1 and lambda_2 as planes through an integer point (X0, Y0), the
    unsnapped vertex 0 rounded, for Float32 (computed in Float64, to be rounded to Float32 once):

        lambda_i(X0 + dx, Y0 + dy) = a_i + b_i dx + c_i dy,   a_i = a + b_i (X0 - x0) + c_i (Y0 - y0)

    Returns (X0, Y0, a1, a2, b1, c1, b2, c2). A sample of pixel (px, py) at offset (ox, oy) inside it
    is at dx = (px - X0) + ox: the difference of two integers, exact in Float32 (|X0| < 2^23: the
    snapped vertices are Int32 fixed point), plus an offset of a few bits, so dx is exact and no
    Float32 screen position (whose rounding grows with |x|) is ever formed. What is left is the
    rounding of the planes' values and of two FMAs, a few 2^-24 of |a_i| + |b_i dx| + |c_i dy|,
    which is about 1 over a triangle of any size anywhere on the screen (plane_barycentrics32). The
    error is absolute, not relative to lambda_i: float32_error bounds what it does to w."""
    x0, y0, b1, c1, b2, c2, a = barycentric_plane(st)
    X0, Y0 = dr.round(x0), dr.round(y0)
    ex, ey = X0 - x0, Y0 - y0
    return [X0, Y0, dr.fma(b1, ex, dr.fma(c1, ey, a)), dr.fma(b2, ex, dr.fma(c2, ey, a)), b1, c1, b2, c2]


# The most relative error in a fragment's w (and so in its barycentrics' weights) that a triangle's
# Float32 planes may add (float32_error); a triangle whose bound exceeds it, as one reaching towards
# the horizon does (its near vertex's lambda small where its 1/w is large), reads Float64 planes
FLOAT32_LIMIT = 2.0 ** -17


def float32_error(st: ScreenTriangles, plane32):
    """A bound on the relative error of w = 1 / sum_i lambda_i iw_i that Float32 planes (plane32, from
    barycentric_plane32, Float64) give at any covered sample of the triangles st:

        d_i = 2^-22 (|a_i| + |b_i| Dx + |c_i| Dy + 1),  d_0 = d_1 + d_2,   error <= sum_i d_i iw_i / min_i iw_i

    with Dx, Dy the vertices' farthest offsets from (X0, Y0) plus 2^-8 pixel (a covered sample is inside
    the snapped triangle, whose vertices are within 2^-9 of these): d_i bounds lambda_i's error
    (plane_barycentrics32), and sum_i lambda_i iw_i >= min_i iw_i (the lambdas are convex weights)."""
    X0, Y0, a1, a2, b1, c1, b2, c2 = plane32
    F64 = type(X0)
    xs, ys = (st.fx0, st.fx1, st.fx2), (st.fy0, st.fy1, st.fy2)
    Dx = dr.maximum(dr.maximum(dr.abs(xs[0] - X0), dr.abs(xs[1] - X0)), dr.abs(xs[2] - X0)) + 2.0 ** -8
    Dy = dr.maximum(dr.maximum(dr.abs(ys[0] - Y0), dr.abs(ys[1] - Y0)), dr.abs(ys[2] - Y0)) + 2.0 ** -8
    d1 = 2.0 ** -22 * (dr.abs(a1) + dr.abs(b1) * Dx + dr.abs(c1) * Dy + 1.0)
    d2 = 2.0 ** -22 * (dr.abs(a2) + dr.abs(b2) * Dx + dr.abs(c2) * Dy + 1.0)
    iw = [F64(v) for v in (st.iw0, st.iw1, st.iw2)]
    return ((d1 + d2) * iw[0] + d1 * iw[1] + d2 * iw[2]) / _lo(*iw)


def needs_float64(st: ScreenTriangles):
    """Whether the triangles st's fragments read Float64 planes: float32_error over FLOAT32_LIMIT, or
    not a number (planes too steep for Float32)."""
    return ~(float32_error(st, barycentric_plane32(st)) <= FLOAT32_LIMIT)


# Per screen triangle, the values its fragments read, packed side by side (one row per triangle) and
# read with Dr.Jit's packet gathers: one row load per lane instead of one gather per value.
PACKED = True


# The screen barycentrics' planes too (barycentric_plane32 or barycentric_plane), as rows (off:
# six Float64 gathers of the vertices; for bench.experiments toggle)
SCREEN_ROWS = True


def packed(T) -> bool:
    """Whether the fragments read packed rows (single precision: the rows are Float32)."""
    return PACKED and T.precision == "single"


def _tables(st: ScreenTriangles) -> dict:
    """st's packed tables, key -> (flat table, row length), kept with st for the frame."""
    return st.__dict__.setdefault("_tables", {})


def has_rows(T, st: ScreenTriangles, key) -> bool:
    """Whether the fragments can read st's table ``key``: packed, and built already or buildable here.
    Inside a symbolic region (fragment.stage's dr.if_stmt) building is a scatter, a side effect
    Dr.Jit cannot evaluate there: the reader gathers field by field instead (the same values)."""
    return packed(T) and (key in _tables(st) or not dr.flag(dr.JitFlag.SymbolicScope))


def prepare_rows(T, st: ScreenTriangles, specs: dict, also=(), flags: tuple = ()):
    """Build those of the tables ``specs`` (key -> columns(), as packed_rows takes them) that st lacks,
    all in one kernel: each built alone was a kernel of its own to launch and, on a cold start, to
    compile (25-65 ms each here). ``also``: more arrays of st's triangles evaluated in that kernel, or
    a spec of them (a partial, as below) whose arrays are returned.

    Where every spec is a ``functools.partial(f, T, st, *arrays)`` of a module function (its
    columns from st and those arrays alone), the kernel's trace is recorded once and replayed
    (dr.freeze, FROZEN_TABLES), keyed by the functions, the arrays' layout and ``flags`` (the module
    flags those functions read: a flag that changes records anew). The tables are allocated outside
    the recording (a size made inside would be replayed as recorded), so a spec is first traced
    once, which gives its row length."""
    tables = _tables(st)
    todo = [key for key in specs if key not in tables]
    # (an empty batch is traced: a frozen function given empty arrays aborts the process)
    plain = FROZEN_TABLES and (todo or callable(also)) and \
        all(_plain(specs[key], T, st) for key in todo) and (not callable(also) or _plain(also, T, st)) and \
        len(st) > 0
    layouts = [_layout_key(T, specs[key], flags) for key in todo] if plain else []
    if plain and all(k in _LAYOUT for k in layouts):
        out = [dr.empty(_LAYOUT[k][1], _LAYOUT[k][0] * len(st)) for k in layouts]
        extra = (also.func, tuple(also.args[2:])) if callable(also) else None
        more = _frozen_built(T.name, T.precision, tuple(specs[key].func for key in todo), st,
                             tuple(tuple(specs[key].args[2:]) for key in todo), extra, tuple(flags), out)
        tables.update((key, (table, _LAYOUT[k][0])) for key, table, k in zip(todo, out, layouts))
        return more
    if callable(also):
        also = tuple(also())
    for key in todo:
        tables[key] = _rows(T, specs[key]())
    for key, k in zip(todo, layouts):
        _LAYOUT[k] = tables[key][1], type(tables[key][0])
    if todo or also:                    # (dr.eval() of nothing would evaluate everything pending)
        with backend.gathers(T):                    # one row per triangle (backend.FAST_GATHER)
            dr.eval(*[tables[key][0] for key in todo], *also)
    return also


def _plain(spec, T, st) -> bool:
    """Whether ``spec`` is a partial of a module function over (T, st, *arrays): what a recording of
    prepare_rows can replay (a lambda is a new object every frame, and reads what it closes over)."""
    return isinstance(spec, functools.partial) and not spec.keywords and len(spec.args) >= 2 and \
        spec.args[0] is T and spec.args[1] is st


# a spec's table layout, (row length, flat type), from its first (traced) build: the function, backend,
# precision, flags and the types of its arrays decide it
_LAYOUT: dict = {}


def _layout_key(T, spec, flags: tuple) -> tuple:
    return (spec.func, T.name, T.precision, _recording_state(), tuple(flags),
            tuple(type(a) if dr.is_array_v(a) else tuple(map(type, a)) for a in spec.args[2:]))


def _built(name, precision, funcs, st, arrays, extra, flags, out):
    """prepare_rows' kernel as dr.freeze records it: the tables of funcs(T, st, *arrays) written into
    ``out`` (allocated by the caller), and the arrays of extra (a function and its arrays), in one
    kernel. ``flags`` only key the recording."""
    T = backend.get(name, precision)
    for f, a, table in zip(funcs, arrays, out):
        _rows(T, f(T, st, *a), table)
    more = tuple(extra[0](T, st, *extra[1])) if extra is not None else ()
    with backend.gathers(T):
        dr.eval(*out, *more)
    return more


def _recording_state(*_, **__):
    """What else decides the tables' kernel: the flags this module's columns read, and the LLVM target
    (backend.llvm_target, FAST_GATHER: a replay launches the kernel it recorded)."""
    return PLANE_BARYCENTRICS, FLOAT32_PLANES, FLOAT32_LIMIT, SUBPIXEL_BITS, backend.FAST_GATHER, \
        backend._target.get("set"), backend._target.get("set_width")


# prepare_rows' kernel is recorded once per backend, set of tables, layout of their inputs and flags,
# and replayed (dr.freeze), where its specs allow (_plain): its trace was some 380 of a warm frame's
# Dr.Jit variables (`bench.experiments trace-count`). Off: traced every frame (for the tests, and for
# a patched stage: references/mistakes.py)
FROZEN_TABLES = True
_frozen_built = dr.freeze(_built, limit=32, warn_after=1000, state_fn=_recording_state)


def _row_type(T, flat):
    """The row type of a table of ``flat``'s type: Float32 or Float64 rows."""
    return T.ArrayXf64 if dr.type_v(flat) == dr.VarType.Float64 else T.ArrayXf


def _rows(T, columns, table=None):
    """Flat table of the columns (all Float32, or all Float64) side by side, padded to a packet's size
    (a multiple of 4 or 8), scattered but not evaluated (prepare_rows evaluates the tables it builds
    together); into ``table`` where given (of that size)."""
    k = len(columns)
    P = 4 if k <= 4 else 8 if k <= 8 else -(-k // 4) * 4
    n = dr.width(columns[0])
    Flat = type(columns[0])
    zero = dr.zeros(Flat, n)
    table = dr.empty(Flat, P * n) if table is None else table
    # a vector scattered into a flat array writes table[P i + j]: one kernel (a scatter per column
    # was one kernel each)
    dr.scatter(table, _row_type(T, zero)(*columns, *[zero] * (P - k)), dr.arange(T.UInt32, n))
    return table, P


def packed_rows(T, st: ScreenTriangles, key, columns, tri):
    """The rows ``tri`` of st's table ``key`` (made from ``columns()``, Float32 arrays, on first use;
    ``tri`` None only makes it, outside a symbolic loop that will read it), one value per column."""
    prepare_rows(T, st, {key: columns})
    if tri is None:
        return None
    table, P = _tables(st)[key]
    return dr.gather(_row_type(T, table), table, tri, shape=(P, dr.width(tri)))


def float32_planes(T) -> bool:
    """Whether the fragments' screen barycentrics are Float32 (barycentric_plane32): in single
    precision, with PLANE_BARYCENTRICS and FLOAT32_PLANES."""
    return PLANE_BARYCENTRICS and FLOAT32_PLANES and T.precision == "single"


def core_columns(T, st: ScreenTriangles) -> list:
    """The columns of the fragments' core rows (core_rows)."""
    bits = lambda u: dr.reinterpret_array(T.Float32, T.UInt32(u))
    flag = lambda m: dr.select(m, T.Float32(1), T.Float32(0))
    return [st.iw0, st.iw1, st.iw2, flag(st.flip), bits(st.prim),
            *([flag(needs_float64(st))] if float32_planes(T) else [])]


def core_rows(T, st: ScreenTriangles, tri):
    """(iw0, iw1, iw2, flip, prim, needs Float64 planes or None) of screen triangles ``tri``."""
    r = packed_rows(T, st, "core", lambda: core_columns(T, st), tri)
    return r[0], r[1], r[2], r[3] != 0, dr.reinterpret_array(T.UInt32, r[4]), \
        (r[5] != 0 if float32_planes(T) else None)


def screen_planes(T, st: ScreenTriangles) -> list:
    """The screen barycentrics' planes of the (gathered) triangles st: barycentric_plane32's, rounded
    to Float32, or barycentric_plane's (Float64)."""
    if float32_planes(T):
        return [T.Float32(v) for v in barycentric_plane32(st)]
    return barycentric_plane(st)


def screen_columns(T, st: ScreenTriangles) -> list:
    """The columns of the fragments' screen rows: the planes of screen_planes (8 Float32, or 7 Float64),
    or without PLANE_BARYCENTRICS the unsnapped vertices, Float64 (coverage.screen_barycentrics)."""
    if PLANE_BARYCENTRICS:
        return screen_planes(T, st)
    return [st.fx0, st.fy0, st.fx1, st.fy1, st.fx2, st.fy2]
