"""The regression suite against the stored Mitsuba references (no Mitsuba rendering, except in
the slow tests), and the harness itself: the store's bookkeeping by scene identity, stale and
vacuous checks failing loudly, the references against the closed form."""
from __future__ import annotations

import math
import re
import shutil

import numpy as np
import pytest

from cli.main import main
from raster import compare, pipeline, scene
from raster.errors import RasterError
from references import analytic, power, store, validate

CHECKS = store.check_scenes()


def test_there_are_check_scenes_of_every_kind():
    names = {p.stem for p in CHECKS}
    assert {"falloff_above", "falloff_angle", "cosine_00", "cosine_30", "cosine_60", "cosine_75",
            "highlight_p10", "highlight_p100", "highlight_p1000", "checkerboard", "spot", "horizon"} <= names


@pytest.mark.parametrize("path", CHECKS, ids=[p.stem for p in CHECKS])
def test_check_passes_against_its_stored_reference(path):
    """The manifest knows the scene's identity (else: stale or missing, naming the command), and
    every judged row passes; the check judged something."""
    look = store.Store().lookup(path)
    assert look.state == "ok", look.message
    (outcome,) = validate.run([path])
    failing = [f"{r.check} {r.metric} = {r.value:.4g} ({r.threshold})" for r in outcome.rows if r.passed is False]
    assert outcome.passed, "; ".join(failing) + " " + outcome.note
    judged = [r for r in outcome.rows if r.passed is not None]
    if outcome and validate.check_scene(path).check.get("bands"):      # a mip-mapped texture: band means
        assert sum(r.metric.startswith("band ") and " mean " in r.metric for r in judged) == 3 * 4
    else:
        assert any(r.metric.startswith("pixels") for r in judged) and any(r.metric.startswith("bias") for r in judged)


@pytest.mark.parametrize("name", ["falloff_above", "falloff_angle", "cosine_00", "cosine_30", "cosine_60", "cosine_75"])
def test_reference_is_the_closed_form_and_a_half_percent_error_in_it_is_seen(name):
    """Mitsuba's image (its own diffuse BSDF and emitters) against the closed form's pixel averages,
    computed in numpy apart from both renderers (references/analytic.py), at the reference's noise:
    it passes, and the closed form of a scene with k_d 0.5% off in one channel fails."""
    path = store.CHECKS / f"{name}.toml"
    sc = scene.load(path)
    ref, names, meta = compare.read(store.reference(path))
    A, _ = analytic.render(sc, 16)
    A8, _ = analytic.render(sc, 8)
    edge = compare.edge_mask(ref, names)
    se = ref[..., [names.index(c) for c in compare.SE]].astype(np.float64)

    def judge(oracle):
        st = compare.Statistics(ref[..., :3].astype(np.float64), oracle, se, compare.Options(), 63, None, None, edge,
                                test_error=[A8 - A])
        return [t for t in st.run()[0] if t.family in ("pixels", "bias")]
    assert all(t.passed for t in judge(A)), [(t.name, t.value) for t in judge(A) if not t.passed]
    off = A.copy()
    off[..., 1] *= 1.005
    assert not all(t.passed for t in judge(off))


@pytest.mark.slow
def test_rerendered_reference_is_consistent_with_the_stored_one():
    """Mitsuba again, with other seeds (16 batches): statistically the same image (a drift in the
    translation to Mitsuba, or in Mitsuba itself, shows here). Also `raster validate --thorough`."""
    from references import mitsuba_scene
    path = store.CHECKS / "spot.toml"
    sc = scene.load(path)
    sc.reference.update(batches=16, seed=1000)
    new = mitsuba_scene.render_batches(sc)
    ref, names, _ = compare.read(store.reference(path))
    old, old_se = ref[..., :3], ref[..., [names.index(c) for c in compare.SE]]
    inner = ~compare.edge_mask(ref, names)
    z = ((new["mean"] - old) / np.sqrt(new["se"] ** 2 + old_se ** 2 + 1e-300))[inner]
    level = compare.sidak(0.01, z.size)
    assert (compare.t_sf(np.abs(z), 15) >= level).all(), f"max |z| = {np.abs(z).max():.2f}"


# The quick tier runs the two Mitsuba-rendering tests below on one check, the full tier on the rest.
QUICK_CHECKS = [p for p in CHECKS if p.stem == "cosine_30"]
OTHER_CHECKS = [p for p in CHECKS if p not in QUICK_CHECKS]


def thorough(paths, tmp_path, capsys):
    """`raster validate --thorough`: each stored reference agrees with a fresh one of other seeds, the
    rasterizer passes against that one too, and it is converged at four times its spp."""
    assert main(["validate", "--thorough", "-v", "--report", str(tmp_path / "r"), *map(str, paths)]) == 0
    out = capsys.readouterr().out
    assert out.count("against a fresh reference (other seeds)") == len(paths)
    return out


def test_thorough_validation_passes(tmp_path, capsys):
    thorough(QUICK_CHECKS, tmp_path, capsys)


@pytest.mark.slow
def test_thorough_validation_passes_on_the_other_checks(tmp_path, capsys):
    assert "integration error / se at spp 4096" in thorough(OTHER_CHECKS, tmp_path, capsys)


