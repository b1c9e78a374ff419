"""The closed form (references/analytic.py, numpy, apart from both renderers) as an oracle for the
rasterizer's values at pixel centres: the lecture's Blinn-Phong on exact planes, and on a sphere's own
triangles at each shading frequency (flat: once per face at its centroid with the face normal;
Gouraud: at the vertices, colours interpolated; Phong: normals interpolated and re-normalized)."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from conftest import make_scene
from raster import pipeline
from references import analytic

LIGHTS = [{"type": "point", "position": [2.0, 2.5, 3.0], "intensity": [9.0, 8.0, 7.0]},
          {"type": "directional", "direction": [-0.3, -1.0, -0.5], "irradiance": [0.4, 0.5, 0.6]},
          {"type": "ambient", "intensity": [0.05, 0.04, 0.03]}]
CAMERA = {"eye": [0.4, 0.7, 3.2], "target": [0.0, 0.0, 0.0], "fov": 42.0}
MATERIAL = {"ka": [1.0, 0.9, 0.8], "kd": [0.5, 0.4, 0.3], "ks": [0.4, 0.4, 0.4], "p": 20.0}


def sphere(shading, subdivisions=2, n=48, material=MATERIAL, normals="average"):
    return make_scene([{"shape": "sphere", "subdivisions": subdivisions, "shading": shading, "normals": normals,
                        "material": material}], lights=LIGHTS, camera=CAMERA, film={"width": n, "height": n},
                      render={"spp": 1})


def centres(sc):
    """The rasterizer's and the closed form's pixel-centre images, and where both see the surface
    with a pixel of margin (a pixel centre within rounding of a silhouette may go either way)."""
    img = pipeline.render(sc)
    A, a = analytic.render(sc, 1, surface="mesh")
    both = (img.alpha == 1) & (a == 1)
    inner = both.copy()
    inner[1:] &= both[:-1]; inner[:-1] &= both[1:]; inner[:, 1:] &= both[:, :-1]; inner[:, :-1] &= both[:, 1:]
    return img.rgb.astype(np.float64), A, inner


def rel_error(t, a, m):
    return np.abs(t - a)[m] / np.maximum(np.abs(a[m]), 1e-3 * a.max())


@pytest.mark.parametrize("shading", ["flat", "gouraud", "phong"])
@pytest.mark.parametrize("subdivisions", [1, 3])
def test_each_shading_frequency_equals_its_closed_form(shading, subdivisions):
    t, a, m = centres(sphere(shading, subdivisions))
    assert m.sum() > 500
    err = rel_error(t, a, m)
    assert err.max() < 2e-5, f"max relative error {err.max():.2e}"


def test_the_oracle_tells_the_frequencies_apart():
    """Each frequency's closed form differs from the others' by far more than the tolerance above, so
    the test fails if the pipeline ran the shader at the wrong place."""
    imgs = {s: centres(sphere(s, 1)) for s in ("flat", "gouraud", "phong")}
    for s in imgs:
        for o in imgs:
            if s != o:
                t, _, m = imgs[s]
                _, a, m2 = imgs[o]
                assert rel_error(t, a, m & m2).max() > 1e-2, (s, o)


@pytest.mark.parametrize("change", ["k_s +2%", "p +3%", "normals area"])
def test_a_small_change_of_the_scene_leaves_the_oracle(change):
    """The pixel-centre oracle of the unchanged scene against the rasterizer of a changed one."""
    sc = sphere("phong", 3)
    changed = copy.deepcopy(sc)
    m = changed.objects[0].material
    if change == "k_s +2%":
        m.ks = tuple(1.02 * x for x in m.ks)
    elif change == "p +3%":
        m.p *= 1.03
    else:
        changed.objects[0].normals = "area"
    _, a, mask = centres(sc)
    t = pipeline.render(changed).rgb.astype(np.float64)
    assert rel_error(t, a, mask).max() > 1e-3


def test_planes_under_every_light_type_equal_the_closed_form():
    """Exact geometry: a tilted square under a point, a directional and an ambient light, Phong and flat."""
    for shading in ("phong", "flat"):
        sc = make_scene([{"shape": "plane", "size": 6.0, "rotate": [20.0, 10.0, 0.0], "translate": [0.1, -0.5, 0.0],
                          "shading": shading, "material": MATERIAL}], lights=LIGHTS, camera=CAMERA,
                        film={"width": 40, "height": 30}, render={"spp": 1})
        t, a, m = centres(sc)
        assert m.sum() > 300
        assert rel_error(t, a, m).max() < 1e-5


def test_the_closed_form_converges_as_its_grid_refines():
    """Pixel averages over 8 x 8 and 16 x 16 points of a smooth image differ by a quarter of what 4 x 4 and
    8 x 8 do (the midpoint rule's h^2): the oracle's own error is measurable and small."""
    sc = make_scene([{"shape": "plane", "size": 200.0}], lights=[LIGHTS[0]], camera=CAMERA,
                    film={"width": 24, "height": 24}, render={"spp": 1})
    a4, a8, a16 = (analytic.render(sc, n)[0] for n in (4, 8, 16))
    d1, d2 = np.abs(a8 - a4).max(), np.abs(a16 - a8).max()
    assert 3.0 < d1 / d2 < 5.0 and d2 < 1e-4 * a16.max()
