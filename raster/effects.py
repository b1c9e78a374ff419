"""What a scene calls for: the effects the pipeline will simulate, and why.

The pipeline traces into its kernels only what is listed here as on; ``raster info``
prints the list with the object or light that calls for each effect.
"""
from __future__ import annotations

import dataclasses

from .lights import TYPES
from .scene import Scene


@dataclasses.dataclass
class Effect:
    name: str
    on: bool | None      # None: raster cannot know (a user shader program decides)
    why: str


# What each built-in shader computes of the lecture's terms (and whether it reads k_d).
_SHADER_TERMS = {"blinn_phong": {"ambient", "diffuse", "specular", "kd"}, "diffuse_texture": {"diffuse", "kd"},
                 "normal": set(), "depth": set()}


def _fmt(c) -> str:
    return "[" + ", ".join(f"{x:g}" for x in c) + "]"


def analyse(scene: Scene, aovs: tuple = ()) -> dict[str, Effect]:
    """One Effect per switchable part of the pipeline, keyed by a short name."""
    out = {}
    idx = lambda kind: [i for i, l in enumerate(scene.lights) if l.type == kind]
    for kind, cls in TYPES.items():                 # each direct light type: a loop in the kernel, or none
        if not cls.direct:
            continue
        ids = idx(kind)
        out[f"{kind} lights"] = Effect(f"{kind} lights", bool(ids),
                                       ", ".join(f"lights[{i}]" for i in ids) if ids else f"no {kind} light")
    amb = [i for i, l in enumerate(scene.lights) if not l.direct]
    out["ambient term"] = Effect("ambient term k_a I_a", bool(amb),
                                 ", ".join(f"lights[{i}] (I_a = {_fmt(scene.lights[i].intensity)})" for i in amb)
                                 if amb else "no ambient light")
    direct = any(l.direct for l in scene.lights)
    spec = [f"{o.where.split(': ')[-1]} (k_s = {_fmt(o.material.ks)}, p = {o.material.p:g})"
            for o in scene.objects if max(o.material.ks) > 0]
    diff = [o.where.split(": ")[-1] for o in scene.objects
            if max(o.material.kd) > 0 or o.material.texture is not None]
    out["diffuse term"] = Effect("diffuse term k_d E max(0, n.l)", direct and bool(diff),
                                 ", ".join(diff) if direct and diff else
                                 ("no point or directional light" if not direct else "no object has k_d > 0"))
    out["specular term"] = Effect("specular term k_s E max(0, n.h)^p", direct and bool(spec),
                                  ", ".join(spec) if direct and spec else
                                  ("no point or directional light" if not direct else "no object has k_s > 0"))
    tex = [f"{o.where.split(': ')[-1]} ({o.material.texture.name}, {o.material.filter}, {o.material.wrap})"
           for o in scene.objects if o.material.texture is not None]
    out["texture fetch"] = Effect("texture fetch", bool(tex), ", ".join(tex) if tex else "no object has a texture")
    _apply_shader(out, scene.render.shader)
    vs = scene.render.vertex_shader
    out["vertex shader"] = Effect("vertex shader", bool(vs), f"[render] vertex_shader = {vs!r} (time = "
                                  f"{scene.render.time:g})" if vs else "no [render] vertex_shader")
    attrs = [f"{o.where.split(': ')[-1]} ({', '.join(o.attributes)})" for o in scene.objects if o.attributes]
    out["custom attributes"] = Effect("custom attributes (interpolated for the shader)", bool(attrs),
                                      ", ".join(attrs) if attrs else "no object has [objects.attributes]")
    for freq in ("flat", "gouraud", "phong"):
        objs = [o.where.split(": ")[-1] for o in scene.objects if scene.shading_of(o) == freq]
        why = ", ".join(objs) if objs else f"no object is shaded {freq}"
        out[f"{freq} shading"] = Effect(f"{freq} shading", bool(objs), why)
    out["back-face culling"] = Effect("back-face culling", scene.render.cull_backfaces,
                                      "[render] cull_backfaces = true" if scene.render.cull_backfaces
                                      else "[render] cull_backfaces = false")
    n, cells = scene.render.coverage_samples, scene.render.shading_samples
    shading = "one shading a pixel and triangle" if cells == 1 else \
        f"one shading a pixel, triangle and cell of {cells}"
    out["antialiasing"] = Effect(f"antialiasing ({n} coverage samples per pixel, {shading})", True,
                                 f"[render] coverage_samples = {n}" +
                                 (f", shading_samples = {cells}" if cells > 1 else "")) if n else \
        Effect(f"antialiasing ({scene.render.spp} samples per pixel)", scene.render.spp > 1,
               f"[render] spp = {scene.render.spp}")
    ref = scene.reference or {}
    if ref.get("shadows") or ref.get("bounces"):
        what = ", ".join(x for x, on in (("shadows", ref.get("shadows")), (f"{ref.get('bounces')} bounces",
                                                                          ref.get("bounces"))) if on)
        out["reference-only"] = Effect(f"{what} (reference only)", False,
                                       "[reference] asks Mitsuba for them; the rasterizer has none: "
                                       "raster validate reports this scene as reference-only")
    out["AOVs"] = Effect(f"AOVs ({', '.join(aovs)})" if aovs else "AOVs", bool(aovs),
                         "asked for with --aov" if aovs else "none asked for (--aov)")
    return out


def _apply_shader(out: dict, shader: str) -> None:
    """The terms a shader other than Blinn-Phong computes: fewer for the built-ins, unknown for user code."""
    terms = _SHADER_TERMS.get(shader)
    keys = {"ambient": "ambient term", "diffuse": "diffuse term", "specular": "specular term", "kd": "texture fetch"}
    for term, key in keys.items():
        e = out[key]
        if terms is None:           # a "module:function" program: only running it would tell
            if e.on:
                out[key] = Effect(e.name, None, f"the shader {shader} is user code: raster cannot tell whether it "
                                                f"computes this (the scene offers it: {e.why})")
        elif term not in terms and e.on:
            out[key] = Effect(e.name, False, f"the {shader} shader does not compute it")
