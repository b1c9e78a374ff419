"""The closed-form references ([reference] renderer = "closed_form", references/analytic.py) and the
checks built on them: flat and Gouraud shading as verdicts, the highlight checks' flat and Gouraud
rows gated against their own triangles' closed form, and the minified texture (horizon) judged per
band by contrast against a closed-form trilinear mip-map (references/minify.py). Oracles: Mitsuba's
stored references where both can render, exact texel arithmetic, and raster's mistakes planted one
at a time (tests/closed_form_mistakes.py) failing the checks."""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from closed_form_mistakes import MISTAKES, mistake
from cli.main import main
from raster import compare, pipeline, scene, texture
from references import analytic, minify, store, validate

CHECKS = {p.stem: p for p in store.check_scenes()}


def judged(path, **kw) -> tuple[bool, list]:
    (o,) = validate.run([Path(path)], analytic_oracle=False, **kw)
    return o.passed, [(r.check, r.metric, r.value) for r in o.rows if r.passed is False]


def agree(a, b, sigma, mask, dof, alpha=0.01) -> float:
    """The largest |z| of a against b over mask's pixels and channels, asserted under Student's t
    with ``dof`` (the fewer degrees of freedom of the two se's: conservative), Sidak-corrected."""
    z = np.abs(a - b)[mask] / np.sqrt(sigma[mask] + 1e-300)
    crit = compare.t_isf(compare.sidak(alpha, z.size), dof)
    assert z.max() <= crit, (z.max(), crit)
    return float(z.max())


# --------------------------------------------------------------------------- the closed-form reference
def closed_form_of(name, **reference):
    sc = validate.check_scene(CHECKS[name])
    v = copy.deepcopy(sc)
    v.reference = dict(v.reference, renderer="closed_form", **reference)
    return sc, v, store.render(v)


def against_mitsuba(sc, r):
    ref, names, meta = compare.read(store.reference(CHECKS[sc.name], sc))
    se_m = compare.channels(ref, names, compare.SE, "ref").astype(np.float64)
    floor, floor_abs = compare.float_floor(store.specular_exponent(sc))
    m = ref[..., :3].astype(np.float64)
    f = floor * np.abs(m) + floor_abs * m.max()
    edge = compare.edge_mask(ref, names)
    inner = ~edge & ~compare.edge_mask(store.planes(r), store.CHANNELS)
    z = agree(r["mean"], m, se_m ** 2 + r["se"] ** 2 + f ** 2, inner[..., None].repeat(3, -1),
              r["settings"]["batches"] - 1)
    # the channels that find edges and regions agree where both see the surface whole
    assert np.array_equal(r["alpha"][inner], ref[..., names.index("A")][inner])
    np.testing.assert_allclose(r["depth"][inner], ref[..., names.index("depth")][inner], rtol=1e-3)   # pixel averages
    assert np.mean(r["region"][inner] == ref[..., names.index("region")][inner]) > 0.97
    return z


def test_the_closed_form_reference_of_a_plane_is_mitsubas_within_their_se():
    """falloff_above (Mitsuba's own diffuse BSDF and point emitter) rebuilt as a closed-form reference:
    every interior pixel within the two references' se and the float floor."""
    sc, v, r = closed_form_of("falloff_above", batches=8, spp=16)
    assert r["settings"]["batches"] == 8 and (r["se"] > 0).any()
    against_mitsuba(sc, r)


@pytest.mark.slow
def test_the_closed_form_reference_of_a_phong_sphere_is_mitsubas_within_their_se():
    """highlight_p10 (20,480 triangles, Phong normals, the Blinn-Phong BSDF in Mitsuba) as a
    closed-form reference: the same pixel averages within their se, the same silhouettes."""
    sc, v, r = closed_form_of("highlight_p10", batches=4, spp=16)
    against_mitsuba(sc, r)


