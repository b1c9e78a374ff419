"""The pipeline, stage after stage, as on the lecture's slide:

    vertex -> clip -> coverage (setup, edge functions) -> depth (z-buffer)
           -> interpolate -> shade (fragment stage) -> resolve

Deferred shading: the z-buffer pass keeps the nearest triangle per sample, then
only the visible samples are interpolated and shaded, once each. The shading
frequency decides where the shader runs (shade_* below): per sample (phong, with
interpolated, re-normalized normals), per vertex with the colours interpolated
(gouraud), or once per triangle with its face normal (flat).
"""
from __future__ import annotations

import dataclasses
import math
import time

import drjit as dr
import numpy as np

from . import backend, clip, coverage, depth, effects, geometry, interpolate, resolve, resources, shade, texture, vertex
from .errors import RasterError
from .scene import Scene

AOVS = ("position", "normal", "uv", "triangle")

# At 1 spp, when at least this fraction of the pixels is covered, every pixel is shaded and the
# uncovered ones masked: cheaper than compressing the covered ones and clearing the image.
DENSE = 0.75

# Per-stage timing for `raster bench`: when a list, each stage boundary evaluates the stage's
# outputs and appends (stage, seconds of kernel execution) from Dr.Jit's kernel history. Off
# (None) in normal renders, where stages fuse freely.
PROFILE: list | None = None


def mark(stage: str, *arrays) -> None:
    if PROFILE is None:
        return
    dr.eval(*arrays)
    dr.sync_thread()
    PROFILE.append((stage, sum(h.get("execution_time", 0.0) for h in dr.kernel_history()) / 1000.0))


@dataclasses.dataclass
class Image:
    """A rendered frame as numpy arrays (row 0 at the top).

    rgb: (H, W, 3) linear radiance; alpha: (H, W) covered fraction of the samples;
    z: (H, W) distance from the eye to the surface at the pixel centre (inf where empty);
    aovs: name -> (H, W, k) point samples at the pixel centre; stats: timings in seconds (and
    kernel counts, see render).
    """
    rgb: np.ndarray
    alpha: np.ndarray
    z: np.ndarray
    aovs: dict
    stats: dict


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


def vertex_stage(T, scene: Scene, meshes: list[geometry.Mesh], view_proj: np.ndarray) -> Geometry:
    """Model, view and projection transforms of every object's vertices (vertex.py).

    Camera-relative: the matrices are composed in float64 with the eye's translation
    folded in, M' = T(-eye) M and (P V)' = P V T(eye), so no float32 array ever holds a
    large world coordinate: a scene a million units from the origin renders as it does at
    the origin (README, "Hard cases").
    """
    to_eye = np.eye(4)
    to_eye[:3, 3] = -np.asarray(scene.camera.eye, dtype=np.float64)
    from_eye = np.linalg.inv(to_eye)
    view_proj = view_proj @ from_eye
    worlds, normals, uvs, clips, faces, objs, vobjs = [], [], [], [], [[], [], []], [], []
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
        pos = T.Array3f(*mesh.positions.T)
        nrm = T.Array3f(*mesh.normals.T)
        w, n, c = vertex.transform_vertices(T, pos, nrm, to_eye @ geometry.model_matrix(obj), view_proj)
        worlds.append(w); normals.append(n); clips.append(c)
        uv = mesh.uv if mesh.uv is not None else np.zeros((len(mesh.positions), 2))
        uvs.append(T.Array2f(*uv.T))
        for k in range(3):
            faces[k].append(T.UInt32((mesh.faces[:, k] + base).astype(np.uint32)))
        objs.append(dr.full(T.UInt32, i, len(mesh.faces)))
        vobjs.append(dr.full(T.UInt32, i, len(mesh.positions)))
        base += len(mesh.positions)
    cat = backend.cat
    g = Geometry(cat(worlds), cat(normals), cat(uvs), cat(clips), tuple(cat(f) for f in faces), cat(objs),
                 cat(vobjs))
    dr.eval(g.world, g.normal, g.uv, g.clip, *g.faces, g.obj, g.vobj)     # one kernel: every later stage gathers from these
    return g


