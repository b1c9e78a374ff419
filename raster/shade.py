"""Fragment stage: shader programs, run once per fragment (or per vertex / per face).

A shader is a function ``shader(frag, material, lights) -> Array3f`` of Dr.Jit
arrays, the analogue of the lecture's GLSL fragment shader: ``frag`` holds the
interpolated inputs, ``material`` the object's values at the fragment (k_d already
read from the texture where the object has one), ``lights`` the scene's lights as
constants. The default is the lecture's Blinn-Phong reflection model

    L = k_a I_a + sum_lights [ k_d E max(0, n . l) + k_s E max(0, n . h)^p ],
    h = (v + l) / |v + l|,

with E = I / r^2 for a point light at distance r (l = (p_light - x) / r) and
E = irradiance for a directional light (l = -direction). The specular term is
zero where n . l <= 0 (a light behind the surface makes no highlight; the Mitsuba
reference uses the same convention). Colours are RGB; nothing is clamped.

Only what the scene holds is traced into the kernel: no ambient light, no ambient
term; no k_s > 0 on any object, no specular code; an absent light type, no loop
over it (see effects.py, and ``raster info``).

``raster.shade(position, normal, ...)`` is the primitive: a shader over numpy fragments.
"""
from __future__ import annotations

import dataclasses

import drjit as dr
import numpy as np

from . import scene as scene_mod
from .backend import get, parameter
from .errors import RasterError
from .interpolate import Deferred, Fragment, safe_normalize  # noqa: F401 (the shaders' inputs, interpolate's)
from .lights import ambient_sum
from .primitive import callable_module
from .scene import Scene, user_function


@dataclasses.dataclass
class Material:
    """Material values per fragment, and which terms the scene calls for (static flags)."""
    ka: object
    kd: object
    ks: object
    p: object
    diffuse: bool = True       # False: no object has k_d > 0 or a texture: no diffuse code is traced
    specular: bool = True      # False: no object has k_s > 0: no specular code is traced
    exponent: float | None = None   # p as a Python number where every object has the same one


@dataclasses.dataclass
class Lights:
    """The scene's lights as a shader sees them: the direct ones (lights.py, each with its own
    incident term), positions relative to ``origin`` (the eye), and the ambient sum."""
    direct: list                     # lights.PointLight, lights.DirectionalLight, ...
    origin: tuple                    # the camera-relative frame's origin (world), float64
    ambient: tuple | None            # sum of the ambient intensities I_a, or None if there are none

    @staticmethod
    def of(scene: Scene, origin=(0.0, 0.0, 0.0)) -> "Lights":
        """The scene's lights, seen from ``origin``."""
        return Lights([l for l in scene.lights if l.direct], tuple(float(o) for o in origin),
                      ambient_sum(scene.lights))


ROUNDING = 8        # n.l within this many units of rounding of 0 counts as 0 (see cosine)


def _incident(frag: Fragment, lights: Lights):
    """(l, E, reach) per direct light; reach = |x| / r, how far the surface point's own rounding tilts l."""
    for light in lights.direct:
        yield light.incident(frag, lights.origin)


def incident(frag: Fragment, lights: Lights):
    """Yield (l, E) for every light: the unit direction to the light and the irradiance it delivers.

    A point light exactly at the surface point has no direction: l = 0 there (it adds
    nothing), and E = I / max(r^2, 1e-20) stays finite as r -> 0.
    """
    for l, E, _ in _incident(frag, lights):
        yield l, E


def cosine(frag: Fragment, l, reach):
    """n . l, with values within the rounding of the inputs taken as exactly 0.

    The surface point x comes from the camera ray and the depth, with a rounding error of a
    few units in the last place of |x| (camera-relative); it tilts l = (p - x) / r by about
    eps |x| / r, and the interpolated normal carries eps of its own. Where |n . l| is below
    ROUNDING eps (1 + |x| / r) its sign is noise: a light in the surface's own plane (exact
    answer n . l = 0, so no diffuse and, by the n . l > 0 convention, no specular) would
    otherwise switch the specular term on at random pixels.
    """
    n_l = dr.dot(frag.normal, l)
    eps = dr.epsilon(type(n_l))
    return dr.select(dr.abs(n_l) <= ROUNDING * eps * (1.0 + reach), 0.0, n_l)


def ambient(frag: Fragment, mat: Material, lights: Lights):
    """k_a I_a, or zero (and no code) where the scene has no ambient light."""
    out = dr.zeros(type(frag.position), dr.width(frag.depth))
    if lights.ambient is not None:
        out += mat.ka * parameter(type(frag.position), *lights.ambient)
    return out


def specular_lobe(n, v, l, p):
    """max(0, n . h)^p with h = (v + l)/|v + l|; 0 where v = -l (no half vector), 1 where p = 0.

    ``p`` an array: exp2(p log2 c) per lane; a Python number: compiled in (an integral one is a
    few multiplications, which Dr.Jit's power does by repeated squaring).
    """
    s = v + l
    h = s * dr.rsqrt(dr.maximum(dr.squared_norm(s), 1e-30))
    c = dr.clip(dr.dot(n, h), 0.0, 1.0)
    if isinstance(p, (int, float)):
        return dr.power(c, float(p)) if p != 0 else dr.full(type(c), 1.0, dr.width(c))
    return dr.select(p == 0, 1.0, dr.power(c, p))


def blinn_phong(frag: Fragment, mat: Material, lights: Lights):
    """The lecture's model: ambient + sum over lights of diffuse + specular (see the module's docstring)."""
    out = ambient(frag, mat, lights)
    for l, E, reach in _incident(frag, lights):
        n_l = cosine(frag, l, reach)
        if mat.diffuse:
            out += mat.kd * E * dr.maximum(n_l, 0.0)
        if mat.specular:
            lobe = specular_lobe(frag.normal, frag.view, l, mat.p if mat.exponent is None else mat.exponent)
            out += dr.select(n_l > 0, mat.ks * E * lobe, 0.0)
    return out