def test_the_renderer_enters_the_identity_only_when_it_is_not_mitsuba(tmp_path, monkeypatch):
    sc = validate.check_scene(CHECKS["falloff_above"])
    assert "renderer" not in store.identity(sc)["reference"]           # every stored reference keeps its name
    v = copy.deepcopy(sc)
    v.reference["renderer"] = "closed_form"
    assert store.identity(v)["reference"]["renderer"] == "closed_form"
    assert store.identity_hash(store.identity(v)) != store.identity_hash(store.identity(sc))
    # built by the CLI into a store of its own: every channel, and the manifest says who rendered it
    monkeypatch.setenv("RASTER_STORE", str(tmp_path / "store"))
    src = tmp_path / "tiny.toml"
    src.write_text('[film]\nwidth = 12\nheight = 10\n[render]\nspp = 16\nshading = "flat"\n[[lights]]\n'
                   'type = "point"\nposition = [1, 2, 3]\n[[objects]]\nshape = "sphere"\nsubdivisions = 1\n'
                   '[objects.material]\nks = [0.3, 0.3, 0.3]\n'
                   '[reference]\nrenderer = "closed_form"\nspp = 4\nbatches = 4\n[check]\nkind = "image"\n')
    assert main(["reference", "build", str(src)]) == 0
    look = store.Store().lookup(src)
    px, names, meta = compare.read(look.path)
    assert sorted(names) == sorted(store.CHANNELS) and meta["raster:batches"] == 4
    assert look.entry["renderer"] == "closed_form" and look.entry["seeds"] == [1, 2, 3, 4]
    cut = px[..., names.index("cut")]
    assert cut.any() and not cut.all()         # a flat sphere's face boundaries are jumps inside pixels


def test_a_scene_without_a_closed_form_is_refused_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RASTER_STORE", str(tmp_path / "store"))
    src = tmp_path / "t.toml"
    src.write_text(CHECKS["spot"].read_text().replace("[reference]", '[reference]\nrenderer = "closed_form"')
                   .replace('"../', f'"{CHECKS["spot"].parent}/../'))
    assert main(["reference", "build", str(src)]) == 2
    err = capsys.readouterr().err.strip()
    assert "closed_form" in err and "\n" not in err and not (tmp_path / "store").exists()


# --------------------------------------------------------------------------- flat and Gouraud as verdicts
SHADING_MISTAKES = [("flat", "flat: shaded at a vertex, not the centroid"),
                    ("gouraud", "gouraud: v reversed (from the eye)")]


@pytest.mark.parametrize("name", ["flat", "gouraud"])
def test_the_shading_frequency_checks_pass_raster_and_are_judged_by_their_pixels(name):
    passed, bad = judged(CHECKS[name])
    assert passed, bad
    sc = validate.check_scene(CHECKS[name])
    assert sc.reference["renderer"] == "closed_form" and sc.shading_of(sc.objects[0]) == name


@pytest.mark.parametrize("name,what", SHADING_MISTAKES)
def test_a_shading_mistake_fails_its_check(name, what):
    with mistake(what):
        passed, bad = judged(CHECKS[name])
    assert not passed and any(m == "pixels: max |z|" for _, m, _ in bad), bad


@pytest.mark.parametrize("name,other", [("flat", "gouraud"), ("flat", "phong"), ("gouraud", "flat"),
                                        ("gouraud", "phong")])
def test_another_shading_frequency_fails_the_check(name, other, tmp_path):
    """Gouraud's colours interpolated from normals instead (Phong), flat as Gouraud, ...: the scene
    edited, judged against the check's own reference."""
    src = CHECKS[name]
    t = tmp_path / f"{name}.toml"
    t.write_text(src.read_text().replace(f'shading = "{name}"', f'shading = "{other}"'))
    passed, bad = judged(t, reference=store.reference(src))
    assert not passed and any(m.startswith("bias") for _, m, _ in bad), bad


@pytest.mark.slow
@pytest.mark.parametrize("name", ["highlight_p10", "highlight_p100", "highlight_p1000"])
@pytest.mark.parametrize("shading,what", SHADING_MISTAKES)
def test_the_highlight_checks_gate_the_flat_and_gouraud_rows(name, shading, what):
    """Each variant is gated against its own triangles' closed form: a Gouraud v reversed (the
    highlight moves 35-55 px) and flat shading at a vertex fail the rows of that shading."""
    with mistake(what):
        passed, bad = judged(CHECKS[name])
    assert not passed
    assert {c.split("[")[-1].split(":")[0] for c, _, _ in bad} == {shading}, bad


def test_the_highlight_checks_own_closed_form_rows_are_gated():
    rows, _ = validate.highlight_rows(validate.check_scene(CHECKS["highlight_p10"]),
                                      compare.read(store.reference(CHECKS["highlight_p10"]))[0])
    own = [r for r in rows if "own triangles" in r.metric]
    assert {r.check.split("[")[-1][:-1] for r in own} == {"flat:1", "flat:5", "gouraud:1", "gouraud:5", "phong:1"}
    assert all(r.passed for r in own)
    true = [r for r in rows if "own triangles" not in r.metric and "[Mitsuba" not in r.check]
    assert {r.passed for r in true if "phong:5" not in r.check} == {None}     # the true sphere: info


