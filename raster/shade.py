"""Fragment stage: the shader program run once per visible sample.

A shader is a function ``shader(frag, material, lights) -> Array3f`` of Dr.Jit
arrays, the analogue of the lecture's GLSL fragment shader. The default one
evaluates (this issue's part of) the lecture's reflection model

    L = k_a I_a + sum_lights k_d E max(0, n . l),

with E = I / r^2 for a point light at distance r (l = (p_light - x) / r) and
E = irradiance for a directional light (l = -direction). Nothing is clamped.

Only what the scene holds is traced: no ambient light, no ambient term; a light
type that is absent adds no code.
"""
from __future__ import annotations

import dataclasses

import drjit as dr
import numpy as np

from .backend import Types
from .scene import Scene


@dataclasses.dataclass
class Fragment:
    """The interpolated inputs of one shader invocation per lane (world space)."""
    position: object    # Array3f, surface point x
    normal: object      # Array3f, unit shading normal n
    uv: object          # Array2f texture coordinates (zeros where the mesh has none)
    view: object        # Array3f, unit vector from x towards the eye, v
    depth: object       # Float, view-space depth w
    obj: object         # UInt32, object index


@dataclasses.dataclass
class Material:
    """Per-fragment material values (gathered from per-object tables by Fragment.obj)."""
    ka: object
    kd: object
    ks: object
    p: object


@dataclasses.dataclass
class Lights:
    """The scene's lights as constants: lists of (position, intensity) and (direction, irradiance)."""
    point: list
    directional: list
    ambient: tuple | None            # sum of the ambient intensities I_a, or None if there are none

    @staticmethod
    def of(scene: Scene) -> "Lights":
        vec = lambda a: tuple(float(x) for x in a)      # Dr.Jit takes Python floats as constants
        point = [(vec(l.position), vec(l.intensity)) for l in scene.lights if l.type == "point"]
        dirs = [(vec(np.array(l.direction) / np.linalg.norm(l.direction)), vec(l.irradiance))
                for l in scene.lights if l.type == "directional"]
        amb = [l.intensity for l in scene.lights if l.type == "ambient"]
        return Lights(point, dirs, vec(np.sum(amb, axis=0)) if amb else None)


def material_tables(T: Types, scene: Scene):
    """Per-object material arrays (one entry per object), gathered per fragment by ``gather_material``."""
    mats = [o.material for o in scene.objects]
    col = lambda key: T.Array3f(*np.array([getattr(m, key) for m in mats], dtype=np.float64).T)
    return Material(col("ka"), col("kd"), col("ks"), T.Float(np.array([m.p for m in mats], dtype=np.float64)))


def gather_material(T: Types, table: Material, obj) -> Material:
    return Material(*[dr.gather(type(v), v, obj) for v in (table.ka, table.kd, table.ks, table.p)])


def incident(frag: Fragment, lights: Lights):
    """Yield (l, E) for every light: the unit direction to the light and the irradiance it delivers."""
    V = type(frag.position)
    for pos, intensity in lights.point:
        d = V(*pos) - frag.position
        r2 = dr.squared_norm(d)
        yield d * dr.rsqrt(r2), V(*intensity) / r2
    for direction, irradiance in lights.directional:
        yield -V(*direction), V(*irradiance)


def ambient(frag: Fragment, mat: Material, lights: Lights):
    """k_a I_a, or zero (and no code) where the scene has no ambient light."""
    out = dr.zeros(type(frag.position), dr.width(frag.depth))
    if lights.ambient is not None:
        out += mat.ka * type(frag.position)(*lights.ambient)
    return out


def lambert(frag: Fragment, mat: Material, lights: Lights):
    """k_a I_a + sum k_d E max(0, n . l)."""
    out = ambient(frag, mat, lights)
    for l, E in incident(frag, lights):
        out += mat.kd * E * dr.maximum(dr.dot(frag.normal, l), 0)
    return out
