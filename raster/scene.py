"""The scene file (TOML): parsing, defaults and validation.

Every key a user may write is declared once, in the ``*_KEYS`` tables below, with
its default and its check. Anything else is an error that names the file, the
table and the key (with the closest valid name). The result is a plain
:class:`Scene` of Python values; nothing here touches Dr.Jit. user_function imports the
functions a scene names from a .py file beside it (its shader and vertex shader).
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import importlib.util
import inspect
import math
import os
import sys
import tomllib
import traceback
from pathlib import Path
from typing import Any

from . import lights as light_types
from .errors import RasterError, UserCodeError
from .schema import Invalid, _show, boolean, choice, color, integer, number, samples, string, vec3  # noqa: F401

SHADINGS = ("flat", "gouraud", "phong")
BACKENDS = ("llvm", "cuda")
PRECISIONS = ("single", "double")
SHAPES = ("sphere", "uv_sphere", "plane", "cube")
NORMALS = ("average", "area", "angle", "file", "analytic")
FILTERS = ("nearest", "bilinear", "trilinear", "anisotropic")
WRAPS = ("repeat", "clamp", "mirror")
MAX_FILM = 8192           # inside the guard band that keeps fixed-point coordinates exact (clip.py)


def file_path(ctx: "_Ctx", base: Path, value: str, place: str) -> Path:
    """A file named by the scene, relative to its folder, checked where it is parsed: a name the
    file system can take, and, where it exists, a regular file (not a folder, a device or a pipe).
    A missing file is reported by its loader, which says what it looked for."""
    try:
        os.fsencode(value)
    except UnicodeError:
        ctx.fail(place, f"the path has characters the file system cannot take: {_show(value)}")
    try:
        path = (base / value).resolve()
        exists = path.exists()
    except (OSError, ValueError) as e:
        ctx.fail(place, f"not a usable path ({e}): {_show(value)}")
    if exists and path.is_dir():
        ctx.fail(place, f"is a folder, not a file ({path})")
    if exists and not path.is_file():
        ctx.fail(place, f"is not a regular file (a device, pipe or socket: {path})")
    return path


# --------------------------------------------------------------------------- schema
def coverage_samples(v) -> int:
    """[render] coverage_samples: a sample pattern of 2 to 64 samples (a pixel's mask is 64 bits)."""
    n = samples(v)
    if not 2 <= n <= 64:
        raise Invalid(f"must be 2 to 64 (a pixel's coverage mask is 64 bits), got {n}")
    return n


def shading_samples(v) -> int:
    """[render] shading_samples: 1, 4 or 16 shading samples a fragment (1 x 1, 2 x 2 or 4 x 4 cells of the
    pixel) under coverage_samples."""
    n = integer(1, 16)(v)
    if n not in (1, 4, 16):
        raise Invalid(f"must be 1, 4 or 16 (the pixel's 1 x 1, 2 x 2 or 4 x 4 cells), got {n}")
    return n


def cells_fit(coverage: int, shading: int) -> bool:
    """Whether the pattern of ``coverage`` samples puts one in each of the pixel's ``shading`` cells: the
    2 x 2 cells every pattern of 4 or more; the 4 x 4 cells the k x k grids with k >= 4 (Direct3D's 16
    leaves two empty). masks.cells_fit counts them on the patterns; a test keeps the two equal."""
    if shading == 1 or not coverage:
        return True
    if shading == 4:
        return coverage >= 4
    return coverage not in (2, 4, 8, 16) and math.isqrt(coverage) >= 4


def cells_unfit(coverage: int, shading: int) -> str:
    """Why ``shading`` cells do not fit the pattern of ``coverage`` samples (cells_fit is False)."""
    k = math.isqrt(shading)
    return (f"shading_samples = {shading} needs a coverage sample in each of the pixel's {k} x {k} cells, which "
            f"the {coverage}-sample pattern leaves empty (use coverage_samples = {4 if k == 2 else 64} or more)")


# key: (default, check). A default of None means "absent unless given".
CAMERA_KEYS = {
    "eye": ((0.0, 1.0, 3.0), vec3),
    "target": ((0.0, 0.0, 0.0), vec3),
    "up": ((0.0, 1.0, 0.0), vec3),
    "fov": (45.0, number(0, 180, lo_open=True, hi_open=True)),   # vertical, degrees
    "near": (0.1, number(0, lo_open=True)),
    "far": (100.0, number(0, lo_open=True)),
}
FILM_KEYS = {
    "width": (512, integer(1, MAX_FILM)),
    "height": (512, integer(1, MAX_FILM)),
}
RENDER_KEYS = {
    "spp": (4, samples),
    "shading": ("phong", choice(*SHADINGS)),
    "backend": ("llvm", choice(*BACKENDS)),
    "precision": ("single", choice(*PRECISIONS)),
    "cull_backfaces": (False, boolean),
    # "sample": the shader runs for every sample (supersampling); "pixel": as MSAA does, coverage
    # and depth per sample, the shader once per pixel and triangle at the centroid of its samples
    "shading_rate": ("sample", choice("sample", "pixel")),
    # N coverage samples per pixel apart from shading (masks.py): coverage and depth at N samples, the
    # shader once per pixel and visible triangle, each weighted by its share of the N; absent: off
    # (coverage at spp, as spp and shading_rate say)
    "coverage_samples": (None, lambda v: coverage_samples(v)),
    # under coverage_samples: the shader runs once per cell of the pixel (a k x k grid, k^2 = 1, 4, 16)
    # that a fragment's mask touches, at the centroid of its samples in the cell (masks.cells)
    "shading_samples": (1, lambda v: shading_samples(v)),
    "shader": ("blinn_phong", string),    # a built-in (shade.SHADERS) or "module:function" beside the scene
    "vertex_shader": (None, string),      # "module:function" beside the scene, run on every vertex (vertex.py)
    "time": (0.0, number()),              # seconds, handed to the vertex shader (for animation)
}
# the light types' keys live with each type (lights.py)
LIGHT_KEYS = {kind: cls.KEYS for kind, cls in light_types.TYPES.items()}     # (for tools that edit scene files)
OBJECT_KEYS = {
    "shape": (None, choice(*SHAPES)),
    "mesh": (None, string),
    "radius": (1.0, number(0, lo_open=True)),
    "subdivisions": (3, integer(0, 8)),
    "segments": (None, integer(1, 4096)),
    "size": (2.0, number(0, lo_open=True)),
    "translate": ((0.0, 0.0, 0.0), vec3),
    "rotate": ((0.0, 0.0, 0.0), vec3),
    "scale": (1.0, number(0, lo_open=True)),
    "shading": (None, choice(*SHADINGS)),     # overrides [render] shading for this object
    "normals": ("average", choice(*NORMALS)),
    "material": ({}, None),     # checked against MATERIAL_KEYS
    "attributes": ({}, None),   # name -> one row per mesh vertex: a .npy file (or, from Python, an array)
}
MATERIAL_KEYS = {
    "ka": ((1.0, 1.0, 1.0), color),
    "kd": ((0.6, 0.6, 0.6), color),
    "ks": ((0.0, 0.0, 0.0), color),
    "p": (64.0, number(0)),
    "texture": (None, string),                 # image file for k_d, relative to the scene file
    "filter": ("bilinear", choice(*FILTERS)),
    "wrap": ("repeat", choice(*WRAPS)),
    "lod_bias": (0.0, number(-16, 16)),          # added to the mip-map level of detail (trilinear, anisotropic)
}
# The Mitsuba harness's tables: the core keeps them as written, and references/ parses their keys
# (references/tables.py registers its parsers here when it is imported).
HARNESS_TABLES = ("reference", "check")
TABLE_PARSERS: dict = {}


def register_table(name: str, parse) -> None:
    """``parse(ctx, raw) -> dict`` validates the harness table ``name`` of every scene parsed after."""
    TABLE_PARSERS[name] = parse


TOP_KEYS = ("camera", "film", "render", "lights", "objects", "reference", "check")


# --------------------------------------------------------------------------- result
@dataclasses.dataclass
class Camera:
    eye: tuple
    target: tuple
    up: tuple
    fov: float
    near: float
    far: float


@dataclasses.dataclass
class Film:
    width: int
    height: int


@dataclasses.dataclass
class Render:
    spp: int
    shading: str
    backend: str
    precision: str
    cull_backfaces: bool
    shading_rate: str
    shader: str
    vertex_shader: str | None = None
    time: float = 0.0
    coverage_samples: int | None = None
    shading_samples: int = 1


Light = light_types.Light


@dataclasses.dataclass
class Material:
    ka: tuple
    kd: tuple
    ks: tuple
    p: float
    texture: Path | None
    filter: str
    wrap: str
    lod_bias: float = 0.0


@dataclasses.dataclass
class Object:
    shape: str | None
    mesh: Path | None
    radius: float
    subdivisions: int
    segments: int | None
    size: float
    translate: tuple
    rotate: tuple
    scale: float
    shading: str | None
    normals: str
    material: Material
    where: str          # "objects[0]" for messages
    data: Any = None    # a geometry.Mesh given from Python instead of shape/mesh (tests, the harness)
    attributes: dict = dataclasses.field(default_factory=dict)   # name -> (N, k) float64, k 1..4


@dataclasses.dataclass
class Scene:
    camera: Camera
    film: Film
    render: Render
    lights: list[Light]
    objects: list[Object]
    path: Path | None = None
    reference: dict | None = None     # [reference] (references/tables.py); None when the file has none
    check: dict | None = None         # [check] (references/tables.py); None when the file has none
    base: Path | None = None          # where relative names start when there is no file (load_scene(dict, base))
    harness_parsed: bool = False      # [reference] and [check] validated by the harness (else as written)

    @property
    def name(self) -> str:
        return self.path.stem if self.path else "scene"

    @property
    def folder(self) -> Path:
        return self.path.parent if self.path else (self.base or Path("."))

    def shading_of(self, obj: Object) -> str:
        return obj.shading or self.render.shading


# --------------------------------------------------------------------------- parsing
class _Ctx:
    def __init__(self, where: str):
        self.where = where

    def fail(self, place: str, msg: str):
        raise RasterError(f"{place}: {msg}", self.where)


def _table(ctx: _Ctx, data: Any, keys: dict, place: str) -> dict:
    """``data`` checked against ``keys`` ({key: (default, check)}), defaults filled in."""
    if not isinstance(data, dict):
        ctx.fail(place, f"expected a table, got {_show(data)}")
    for k in data:
        if k not in keys:
            close = difflib.get_close_matches(k, list(keys), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (valid keys: {', '.join(keys)})"
            ctx.fail(place, f"unknown key {k!r}{hint}")
    out = {}
    for k, (default, check) in keys.items():
        if k in data:
            if check is None:
                out[k] = data[k]
                continue
            try:
                out[k] = check(data[k])
            except Invalid as e:
                ctx.fail(f"{place}.{k}" if not place.startswith("[") else f"{place} {k}", str(e))
        else:
            out[k] = default
    return out



table = _table          # for the harness's own tables (references/tables.py)

def parse(data: dict, where: str = "scene", base: Path | None = None) -> Scene:
    """Validate a TOML document (already parsed) into a Scene; ``base`` resolves mesh paths."""
    ctx = _Ctx(where)
    base = base or Path(".")
    top = _table(ctx, data, {k: (None, None) for k in TOP_KEYS}, "scene")
    cam = Camera(**_table(ctx, top["camera"] or {}, CAMERA_KEYS, "[camera]"))
    if cam.near >= cam.far:
        ctx.fail("[camera]", f"near ({cam.near:g}) must be less than far ({cam.far:g})")
    view = [t - e for t, e in zip(cam.target, cam.eye)]
    if math.hypot(*view) == 0:
        ctx.fail("[camera]", "eye and target are the same point")
    cross = (view[1] * cam.up[2] - view[2] * cam.up[1], view[2] * cam.up[0] - view[0] * cam.up[2],
             view[0] * cam.up[1] - view[1] * cam.up[0])
    if math.hypot(*cross) <= 1e-12 * math.hypot(*view) * max(math.hypot(*cam.up), 1e-300):
        ctx.fail("[camera] up", "is zero or parallel to the viewing direction (target - eye)")
    film = Film(**_table(ctx, top["film"] or {}, FILM_KEYS, "[film]"))
    render = Render(**_table(ctx, top["render"] or {}, RENDER_KEYS, "[render]"))
    if render.shading_samples > 1 and not render.coverage_samples:
        ctx.fail("[render] shading_samples", "applies under coverage_samples only (set [render] coverage_samples, "
                                             "or use spp for shading samples)")
    if not cells_fit(render.coverage_samples or 0, render.shading_samples):
        ctx.fail("[render] shading_samples", cells_unfit(render.coverage_samples, render.shading_samples))

    def array_of_tables(key):
        raw = top[key] if top[key] is not None else []
        if not isinstance(raw, list):
            ctx.fail(key, f"expected an array of tables ([[{key}]])")
        return raw

    lights = []
    for i, raw in enumerate(array_of_tables("lights")):
        place = f"lights[{i}]"
        if not isinstance(raw, dict):
            ctx.fail(place, "expected a table")
        kind = raw.get("type")
        if not isinstance(kind, str) or kind not in light_types.TYPES:
            close = difflib.get_close_matches(str(kind), list(light_types.TYPES), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            ctx.fail(f"{place}.type", f"unknown light type {_show(kind)}{hint}; "
                                      f"choose one of: {', '.join(light_types.TYPES)}")
        cls = light_types.TYPES[kind]
        vals = _table(ctx, raw, cls.KEYS, place)
        for req in cls.REQUIRED:
            if req not in raw:
                ctx.fail(place, f"a {kind} light needs {req!r}")
        light = cls(**vals)
        problem = light.validate()
        if problem:
            ctx.fail(f"{place}.{problem[0]}", problem[1])
        lights.append(light)

    objects = []
    for i, raw in enumerate(array_of_tables("objects")):
        place = f"objects[{i}]"
        vals = _table(ctx, raw, OBJECT_KEYS, place)
        if (vals["shape"] is None) == (vals["mesh"] is None):
            ctx.fail(place, "give exactly one of 'shape' (a built-in) or 'mesh' (a file)")
        mat = _table(ctx, vals["material"], MATERIAL_KEYS, f"{place}.material")
        if mat["texture"] is not None:
            mat["texture"] = file_path(ctx, base, mat["texture"], f"{place}.material.texture")
        vals["material"] = Material(**mat)
        if vals["mesh"] is not None:
            vals["mesh"] = file_path(ctx, base, vals["mesh"], f"{place}.mesh")
        vals["attributes"] = _attributes(ctx, base, vals["attributes"], f"{place}.attributes")
        if vals["normals"] == "analytic" and vals["shape"] not in ("sphere", "uv_sphere"):
            ctx.fail(f"{place}.normals", "'analytic' normals exist for the built-in sphere and uv_sphere only")
        objects.append(Object(**vals, where=f"{where}: {place}"))
    harness = {}
    for name in HARNESS_TABLES:
        raw = top[name]
        if raw is not None and not isinstance(raw, dict):
            ctx.fail(f"[{name}]", f"expected a table, got {_show(raw)}")
        harness[name] = None if raw is None else TABLE_PARSERS[name](ctx, raw) if name in TABLE_PARSERS else dict(raw)
    return Scene(cam, film, render, lights, objects, reference=harness["reference"], check=harness["check"],
                 base=base, harness_parsed=all(n in TABLE_PARSERS for n in HARNESS_TABLES))


def _attributes(ctx: "_Ctx", base: Path, table: Any, place: str) -> dict:
    """An object's custom per-vertex attributes: name -> (N, k) float64 array, k = 1 to 4 channels.
    A value is a .npy file relative to the scene, or (from Python) an array or a list of rows."""
    import numpy as np
    if not isinstance(table, dict):
        ctx.fail(place, f"expected a table of name = \"file.npy\", got {_show(table)}")
    out = {}
    for name, value in table.items():
        where = f"{place}.{name}"
        if not name.isidentifier():
            ctx.fail(where, "an attribute's name must be an identifier (letters, digits, _)")
        if isinstance(value, str):
            try:
                string(value)
            except Invalid as e:
                ctx.fail(where, str(e))
            path = file_path(ctx, base, value, where)
            try:
                value = np.load(path, allow_pickle=False)
            except FileNotFoundError:
                ctx.fail(where, f"attribute file not found ({path})")
            except (OSError, ValueError) as e:
                ctx.fail(where, f"cannot read the attribute file as .npy ({e})")
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            ctx.fail(where, f"expected numbers, one row per vertex, got {_show(value)}")
        a = a[:, None] if a.ndim == 1 else a
        if a.ndim != 2 or not 1 <= a.shape[1] <= 4 or len(a) == 0:
            ctx.fail(where, f"expected (N,) or (N, k) values with k = 1 to 4, got shape {a.shape}")
        if not np.isfinite(a).all():
            ctx.fail(where, "holds NaN or Inf")
        out[name] = a
    return out


def load_scene(source, base: str | Path | None = None) -> Scene:
    """A scene from a file (a path) or from a dict with a scene file's tables (``base``: the folder
    its relative paths start from, default the current one). Errors as for a file: one RasterError."""
    if isinstance(source, dict):
        return parse(source, "scene", Path(base) if base is not None else Path("."))
    return load(source)


def load(path: str | Path) -> Scene:
    """Read and validate a scene file; every problem is a RasterError naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RasterError("scene file not found", str(path)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise RasterError(f"cannot read the scene file ({e.__class__.__name__}: {e})", str(path)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RasterError(f"TOML syntax error: {e}", str(path)) from None
    except RecursionError:
        raise RasterError("TOML nested too deeply (arrays or inline tables inside one another hundreds of "
                          "levels deep)", str(path)) from None
    if not data:
        raise RasterError("the scene file is empty: nothing to render (docs/scene-format.md)", str(path))
    scene = parse(data, str(path), path.parent)
    scene.path = path
    return scene


def override(scene: Scene, **options) -> Scene:
    """Apply command-line overrides (None means "keep the file's value"), re-checked as the file's."""
    ctx = _Ctx(str(scene.path or "command line"))
    for key, value in options.items():
        if value is None:
            continue
        for table, keys in (("film", FILM_KEYS), ("render", RENDER_KEYS)):
            if key in keys:
                try:
                    setattr(getattr(scene, table), key, keys[key][1](value))
                except Invalid as e:
                    ctx.fail(f"--{key}", str(e))
                break
        else:
            raise KeyError(key)
    return scene


API = "the 0.x shader interface: docs/api.md"
# Names the shader interface had and no longer has: what replaces each (docs/api.md, CHANGELOG 0.2.0).
REMOVED = {("Lights", "point"): "lights.point was removed in 0.2.0: `for l, E in incident(frag, lights)` "
                                "(raster.shade.incident) yields every light's direction and irradiance",
           ("Lights", "directional"): "lights.directional was removed in 0.2.0: `for l, E in incident(frag, "
                                      "lights)` (raster.shade.incident) yields every light's direction and irradiance"}
INTERFACE = ("Fragment", "Material", "Lights", "Vertex")


def _interface_checked(fn, name: str, where: str):
    """``fn`` as it is, except that reading a name the interface objects do not have (one removed in
    an earlier version, or misspelt) is a one-line error naming it (exit 2), not an internal error."""
    @functools.wraps(fn)
    def call(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except AttributeError as e:
            kind = type(getattr(e, "obj", None)).__name__
            if kind not in INTERFACE or not any(a is e.obj for a in args):
                raise
            why = REMOVED.get((kind, e.name)) or f"{kind} has no {e.name!r}"
            # at the line of the user's file that read it (errors.UserCodeError's place), else the scene's key
            mine = [f for f in traceback.extract_tb(e.__traceback__) if f.filename == fn.__code__.co_filename]
            at = f"{mine[-1].filename}:{mine[-1].lineno}" if mine else where
            raise RasterError(f"{name} raised AttributeError: {why} ({API})", at) from None
    return call


def user_function(scene: Scene, name: str, key: str, alternatives: str = ""):
    """The function "module:function" of ``module.py`` beside the scene, named by [render] ``key``."""
    where = f"{scene.path or 'scene'}: [render] {key}"
    if ":" not in name:
        raise RasterError(f"unknown {key.replace('_', ' ')} {name!r} ({alternatives}"
                          f"\"module:function\" from a .py file beside the scene)", where)
    module, _, func = name.partition(":")
    path = scene.folder / f"{module}.py"
    if not path.is_file():
        raise RasterError(f"shader module {module!r} not found (looked for {path})", where)
    st = path.stat()
    mod = _user_module(str(path.resolve()), module, st.st_mtime_ns, st.st_size, str(path), where)
    fn = getattr(mod, func, None)
    if not callable(fn):
        raise RasterError(f"{path} has no function {func!r}", where)
    return _interface_checked(fn, name, where)


@functools.lru_cache(maxsize=32)
def _user_module(path: str, module: str, mtime_ns: int, size: int, shown: str, where: str):
    """The user's module at ``path``, imported once per version of the file (not once per frame)."""
    try:
        spec = importlib.util.spec_from_file_location(f"raster_user_shader_{module}", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
    except Exception as e:  # the user's module failed to import: say where and why, in one line
        raise RasterError(f"shader module {shown} failed to import ({e.__class__.__name__}: {e})", where) from None
    return mod


def call_user(fn, what: str, *args):
    """``fn(*args)`` for a function of the user's (a shader, a vertex program): an exception raised
    in it is the user's (errors.UserCodeError: exit 2 naming its file, line and message), not a bug
    in raster. Built-in shaders are called directly."""
    try:
        return fn(*args)
    except RasterError:
        raise
    except Exception as e:
        inner = inspect.unwrap(fn)          # a user function is wrapped (_interface_checked): its own code
        code = getattr(inner, "__code__", None) or getattr(getattr(inner, "__call__", None), "__code__", None)
        path = code.co_filename if code is not None else None
        if path is None or not any(f.filename == path for f in traceback.extract_tb(e.__traceback__)):
            raise
        raise UserCodeError.of(e, path, what) from None