def geometry_stages(T, scene: Scene, meshes):
    """vertex -> assemble -> cull -> clip -> setup: the screen triangles ready for coverage."""
    cam, W, H = scene.camera, scene.film.width, scene.film.height
    with np.errstate(all="ignore"):        # checked just below: a warning would be a second line of output
        view_proj = vertex.perspective(cam.fov, W / H, cam.near, cam.far) @ vertex.look_at(cam.eye, cam.target,
                                                                                           cam.up)
    if not np.isfinite(view_proj).all():
        raise RasterError("the camera is degenerate: eye, target and up give no view (too close together or "
                          "too far apart for float64)", f"{scene.path or 'scene'}: [camera]")
    for obj in scene.objects:
        if not np.isfinite(geometry.model_matrix(obj)).all():
            raise RasterError("the model transform overflows", obj.where)
    g = vertex_stage(T, scene, meshes, view_proj)
    mark("vertex", g.world, g.normal, g.uv, g.clip)
    tris = clip.assemble(T, g.clip, g.faces)
    tris = clip.cull(T, tris, scene.render.cull_backfaces)
    tris, g.clipped = clip.clip(T, tris, W, H)
    mark("clip", *tris.fields())
    st = coverage.setup(T, tris, W, H)
    mark("setup", *st.fields())
    return g, st


def sample_counts(scene: Scene) -> np.ndarray:
    """How many triangles cover each sample, before the depth test: (H, W, spp) integers.

    The coverage stage's own account, for watertightness checks (no sample covered
    twice by a surface, none missed).
    """
    T = backend.get(scene.render.backend, scene.render.precision)
    W, H = scene.film.width, scene.film.height
    pattern = coverage.sample_pattern(scene.render.spp)
    S = len(pattern)
    counts = dr.zeros(T.UInt32, W * H * S)
    meshes = [geometry.object_mesh(o) for o in scene.objects]
    _, st = geometry_stages(T, scene, meshes)
    if len(st):
        tri, px, py, s = coverage.candidates(T, st, S, pattern=pattern)   # the spans the render uses
        if dr.width(tri):
            X, Y = coverage.sample_position(T, pattern, px, py, s)
            _, inside = coverage.edge_functions(st.gather(tri), X, Y)
            index = (T.UInt32(py) * W + T.UInt32(px)) * S + s
            dr.scatter_add(counts, T.UInt32(1), index, inside)
    return np.array(counts).reshape(H, W, S)


def camera_ray(T, scene: Scene, sx, sy):
    """The camera ray through screen point (sx, sy) (Float64 pixels), world axes, scaled to unit view depth."""
    cam, W, H = scene.camera, scene.film.width, scene.film.height
    t = math.tan(math.radians(cam.fov) / 2)
    R = vertex.look_at(cam.eye, cam.target, cam.up)[:3, :3]           # rows: right, up, -forward
    x = T.Float((sx * (2.0 / W) - 1.0) * (t * W / H))
    y = T.Float((1.0 - sy * (2.0 / H)) * t)
    r, u, b = (T.Array3f(*[float(v) for v in R[i]]) for i in range(3))
    return r * x + u * y - b


def ray_length(T, scene: Scene, px, py):
    """|d| of the camera ray through pixel centre (px, py) with d scaled to unit view depth."""
    W, H = scene.film.width, scene.film.height
    t = math.tan(math.radians(scene.camera.fov) / 2)
    x = ((T.Float(px) + 0.5) * (2.0 / W) - 1.0) * (t * W / H)
    y = (1.0 - (T.Float(py) + 0.5) * (2.0 / H)) * t
    return dr.sqrt(dr.fma(x, x, dr.fma(y, y, 1.0)))


