"""Interpolation: perspective-correct barycentrics and vertex attributes at samples.

Screen-space barycentrics lambda_i = E_i / (2 area) are affine on the screen but
not on the surface. Attributes are affine in 1/w, so the surface barycentrics are

    b_i = (lambda_i / w_i) / sum_j (lambda_j / w_j).

For a triangle made by clipping, b is over its clipped vertices; each of those
carries weights q over the original triangle (clip.py), so the original
triangle's barycentrics are sum_i b_i q_i and every attribute is interpolated from
the original vertices: a = sum_k beta_k a_k.

``raster.interpolate(attr, rast)`` is the primitive: any per-vertex attributes at the samples of a
rasterize() result, with their screen-space derivatives when asked. fragments() puts it together
for the renderer's visible samples: their barycentrics, the surface point
rebuilt from the camera ray and the depth, and the interpolated, re-normalized normal and uv.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from types import SimpleNamespace

import drjit as dr
import numpy as np

from . import backend, coverage, depth, setup, vertex
from .backend import Types
from .errors import RasterError
from .primitive import callable_module
from .setup import ScreenTriangles


class Deferred:
    """A Fragment value computed on first read (Fragment.__getattribute__): what no shader reads costs
    nothing, not even the per-triangle table it would be read from (interpolate.vertex_rows)."""
    __slots__ = ("make",)

    def __init__(self, make):
        self.make = make


@dataclasses.dataclass
class Fragment:
    """The inputs of one shader invocation per lane (world space)."""
    position: object    # Array3f, surface point x, camera-relative (world minus the eye: the eye is at 0)
    normal: object      # Array3f, unit shading normal n
    uv: object          # Array2f texture coordinates (zeros where the mesh has none)
    view: object        # Array3f, unit vector from x towards the eye, v
    depth: object       # Float, view-space depth w
    obj: object         # UInt32, object index
    attributes: dict = dataclasses.field(default_factory=dict)   # the scene's custom attributes, interpolated
    derivative: object = None   # name -> (d/dx, d/dy) of "uv", "normal" or an attribute (interpolate.fragments)
    uv_local: object = None     # period -> uv shifted by whole periods per triangle (for periodic lookups)

    def __getattribute__(self, name):
        value = object.__getattribute__(self, name)
        if type(value) is Deferred:
            value = value.make()
            object.__setattr__(self, name, value)
        return value

    def uv_derivatives(self):
        """(d uv / dx, d uv / dy) per screen pixel (x right, y down) at the fragment: analytic and
        perspective-correct, from the triangle's barycentric derivatives; only the shaders that call
        it trace it. Per-sample (Phong) shading only."""
        if self.derivative is None:
            raise RasterError("screen-space derivatives exist at per-sample (phong) fragments only")
        return self.derivative("uv")


def safe_normalize(v, fallback):
    """v / |v|, or ``fallback`` where v is (nearly) the zero vector: never NaN."""
    n2 = dr.squared_norm(v)
    return dr.select(n2 > 1e-24, v * dr.rsqrt(dr.maximum(n2, 1e-30)), fallback)



def barycentrics(st: ScreenTriangles, lam, clipped: bool = True):
    """Perspective-correct barycentrics (Array3f) over the original triangles of the (gathered) st.

    ``clipped=False`` (no triangle of the frame was clipped): every q is a unit vector, vertices 1
    and 2 swapped where setup flipped the winding, so beta is b itself in the original order (9 fewer
    gathers per fragment, 13-19% of Spot's shading).
    """
    b, _ = perspective_weights(st, lam)
    return over_original(st, b, clipped)


def perspective_weights(st: ScreenTriangles, lam):
    """(b, 1 / D): b_i = lambda_i iw_i / D over the (gathered) st's screen vertices, D = sum_j lambda_j
    iw_j (b is the same for any scale of lambda)."""
    u = [lam[0] * st.iw0, lam[1] * st.iw1, lam[2] * st.iw2]
    inv = dr.rcp(u[0] + u[1] + u[2])
    return [uk * inv for uk in u], inv


def over_original(st: ScreenTriangles, b, clipped: bool = True):
    """Weights (or their derivatives) b_i over the clipped triangle's vertices, as weights over the
    original triangle's: sum_i b_i q_i, or without clipping b in the file's vertex order (setup's
    flip undone)."""
    if not clipped:
        return type(st.q0)(b[0], dr.select(st.flip, b[2], b[1]), dr.select(st.flip, b[1], b[2]))
    return b[0] * st.q0 + b[1] * st.q1 + b[2] * st.q2


# With Float32 planes, one division a fragment: the clamped lambdas are left undivided by their sum
# s, and b_i = lambda_i iw_i / D, w = s / D with D = sum_j lambda_j iw_j (b is the same for any
# scale of lambda); it was three divisions, by s, by the perspective sum and for w (off: those three;
# for bench.experiments toggle)
ONE_DIVISION = True


def vertex_columns(T, st: ScreenTriangles, values, faces) -> list:
    """The columns of vertex_rows: the attribute at vertices 0, 1, 2 of each screen triangle's original one."""
    scalar = dr.depth_v(values) == 1
    f = [dr.gather(T.UInt32, fi, st.prim) for fi in faces]
    a = [dr.gather(type(values), values, fi) for fi in f]
    return [T.Float32(a[v] if scalar else a[v][c]) for v in range(3) for c in range(1 if scalar else len(values))]


def vertex_spec(T, st: ScreenTriangles, values, faces) -> dict:
    """{key: columns()} of the vertex_rows table of ``values`` (for prepare_rows)."""
    return {("vertex", id(values)): functools.partial(vertex_columns, T, st, values, tuple(faces))}


def vertex_rows(T, st: ScreenTriangles, values, faces, tri):
    """The vertex attribute ``values`` at the three vertices (file order) of the original triangle of
    each screen triangle ``tri``: three values of type(values)."""
    scalar = dr.depth_v(values) == 1
    k = 1 if scalar else len(values)
    (key, columns), = vertex_spec(T, st, values, faces).items()
    r = setup.packed_rows(T, st, key, columns, tri)
    return [type(values)(r[v]) if scalar else type(values)(*[r[v * k + c] for c in range(k)]) for v in range(3)]


def attribute_rows(T, st, tri, values, faces, beta):
    """sum_k beta_k a_k of the vertex attribute ``values`` at screen triangles ``tri`` (packed rows)."""
    a = vertex_rows(T, st, values, faces, tri)
    return beta.x * a[0] + beta.y * a[1] + beta.z * a[2]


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
    F = type(sx)                             # (the camera's values as parameters: backend.parameter)
    x = T.Float((sx * (2.0 / W) - 1.0) * backend.parameter(F, t * W / H))
    y = T.Float((1.0 - sy * (2.0 / H)) * backend.parameter(F, t))
    r, u, b = (backend.parameter(T.Array3f, *R[i]) for i in range(3))
    return r * x + u * y - b


def ray_length(T, scene, px, py):
    """|d| of the camera ray through pixel centre (px, py) with d scaled to unit view depth."""
    W, H = scene.film.width, scene.film.height
    t = math.tan(math.radians(scene.camera.fov) / 2)
    x = ((T.Float(px) + 0.5) * (2.0 / W) - 1.0) * backend.parameter(T.Float, t * W / H)
    y = (1.0 - (T.Float(py) + 0.5) * (2.0 / H)) * backend.parameter(T.Float, t)
    return dr.sqrt(dr.fma(x, x, dr.fma(y, y, 1.0)))


def sample_barycentrics(T, st, pattern, S: int, width: int, vis, idx, clipped: bool = True, at=None):
    """The visible samples ``idx`` (indices into the visibility buffer ``vis``) at their own positions or, with
    ``at`` = (sx, sy), at those Float64 screen points: (prim, beta, w, sx, sy, sti), with prim each
    sample's original triangle, beta its perspective-correct barycentrics over that triangle's
    vertices, w its view depth, (sx, sy) the screen point (Float32 for a sample's own position with
    setup.float32_planes, where it is exact below 2^15 pixels, else Float64) and sti its (gathered)
    screen triangle."""
    tri = depth.triangle_at(T, vis, idx)
    sti = st.gather(tri)
    f32 = setup.float32_planes(T)
    need64 = None
    if setup.has_rows(T, st, "core"):
        iw0, iw1, iw2, flip, prim, need64 = setup.core_rows(T, st, tri)
        sti = dataclasses.replace(sti, iw0=iw0, iw1=iw1, iw2=iw2, flip=flip, prim=prim)
    if f32 and need64 is None:
        need64 = setup.needs_float64(sti)
    plane = None
    if setup.SCREEN_ROWS and setup.has_rows(T, st, "screen"):
        # one packet (8 Float32, or 8 Float64: a cache line) instead of six scalar Float64 gathers: 2.27
        # -> 1.78 ms for 2^20 lanes here, as Float64
        r = setup.packed_rows(T, st, "screen", lambda: setup.screen_columns(T, st), tri)
        if setup.PLANE_BARYCENTRICS:
            plane = r                    # (sti's vertices stay gathers, read by derivatives_at only)
        else:
            sti = dataclasses.replace(sti, fx0=r[0], fy0=r[1], fx1=r[2], fy1=r[3], fx2=r[4], fy2=r[5])
    if at is None:
        pixel = idx // S
        s = idx - pixel * S
        py = pixel // width
        px = pixel - py * width
        if f32:
            # integer pixel and offset apart (plane_barycentrics32): no Float64 on this path
            fx, fy = T.Float32(px), T.Float32(py)
            ox, oy = coverage.sample_offset(T.Float32, pattern, s)
            sx, sy = fx + ox, fy + oy
        else:
            sx, sy = coverage.sample_position_float(T, pattern, px, py, s)
    else:
        sx, sy = at
        if f32:
            fx, fy = dr.floor(sx), dr.floor(sy)
            ox, oy = T.Float32(sx - fx), T.Float32(sy - fy)
            fx, fy = T.Float32(fx), T.Float32(fy)
    if f32:
        def float64(*_):
            """Float64 planes and points, for a packet with a triangle that needs them: traced in the
            branch, vertices gathered there, so that no other packet runs a Float64 operation. (A
            table of the Float64 planes beside the Float32 ones cost more memory and as much time.)"""
            F64 = dr.float64_array_t(T.Float)
            v = {k: dr.gather(F64, getattr(st, k), tri) for k in ("fx0", "fy0", "fx1", "fy1", "fx2", "fy2")}
            x64 = (F64(fx) + F64(ox), F64(fy) + F64(oy)) if at is None else at      # (exact)
            return tuple(coverage.plane_barycentrics(T, setup.barycentric_plane(SimpleNamespace(**v)), *x64,
                                                     normalise=not ONE_DIVISION))

        lam = coverage.plane_barycentrics32(T, plane if plane is not None else setup.screen_planes(T, sti), fx, fy, ox, oy,
                                            normalise=not ONE_DIVISION)
        lam = list(dr.if_stmt(args=tuple(lam), cond=need64, mode="symbolic", true_fn=float64,
                              false_fn=lambda *lam: lam))
    elif setup.PLANE_BARYCENTRICS:
        lam = coverage.plane_barycentrics(T, plane if plane is not None else setup.barycentric_plane(sti), sx, sy)
    else:
        lam = coverage.screen_barycentrics(T, sti, sx, sy)
    if f32 and ONE_DIVISION:
        # lam clamped, not yet divided by its sum s: w = s / D
        b, inv = perspective_weights(sti, lam)
        return sti.prim, over_original(sti, b, clipped), (lam[0] + lam[1] + lam[2]) * inv, sx, sy, sti
    return sti.prim, barycentrics(sti, lam, clipped), depth.view_depth(sti, lam), sx, sy, sti


def derivatives_at(T, sti, sx, sy, clipped: bool = True):
    """d beta / dx and d beta / dy (Array3f each, per screen pixel, x right and y down) at screen
    points (sx, sy) of the (gathered) screen triangles sti.

    lambda_i = E_i / E is affine on the screen (E twice the area), so with u_i = lambda_i / w_i,
    D = sum u_j and b_i = u_i / D: d b_i = (d u_i - b_i d D) / D; beta = sum_i b_i q_i.
    """
    F64 = dr.float64_array_t(type(sx))
    sx, sy = F64(sx), F64(sy)
    x = [F64(sti.fx0), F64(sti.fx1), F64(sti.fx2)]
    y = [F64(sti.fy0), F64(sti.fy1), F64(sti.fy2)]
    iw = [F64(sti.iw0), F64(sti.iw1), F64(sti.iw2)]
    E = (x[1] - x[0]) * (y[2] - y[0]) - (y[1] - y[0]) * (x[2] - x[0])
    inv_E = dr.select(E != 0, dr.rcp(E), 0.0)
    # E_i = (b - a) x (p - a) over the edge (a, b) opposite vertex i
    edges = [(1, 2), (2, 0), (0, 1)]
    lam = [((x[b] - x[a]) * (sy - y[a]) - (y[b] - y[a]) * (sx - x[a])) * inv_E for a, b in edges]
    dlx = [-(y[b] - y[a]) * inv_E for a, b in edges]
    dly = [(x[b] - x[a]) * inv_E for a, b in edges]
    u = [lam[i] * iw[i] for i in range(3)]
    D = u[0] + u[1] + u[2]
    inv_D = dr.select(D != 0, dr.rcp(D), 0.0)
    out = []
    for dl in (dlx, dly):
        du = [dl[i] * iw[i] for i in range(3)]
        dD = du[0] + du[1] + du[2]
        db = [T.Float((du[i] - u[i] * inv_D * dD) * inv_D) for i in range(3)]
        out.append(over_original(sti, db, clipped))
    return out[0], out[1]


def fragments(T, scene, g, st, pattern, S: int, vis, idx, at=None):
    """Interpolate the fragments of the visible samples ``idx`` (indices into the visibility buffer ``vis``),
    at the samples' own positions or, with ``at`` = (sx, sy), at those Float64 screen points.

    Returns (Fragment, prim, beta): prim is each fragment's original triangle and beta
    its perspective-correct barycentrics over that triangle's vertices.
    """
    prim, beta, w, sx, sy, sti = sample_barycentrics(T, st, pattern, S, scene.film.width, vis, idx, g.clipped, at)
    # The surface point is where the sample's camera ray meets depth w: exact for any triangle,
    # where sum(beta_k p_k) loses everything to cancellation on a huge one (vertices at 1e7).
    position = w * camera_ray(T, scene, sx, sy)
    tri = depth.triangle_at(T, vis, idx) if setup.packed(T) else None     # (sample_barycentrics' own: traced once)
    rows = lambda values: setup.has_rows(T, st, ("vertex", id(values)))
    attr = lambda values: attribute_rows(T, st, tri, values, g.faces, beta) if rows(values) else \
        attribute(T, values, g.faces, prim, beta)
    uv = Deferred(lambda: attr(g.uv))             # read by textures and some shaders only
    view = safe_normalize(-position, T.Array3f(0, 0, 1))   # camera-relative: the eye is at the origin
    # interpolated normals can cancel (opposite vertex normals): then face the viewer, never NaN
    normal = safe_normalize(attr(g.normal), view)
    obj = dr.gather(T.UInt32, g.obj, prim)
    attributes = {name: attr(a) for name, a in g.attributes.items()}

    def uv_local(period: float):
        """uv less a multiple of ``period`` taken per triangle (the floor of its first vertex's): the
        same lookup under a periodic wrap, without float32 losing the fraction of UVs far from 0."""
        if rows(g.uv):
            v = vertex_rows(T, st, g.uv, g.faces, tri)
        else:
            v = [dr.gather(T.Array2f, g.uv, dr.gather(T.UInt32, fk, prim)) for fk in g.faces]
        shift = period * dr.floor(v[0] * (1.0 / period))
        v = [vk - shift for vk in v]
        return beta.x * v[0] + beta.y * v[1] + beta.z * v[2]

    def derivative(name):           # traced only when a shader asks
        values = {"uv": g.uv, "normal": g.normal, **g.attributes}[name]
        dx, dy = derivatives_at(T, sti, sx, sy, g.clipped)
        return attribute(T, values, g.faces, prim, dx), attribute(T, values, g.faces, prim, dy)
    return Fragment(position, normal, uv, view, w, obj, attributes, derivative, uv_local), prim, beta


def interpolate(attr, rast, derivatives: bool = False):
    """Per-vertex attributes at every sample of ``rast`` (a rasterize() result), perspective-correct.

    attr: (N,) or (N, k) values per vertex (numpy, or a Dr.Jit array or vector of arrays), indexed
    like the vertices rast's triangles refer to. Returns a float32 numpy array (H, W, S, k) (k = 1
    for (N,) input), 0 where no triangle covers the sample; with ``derivatives=True`` also
    (H, W, S, k, 2): d/dx and d/dy per pixel (x right, y down), exact for the interpolant.
    """
    T = rast.T
    if isinstance(attr, np.ndarray) or not hasattr(attr, "__len__") or not dr.is_array_v(attr):
        a = np.asarray(attr, dtype=np.float64)
        a = a[:, None] if a.ndim == 1 else a
        if a.ndim != 2:
            raise RasterError(f"attr must be (N,) or (N, k) per-vertex values, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise RasterError("attr holds NaN or Inf")
        channels = [T.Float(a[:, c].tolist()) for c in range(a.shape[1])]
    else:
        channels = [attr] if dr.depth_v(attr) == 1 else [attr[c] for c in range(len(attr))]
        channels = [T.Float(c) for c in channels]
    n = dr.width(channels[0])
    idx, prim, beta, w, sx, sy, sti = rast.samples()
    if prim is not None and n <= int(dr.max(dr.maximum(dr.maximum(rast.faces[0], rast.faces[1]),
                                                      rast.faces[2]))[0]):
        raise RasterError(f"attr has {n} entries, fewer than the vertices the triangles use")
    values = [rast._full(attribute(T, c, rast.faces, prim, beta) if prim is not None else T.Float(), 0.0)
              for c in channels]
    out = np.stack(values, -1).astype(np.float32)
    if not derivatives:
        return out
    if prim is None:
        return out, np.zeros(out.shape + (2,), np.float32)
    dx, dy = derivatives_at(T, sti, sx, sy, rast.clipped)
    grads = [np.stack([rast._full(attribute(T, c, rast.faces, prim, d), 0.0) for d in (dx, dy)], -1)
             for c in channels]
    return out, np.stack(grads, -2).astype(np.float32)


callable_module(__name__, interpolate)
