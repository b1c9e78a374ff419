"""Mistakes in flat and Gouraud shading and in the mip-map, made by raster itself for the
closed-form checks' tests (tests/test_closed_form.py): each replaces one function of raster
(raster.fragment, raster.texture, raster.resolve) while it is active (a context manager), so
raster's own code has no test-only branch."""
from __future__ import annotations

import contextlib

import drjit as dr

from raster import fragment, resolve, shade, texture


def _gouraud_view_reversed(T, scene, g, sh, objects):
    """Gouraud with v pointing from the eye to the vertex (p - eye), not from the vertex to the eye."""
    idx = fragment.of_objects(T, g.vobj, objects)
    colours = dr.zeros(T.Array3f, dr.width(g.vobj))
    if dr.width(idx):
        pos = dr.gather(T.Array3f, g.world, idx)
        c = dr.gather(T.Array4f, g.clip, idx)
        frag = shade.Fragment(pos, dr.gather(T.Array3f, g.normal, idx), dr.gather(T.Array2f, g.uv, idx),
                              shade.safe_normalize(pos, T.Array3f(0, 0, 1)), c.w, dr.gather(T.UInt32, g.vobj, idx),
                              {})
        dr.scatter(colours, sh.run(frag), idx)
    return colours


def _flat_at_vertex(T, scene, g, sh, objects):
    """Flat shading at the triangle's first vertex (its position and view vector) instead of its centroid."""
    idx = fragment.of_objects(T, g.obj, objects)
    colours = dr.zeros(T.Array3f, dr.width(g.obj))
    if dr.width(idx):
        f = [dr.gather(T.UInt32, fk, idx) for fk in g.faces]
        p = [dr.gather(T.Array3f, g.world, fk) for fk in f]
        uv = dr.gather(T.Array2f, g.uv, f[0])
        w = dr.gather(T.Array4f, g.clip, f[0]).w
        view = shade.safe_normalize(-p[0], T.Array3f(0, 0, 1))
        nrm = shade.safe_normalize(dr.cross(p[1] - p[0], p[2] - p[0]), view)
        frag = shade.Fragment(p[0], nrm, uv, view, w, dr.gather(T.UInt32, g.obj, idx), {})
        dr.scatter(colours, sh.run(frag), idx)
    return colours


_rho, _box, _bilinear = texture.MipMap.rho, resolve.box, texture.MipMap.bilinear


def _rho_times(f):
    """The footprint |(du, dv)| scaled by f: lambda off by log2(f) levels (0: level 0 always, inf: the coarsest)."""
    return lambda self, d: _rho(self, d) * f


def _nearest_texel(self, level, u, v):
    """The texel containing (u, v), for the bilinear lookup of each mip level."""
    w, h, _ = level
    return _bilinear(self, level, (dr.floor(u * w) + 0.5) / w, 1.0 - (dr.floor((1.0 - v) * h) + 0.5) / h)


def _box_over_spp_plus_one(values, spp, *args, **kw):
    """The resolve's box filter dividing the samples' sum by spp + 1."""
    return _box(values, spp, *args, **kw) * (spp / (spp + 1.0))


# name -> [(module or class, attribute, replacement)]
MISTAKES = {
    "gouraud: v reversed (from the eye)": [(fragment, "shade_vertices", _gouraud_view_reversed)],
    "flat: shaded at a vertex, not the centroid": [(fragment, "shade_faces", _flat_at_vertex)],
    "mip: lambda one level too coarse": [(texture.MipMap, "rho", _rho_times(2.0))],
    "mip: lambda one level too fine": [(texture.MipMap, "rho", _rho_times(0.5))],
    "mip: always the coarsest level": [(texture.MipMap, "rho", _rho_times(1e30))],
    "mip: none (bilinear at level 0)": [(texture.MipMap, "rho", _rho_times(0.0))],
    "mip: nearest texel of level 0": [(texture.MipMap, "rho", _rho_times(0.0)),
                                      (texture.MipMap, "bilinear", _nearest_texel)],
    "resolve: box filter / (spp + 1)": [(resolve, "box", _box_over_spp_plus_one)],
}


@contextlib.contextmanager
def mistake(name: str):
    """raster with one mistake planted for the duration."""
    old = [(where, attr, getattr(where, attr)) for where, attr, _ in MISTAKES[name]]
    for where, attr, fn in MISTAKES[name]:
        setattr(where, attr, fn)
    try:
        yield
    finally:
        for where, attr, fn in old:
            setattr(where, attr, fn)
