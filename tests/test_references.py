"""The regression suite against the stored Mitsuba references (no Mitsuba rendering, except in
the one slow test), and the harness itself: physics, the store's bookkeeping."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cli.main import main
from raster import compare, pipeline, scene
from references import store, validate

CHECKS = store.check_scenes()


def test_there_are_check_scenes_of_every_kind():
    names = {p.stem for p in CHECKS}
    assert {"falloff_above", "falloff_angle", "cosine_00", "cosine_30", "cosine_60", "cosine_75",
            "highlight_p10", "highlight_p100", "highlight_p1000", "checkerboard", "spot"} <= names


@pytest.mark.parametrize("path", CHECKS, ids=[p.stem for p in CHECKS])
def test_check_passes_against_its_stored_reference(path):
    ref = store.reference_path(path)
    assert ref.exists(), f"missing reference: run `raster reference build {path.relative_to(store.ROOT)}`"
    state = dict(store.status([path]))[path]
    assert state == "ok", (f"reference is {state}: run "
                           f"`raster reference build --overwrite {path.relative_to(store.ROOT)}`")
    (outcome,) = validate.run([path])
    failing = [f"{r.check} {r.metric} = {r.value:.4g} ({r.threshold})" for r in outcome.rows if r.passed is False]
    assert outcome.passed, "; ".join(failing) + " " + outcome.note


def test_reference_falloff_is_the_analytic_law():
    """The harness's Mitsuba scene (camera, point light, diffuse with the pi scaling) obeys
    L = k_d I h / (h^2 + d^2)^(3/2) up to the pixel-area average, independently of the rasterizer."""
    from conftest import plane_hits
    sc = scene.load(store.CHECKS / "falloff_above.toml")
    ref, names, _ = compare.read(store.reference_path(sc.path))
    cam = {"eye": sc.camera.eye, "target": sc.camera.target, "up": sc.camera.up, "fov": sc.camera.fov}
    hit = plane_hits(cam, sc.film.width, sc.film.height, [0, 0, 0], [0, 1, 0])
    h, I = sc.lights[0].position[1], sc.lights[0].intensity[0]
    law = h * I / (h * h + hit[..., 0] ** 2 + hit[..., 2] ** 2) ** 1.5
    for c, kd in enumerate(sc.objects[0].material.kd):
        np.testing.assert_allclose(ref[..., c], kd * law, rtol=1e-2)


def test_reference_cosine_law():
    for deg in (0, 30, 60, 75):
        sc = scene.load(store.CHECKS / f"cosine_{deg:02d}.toml")
        ref, _, _ = compare.read(store.reference_path(sc.path))
        E = sc.lights[0].irradiance[0]
        np.testing.assert_allclose(ref[..., :3], 0.5 * E * math.cos(math.radians(deg)), rtol=1e-5)


@pytest.mark.slow
def test_rerendered_reference_is_consistent_with_the_stored_one():
    """Mitsuba again, at low spp and other seeds: statistically the same image (a drift in the
    translation to Mitsuba, or in Mitsuba itself, shows here)."""
    from references import mitsuba_scene
    path = store.CHECKS / "spot.toml"
    sc = scene.load(path)
    sc.reference.update(spp=16, batches=8, seed=1000)
    new = mitsuba_scene.render_batches(sc)
    ref, names, _ = compare.read(store.reference_path(path))
    old, old_se = ref[..., :3], ref[..., [names.index(c) for c in compare.SE]]
    z = (new["mean"] - old) / np.sqrt(new["se"] ** 2 + old_se ** 2 + 1e-12)
    from scipy import stats
    n = z.size
    level = -math.expm1(math.log1p(-0.01) / n)
    assert (2 * stats.t.sf(np.abs(z), 7) >= level).all(), f"max |z| = {np.abs(z).max():.2f}"
    bias = (new["mean"] - old).sum() / math.sqrt((new["se"] ** 2 + old_se ** 2).sum())
    assert abs(bias) < 5


@pytest.fixture
def tmp_store(tmp_path, monkeypatch):
    monkeypatch.setattr(store, "STORE", tmp_path / "store")
    monkeypatch.setattr(store, "MANIFEST", tmp_path / "store" / "manifest.json")
    src = tmp_path / "tiny.toml"
    src.write_text('[film]\nwidth = 12\nheight = 10\n[[lights]]\ntype = "point"\nposition = [1, 2, 3]\n'
                   '[[objects]]\nshape = "sphere"\nsubdivisions = 1\n[reference]\nspp = 4\nbatches = 2\n'
                   '[check]\nkind = "image"\n')
    return src


def test_build_writes_the_reference_and_manifest_and_check_tracks_it(tmp_store, capsys):
    assert dict(store.status([tmp_store]))[tmp_store] == "missing"
    assert main(["reference", "build", str(tmp_store)]) == 0
    ref = store.reference_path(tmp_store)
    px, names, meta = compare.read(ref)
    assert sorted(names) == sorted(store.CHANNELS) and px.shape == (10, 12, 9)   # EXR orders channels itself
    assert meta["raster:batches"] == 2 and meta["raster:spp"] == 4
    entry = store.load_manifest()["tiny"]
    assert entry["batches"] == 2 and entry["seeds"] == [1, 2] and entry["mitsuba"] and entry["scene_hash"]
    assert dict(store.status([tmp_store]))[tmp_store] == "ok"
    tmp_store.write_text(tmp_store.read_text().replace("[1, 2, 3]", "[1, 2, 4]"))
    assert dict(store.status([tmp_store]))[tmp_store] == "stale"


def test_build_refuses_to_overwrite_without_the_flag(tmp_store, capsys):
    assert main(["reference", "build", str(tmp_store)]) == 0
    ref = store.reference_path(tmp_store)
    before = ref.read_bytes()
    capsys.readouterr()
    assert main(["reference", "build", str(tmp_store)]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert ref.read_bytes() == before
    assert main(["reference", "build", "--overwrite", str(tmp_store)]) == 0
    assert sorted(p.name for p in store.STORE.iterdir()) == ["manifest.json", "tiny.exr"]   # no temporaries


def test_validate_writes_a_report_failures_first(tmp_path, capsys):
    code = main(["validate", "--report", str(tmp_path / "r"), str(store.CHECKS / "cosine_30.toml"),
                 str(store.CHECKS / "highlight_p100.toml")])
    out = capsys.readouterr().out
    assert code == 0 and "2 of 2 checks pass" in out
    page = (tmp_path / "r" / "index.html").read_text()
    import re
    for src in re.findall(r"(?:src|href)='([^']+)'", page):
        assert (tmp_path / "r" / src).exists(), src
    assert "cosine_30.rasterizer.png" in page and "cosine_30.difference.png" in page


def test_reference_ambient_counts_on_both_sides_as_the_rasterizers_does():
    """Ambient only, on a coarse sphere with smooth normals: every hit gets k_a I_a, also at the
    silhouette where the interpolated normal turns away (Mitsuba's one-sided area emitter did not)."""
    from conftest import make_scene
    from references import mitsuba_scene
    sc = make_scene([{"shape": "sphere", "subdivisions": 1, "material": {"ka": [0.5, 0.4, 0.3]}}],
                    lights=[{"type": "ambient", "intensity": [0.2, 0.2, 0.2]}],
                    camera={"eye": [0, 0, 3.0], "target": [0, 0, 0], "fov": 50.0}, film={"width": 32, "height": 32})
    sc.reference = {"geometry": "mesh", "shadows": False, "bounces": 0, "spp": 16, "batches": 2, "seed": 3,
                    "variant": "llvm_ad_rgb", "bsdf": "blinn_phong"}
    r = mitsuba_scene.render_batches(sc)
    expect = np.array([0.1, 0.08, 0.06])[None, None, :] * r["alpha"][..., None]
    np.testing.assert_allclose(r["mean"], expect, atol=1e-6)
    img = pipeline.render(sc)
    inside = img.rgb[img.alpha == 1]
    np.testing.assert_allclose(inside, np.broadcast_to(0.2 * np.array([0.5, 0.4, 0.3]), inside.shape), rtol=1e-6)
