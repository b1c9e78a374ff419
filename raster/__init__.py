"""raster: the shading lecture's real-time pipeline as a Dr.Jit rasterizer.

Stages, one module each, in a stack (docs/conventions.md): vertex, clip, setup, coverage, depth,
interpolate, fragment (with shade and texture), resolve; pipeline chains them. scene reads scene
files, geometry builds meshes, image writes EXR/PNG.

The library, in nvdiffrast's spirit (each a pure function, numpy in and out):

    rast = raster.rasterize(pos, tri, (H, W), spp)      # clip-space triangles -> per-sample visibility
    uv = raster.interpolate(uv_per_vertex, rast)        # any per-vertex attribute, perspective-correct
    kd = raster.texture(image, uv)                      # a lookup with the renderer's filters and wraps
    rgb = raster.shade(position, normal, uv, ...)       # a shader program once per fragment
    pixels = raster.resolve(samples, covered)           # the box filter from samples to pixels

and their composition on a scene:

    img = raster.render(raster.load_scene("scenes/spot.toml"))    # img.rgb, img.alpha, img.z: numpy

Names are loaded on first use, so that ``import raster`` (and ``raster --help``) stay light.
"""
from __future__ import annotations

import importlib

__version__ = "0.2.0"

# each primitive is its stage's module, callable (primitive.py)
_PRIMITIVES = ("rasterize", "interpolate", "texture", "shade", "resolve")
_NAMES = {"render": ("pipeline", "render"), "Image": ("pipeline", "Image"), "Raster": ("rasterize", "Raster"),
          "load_scene": ("scene", "load_scene"), "Scene": ("scene", "Scene"), "RasterError": ("errors", "RasterError")}
__all__ = [*_PRIMITIVES, *_NAMES]


def __getattr__(name: str):
    if name in _PRIMITIVES:
        return importlib.import_module(f".{name}", __name__)
    if name in _NAMES:
        module, attr = _NAMES[name]
        return getattr(importlib.import_module(f".{module}", __name__), attr)
    raise AttributeError(f"module 'raster' has no attribute {name!r}")
