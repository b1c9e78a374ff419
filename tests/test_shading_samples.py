"""[render] shading_samples = S under coverage_samples = N: a fragment (a pixel's samples showing one
triangle) shades once per cell of a k x k grid over the pixel (S = k^2) that its mask touches, at the
centroid of its samples there, weighted by their count / N (raster/masks.py: cells).

Oracles: the definition evaluated apart from the renderer (the cells' centroids from the sample
pattern, the surface point from the canonical camera's geometry, the shader through raster.shade),
exact counting (a constant colour gives the covered share whatever S, bit for bit), and convergence (a
highlight's interior error against 256 samples a pixel falls as S grows)."""
from __future__ import annotations

import numpy as np
import pytest

from raster import coverage, pipeline, scene, shade
from raster.errors import RasterError
from conftest import canon_scene, flat_mesh

pytestmark = pytest.mark.usefixtures("each_backend")   # on llvm, and on cuda where there is a GPU
N = 24
MATERIAL = {"kd": [0.3, 0.3, 0.3], "ks": [1.0, 1.0, 1.0], "p": 200.0}
LIGHTS = [{"type": "point", "position": [0.1, -0.05, -0.8], "intensity": [0.2, 0.2, 0.2]}]


def kd_colour(frag, mat, lights):
    return mat.kd


def plane(**render):
    """Two triangles over the whole film at view depth 1, a tight highlight on them: a pixel's shading
    changes across it, so where it shades shows."""
    tris = [[[0, 0], [N, 0], [0, N]], [[N, 0], [N, N], [0, N]]]
    sc = canon_scene([{"data": flat_mesh(tris, N), "material": MATERIAL}], N, **render)
    sc.lights = scene.parse({"lights": LIGHTS}, "test").lights
    return sc


def cell_centroids(samples: int, cells: int) -> np.ndarray:
    """(cells, 2): the mean offset of the pattern's samples in each cell of the k x k grid, row after row."""
    p, k = coverage.sample_pattern(samples), int(round(cells ** 0.5))
    q = np.floor(p[:, 1] * k) * k + np.floor(p[:, 0] * k)
    return np.array([p[q == c].mean(0) for c in range(cells)])


def expected_interior(samples: int, cells: int) -> np.ndarray:
    """(N, N, 3): the mean of the shader at the cells' centroids of every pixel, the surface point where
    the canonical camera's ray meets the plane z = -1 (NDC (x, y) is the world's (x, y) there)."""
    c = cell_centroids(samples, cells)
    py, px = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    sx, sy = px[..., None] + c[:, 0], py[..., None] + c[:, 1]
    pos = np.stack([sx * 2 / N - 1, 1 - sy * 2 / N, -np.ones_like(sx)], -1)
    out = shade(pos, np.broadcast_to([0.0, 0.0, 1.0], pos.shape), material=MATERIAL, lights=LIGHTS)
    return out.mean(axis=2)


def interior() -> np.ndarray:
    """The pixels the diagonal x + y = N does not reach (every sample in one triangle)."""
    py, px = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
    return np.abs(px + py + 1 - N) > 1.5


@pytest.mark.parametrize("samples, cells", [(16, 4), (64, 4), (64, 16)])
def test_a_whole_pixel_is_the_mean_of_the_shader_at_its_cells_centroids(samples, cells):
    img = pipeline.render(plane(coverage_samples=samples, shading_samples=cells)).rgb
    want = expected_interior(samples, cells)
    inside = interior()
    np.testing.assert_allclose(img[inside], want[inside], rtol=1e-4, atol=1e-6)
    # and shading once a pixel (at the centre) is measurably something else there
    once = pipeline.render(plane(coverage_samples=samples)).rgb
    assert np.abs(once - img)[inside].max() > 100 * (1e-4 * np.abs(want[inside]).max() + 1e-6)


@pytest.mark.parametrize("samples, cells", [(16, 4), (64, 4), (64, 16)])
def test_the_cells_split_each_fragments_samples_none_lost_none_twice(samples, cells):
    """A constant colour (dyadic, so every product and sum is exact): the pixel is its triangles' covered
    shares whatever S, so S cells give the bits of one, silhouettes and shared edges included."""
    rng = np.random.default_rng(cells)
    tris = [rng.uniform(1, N - 1, (3, 2)) for _ in range(3)]
    objs = [{"data": flat_mesh([t], N, depth=1.0 + i), "material": {"kd": kd}}
            for i, (t, kd) in enumerate(zip(tris, ([0.5, 0.25, 1.0], [0.125, 1.0, 0.75], [1.0, 0.5, 0.0])))]
    one = pipeline.render(canon_scene(objs, N, coverage_samples=samples), shader=kd_colour)
    split = pipeline.render(canon_scene(objs, N, coverage_samples=samples, shading_samples=cells), shader=kd_colour)
    assert ((one.alpha > 0) & (one.alpha < 1)).sum() > 20
    np.testing.assert_array_equal(split.rgb, one.rgb)
    np.testing.assert_array_equal(split.alpha, one.alpha)