# --------------------------------------------------------------------------- the minified texture
def test_the_closed_form_mip_map_is_rasters_texel_for_texel():
    """The pyramid of a power-of-two texture and its bilinear lookups, two independent codes."""
    rng = np.random.default_rng(3)
    rgb = rng.random((16, 32, 3))
    mine, theirs = minify.pyramid(rgb), texture.pyramid(rgb.astype(np.float32))
    assert len(mine) == len(theirs)
    for a, b in zip(mine, theirs):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    uv = rng.random((500, 2)) * 3 - 1
    for wrap in ("repeat", "clamp", "mirror"):
        ours = raster_lookup(rgb, uv, wrap)
        np.testing.assert_allclose(minify.bilinear(mine[0], uv[:, 0], uv[:, 1], wrap), ours, atol=2e-5)


def raster_lookup(rgb, uv, wrap):
    return np.asarray(texture.texture(rgb.astype(np.float32), uv, filter="bilinear", wrap=wrap), np.float64)


def test_the_closed_form_trilinear_is_rasters_at_the_specs_level_of_detail():
    """lambda = log2(max(|(W du/dx, H dv/dx)|, |(W du/dy, H dv/dy)|)), clamped to the pyramid, the
    two levels around it blended: raster's primitive and the closed form, for random derivatives."""
    rng = np.random.default_rng(4)
    rgb = rng.random((32, 64, 3))
    uv = rng.random((2000, 2))
    dx, dy = rng.normal(size=(2, 2000, 2)) * np.exp(rng.uniform(-7, 0, (2, 2000, 1)))
    ours = np.asarray(texture.texture(rgb.astype(np.float32), uv, filter="trilinear", wrap="repeat",
                                      uv_dx=dx, uv_dy=dy), np.float64)
    size = np.array([64.0, 32.0])
    lod = np.log2(np.maximum(np.linalg.norm(dx * size, axis=-1), np.linalg.norm(dy * size, axis=-1)))
    spec = minify.trilinear(minify.pyramid(rgb), lod, uv[:, 0], uv[:, 1], "repeat")
    np.testing.assert_allclose(spec, ours, atol=5e-5)


def test_rasters_level_of_detail_is_the_specs_at_pixel_centres(tmp_path):
    """At 1 spp raster shades the pixel centre: its horizon image is the closed form's at the same
    points (lambda from the exact derivatives, f = 1), pixel by pixel."""
    sc = validate.check_scene(CHECKS["horizon"])
    v = copy.deepcopy(sc)
    v.render.spp = 1
    t = pipeline.render(v).rgb.astype(np.float64)
    c = minify.render(v, 1, n=1, regular=True)[0.0][0]
    lit = c.mean(-1) > 1e-3
    assert np.quantile(np.abs(t - c)[lit] / c[lit], 0.999) < 2e-3


def test_the_closed_form_mip_map_at_level_0_is_mitsubas_pixel_average_near_the_camera():
    sc = validate.check_scene(CHECKS["horizon"])
    ref, names, _ = compare.read(store.reference(CHECKS["horizon"], sc))
    bands = compare.distance_bands(ref, names, 4)
    truth = minify.render(sc, 4)[-math.inf][0]
    r = ref[..., :3].astype(np.float64)
    for b in (0, 1):           # 64 points a pixel resolve its squares there
        m = bands == b
        assert abs(truth[m].mean() / r[m].mean() - 1) < 1e-3
        assert np.abs(truth - r)[m].mean() / r[m].mean() < 0.03


MIP_MISTAKES = {           # mistake -> the rows that must fail
    "mip: lambda one level too coarse": "contrast",
    "mip: lambda one level too fine": "contrast",
    "mip: always the coarsest level": "contrast",
    "mip: none (bilinear at level 0)": "contrast",
    "mip: nearest texel of level 0": "contrast",
    "resolve: box filter / (spp + 1)": "mean",
}


@pytest.mark.parametrize("what", sorted(MIP_MISTAKES))
def test_a_mip_map_mistake_fails_horizon(what):
    with mistake(what):
        passed, bad = judged(CHECKS["horizon"])
    assert not passed and any(MIP_MISTAKES[what] in m for _, m, _ in bad), bad


def test_horizon_passes_raster_by_contrast_and_band_means():
    (o,) = validate.run([CHECKS["horizon"]])
    assert o.passed, [(r.metric, r.value, r.threshold) for r in o.rows if r.passed is False]
    rows = [r for r in o.rows if "contrast kept" in r.metric]
    assert len(rows) == 4 and all(r.passed for r in rows)
    # the band means' error bar is the closed form's mip-map error, which no mistake of raster's changes
    assert any("closed form's mip-map error" in r.metric for r in o.rows)
