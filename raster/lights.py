"""Light sources: one class per type, holding what the type means to every part of the tool.

- ``KEYS``, ``REQUIRED``, ``validate``: its [[lights]] table in a scene file (scene.py parses it);
- ``incident``: the direction to it and the irradiance it delivers at a surface point, the
  lecture's E = I / r^2 for a point light (the rasterizer's term, shade.py);
- ``mitsuba``: its emitter in the reference (references/mitsuba_scene.py);
- ``glsl``: the same term in the GL peer's fragment shader (bench/llvmpipe.py).

A *direct* light lights a surface along a direction, so it has a diffuse and a specular term;
the ambient light adds k_a I_a alone. Adding a light type is a class here and an entry in TYPES.
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from .opaque import parameter
from .schema import color, string, vec3

MIN_R2 = 1e-20      # a point light on the surface: E = I / max(r^2, MIN_R2), finite


def _glsl_vec(v) -> str:
    return "vec3(" + ", ".join(f"{float(x):.9g}" for x in v) + ")"


@dataclasses.dataclass
class Light:
    """The base of the light types."""
    KEYS: ClassVar[dict] = {}
    REQUIRED: ClassVar[tuple] = ()
    direct: ClassVar[bool] = True

    def validate(self) -> tuple[str, str] | None:
        """(key, problem) if the values are unusable together, else None."""
        return None

    def incident(self, frag, origin):
        """(l, E, reach) at fragments ``frag`` (positions relative to ``origin``): the unit direction to
        the light, the irradiance it delivers, and how far the surface point's own rounding tilts l
        (|x| / r; shade.cosine)."""
        raise NotImplementedError

    def mitsuba(self, scale: float) -> dict | None:
        """Its Mitsuba emitter, intensities times ``scale`` (pi where Mitsuba's BSDF is k_d / pi)."""
        return None

    def glsl(self) -> str:
        """GLSL that declares ``vec3 l`` and ``vec3 E`` at the fragment's ``v_pos`` (world space)."""
        raise NotImplementedError


@dataclasses.dataclass
class PointLight(Light):
    """An isotropic point light: E = I / r^2 at distance r, towards l = (p - x) / r."""
    position: tuple
    intensity: tuple = (1.0, 1.0, 1.0)
    type: str = "point"
    KEYS: ClassVar[dict] = {"type": ("point", string), "position": (None, vec3),
                            "intensity": ((1.0, 1.0, 1.0), color)}
    REQUIRED: ClassVar[tuple] = ("position",)

    def incident(self, frag, origin):
        import drjit as dr              # here, not at the top: scene files are parsed without Dr.Jit
        V = type(frag.position)
        d = parameter(V, *[p - o for p, o in zip(self.position, origin)]) - frag.position
        r2 = dr.maximum(dr.squared_norm(d), MIN_R2)
        inv = dr.rsqrt(r2)
        return d * inv, parameter(V, *self.intensity) / r2, dr.norm(frag.position) * inv

    def mitsuba(self, scale: float) -> dict:
        return {"type": "point", "position": list(self.position),
                "intensity": {"type": "rgb", "value": [scale * x for x in self.intensity]}}

    def glsl(self) -> str:
        return (f"vec3 d = {_glsl_vec(self.position)} - v_pos; float r2 = max(dot(d, d), {MIN_R2:g});"
                f" vec3 l = d * inversesqrt(r2); vec3 E = {_glsl_vec(self.intensity)} / r2;")


@dataclasses.dataclass
class DirectionalLight(Light):
    """A light at infinity travelling along ``direction``: E = irradiance, l = -direction / |direction|."""
    direction: tuple
    irradiance: tuple = (1.0, 1.0, 1.0)
    type: str = "directional"
    KEYS: ClassVar[dict] = {"type": ("directional", string), "direction": (None, vec3),
                            "irradiance": ((1.0, 1.0, 1.0), color)}
    REQUIRED: ClassVar[tuple] = ("direction",)

    def validate(self):
        return ("direction", "must not be the zero vector") if math.hypot(*self.direction) == 0 else None

    def unit(self) -> tuple:
        """-direction / |direction| (hypot: no underflow for a denormal direction)."""
        return tuple(-float(x) / math.hypot(*self.direction) for x in self.direction)

    def incident(self, frag, origin):
        V = type(frag.position)
        return parameter(V, *self.unit()), parameter(V, *self.irradiance), 0.0

    def mitsuba(self, scale: float) -> dict:
        return {"type": "directional", "direction": list(self.direction),
                "irradiance": {"type": "rgb", "value": [scale * x for x in self.irradiance]}}

    def glsl(self) -> str:
        return f"vec3 l = {_glsl_vec(self.unit())}; vec3 E = {_glsl_vec(self.irradiance)};"


@dataclasses.dataclass
class AmbientLight(Light):
    """The lecture's ambient light: k_a I_a everywhere, on both sides of every surface."""
    intensity: tuple = (0.1, 0.1, 0.1)
    type: str = "ambient"
    KEYS: ClassVar[dict] = {"type": ("ambient", string), "intensity": ((0.1, 0.1, 0.1), color)}
    direct: ClassVar[bool] = False


TYPES = {"point": PointLight, "directional": DirectionalLight, "ambient": AmbientLight}


def ambient_sum(lights) -> tuple | None:
    """The sum of the ambient intensities I_a, or None where the scene has no ambient light."""
    amb = [l.intensity for l in lights if not l.direct]
    return tuple(float(x) for x in np.sum(amb, axis=0)) if amb else None
