"""Each primitive is its stage's module, callable: ``raster.interpolate(attr, rast)`` runs the
primitive while ``raster.interpolate.barycentrics`` stays the module's own function.

A stage module and its primitive share the lecture's name (interpolate, texture, shade, resolve,
rasterize), so the package cannot bind both: the module's class becomes a subclass of
ModuleType whose call is the primitive (Python lets a module change its class, PEP 549's
mechanism). ``from raster.shade import incident`` and ``raster.shade(...)`` then both work.
"""
from __future__ import annotations

import sys
import types


def callable_module(name: str, fn) -> None:
    """Make the module ``name`` callable as ``fn``."""
    module = sys.modules[name]

    class Primitive(types.ModuleType):
        __call__ = staticmethod(fn)

    Primitive.__doc__ = fn.__doc__
    module.__class__ = Primitive