def fragments(T, scene: Scene, g: Geometry, st, pattern, S: int, vis_tri, idx, at=None):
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
    beta = interpolate.barycentrics(sti, lam, g.clipped)
    prim = sti.prim
    # The surface point is where the sample's camera ray meets depth w: exact for any triangle,
    # where sum(beta_k p_k) loses everything to cancellation on a huge one (vertices at 1e7).
    position = w * camera_ray(T, scene, sx, sy)
    uv = interpolate.attribute(T, g.uv, g.faces, prim, beta)
    view = shade.safe_normalize(-position, T.Array3f(0, 0, 1))   # camera-relative: the eye is at the origin
    # interpolated normals can cancel (opposite vertex normals): then face the viewer, never NaN
    normal = shade.safe_normalize(interpolate.attribute(T, g.normal, g.faces, prim, beta), view)
    obj = dr.gather(T.UInt32, g.obj, prim)
    return shade.Fragment(position, normal, uv, view, w, obj), prim, beta


class Shading:
    """The fragment stage's fixed inputs: shader, per-object materials and textures, lights, effects."""

    # compile in the material values every object shares (off in tests that measure the pruning alone:
    # Dr.Jit folds a constant k_s = 0 away by itself)
    constants = True

    def __init__(self, T, scene: Scene, shader=None, prune: bool = True):
        self.T, self.scene = T, scene
        self.shader = shader or shade.resolve_shader(scene)
        self.lights = shade.Lights.of(scene, origin=scene.camera.eye)
        fx = effects.analyse(scene)
        # prune=False traces every term whatever the scene holds (to measure what pruning saves)
        # a term is traced unless the analysis rules it out (on is None: a user shader may use it)
        self.specular = fx["specular term"].on is not False or not prune
        self.diffuse = fx["diffuse term"].on is not False or not prune
        if not prune and self.lights.ambient is None:
            self.lights.ambient = (0.0, 0.0, 0.0)
        mats = [o.material for o in scene.objects]
        # from Python lists, not numpy views: Dr.Jit then owns aligned memory and the traced kernel is
        # the same every frame (numpy-mapped inputs changed its alignment, and recompiled it, per frame)
        col = lambda key: T.Array3f(*[[float(getattr(m, key)[c]) for m in mats] for c in range(3)])
        self.table = shade.Material(col("ka"), col("kd"), col("ks"),
                                    T.Float([float(m.p) for m in mats]))
        # a value every object shares is compiled in as a constant: no gather per fragment (one object,
        # the common case, gathers nothing), and a shared exponent makes the power a few multiplications
        self.uniform = {key: tuple(float(x) for x in np.atleast_1d(getattr(mats[0], key)))
                        for key in ("ka", "kd", "ks", "p")
                        if all(np.array_equal(getattr(m, key), getattr(mats[0], key)) for m in mats)} \
            if prune and self.constants else {}
        self.textures = {i: texture.load(T, m.texture, m.filter, m.wrap, f"{o.where}.material.texture")
                         for i, (o, m) in enumerate(zip(scene.objects, mats)) if m.texture is not None}

    def value(self, key: str, frag: shade.Fragment):
        """The material value ``key`` at the fragments: a constant if every object shares it, else gathered."""
        column = getattr(self.table, key)
        if key in self.uniform:
            n = dr.width(frag.depth)
            return type(column)(*[dr.full(self.T.Float, v, n) for v in self.uniform[key]]) \
                if dr.depth_v(column) > 1 else dr.full(self.T.Float, self.uniform[key][0], n)
        return dr.gather(type(column), column, frag.obj)

    def material(self, frag: shade.Fragment) -> shade.Material:
        """Material values at the fragments: by object, k_d from the texture where there is one."""
        only = len(self.scene.objects) == 1
        kd = None if only and self.textures else self.value("kd", frag)
        for i, tex in self.textures.items():
            kd = tex.fetch(frag.uv) if only else dr.select(frag.obj == i, tex.fetch(frag.uv), kd)
        return shade.Material(self.value("ka", frag), kd, self.value("ks", frag), self.value("p", frag),
                              diffuse=self.diffuse, specular=self.specular,
                              exponent=self.uniform["p"][0] if "p" in self.uniform else None)

    def run(self, frag: shade.Fragment):
        return self.shader(frag, self.material(frag), self.lights)


