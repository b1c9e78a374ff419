"""The pipeline, stage after stage, as on the lecture's slide:

    vertex -> clip -> coverage (setup, edge functions) -> depth (z-buffer)
           -> interpolate -> shade (fragment stage) -> resolve

Deferred shading: the z-buffer pass keeps the nearest triangle per sample, then
only the visible samples are interpolated and shaded, once each.
"""
from __future__ import annotations

import dataclasses
import math
import time

import drjit as dr
import numpy as np

from . import backend, clip, coverage, depth, geometry, interpolate, resolve, shade, vertex
from .errors import RasterError
from .scene import Scene

AOVS = ("position", "normal", "uv", "triangle")


@dataclasses.dataclass
class Image:
    """A rendered frame as numpy arrays (row 0 at the top).

    rgb: (H, W, 3) linear radiance; alpha: (H, W) covered fraction of the samples;
    z: (H, W) distance from the eye to the surface at the pixel centre (inf where empty);
    aovs: name -> (H, W, k) point samples at the pixel centre; stats: timings in seconds.
    """
    rgb: np.ndarray
    alpha: np.ndarray
    z: np.ndarray
    aovs: dict
    stats: dict


@dataclasses.dataclass
class Geometry:
    """All objects' vertices after the vertex stage, and their triangles, as one batch."""
    world: object       # Array3f per vertex
    normal: object      # Array3f per vertex
    uv: object          # Array2f per vertex
    clip: object        # Array4f per vertex
    faces: tuple        # 3 x UInt32 per triangle
    obj: object         # UInt32 per triangle: its object's index


def vertex_stage(T, scene: Scene, meshes: list[geometry.Mesh], view_proj: np.ndarray) -> Geometry:
    """Model, view and projection transforms of every object's vertices (vertex.py)."""
    worlds, normals, uvs, clips, faces, objs = [], [], [], [], [[], [], []], []
    base = 0
    for i, (obj, mesh) in enumerate(zip(scene.objects, meshes)):
        pos = T.Array3f(*mesh.positions.T)
        nrm = T.Array3f(*mesh.normals.T)
        w, n, c = vertex.transform_vertices(T, pos, nrm, geometry.model_matrix(obj), view_proj)
        worlds.append(w); normals.append(n); clips.append(c)
        uv = mesh.uv if mesh.uv is not None else np.zeros((len(mesh.positions), 2))
        uvs.append(T.Array2f(*uv.T))
        for k in range(3):
            faces[k].append(T.UInt32((mesh.faces[:, k] + base).astype(np.uint32)))
        objs.append(dr.full(T.UInt32, i, len(mesh.faces)))
        base += len(mesh.positions)
    cat = backend.cat
    return Geometry(cat(worlds), cat(normals), cat(uvs), cat(clips), tuple(cat(f) for f in faces), cat(objs))


def geometry_stages(T, scene: Scene, meshes):
    """vertex -> assemble -> cull -> clip -> setup: the screen triangles ready for coverage."""
    cam, W, H = scene.camera, scene.film.width, scene.film.height
    view_proj = vertex.perspective(cam.fov, W / H, cam.near, cam.far) @ vertex.look_at(cam.eye, cam.target, cam.up)
    g = vertex_stage(T, scene, meshes, view_proj)
    tris = clip.assemble(T, g.clip, g.faces)
    tris = clip.cull(T, tris, scene.render.cull_backfaces)
    tris = clip.clip(T, tris, W, H)
    return g, coverage.setup(T, tris, W, H)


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
        tri, px, py, s = coverage.candidates(T, st, S)
        if dr.width(tri):
            X, Y = coverage.sample_position(T, pattern, px, py, s)
            _, inside = coverage.edge_functions(st.gather(tri), X, Y)
            index = (T.UInt32(py) * W + T.UInt32(px)) * S + s
            dr.scatter_add(counts, T.UInt32(1), index, inside)
    return np.array(counts).reshape(H, W, S)


def ray_length(T, scene: Scene, px, py):
    """|d| of the camera ray through pixel centre (px, py) with d scaled to unit view depth."""
    W, H = scene.film.width, scene.film.height
    t = math.tan(math.radians(scene.camera.fov) / 2)
    x = ((T.Float(px) + 0.5) * (2.0 / W) - 1.0) * (t * W / H)
    y = (1.0 - (T.Float(py) + 0.5) * (2.0 / H)) * t
    return dr.sqrt(dr.fma(x, x, dr.fma(y, y, 1.0)))


