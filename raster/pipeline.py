"""The pipeline, stage after stage, as on the lecture's slide:

    vertex -> clip -> coverage (setup, edge functions) -> depth (z-buffer)
           -> interpolate -> shade (fragment stage) -> resolve

Deferred shading: the z-buffer pass keeps the nearest triangle per sample, then only the
visible samples are interpolated and shaded, once each (fragment.py: per sample, per vertex or
per face, by each object's shading frequency). render() is that chain; each stage is its
module's.
"""
from __future__ import annotations

import dataclasses
import math
import time

import drjit as dr
import numpy as np

from . import backend, coverage, fragment, geometry, masks, profile, rasterize, resolve, resources, vertex
from .errors import RasterError
from .profile import mark
from .resolve import AOV_TYPES
from . import scene as scene_mod
from .scene import Scene

AOVS = ("position", "normal", "uv", "triangle")
AOV_CHANNELS = {"position": 3, "normal": 3, "uv": 2, "triangle": 1}

@dataclasses.dataclass
class Image:
    """A rendered frame as numpy arrays (row 0 at the top).

    rgb: (H, W, 3) linear radiance; alpha: (H, W) covered fraction of the samples;
    z: (H, W) distance from the eye to the surface at the pixel centre (inf where empty; None from
    render(z=False));
    aovs: name -> (H, W, k) point samples at the pixel centre; stats: timings in seconds (and
    kernel counts, see render). rgb and alpha are views of one (H, W, 4) RGBA buffer (strided:
    np.ascontiguousarray where a consumer needs contiguous channels).
    """
    rgb: np.ndarray
    alpha: np.ndarray
    z: np.ndarray | None
    aovs: dict
    stats: dict

    def preview(self) -> np.ndarray:
        """(H, W, 3) uint8: the sRGB-encoded image, clamped (what a .png output holds; for imshow)."""
        from .image import srgb8
        return srgb8(self.rgb)


def vertex_stage(T, scene: Scene, meshes) -> vertex.Geometry:
    """The scene's camera and model transforms checked, then every object's vertices transformed."""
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
    g = vertex.vertex_stage(T, scene, meshes, view_proj)
    mark("vertex", g.world, g.normal, g.uv, g.clip)
    return g


def facing_away(T, scene: Scene, meshes, g):
    """Which triangles clip.cull drops where they face away: all of them (True) where the scene culls
    back faces, else those of the objects whose own front faces hide them (geometry.hidden_back_faces):
    the same image, without their coverage. False for none, else a Bool per triangle."""
    if scene.render.cull_backfaces:
        return True
    hidden = geometry.hidden_back_faces(scene, meshes)
    if all(hidden) or not any(hidden):
        return all(hidden)
    return dr.gather(T.Bool, T.Bool(hidden), g.obj)


def geometry_stages(T, scene: Scene, meshes):
    """vertex -> assemble -> cull -> clip -> setup: the screen triangles ready for coverage."""
    g = vertex_stage(T, scene, meshes)
    st, g.clipped = rasterize.triangles(T, g.clip, g.faces, scene.film.width, scene.film.height,
                                        facing_away(T, scene, meshes, g), g.clip_rows)
    return g, st