def of_objects(T, obj_ids, objects: list[int]):
    """Indices of the entries of ``obj_ids`` (object index per vertex, triangle or sample) in ``objects``."""
    mask = T.Bool(False)
    for i in objects:
        mask |= obj_ids == i
    return dr.compress(mask)


def shade_vertices(T, scene: Scene, g: Geometry, sh: Shading, objects: list[int]):
    """Gouraud: the shader at every vertex of ``objects``; returns one colour per vertex (all vertices)."""
    idx = of_objects(T, g.vobj, objects)
    colours = dr.zeros(T.Array3f, dr.width(g.vobj))
    if dr.width(idx):
        pos = dr.gather(T.Array3f, g.world, idx)
        c = dr.gather(T.Array4f, g.clip, idx)
        frag = shade.Fragment(pos, dr.gather(T.Array3f, g.normal, idx), dr.gather(T.Array2f, g.uv, idx),
                              shade.safe_normalize(-pos, T.Array3f(0, 0, 1)), c.w, dr.gather(T.UInt32, g.vobj, idx))
        dr.scatter(colours, sh.run(frag), idx)
    return colours


def shade_faces(T, scene: Scene, g: Geometry, sh: Shading, objects: list[int]):
    """Flat: the shader once per triangle of ``objects``, at its centroid with its face normal."""
    idx = of_objects(T, g.obj, objects)
    colours = dr.zeros(T.Array3f, dr.width(g.obj))
    if dr.width(idx):
        f = [dr.gather(T.UInt32, fk, idx) for fk in g.faces]
        p = [dr.gather(T.Array3f, g.world, fk) for fk in f]
        uv = [dr.gather(T.Array2f, g.uv, fk) for fk in f]
        w = [dr.gather(T.Array4f, g.clip, fk).w for fk in f]
        centre = (p[0] + p[1] + p[2]) * (1.0 / 3.0)
        cross = dr.cross(p[1] - p[0], p[2] - p[0])
        # a degenerate face has no normal: fall back to the interpolated vertex normals
        vn = dr.gather(T.Array3f, g.normal, f[0]) + dr.gather(T.Array3f, g.normal, f[1]) + dr.gather(T.Array3f, g.normal, f[2])
        view = shade.safe_normalize(-centre, T.Array3f(0, 0, 1))
        nrm = shade.safe_normalize(dr.select(dr.squared_norm(cross) > 0, cross, vn), view)
        frag = shade.Fragment(centre, nrm, (uv[0] + uv[1] + uv[2]) * (1.0 / 3.0),
                              view, (w[0] + w[1] + w[2]) * (1.0 / 3.0),
                              dr.gather(T.UInt32, g.obj, idx))
        dr.scatter(colours, sh.run(frag), idx)
    return colours


def shade_samples(T, scene: Scene, g: Geometry, st, pattern, S: int, tri, idx, sh: Shading, at=None):
    """The colour of every visible colour sample ``idx`` (one lane each), each by its object's
    shading frequency; ``at``: the screen points to shade at (see fragments)."""
    freq = [scene.shading_of(o) for o in scene.objects]
    mixed = len(set(freq)) > 1
    if mixed:
        sample_obj = dr.gather(T.UInt32, g.obj, dr.gather(T.UInt32, st.prim, dr.gather(T.UInt32, tri, idx)))
        out = dr.zeros(T.Array3f, dr.width(idx))
    for f in ("phong", "gouraud", "flat"):
        objects = [i for i, fi in enumerate(freq) if fi == f]
        if not objects:
            continue
        lanes = of_objects(T, sample_obj, objects) if mixed else None
        sub = idx if lanes is None else dr.gather(T.UInt32, idx, lanes)
        sub_at = at if lanes is None or at is None else tuple(dr.gather(type(a), a, lanes) for a in at)
        frag, prim, beta = fragments(T, scene, g, st, pattern, S, tri, sub, sub_at)
        if f == "phong":
            colour = sh.run(frag)
        elif f == "gouraud":
            colour = interpolate.attribute(T, shade_vertices(T, scene, g, sh, objects), g.faces, prim, beta)
        else:
            colour = dr.gather(T.Array3f, shade_faces(T, scene, g, sh, objects), prim)
        if not mixed:
            return colour
        dr.scatter(out, colour, lanes)
    return out