def fragments(T, scene: Scene, g: Geometry, st, pattern, S: int, vis_tri, idx):
    """Interpolate the fragments of the visible samples ``idx`` (indices into the sample buffer).

    Returns (Fragment, prim) where prim is each fragment's original triangle.
    """
    W = scene.film.width
    tri = dr.gather(T.UInt32, vis_tri, idx)
    pixel = idx // S
    s = idx - pixel * S
    py = pixel // W
    px = pixel - py * W
    sti = st.gather(tri)
    lam = coverage.screen_barycentrics(T, sti, *coverage.sample_position_float(T, pattern, px, py, s))
    w = depth.view_depth(sti, lam)
    beta = interpolate.barycentrics(sti, lam)
    prim = sti.prim
    position = interpolate.attribute(T, g.world, g.faces, prim, beta)
    normal = dr.normalize(interpolate.attribute(T, g.normal, g.faces, prim, beta))
    uv = interpolate.attribute(T, g.uv, g.faces, prim, beta)
    view = dr.normalize(T.Array3f(*scene.camera.eye) - position)
    obj = dr.gather(T.UInt32, g.obj, prim)
    return shade.Fragment(position, normal, uv, view, w, obj), prim


def _numpy(a, H, W, k=None):
    arr = np.array(a, dtype=np.float32) if k is None else np.stack([np.array(a[i], dtype=np.float32) for i in range(k)], -1)
    return arr.reshape((H, W) if k is None else (H, W, k))


def render(scene: Scene, aovs: tuple = (), shader=None) -> Image:
    """Render ``scene``; ``aovs`` is a subset of AOVS; ``shader`` replaces the fragment stage."""
    for a in aovs:
        if a not in AOVS:
            raise RasterError(f"unknown AOV {a!r} (choose from: {', '.join(AOVS)})")
    T = backend.get(scene.render.backend, scene.render.precision)
    cam, W, H, spp = scene.camera, scene.film.width, scene.film.height, scene.render.spp
    pattern = coverage.sample_pattern(spp)
    meshes = [geometry.object_mesh(o) for o in scene.objects]

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()                                   # clear
    t0 = time.perf_counter()

    # One visibility slot per colour sample, plus one at the pixel centre for Z and the AOVs.
    if spp > 1:
        pattern = np.concatenate([pattern, [[0.5, 0.5]]])
    S = len(pattern)
    centre = S - 1

    rgb = dr.zeros(T.Array3f, W * H)
    alpha = dr.zeros(T.Float, W * H)
    z = dr.full(T.Float, math.inf, W * H)
    aov_out = {}
    n_tris = sum(len(m.faces) for m in meshes)
    if n_tris:
        g, st = geometry_stages(T, scene, meshes)
        vis = depth.visibility(T, st, W, H, pattern, cam.near, cam.far)
        covered, tri = depth.decode(T, vis)

        # ---- shading, once per visible colour sample (deferred)
        s = dr.arange(T.UInt32, W * H * S) % S
        idx = dr.compress(covered & (s < spp))
        if dr.width(idx):
            frag, _ = fragments(T, scene, g, st, pattern, S, tri, idx)
            mat = shade.gather_material(T, shade.material_tables(T, scene), frag.obj)
            colour = (shader or shade.lambert)(frag, mat, shade.Lights.of(scene))
            samples_rgb = dr.zeros(T.Array3f, W * H * S)
            dr.scatter(samples_rgb, colour, idx)
            samples_a = dr.zeros(T.Float, W * H * S)
            dr.scatter(samples_a, T.Float(1.0), idx)
            rgb = T.Array3f(*[resolve.box(samples_rgb[k], spp, S) for k in range(3)])
            alpha = resolve.box(samples_a, spp, S)

        # ---- pixel-centre point samples: Z and the AOVs
        idx = dr.compress(covered & (s == centre))
        if dr.width(idx):
            frag, prim = fragments(T, scene, g, st, pattern, S, tri, idx)
            pixel = idx // S
            dr.scatter(z, frag.depth * ray_length(T, scene, pixel % W, pixel // W), pixel)
            values = {"position": frag.position, "normal": frag.normal, "uv": frag.uv,
                      "triangle": T.Float32(prim + 1)}
            for name in aovs:
                aov_out[name] = dr.zeros(type(values[name]), W * H)
                dr.scatter(aov_out[name], values[name], pixel)
    for name in aovs:               # requested, but nothing was visible
        if name not in aov_out:
            aov_out[name] = dr.zeros({"position": T.Array3f, "normal": T.Array3f, "uv": T.Array2f,
                                      "triangle": T.Float32}[name], W * H)
    dr.eval(rgb, alpha, z, *aov_out.values())
    dr.sync_thread()
    elapsed = time.perf_counter() - t0
    history = dr.kernel_history()
    compile_s = sum(h.get("codegen_time", 0) + h.get("backend_time", 0) for h in history) / 1000.0

    out_aovs = {}
    for name, arr in aov_out.items():
        k = {"position": 3, "normal": 3, "uv": 2}.get(name)
        out_aovs[name] = _numpy(arr, H, W, k) if k else _numpy(arr, H, W)[..., None]
    return Image(_numpy(rgb, H, W, 3), _numpy(alpha, H, W), _numpy(z, H, W), out_aovs,
                 {"total_s": elapsed, "compile_s": min(compile_s, elapsed), "run_s": max(elapsed - compile_s, 0.0),
                  "kernels": len(history), "triangles": n_tris})
