"""[render] shading_rate: "sample" runs the shader for every sample, "pixel" (MSAA) once per pixel and
triangle at the centroid of its covered samples. Oracles: geometry (a colour affine in screen position
averages to its value at the centroid; a pattern centred on the pixel has the pixel centre as its
centroid) and counting (one shader run per distinct pixel and triangle)."""
from __future__ import annotations

import drjit as dr
import numpy as np
import pytest

from raster import backend, coverage, depth, fragment, pipeline
from conftest import canon_scene, flat_mesh, make_scene

N = 24
TRIS = [[[2.3, 1.7], [21.6, 4.2], [6.1, 22.8]], [[21.6, 4.2], [22.9, 20.4], [6.1, 22.8]]]   # a shared edge


def position_colour(frag, mat, lights):
    """The camera-relative surface point as a colour: on a plane of constant view depth it is affine
    in screen position, so the mean over samples equals its value at their centroid."""
    return frag.position + 3.0


@pytest.mark.parametrize("spp", [2, 4, 8, 16])
def test_pixel_rate_equals_sample_rate_for_a_colour_affine_in_screen_position(spp):
    mesh = flat_mesh(TRIS, N, depth=2.0)
    render = lambda rate: pipeline.render(canon_scene([{"data": mesh}], N, spp, shading_rate=rate),
                                          shader=position_colour)
    sample, pixel = render("sample"), render("pixel")
    edge = (sample.alpha > 0) & (sample.alpha < 1)
    assert edge.sum() > 20                                   # partly covered pixels are in the test
    np.testing.assert_array_equal(sample.alpha, pixel.alpha)   # coverage and depth stay per sample
    np.testing.assert_allclose(pixel.rgb, sample.rgb, rtol=0, atol=2e-6)


def test_a_covered_pixel_shades_once_at_its_centre():
    """Every sample of an interior pixel on one triangle: the centroid is the pixel centre, where the
    1-spp render shades; a lit sphere's highlight (not affine) then matches that render, not the 4-spp one."""
    sphere = [{"shape": "sphere", "subdivisions": 1, "translate": [0, 0, -3], "material": {"ks": 0.6, "p": 40.0}}]
    lights = [{"type": "point", "position": [1, 1, 0], "intensity": [4, 4, 4]}]
    sc = lambda spp, rate="sample": make_scene(sphere, lights=lights, camera={"eye": [0, 0, 0], "target": [0, 0, -1]},
                                               film={"width": 64, "height": 64},
                                               render={"spp": spp, "shading_rate": rate, "shading": "flat"})
    # flat: one colour per face, so every pixel inside a face is interior to one triangle; a pixel shade
    # then equals the sample shade exactly: the average of equal colours
    np.testing.assert_allclose(pipeline.render(sc(4, "pixel")).rgb, pipeline.render(sc(4)).rgb, atol=1e-6)
    phong = lambda spp, rate="sample": pipeline.render(make_scene(
        sphere, lights=lights, camera={"eye": [0, 0, 0], "target": [0, 0, -1]}, film={"width": 64, "height": 64},
        render={"spp": spp, "shading_rate": rate}), aovs=("triangle",))
    one, pix, sup = phong(1), phong(4, "pixel"), phong(4)
    tri = one.aovs["triangle"][..., 0]
    same = np.ones_like(tri, bool)                 # pixels whose 3x3 neighbourhood shows one triangle
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= np.roll(np.roll(tri, dy, 0), dx, 1) == tri
    inner = same & (one.alpha == 1) & (pix.alpha == 1)
    assert inner.sum() > 30
    np.testing.assert_allclose(pix.rgb[inner], one.rgb[inner], rtol=1e-5, atol=1e-7)
    assert np.abs(sup.rgb[inner] - one.rgb[inner]).max() > 1e-4     # supersampling does differ there


def test_one_shader_run_per_pixel_and_triangle():
    T = backend.get("llvm", "single")
    sc = canon_scene([{"data": flat_mesh(TRIS, N)}], N, 8, shading_rate="pixel")
    pattern = np.concatenate([coverage.sample_pattern(8), [[0.5, 0.5]]])
    S = len(pattern)
    meshes = [pipeline.geometry.object_mesh(o) for o in sc.objects]
    _, st = pipeline.geometry_stages(T, sc, meshes)
    vis = depth.visibility(T, st, N, N, pattern, 0.1, 100.0)
    covered, _ = depth.decode(T, vis)
    s = dr.arange(T.UInt32, N * N * S) % S
    idx = dr.compress(covered & (s < 8))
    lanes, sx, sy, count = fragment.pixel_rate(T, sc, pattern, S, 8, vis, idx)
    keys = np.array(vis).reshape(N * N, S)[:, :8]
    pairs = {(p, int(k) & 0xFFFFFFFF) for p in range(N * N) for k in keys[p] if k != depth.EMPTY}
    assert dr.width(lanes) == len(pairs)
    assert int(dr.sum(count)[0]) == int((keys != depth.EMPTY).sum())      # every covered sample, once
    x, y = np.array(sx), np.array(sy)
    assert np.isfinite(x).all() and ((x >= 0) & (x <= N) & (y >= 0) & (y <= N)).all()


def test_shading_rate_is_checked():
    from raster import scene
    from raster.errors import RasterError
    with pytest.raises(RasterError, match="shading_rate.*choose one of: sample, pixel"):
        scene.parse({"render": {"shading_rate": "quad"}, "objects": [{"shape": "sphere"}]}, "s.toml")