def diffuse_texture(frag: Fragment, mat: Material, lights: Lights):
    """The lecture's diffuseShader: kd (the texture) * clamp(n . l, 0, 1), summed over the lights
    (the light's intensity plays no part, as in the lecture's GLSL)."""
    out = dr.zeros(type(frag.position), dr.width(frag.depth))
    for l, _, reach in _incident(frag, lights):
        out += mat.kd * dr.clip(cosine(frag, l, reach), 0.0, 1.0)
    return out


def normal(frag: Fragment, mat: Material, lights: Lights):
    """The shading normal as a colour: (n + 1) / 2."""
    return 0.5 * (frag.normal + 1.0)


def depth(frag: Fragment, mat: Material, lights: Lights):
    """The view-space depth w, as grey."""
    return type(frag.position)(frag.depth, frag.depth, frag.depth)


SHADERS = {"blinn_phong": blinn_phong, "diffuse_texture": diffuse_texture, "normal": normal, "depth": depth}


def resolve_shader(scene: Scene):
    """The shader a scene names: a built-in, or "module:function" imported from the scene's folder."""
    name = scene.render.shader
    if name in SHADERS:
        return SHADERS[name]
    return user_function(scene, name, "shader", f"built-ins: {', '.join(SHADERS)}; or ")


def is_builtin(fn) -> bool:
    return any(fn is f for f in SHADERS.values())


def shade(position, normal, uv=None, *, material: dict | None = None, lights=(), shader="blinn_phong",
          eye=(0.0, 0.0, 0.0), attributes: dict | None = None, backend: str = "llvm"):
    """Run a shader program once per fragment, on numpy arrays.

    position, normal: (..., 3) world-space surface points and normals (normalized here); uv:
    (..., 2) or None (zeros); material: "ka", "kd", "ks", "p" as in a scene's [objects.material]
    (defaults the same), each a scalar, an RGB triple or one value per fragment, (..., 3) or (...,)
    (k_d of a textured surface: raster.texture's output); lights: [[lights]] tables of a scene
    file, as dicts; shader: a built-in's name (SHADERS) or a function shader(frag, material,
    lights); eye: the viewer, v = (eye - x) / |eye - x|; attributes: name -> (...,) or (..., k)
    values (k <= 4), the shader's frag.attributes. Returns (..., 3) float32.
    """
    pos = np.asarray(position, dtype=np.float64)
    if pos.shape[-1:] != (3,) or np.shape(normal) != pos.shape:
        raise RasterError(f"position and normal must both be (..., 3), got {pos.shape} and {np.shape(normal)}")
    lead = pos.shape[:-1]
    n = int(np.prod(lead))
    sc = scene_mod.parse({"lights": [dict(l) for l in lights]}, "shade()")
    mat = dict(material or {})
    unknown = set(mat) - {"ka", "kd", "ks", "p"}
    if unknown:
        raise RasterError(f"unknown material key {sorted(unknown)[0]!r} (ka, kd, ks, p)")
    fn = SHADERS.get(shader) if isinstance(shader, str) else shader
    if not callable(fn):
        raise RasterError(f"unknown shader {shader!r} (built-ins: {', '.join(SHADERS)}; or a function)")
    T = get(backend, "single")

    def vec3(v):
        a = np.broadcast_to(np.asarray(v, dtype=np.float64), lead + (3,)).reshape(n, 3)
        return T.Array3f(*[a[:, c].tolist() for c in range(3)])

    def value(key):
        v = np.asarray(mat.get(key, scene_mod.MATERIAL_KEYS[key][0]), dtype=np.float64)
        if key == "p":
            return T.Float(np.broadcast_to(v, lead).reshape(n).tolist())
        return vec3(v[..., None] if v.shape[-1:] != (3,) else v)

    rel = pos - np.asarray(eye, dtype=np.float64)            # the renderer's convention: the eye at the origin
    x = vec3(rel)
    view = safe_normalize(-x, T.Array3f(0, 0, 1))
    nrm = safe_normalize(vec3(normal), view)
    uvs = np.zeros(lead + (2,)) if uv is None else np.broadcast_to(np.asarray(uv, dtype=np.float64), lead + (2,))
    uvs = uvs.reshape(n, 2)
    attrs = {}
    for name, a in (attributes or {}).items():
        a = np.asarray(a, dtype=np.float64)
        a = a.reshape(n, -1) if a.shape[:len(lead)] == lead else None
        if a is None or not 1 <= a.shape[1] <= 4:
            raise RasterError(f"attribute {name!r} must be (...,) or (..., k) with k <= 4 over the fragments")
        channels = [T.Float(a[:, c].tolist()) for c in range(a.shape[1])]
        attrs[name] = channels[0] if len(channels) == 1 else [None, None, T.Array2f, T.Array3f, T.Array4f][
            len(channels)](*channels)
    frag = Fragment(x, nrm, T.Array2f(uvs[:, 0].tolist(), uvs[:, 1].tolist()), view, dr.norm(x),
                    dr.zeros(T.UInt32, n), attrs)
    p = np.asarray(mat.get("p", scene_mod.MATERIAL_KEYS["p"][0]), dtype=np.float64)
    m = Material(value("ka"), value("kd"), value("ks"), value("p"), exponent=float(p) if p.ndim == 0 else None)
    out = fn(frag, m, Lights.of(sc, origin=eye))
    return np.stack([np.array(c) for c in out], -1).reshape(lead + (3,)).astype(np.float32)


callable_module(__name__, shade)
