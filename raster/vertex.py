"""Vertex stage: model, view and projection transforms, then the viewport transform.

vertex_stage runs them over every object of a scene into one batch (Geometry).

Conventions (as in the lecture and OpenGL): right-handed world, the camera looks
down its -z axis, clip space is the projection's output (x, y, z, w) and NDC =
(x, y, z) / w lies in [-1, 1]^3 inside the view frustum (z = -1 on the near
plane). Screen space has pixel (0, 0) at the top-left, x right, y down, pixel
centres at (i + 0.5, j + 0.5).

The 4x4 matrices are built in float64 numpy (they are a handful of numbers); the
per-vertex work is Dr.Jit.
"""
from __future__ import annotations

import math

import dataclasses
import functools

import drjit as dr
import numpy as np

from . import backend, clip as clipping, geometry
from .backend import Types
from .errors import RasterError
from .scene import call_user, user_function


def look_at(eye, target, up) -> np.ndarray:
    """View matrix V: world -> camera space, camera at the origin looking down -z.

    f = (target - eye)/|.|, r = f x up / |.|, u = r x f; rows (r, u, -f), then -R eye.
    """
    # the same camera every frame: numpy's small-matrix calls cost 0.1 ms a frame, so keep it
    return _look_at(*(tuple(float(x) for x in v) for v in (eye, target, up))).copy()


@functools.lru_cache(maxsize=64)
def _look_at(eye, target, up) -> np.ndarray:
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    v = np.eye(4)
    v[0, :3], v[1, :3], v[2, :3] = r, u, -f
    v[:3, 3] = -v[:3, :3] @ eye
    return v