def test_a_highlights_interior_error_falls_with_the_shading_samples():
    """Against 256 samples a pixel shaded each (the pixel's mean radiance), inside the plane."""
    ref = pipeline.render(plane(spp=256)).rgb
    inside = interior()
    err = {s: np.abs(pipeline.render(plane(coverage_samples=64, shading_samples=s)).rgb - ref)[inside].mean()
           for s in (1, 4, 16)}
    assert err[1] > 1.8 * err[4] and err[4] > 2.5 * err[16], err     # (measured 2.3x and 3.7x)


def test_the_key_is_checked():
    base = {"objects": [{"shape": "sphere"}], "render": {"coverage_samples": 16}}
    assert scene.parse(base, "s.toml").render.shading_samples == 1                    # one a fragment unless given
    for bad, why in ((3, "1, 4 or 16"), (64, "between 1 and 16"), ("4", "integer")):
        with pytest.raises(RasterError, match=f"shading_samples.*{why}"):
            scene.parse({**base, "render": {"coverage_samples": 16, "shading_samples": bad}}, "s.toml")
    with pytest.raises(RasterError, match=r"\[render\] shading_samples: applies under coverage_samples only"):
        scene.parse({"objects": [{"shape": "sphere"}], "render": {"shading_samples": 4}}, "s.toml")
    # 16 cells of the 16-sample pattern leave some empty: named when the scene is read, and by the render
    # of a scene changed after (as a sweep's settings change it)
    with pytest.raises(RasterError, match=r"\[render\] shading_samples: .*4 x 4 cells.*coverage_samples = 64"):
        scene.parse({**base, "render": {"coverage_samples": 16, "shading_samples": 16}}, "s.toml")
    sc = canon_scene([{"shape": "sphere"}], 8, coverage_samples=64, shading_samples=16)
    sc.render.coverage_samples = 16
    with pytest.raises(RasterError, match=r"4 x 4 cells.*coverage_samples = 64") as e:
        pipeline.render(sc)
    assert e.value.where == "[render] shading_samples"


def test_the_scene_files_rule_for_cells_is_the_patterns():
    """scene.cells_fit (no sample pattern below it in the stack) against masks.cells_fit (the patterns)."""
    from raster import masks
    for n in (2, 4, 8, 9, 16, 25, 36, 49, 64):
        for s in (1, 4, 16):
            assert scene.cells_fit(n, s) == masks.cells_fit(n, s), (n, s)


def test_raster_render_reports_a_bad_combination_in_one_line(tmp_path, capsys):
    from cli.main import main
    src = tmp_path / "s.toml"
    src.write_text('[render]\ncoverage_samples = 8\nshading_samples = 16\n[film]\nwidth = 8\nheight = 8\n'
                   '[[objects]]\nshape = "sphere"\n')
    out = tmp_path / "o.exr"
    code = main(["render", str(src), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "shading_samples = 16 needs a coverage sample in each" in err and not out.exists()


def test_raster_info_names_the_shading_samples():
    from raster import effects
    fx = effects.analyse(canon_scene([{"shape": "sphere"}], 8, coverage_samples=16, shading_samples=4))
    a = fx["antialiasing"]
    assert "cell of 4" in a.name and a.why == "[render] coverage_samples = 16, shading_samples = 4"


def test_the_harness_measures_the_error_with_the_cells_the_coarser_pattern_holds():
    """validate's coarser render of coverage 64 with 16 cells is coverage 16, whose pattern fills 4: the
    integration error it reports is that render's difference, nonzero inside the highlight."""
    from references import validate
    v = validate._with(canon_scene([{"shape": "sphere"}], 8, 1, coverage_samples=64, shading_samples=16), 16)
    assert (v.render.coverage_samples, v.render.shading_samples) == (16, 4)
    img, errors = validate.converged(plane(coverage_samples=64, shading_samples=16))
    assert [label for label, _ in errors] == ["spp 16"]
    coarse = pipeline.render(plane(coverage_samples=16, shading_samples=4)).rgb
    np.testing.assert_array_equal(errors[0][1], coarse - img)
    assert np.abs(errors[0][1])[interior()].max() > 1e-4


@pytest.mark.parametrize("width, samples, cells", [(256, 16, 4), (128, 64, 16)])
def test_the_memory_estimate_covers_the_measured_peak(width, samples, cells, monkeypatch):
    """The guard's estimate with shading samples against Dr.Jit's watermark of the worst case (every
    pixel through the keys, masks.LAYERS off): never under, within 1.5x of it."""
    from conftest import render_peak, sphere_scene
    from raster import geometry, masks, resources
    sc = sphere_scene(width, 3, spp=1, coverage_samples=samples, shading_samples=cells)
    if sc.render.backend != "llvm":
        pytest.skip("Dr.Jit's watermark is measured on llvm")
    m = geometry.object_mesh(sc.objects[0])
    est = resources.estimate(len(m.positions), len(m.faces), width, width, samples + 1, False, 0, coverage=True,
                             shading_samples=cells)
    monkeypatch.setattr(masks, "LAYERS", False)
    peak = render_peak(sc)[0]
    assert 1.0 <= est["total"] / peak <= 1.5, f"estimate {est['total'] / 2**20:.1f} MiB, peak {peak / 2**20:.1f} MiB"