def render(scene: Scene, aovs: tuple = (), shader=None, prune: bool = True, kernel_stats: bool = True,
           z: bool = True) -> Image:
    """Render ``scene``; ``aovs`` is a subset of AOVS; ``shader`` replaces the scene's shader.

    ``z=False``: no Z (Image.z is None), for a caller that needs only RGBA, as a GL program reading
    back its colour buffer does; at spp > 1 the z-buffer then has no slot at the pixel centre
    (which Z and the AOVs are point samples of), one slot in spp + 1 fewer.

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
    N = scene.render.coverage_samples or spp            # coverage samples (masks.py where set)
    pattern = coverage.sample_pattern(N)
    if N > 1 and (z or aovs):
        pattern = np.concatenate([pattern, [[0.5, 0.5]]])
    S = len(pattern)
    if scene.render.coverage_samples and not scene_mod.cells_fit(N, scene.render.shading_samples):
        # (as parsing does: for a scene changed after it was read)
        raise RasterError(scene_mod.cells_unfit(N, scene.render.shading_samples), "[render] shading_samples")
    n_tris = sum(len(m.faces) for m in meshes)
    textures = {}                       # estimated from the files' headers, before any is decoded
    for path, filt in {(str(o.material.texture), o.material.filter) for o in scene.objects
                       if o.material.texture is not None}:
        textures[path] = textures.get(path, 0) + resources.texture_bytes(path, filt, T.precision == "double")
    budget = resources.check(sum(len(m.positions) for m in meshes), n_tris, W, H, S, T.precision == "double",
                             T.name, sum(AOV_CHANNELS[a] for a in aovs),
                             pixel_rate=N > 1 and scene.render.shading_rate == "pixel",
                             textures=textures, coverage=bool(scene.render.coverage_samples),
                             shading_samples=scene.render.shading_samples if scene.render.coverage_samples else 1)

    kernel_stats = kernel_stats or profile.PROFILE is not None
    dr.set_flag(dr.JitFlag.KernelHistory, kernel_stats)
    if kernel_stats:
        dr.kernel_history()                               # clear
    t0 = time.perf_counter()
    rgb, alpha = dr.zeros(T.Array3f, W * H), dr.zeros(T.Float, W * H)
    zbuf = dr.full(T.Float, math.inf, W * H) if z else None
    aov_out = {n: dr.zeros(getattr(T, AOV_TYPES[n]), W * H) for n in aovs}
    if n_tris:
        g = vertex_stage(T, scene, meshes)                                          # vertex
        specs = lambda st: fragment.row_specs(T, scene, st, g)
        if scene.render.coverage_samples:
            # coverage samples: the z-buffer's fragments (masks.visibility), and the pixel centres' keys
            st, g.clipped = rasterize.triangles(T, g.clip, g.faces, W, H, facing_away(T, scene, meshes, g),
                                                g.clip_rows)
            vis = masks.visibility(T, st, W, H, pattern, N, cam.near, cam.far, budget["total"], specs)
            mark("coverage + z-buffer", vis.keys, vis.covered)
            rgb, alpha, covered, s = fragment.stage(T, scene, g, st, pattern, vis, shader, prune)
            if z or aovs:
                zbuf, aov_out = resolve.centre_samples(T, scene, g, st, pattern[N:], 1, vis.centre, covered, s,
                                                       aovs, z)
        else:
            rast = rasterize.run(T, g.clip, g.faces, W, H, pattern, facing_away(T, scene, meshes, g), cam.near,
                                 cam.far, budget["total"], specs, g.clip_rows)     # clip -> z-buffer
            g.clipped = rast.clipped
            rgb, alpha, covered, s = fragment.stage(T, scene, g, rast.st, pattern, rast.vis, shader, prune)
            if z or aovs:
                zbuf, aov_out = resolve.centre_samples(T, scene, g, rast.st, pattern, S, rast.vis, covered, s, aovs,
                                                       z)
    packed = backend.RGBA and dr.depth_v(rgb) > 1
    if packed:
        rgb, alpha = backend.rgba(T, rgb, alpha), None              # one packet scatter (backend.RGBA)
        mark("resolve", rgb)                                        # (the pixels' write: the resolve's)
    rgb = backend.interleave(T, rgb)
    alpha = None if packed else backend.interleave(T, alpha)
    zbuf = backend.interleave(T, zbuf) if z else None
    aov_out = {name: backend.interleave(T, a, scattered=True) for name, a in aov_out.items()}
    dr.eval(rgb, *([] if packed else [alpha]), *([zbuf] if z else []), *aov_out.values())
    dr.sync_thread()
    mark("Z and AOVs")
    elapsed = time.perf_counter() - t0
    stats = {"total_s": elapsed, "triangles": n_tris, "spp": spp, "slots": S}
    if kernel_stats:
        history = dr.kernel_history()
        compile_s = sum(h.get("codegen_time", 0) + h.get("backend_time", 0) for h in history) / 1000.0
        # kernels Dr.Jit did not find among this process's (compiled now, or read from its disk cache):
        # none where only the camera, a pose, a light or a colour changed (backend.parameter)
        jit = [h for h in history if h.get("type") == dr.KernelType.JIT]
        stats.update({"compile_s": min(compile_s, elapsed), "run_s": max(elapsed - compile_s, 0.0),
                      "kernels": len(history), "operations": sum(h.get("operation_count", 0) for h in history),
                      "new_kernels": sum(not h.get("cache_hit", True) for h in jit)})

    out_aovs = {}
    for name, arr in aov_out.items():
        k = AOV_CHANNELS[name]
        out_aovs[name] = backend.to_numpy(arr, H, W, k) if k > 1 else backend.to_numpy(arr, H, W)[..., None]
    if packed:                                          # RGBA in one buffer: rgb and alpha are views of it
        rgba = backend.to_numpy(rgb, H, W, 4)
        colour, cover = rgba[..., :3], rgba[..., 3]
    else:
        colour, cover = backend.to_numpy(rgb, H, W, 3), backend.to_numpy(alpha, H, W)
    return Image(colour, cover,
                 backend.to_numpy(zbuf, H, W) if z else None, out_aovs, stats)