def pixel_rate(T, scene: Scene, pattern, S: int, spp: int, vis, idx):
    """MSAA's shading rate: of the visible colour samples ``idx``, the first of each (pixel,
    triangle) shades for all of that triangle's samples in the pixel, at their centroid.

    Returns (lanes, sx, sy, count): the lanes of ``idx`` that shade, the centroid (Float64 screen
    position; a convex combination of covered samples, so inside the triangle) and how many samples
    each stands for.
    """
    W = scene.film.width
    F64 = dr.float64_array_t(T.Float)
    pixel = idx // S
    s = idx - pixel * S
    tri = dr.gather(T.UInt64, vis, idx) & 0xFFFFFFFF
    n = dr.width(idx)

    # a sample leads when no earlier sample of its pixel shows its triangle (s / 2 gathers on average)
    def earlier(k, lead):
        lead &= (dr.gather(T.UInt64, vis, pixel * S + k) & 0xFFFFFFFF) != tri
        return k + 1, lead

    _, lead = dr.while_loop(state=(dr.zeros(T.UInt32, n), dr.full(T.Bool, True, n)),
                            cond=lambda k, lead: k < s, body=earlier)
    lanes = dr.compress(lead)
    lpixel, ltri = dr.gather(T.UInt32, pixel, lanes), dr.gather(T.UInt64, tri, lanes)
    OX, OY = F64(pattern[:, 0].tolist()), F64(pattern[:, 1].tolist())

    # the leaders only: how many of the pixel's samples show the triangle, and their centroid
    def gather_same(k, count, cx, cy):
        same = (dr.gather(T.UInt64, vis, lpixel * S + k) & 0xFFFFFFFF) == ltri   # covered: EMPTY never matches
        count += dr.select(same, 1, 0)
        cx += dr.select(same, dr.gather(F64, OX, k), 0.0)
        cy += dr.select(same, dr.gather(F64, OY, k), 0.0)
        return k + 1, count, cx, cy

    m = dr.width(lanes)
    _, count, cx, cy = dr.while_loop(state=(dr.zeros(T.UInt32, m), dr.zeros(T.UInt32, m), dr.zeros(F64, m),
                                            dr.zeros(F64, m)),
                                     cond=lambda k, *_: k < spp, body=gather_same)
    c = F64(count)
    py = lpixel // W
    return lanes, F64(lpixel - py * W) + cx / c, F64(py) + cy / c, count


AOV_TYPES = {"position": "Array3f", "normal": "Array3f", "uv": "Array2f", "triangle": "Float32"}