def no_false_failures(paths):
    """Each unmutated check against 2 references rebuilt with other seeds, by validate's statistics and
    compare's (`raster false-failures --sets 20` runs 20; docs/statistics.md has its figures)."""
    r = power.false_failures(paths, sets=2, first_seed=7_000_001)
    failed = {name: f for name, f in r["checks"].items() if f["validate"] or f["compare"]}
    assert len(r["checks"]) == len(paths) and not failed, failed


def test_no_false_failures_against_references_rebuilt_with_other_seeds():
    no_false_failures(QUICK_CHECKS)


@pytest.mark.slow
def test_no_false_failures_against_references_rebuilt_with_other_seeds_other_checks():
    no_false_failures(OTHER_CHECKS)


# --------------------------------------------------------------------------- the store
@pytest.fixture
def tmp_store(tiny_store):
    return tiny_store


def test_build_writes_the_reference_and_manifest_and_lookup_follows_the_identity(tmp_store, capsys):
    st = store.Store()
    assert st.lookup(tmp_store).state == "missing"
    assert main(["reference", "build", str(tmp_store)]) == 0
    look = st.lookup(tmp_store)
    assert look.state == "ok" and look.path.name.startswith("tiny-")
    px, names, meta = compare.read(look.path)
    assert sorted(names) == sorted(store.CHANNELS) and px.shape == (10, 12, len(store.CHANNELS))
    assert meta["raster:batches"] == 8 and meta["raster:spp"] == 4 and meta["raster:identity"] == \
        store.identity_hash(store.identity(scene.load(tmp_store)))
    entry = look.entry
    assert entry["batches"] == 8 and entry["seeds"] == list(range(1, 9)) and entry["mitsuba"]
    assert entry["sampler"] == "stratified"
    # a copy under another name, a comment, another [render] spp: the same scene, the same reference
    twin = tmp_store.with_name("renamed.toml")
    twin.write_text("# a comment\n" + tmp_store.read_text().replace("spp = 16", "spp = 64"))
    assert st.lookup(twin).state == "ok"
    # what the reference depicts changed: stale, naming what changed and the command
    tmp_store.write_text(tmp_store.read_text().replace("[1, 2, 3]", "[1, 2, 4]"))
    look = st.lookup(tmp_store)
    assert look.state == "stale" and "lights[0].position" in look.message
    assert f"raster reference build --overwrite {tmp_store}" in look.message
    assert main(["reference", "check", str(tmp_store)]) == 1
    # a store named by --store: the commands suggested name it too (else they would write the shipped one)
    other = tmp_store.parent / "other_store"
    shutil.copytree(st.folder, other)
    capsys.readouterr()
    assert main(["reference", "check", "--store", str(other), str(tmp_store)]) == 1
    out = capsys.readouterr().out
    assert f"raster reference build --overwrite --store {other} {tmp_store}" in out
    assert f"raster reference build --overwrite --store {other} SCENE..." in out


def test_an_asset_or_the_harness_changing_makes_a_reference_stale(tmp_path, monkeypatch):
    monkeypatch.setenv("RASTER_STORE", str(tmp_path / "store"))
    shutil.copy(store.CHECKS.parent / "assets" / "checker.png", tmp_path / "tex.png")
    src = tmp_path / "tex.toml"
    src.write_text('[film]\nwidth = 8\nheight = 8\n[render]\nspp = 16\n[[lights]]\ntype = "directional"\n'
                   'direction = [0, -1, 0]\n[[objects]]\nshape = "plane"\n[objects.material]\ntexture = "tex.png"\n'
                   '[reference]\nspp = 4\nbatches = 4\n[check]\n')
    st = store.Store()
    st.build(src)
    assert st.lookup(src).state == "ok"
    original = (tmp_path / "tex.png").read_bytes()
    changed = bytearray(original)
    changed[-20] ^= 1
    (tmp_path / "tex.png").write_bytes(bytes(changed))
    look = st.lookup(src)
    assert look.state == "stale" and "objects[0].material.texture (its contents)" in look.message
    (tmp_path / "tex.png").write_bytes(original)
    assert st.lookup(src).state == "ok"
    monkeypatch.setattr(store, "HARNESS_VERSION", store.HARNESS_VERSION + 1)
    look = st.lookup(src)
    assert look.state == "stale" and "harness" in look.message


def test_build_refuses_to_overwrite_without_the_flag_and_leaves_no_temporaries(tmp_store, capsys):
    assert main(["reference", "build", str(tmp_store)]) == 0
    st = store.Store()
    ref = st.lookup(tmp_store).path
    before = ref.read_bytes()
    capsys.readouterr()
    assert main(["reference", "build", str(tmp_store)]) == 2
    assert "pass --overwrite" in capsys.readouterr().err
    assert ref.read_bytes() == before
    tmp_store.write_text(tmp_store.read_text().replace("[1, 2, 3]", "[1, 2, 5]"))
    assert main(["reference", "build", str(tmp_store)]) == 2        # stale is not missing: still refused
    assert main(["reference", "build", "--overwrite", str(tmp_store)]) == 0
    new = st.lookup(tmp_store).path
    assert sorted(p.name for p in st.folder.iterdir()) == sorted([".lock", "manifest.json", new.name])   # old file gone