def perspective(fov_y_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    """Projection P (OpenGL): camera space -> clip space; NDC z = -1 at the near plane, +1 at the far plane.

    With t = tan(fov/2): x_c = x / (aspect t), y_c = y / t, w_c = -z and
    z_c = ((far + near) z + 2 far near) / (near - far).
    """
    return _perspective(float(fov_y_deg), float(aspect), float(near), float(far)).copy()


@functools.lru_cache(maxsize=64)
def _perspective(fov_y_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    t = math.tan(math.radians(fov_y_deg) / 2)
    p = np.zeros((4, 4))
    p[0, 0] = 1.0 / (aspect * t)
    p[1, 1] = 1.0 / t
    p[2, 2] = (far + near) / (near - far)
    p[2, 3] = 2.0 * far * near / (near - far)
    p[3, 2] = -1.0
    return p


def normal_matrix(model: np.ndarray) -> np.ndarray:
    """(M^-1)^T of the linear part: normals stay perpendicular to surfaces under any model transform."""
    return np.linalg.inv(model[:3, :3]).T


def to_world(model: np.ndarray, positions: np.ndarray, normals: np.ndarray | None = None):
    """The model transform in float64 numpy, for the renderers we compare with (Mitsuba, GL, the
    closed form): world = M p and n_world = normalize((M^-1)^T n) (zero normals stay zero), the same
    maths as transform_vertices, so every renderer sees the same surface."""
    pos = positions @ model[:3, :3].T + model[:3, 3]
    if normals is None:
        return pos, None
    n = normals @ normal_matrix(model).T
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return pos, np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _matmul(T: Types, m: np.ndarray, x, y, z, w=None):
    """Rows of the constant matrix m applied to the vector (x, y, z[, w])."""
    rows = []
    k = backend.parameter                   # (not literals: a new camera or pose, the same kernel)
    for i in range(m.shape[0]):
        acc = dr.fma(k(T.Float, m[i, 0]), x, dr.fma(k(T.Float, m[i, 1]), y, k(T.Float, m[i, 2]) * z))
        if m.shape[1] == 4:
            acc = acc + (k(T.Float, m[i, 3]) if w is None else k(T.Float, m[i, 3]) * w)
        rows.append(acc)
    return rows


def unit(T: Types, n):
    """n / |n|, and +z for a zero normal: never NaN."""
    n2 = dr.squared_norm(n)
    return dr.select(n2 > 0, n * dr.rsqrt(dr.maximum(n2, 1e-30)), T.Array3f(0, 0, 1))


def transform_vertices(T: Types, positions, normals, model: np.ndarray, view_proj: np.ndarray):
    """world = M p, n_world = normalize((M^-1)^T n), clip = (P V) world.

    positions, normals: Array3f of object-space vertices (one object).
    Returns (world: Array3f, normal: Array3f, clip: Array4f).
    """
    world = T.Array3f(*_matmul(T, model[:3], positions.x, positions.y, positions.z))
    n = T.Array3f(*_matmul(T, normal_matrix(model), normals.x, normals.y, normals.z))
    n = unit(T, n)
    clip = T.Array4f(*_matmul(T, view_proj, world.x, world.y, world.z))
    return world, n, clip


def viewport(ndc_x, ndc_y, width: int, height: int):
    """NDC -> screen (pixels): x_s = (x + 1) W / 2, y_s = (1 - y) H / 2 (row 0 at the top)."""
    return (ndc_x + 1.0) * (0.5 * width), (1.0 - ndc_y) * (0.5 * height)


@dataclasses.dataclass
class Geometry:
    """All objects' vertices after the vertex stage, and their triangles, as one batch."""
    world: object       # Array3f per vertex, camera-relative: world position minus the eye
    normal: object      # Array3f per vertex
    uv: object          # Array2f per vertex
    clip: object        # Array4f per vertex
    faces: tuple        # 3 x UInt32 per triangle
    obj: object         # UInt32 per triangle: its object's index
    vobj: object        # UInt32 per vertex: its object's index
    clipped: bool = True    # whether clipping cut any triangle (set by geometry_stages)
    attributes: dict = dataclasses.field(default_factory=dict)   # name -> Float / Array2f..4f per vertex
    clip_rows: object = None    # clip as assembly reads it (clip.vertex_rows), made in the vertices' kernel


@dataclasses.dataclass
class Vertex:
    """A vertex shader's input and output, one lane per vertex of every object (world space).

    A vertex shader, ``[render] vertex_shader = "module:function"``, is ``function(v: Vertex) ->
    Vertex``: it may move positions, turn normals (re-normalized after it) and change or add
    attributes, before clipping; the fragment shader reads them interpolated, as
    ``frag.attributes[name]``.
    """
    position: object    # Array3f, world position
    normal: object      # Array3f, unit world normal
    uv: object          # Array2f
    attributes: dict    # name -> Float or Array2f/3f/4f: the objects' custom attributes
    obj: object         # UInt32, the object's index in the scene
    time: float         # [render] time, seconds: a Python float, so compiled in (a new time, a new
    #                     kernel); dr.opaque(dr.value_t(v.position), v.time) keeps one kernel


def vertex_stage(T, scene, meshes: list[geometry.Mesh], view_proj: np.ndarray) -> Geometry:
    """Model, view and projection transforms of every object's vertices (vertex.py).

    Camera-relative: the matrices are composed in float64 with the eye's translation
    folded in, M' = T(-eye) M and (P V)' = P V T(eye), so no float32 array ever holds a
    large world coordinate: a scene a million units from the origin renders as it does at
    the origin (docs/hard-cases.md).
    """
    to_eye, from_eye = np.eye(4), np.eye(4)
    to_eye[:3, 3] = -np.asarray(scene.camera.eye, dtype=np.float64)
    from_eye[:3, 3] = -to_eye[:3, 3]             # (a translation's inverse: no general inverse needed)
    view_proj = view_proj @ from_eye
    worlds, normals, uvs, clips, faces, objs, vobjs = [], [], [], [], [[], [], []], [], []
    names = {}                                    # attribute name -> channels, over every object
    for i, obj in enumerate(scene.objects):
        for name, a in obj.attributes.items():
            if len(a) != len(meshes[i].positions):
                raise RasterError(f"{len(a)} rows, but the mesh has {len(meshes[i].positions)} vertices (one row "
                                  f"per vertex, in the mesh's order)", f"{obj.where}.attributes.{name}")
            if names.setdefault(name, a.shape[1]) != a.shape[1]:
                raise RasterError(f"{a.shape[1]} channels here, {names[name]} on another object",
                                  f"{obj.where}.attributes.{name}")
    attrs = {name: [] for name in names}
    base = 0
    # Objects in an order fixed by their content, so that depth ties resolve the same whatever
    # order the scene lists them in; triangles keep their file's order (ties inside a mesh go to
    # the earlier face, as in GL). Sorting the triangles too (by a content hash) cost ~20% of a
    # frame of the 81,920-triangle sphere: it scattered neighbouring triangles across the
    # z-buffer (46 against 56 ms at 1024^2, measured).
    order = sorted(range(len(meshes)), key=lambda i: geometry.content_key(scene.objects[i], meshes[i])) \
        if len(meshes) > 1 else [0]
    for i in order:
        obj, mesh = scene.objects[i], meshes[i]
        pos, nrm, uv, fs = geometry.device_arrays(T, mesh)
        w, n, c = transform_vertices(T, pos, nrm, to_eye @ geometry.model_matrix(obj), view_proj)
        worlds.append(w); normals.append(n); clips.append(c)
        uvs.append(uv)
        for k in range(3):
            faces[k].append(fs[k] + base if base else fs[k])
        objs.append(dr.full(T.UInt32, i, len(mesh.faces)))
        vobjs.append(dr.full(T.UInt32, i, len(mesh.positions)))
        for name, k in names.items():             # an object without the attribute has zeros
            a = obj.attributes.get(name, np.zeros((len(mesh.positions), k)))
            attrs[name].append([T.Float(a[:, c].tolist()) for c in range(k)])
        base += len(mesh.positions)
    cat = backend.cat
    vector = {1: lambda c: c[0], 2: lambda c: T.Array2f(*c), 3: lambda c: T.Array3f(*c), 4: lambda c: T.Array4f(*c)}
    attributes = {name: vector[k]([cat([o[c] for o in attrs[name]]) for c in range(k)]) for name, k in names.items()}
    g = Geometry(cat(worlds), cat(normals), cat(uvs), cat(clips), tuple(cat(f) for f in faces), cat(objs),
                 cat(vobjs), attributes=attributes)
    if scene.render.vertex_shader:
        run_vertex_shader(T, scene, g, view_proj)
        dr.eval(g.clip)                 # (computed from the concatenated vertices, pending scatters)
        g.clip_rows = clipping.vertex_rows(T, g.clip)
    else:
        g.clip_rows = clipping.vertex_rows(T, *clips)
    with backend.wide(T):                   # (a dozen arrays written: backend.WIDE)
        dr.eval(g.world, g.normal, g.uv, g.clip, g.clip_rows, *g.faces, g.obj, g.vobj,   # one kernel: every later
                *g.attributes.values())                                              # stage gathers from these
    return g


def run_vertex_shader(T, scene, g: Geometry, view_proj: np.ndarray) -> None:
    """The scene's vertex shader on every vertex, in world space; then clip space again.

    The shader sees world positions (the eye added back to the camera-relative ones): a scene far
    from the origin (1e6) loses float32 digits there that the camera-relative path keeps.
    """
    fn = user_function(scene, scene.render.vertex_shader, "vertex_shader")
    eye = backend.parameter(T.Array3f, *scene.camera.eye)
    v = call_user(fn, f"the vertex shader {scene.render.vertex_shader}",
                  Vertex(g.world + eye, g.normal, g.uv, dict(g.attributes), g.vobj, float(scene.render.time)))
    where = f"{scene.path or 'scene'}: [render] vertex_shader"
    if not isinstance(v, Vertex):
        raise RasterError(f"{scene.render.vertex_shader} returned {type(v).__name__}, not the Vertex it was given",
                          where)
    n = dr.width(g.world)
    for name, value in (("position", v.position), ("normal", v.normal), ("uv", v.uv)):
        if dr.width(value) not in (1, n):
            raise RasterError(f"{scene.render.vertex_shader} returned a {name} of {dr.width(value)} lanes for "
                              f"{n} vertices", where)
    g.world = T.Array3f(v.position) - eye
    g.normal = unit(T, T.Array3f(v.normal))
    g.uv = T.Array2f(v.uv)
    g.attributes = dict(v.attributes)
    g.clip = T.Array4f(*_matmul(T, view_proj, g.world.x, g.world.y, g.world.z))