def centre_samples(T, scene: Scene, g: Geometry, st, pattern, S: int, vis, covered, tri, s, aovs):
    """Z and the AOVs, point-sampled at each pixel centre (the last of the S slots).

    In single precision Z comes straight from the depth the z-buffer kept (float32 w from the
    exact edge functions, ~1e-7 relative: no second pass over the fragments); double precision
    interpolates it again from the unsnapped vertices.
    """
    W, H = scene.film.width, scene.film.height
    centre = S - 1
    z = dr.full(T.Float, math.inf, W * H)
    out = {name: dr.zeros(getattr(T, AOV_TYPES[name]), W * H) for name in aovs}
    exact_z = T.precision == "double"
    if not exact_z:
        pix = dr.arange(T.UInt32, W * H)
        key = dr.gather(T.UInt64, vis, pix * S + centre)
        w_key = T.Float(dr.reinterpret_array(T.Float32, T.UInt32(key >> 32)))
        z = dr.select(key != depth.EMPTY, w_key * ray_length(T, scene, pix % W, pix // W), math.inf)
    if not (aovs or exact_z):
        return z, out
    idx = dr.compress(covered & (s == centre))
    if dr.width(idx):
        frag, prim, _ = fragments(T, scene, g, st, pattern, S, tri, idx)
        pixel = idx // S
        if exact_z:
            dr.scatter(z, frag.depth * ray_length(T, scene, pixel % W, pixel // W), pixel)
        values = {"position": frag.position + T.Array3f(*scene.camera.eye), "normal": frag.normal, "uv": frag.uv,
                  "triangle": T.Float32(prim + 1)}
        for name in aovs:
            dr.scatter(out[name], values[name], pixel)
    return z, out


def interleave(T, a, scattered: bool = False):
    """A vector of k channels as one flat Float32 array, pixel-major (r g b r g b ...).

    ``scattered``: ``a`` was written by a scatter; it is evaluated first (Dr.Jit 1.5 aborts,
    "dirty variable encountered", when a pending scatter's target is scattered from).

    Dr.Jit stores channels apart; numpy's image wants them together. Doing the shuffle in a
    kernel costs ~1 ms at 1024^2 against ~10 ms for numpy's stack of three channels.
    """
    if dr.depth_v(a) == 1:
        return T.Float32(a)
    if scattered:
        dr.eval(a)
    n = dr.width(a[0])
    flat = dr.empty(T.Float32, len(a) * n)
    # a vector scattered into a flat array writes flat[k i + c]: one kernel (one scatter per channel
    # made one kernel each)
    dr.scatter(flat, dr.float32_array_t(type(a))(a), dr.arange(T.UInt32, n))
    return flat


def _numpy(flat, H, W, k=None):
    # a view of Dr.Jit's buffer, which the array keeps alive: no copy (3 ms of a 1024^2 frame)
    return flat.numpy().reshape((H, W) if k is None else (H, W, k))


def render(scene: Scene, aovs: tuple = (), shader=None, prune: bool = True, kernel_stats: bool = True) -> Image:
    """Render ``scene``; ``aovs`` is a subset of AOVS; ``shader`` replaces the scene's shader.

    ``prune=False`` traces every shading term even where the scene does not call for it
    (for measuring what simulating only the scene's effects saves). ``kernel_stats``: count the
    kernels and their compile time into ``stats`` (Dr.Jit's kernel history, which costs 0.3-0.6 ms
    a frame here: timing loops turn it off).
    """
    for a in aovs:
        if a not in AOVS:
            raise RasterError(f"unknown AOV {a!r} (choose from: {', '.join(AOVS)})")
    T = backend.get(scene.render.backend, scene.render.precision)
    cam, W, H, spp = scene.camera, scene.film.width, scene.film.height, scene.render.spp
    meshes = [geometry.object_mesh(o) for o in scene.objects]
    # One visibility slot per colour sample, plus one at the pixel centre for Z and the AOVs.
    pattern = coverage.sample_pattern(spp)
    if spp > 1:
        pattern = np.concatenate([pattern, [[0.5, 0.5]]])
    S = len(pattern)
    n_tris = sum(len(m.faces) for m in meshes)
    budget = resources.check(sum(len(m.positions) for m in meshes), n_tris, W, H, S, T.precision == "double",
                             T.name)

    kernel_stats = kernel_stats or PROFILE is not None
    dr.set_flag(dr.JitFlag.KernelHistory, kernel_stats)
    if kernel_stats:
        dr.kernel_history()                               # clear
    t0 = time.perf_counter()
    rgb, alpha = dr.zeros(T.Array3f, W * H), dr.zeros(T.Float, W * H)
    z, aov_out = dr.full(T.Float, math.inf, W * H), {n: dr.zeros(getattr(T, AOV_TYPES[n]), W * H) for n in aovs}
    if n_tris:
        g, st = geometry_stages(T, scene, meshes)             # vertex -> clip -> setup
        vis = depth.visibility(T, st, W, H, pattern, cam.near, cam.far, budget["total"])   # coverage + z-buffer
        mark("coverage + z-buffer", vis)
        covered, tri = depth.decode(T, vis)
        s = dr.arange(T.UInt32, W * H * S) % S if S > 1 else dr.zeros(T.UInt32, W * H)
        dense = S == 1 and int(dr.count(covered)[0]) >= DENSE * W * H
        if dense:
            idx = dr.arange(T.UInt32, W * H)
        else:
            idx = dr.compress(covered & (s < spp) if S > 1 else covered)     # the visible colour samples
        if dr.width(idx):
            sh = Shading(T, scene, shader, prune)
            if S == 1:
                # one sample per pixel: the shaded colour is the pixel's, written straight into the
                # interleaved image (no sample buffer, no resolve: 3-4 ms of a 1024^2 frame)
                if dense:
                    # nearly every pixel covered: shade them all (an uncovered one as if it showed
                    # triangle 0, then black); every pixel of the image is written, so no clearing
                    safe = dr.select(covered, tri, 0)
                    rgb = interleave(T, dr.select(covered, shade_samples(T, scene, g, st, pattern, S, safe, idx,
                                                                         sh), 0.0))
                else:
                    colour = shade_samples(T, scene, g, st, pattern, S, tri, idx, sh)
                    rgb = dr.zeros(T.Float32, 3 * W * H)
                    dr.scatter(rgb, dr.float32_array_t(type(colour))(colour), idx)   # a vector into a flat
                                                                                     # array: rgb[3 idx + c]
                alpha = dr.select(covered, T.Float(1.0), T.Float(0.0))
                mark("shading", rgb, alpha)
            else:
                if scene.render.shading_rate == "pixel":
                    lanes, sx, sy, count = pixel_rate(T, scene, pattern, S, spp, vis, idx)
                    lead = dr.gather(T.UInt32, idx, lanes)
                    colour = shade_samples(T, scene, g, st, pattern, S, tri, lead, sh, at=(sx, sy))
                    # each leader's colour, weighted by the samples it stands for, in its own slot; the
                    # resolve sums the leaders' slots in order (deterministic, no atomics)
                    samples_rgb = dr.empty(T.Array3f, W * H * S)
                    dr.scatter(samples_rgb, colour * T.Float(count), lead)
                    leaders = dr.zeros(T.Bool, W * H * S)
                    dr.scatter(leaders, True, lead)
                    mark("shading", samples_rgb, leaders)
                    rgb = resolve.box(samples_rgb, spp, S, leaders)
                else:
                    # no memset: the resolve reads only the covered samples' slots
                    samples_rgb = dr.empty(T.Array3f, W * H * S)
                    dr.scatter(samples_rgb, shade_samples(T, scene, g, st, pattern, S, tri, idx, sh), idx)
                    mark("shading", samples_rgb)
                    rgb = resolve.box(samples_rgb, spp, S, covered)
                alpha = T.Float(resolve.fraction(covered, spp, S))
            mark("resolve", rgb, alpha)
        z, aov_out = centre_samples(T, scene, g, st, pattern, S, vis, covered, tri, s, aovs)
    rgb = interleave(T, rgb)
    alpha, z = interleave(T, alpha), interleave(T, z)
    aov_out = {name: interleave(T, a, scattered=True) for name, a in aov_out.items()}
    dr.eval(rgb, alpha, z, *aov_out.values())
    dr.sync_thread()
    mark("Z and AOVs")
    elapsed = time.perf_counter() - t0
    stats = {"total_s": elapsed, "triangles": n_tris, "spp": spp}
    if kernel_stats:
        history = dr.kernel_history()
        compile_s = sum(h.get("codegen_time", 0) + h.get("backend_time", 0) for h in history) / 1000.0
        stats.update({"compile_s": min(compile_s, elapsed), "run_s": max(elapsed - compile_s, 0.0),
                      "kernels": len(history), "operations": sum(h.get("operation_count", 0) for h in history)})

    out_aovs = {}
    for name, arr in aov_out.items():
        k = {"position": 3, "normal": 3, "uv": 2}.get(name)
        out_aovs[name] = _numpy(arr, H, W, k) if k else _numpy(arr, H, W)[..., None]
    return Image(_numpy(rgb, H, W, 3), _numpy(alpha, H, W), _numpy(z, H, W), out_aovs, stats)