def test_validate_fails_loudly_on_a_stale_reference(tmp_store, capsys):
    assert main(["reference", "build", str(tmp_store)]) == 0
    tmp_store.write_text(tmp_store.read_text().replace("[1, 2, 3]", "[1, 2, 4]"))
    capsys.readouterr()
    assert main(["validate", "--report", str(tmp_store.parent / "r"), str(tmp_store)]) == 2
    err = capsys.readouterr().err
    assert "changed since its reference was built" in err and "raster reference build --overwrite" in err


def test_validate_writes_a_report_failures_first(tmp_path, capsys):
    code = main(["validate", "--report", str(tmp_path / "r"), str(store.CHECKS / "cosine_30.toml"),
                 str(store.CHECKS / "highlight_p100.toml")])
    out = capsys.readouterr().out
    assert code == 0 and "2 of 2 checks pass" in out
    page = (tmp_path / "r" / "index.html").read_text()
    for src in re.findall(r"(?:src|href)='([^']+)'", page):
        if src.startswith("#"):                       # the summary's links to each check's section
            assert f"id='{src[1:]}'" in page, src
        else:
            assert (tmp_path / "r" / src).exists(), src
    assert "cosine_30.rasterizer.png" in page and "cosine_30.difference.png" in page


def test_no_check_scenes_is_an_error_not_a_pass(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(store, "CHECKS", tmp_path)
    assert main(["validate", "--report", str(tmp_path / "r")]) == 2
    assert "no check scenes found" in capsys.readouterr().err
    with pytest.raises(RasterError, match="no check scenes found"):
        store.check_scenes(tmp_path / "nowhere")


@pytest.mark.parametrize("edit,message", [
    ('gate = "phong:4"\n', "selects no variant that is judged"),
    ('subdivisions = [1, 3]\n', "does not include it"),
])
def test_a_highlight_check_that_gates_nothing_is_an_error(tmp_path, capsys, edit, message):
    text = (store.CHECKS / "highlight_p100.toml").read_text().replace("subdivisions = [1, 5]\n", edit)
    p = tmp_path / "h.toml"
    p.write_text(text)
    assert main(["validate", "--report", str(tmp_path / "r"), str(p)]) == 2
    assert message in capsys.readouterr().err


def test_reference_ambient_counts_on_both_sides_as_the_rasterizers_does():
    """Ambient only, on a coarse sphere with smooth normals: every hit gets k_a I_a, also at the
    silhouette where the interpolated normal turns away (Mitsuba's one-sided area emitter did not).
    Both-sided ambient is this project's convention (the lecture says nothing of sides)."""
    from conftest import make_scene
    from references import mitsuba_scene
    sc = make_scene([{"shape": "sphere", "subdivisions": 1, "material": {"ka": [0.5, 0.4, 0.3]}}],
                    lights=[{"type": "ambient", "intensity": [0.2, 0.2, 0.2]}],
                    camera={"eye": [0, 0, 3.0], "target": [0, 0, 0], "fov": 50.0}, film={"width": 32, "height": 32})
    sc.reference = {"geometry": "mesh", "shadows": False, "bounces": 0, "spp": 16, "batches": 2, "seed": 3,
                    "variant": "llvm_ad_rgb", "bsdf": "blinn_phong", "sampler": "stratified"}
    r = mitsuba_scene.render_batches(sc)
    expect = np.array([0.1, 0.08, 0.06])[None, None, :] * r["alpha"][..., None]
    np.testing.assert_allclose(r["mean"], expect, atol=1e-6)
    img = pipeline.render(sc)
    inside = img.rgb[img.alpha == 1]
    np.testing.assert_allclose(inside, np.broadcast_to(0.2 * np.array([0.5, 0.4, 0.3]), inside.shape), rtol=1e-6)


def test_the_harness_parses_its_own_tables(tmp_path, monkeypatch):
    """[reference] and [check] are the harness's: the core scene parser keeps them as written and
    validates them only through the parsers references/tables.py registers."""
    from raster import scene as scene_mod
    from references import tables
    p = tmp_path / "s.toml"
    p.write_text('[reference]\nspp = 16\nbatchez = 4\n[[objects]]\nshape = "sphere"\n')
    with pytest.raises(RasterError, match=r"s.toml: \[reference\].*batchez"):
        scene_mod.load(p)
    monkeypatch.setattr(scene_mod, "TABLE_PARSERS", {})           # the core alone
    sc = scene_mod.load(p)
    assert sc.reference == {"spp": 16, "batchez": 4} and not sc.harness_parsed
    with pytest.raises(RasterError, match=r"s.toml: \[reference\].*batchez"):
        tables.ensure(sc)
    p.write_text('[reference]\nspp = 16\n[[objects]]\nshape = "sphere"\n')
    sc = tables.ensure(scene_mod.load(p))
    assert sc.reference["batches"] == tables.REFERENCE_KEYS["batches"][0] and sc.harness_parsed
