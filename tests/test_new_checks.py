"""The lecture's topics on every check, the checks of issue 35 (occlusion, several lights, a magnified
texture) and the edge rule that knows the sample count.

The oracles: Mitsuba's references (each new check passes raster as it is), and mistakes injected into
raster by monkeypatch or by a scene edit (never by a branch in its pipeline), each of which the check
must fail, in raster validate's statistics (the rasterizer converged, its integration error measured)
and as a foreign image at the suite's 16 spp. For the edge rule, a synthetic image whose edge pixels
are binomial coverage fractions: unbiased sampling at m samples passes, an unresolved edge fails.
"""
from __future__ import annotations

import copy
import tomllib

import drjit as dr
import numpy as np
import pytest

from cli.main import main
from raster import compare, depth, pipeline, shade, texture
from references import power, store, suite, tables, validate
from references.topics import TOPICS

CHECKS = {p.stem: p for p in store.check_scenes()}
LECTURE = ["transforms", "coverage", "zbuffer", "perspective", "diffuse", "specular", "frequencies", "normals",
           "texture", "filtering", "ambient"]


# --------------------------------------------------------------------------- topics
def test_every_check_names_its_topics_and_every_topic_is_judged():
    assert list(TOPICS) == LECTURE and all(TOPICS[t] for t in LECTURE)
    named = {}
    for name, p in CHECKS.items():
        topics = validate.check_scene(p).check["topics"]
        assert topics and set(topics) <= set(TOPICS), name
        named[name] = set(topics)
    assert set().union(*named.values()) == set(TOPICS)
    # what the new checks are for
    assert "zbuffer" in named["occlusion"] and "ambient" in named["lights"] and "specular" in named["lights"]
    assert {"texture", "filtering", "ambient"} <= named["magnify"]


def test_an_unknown_topic_is_a_one_line_error_naming_the_file_and_key(tmp_path, capsys):
    text = CHECKS["cosine_00"].read_text().replace('topics = ["transforms", "diffuse"]', 'topics = ["difuse"]')
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    assert main(["validate", str(bad), "--report", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("raster: error")]       # no traceback
    assert "Traceback" not in err and str(bad) in line and "[check] topics" in line and "'difuse'" in line
    bad.write_text(text.replace('["difuse"]', '"diffuse"'))
    assert main(["validate", str(bad), "--report", str(tmp_path / "r")]) == 2
    assert "[check] topics" in capsys.readouterr().err


def test_topics_are_no_part_of_a_references_identity():
    """[check] is not what Mitsuba reads: naming topics leaves every reference up to date."""
    sc = validate.check_scene(CHECKS["spot"])
    other = copy.deepcopy(sc)
    other.check = dict(other.check, topics=["ambient"])
    assert store.identity_hash(store.identity(sc)) == store.identity_hash(store.identity(other))
    assert all(look.state == "ok" for _, look in store.Store().status(list(CHECKS.values())))


# --------------------------------------------------------------------------- the new checks and their mistakes
def _judged(name: str, edit=None) -> tuple[compare.Result, validate.Outcome]:
    """Check ``name`` rendered by raster as it is now (with whatever the caller patched), and with the
    scene edit ``edit(doc)`` applied, against the unmutated scene's reference: (validate's statistics,
    the same image at the suite's 16 spp judged as a foreign one)."""
    j = power.Judge(CHECKS[name])
    sc = j.sc
    if edit is not None:
        sc = validate.check_scene(j.write(power.Mutation("injected", "injected", None, lambda d, s: edit(d))))
    texture._load.cache_clear()           # a patched texture decode must not meet a texture loaded before
    try:
        img, errors = validate.converged(sc)
        res = power.judge_both(sc, img, errors, j.ref, j.names, j.meta)["validate"]
        res.metrics["interior_mean"] = float(np.abs(j.ref[..., :3][~res.edge]).mean())
        low = copy.deepcopy(sc)
        low.render.spp = 16
        rgb = pipeline.render(low).rgb.astype(np.float64)
        foreign = suite._judge(sc, suite.Rendered(rgb, 16, None, None, 0.0), (j.ref, j.names, j.meta), 16,
                               judge_edges=False, highlight=True)
    finally:
        texture._load.cache_clear()
    return res, foreign


def _error(res: compare.Result) -> float:
    """mean |t - r| / mean r over the interior pixels."""
    inner = ~res.edge
    return float(res.error[inner].mean() / max(res.metrics["interior_mean"], 1e-30))


def _margin(res: compare.Result) -> float:
    """The interior pixels' largest |z| over its critical value (> 1 fails)."""
    t = next(t for t in res.tests if t.name == "pixels: max |z|")
    return t.value / float(t.threshold.split("<= ")[1].split()[0])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["occlusion", "lights", "magnify", "clip_wrap", "alias"])
def test_each_new_check_passes_raster_as_it_is(name):
    (out,) = validate.run([CHECKS[name]])
    assert out.passed, out.note
    res, foreign = _judged(name)
    assert res.status <= compare.WARN and foreign.passed, (res.reasons, foreign.note)
    assert _margin(res) < 1


def _edit_material(key, value):
    def edit(d):
        for o in d["objects"]:
            o["material"][key] = value(o["material"]) if callable(value) else value
    return edit


def _scale_ambient(f):
    def edit(d):
        for l in d["lights"]:
            if l["type"] == "ambient":
                l["intensity"] = [f * x for x in l["intensity"]]
    return edit


def _drop_light(kind):
    def edit(d):
        d["lights"] = [l for l in d["lights"] if l["type"] != kind]
    return edit


def _grey_lights(d):
    for l in d["lights"]:
        for k in ("intensity", "irradiance"):
            if k in l:
                l[k] = [sum(l[k]) / 3] * 3


def _patch_texels(mp, shift):
    """Texels.eval reading the texture at (x, y) moved by shift(w, h), in texture coordinates."""
    orig = texture.Texels.eval

    def moved(self, x, y):
        dx, dy = shift(*self.size)
        return orig(self, x + dx, y + dy) if dy is not None else orig(self, x + dx, 1.0 - y)
    mp.setattr(texture.Texels, "eval", moved)


def _no_srgb_decode(mp):
    mp.setattr(texture, "_SRGB8", (np.arange(256, dtype=np.float32) / np.float32(255)).astype(np.float32))


def _ka_times_texture(mp):
    orig = shade.ambient
    mp.setattr(shade, "ambient", lambda frag, mat, lights: orig(frag, mat, lights) * mat.kd)


def _abs_cosine(mp):
    orig = shade.cosine
    mp.setattr(shade, "cosine", lambda frag, l, reach: dr.abs(orig(frag, l, reach)))


def _specular_of_the_first_light_only(mp):
    def shader(frag, mat, lights):
        out = shade.ambient(frag, mat, lights)
        for i, (l, E, reach) in enumerate(shade._incident(frag, lights)):
            n_l = shade.cosine(frag, l, reach)
            out += mat.kd * E * dr.maximum(n_l, 0.0)
            if i == 0:
                lobe = shade.specular_lobe(frag.normal, frag.view, l, mat.p if mat.exponent is None else mat.exponent)
                out += dr.select(n_l > 0, mat.ks * E * lobe, 0.0)
        return out
    mp.setitem(shade.SHADERS, "blinn_phong", shader)


def _depth_key(mp, change):
    """The z-buffer's key of each sample changed by ``change(T, key)`` (traced, not replayed)."""
    orig = depth.plane_key
    mp.setattr(depth, "FROZEN_PASS", False)
    mp.setattr(depth, "FROZEN_DIRECT", False)

    def key(T, p, tri, X, Y, near, far):
        k, ok = orig(T, p, tri, X, Y, near, far)
        return change(T, k), ok
    mp.setattr(depth, "plane_key", key)


def _farthest(T, k):                      # the depth test reversed: the farthest surface kept
    return ((T.UInt64(0xFFFFFFFF) - (k >> 32)) << 32) | (k & T.UInt64(0xFFFFFFFF))


def _depth_16_bits(T, k):                 # depth kept to 16 bits (bfloat16's 7-bit mantissa): ties at the curve
    return k & T.UInt64(0xFFFF0000FFFFFFFF)


# (check, mistake, scene edit, monkeypatch, the smallest interior margin it must have: |z| / critical),
# each margin well below what it gave when measured (docs/validation.md lists those)
MISTAKES = [
    ("magnify", "no sRGB decode of mid-tone texels", None, _no_srgb_decode, 1e3),
    ("magnify", "k_a dropped", _edit_material("ka", [0.0, 0.0, 0.0]), None, 1e3),
    ("magnify", "ambient counted twice", _scale_ambient(2.0), None, 1e3),
    ("magnify", "k_a times the texture", None, _ka_times_texture, 1e3),
    ("magnify", "nearest where the scene says bilinear", _edit_material("filter", "nearest"), None, 1e3),
    ("magnify", "texel centres at i / W (no half-texel offset)", None,
     lambda mp: _patch_texels(mp, lambda w, h: (0.5 / w, 0.5 / h)), 1e3),
    ("magnify", "u off by a tenth of a texel", None, lambda mp: _patch_texels(mp, lambda w, h: (0.1 / w, 0.0)), 1e2),
    ("magnify", "v not flipped", None, lambda mp: _patch_texels(mp, lambda w, h: (0.0, None)), 1e3),
    ("occlusion", "depth test reversed", None, lambda mp: _depth_key(mp, _farthest), 1e3),
    ("lights", "the directional light dropped", _drop_light("directional"), None, 1e3),
    ("lights", "the point light dropped", _drop_light("point"), None, 1e3),
    ("lights", "ambient added once per direct light", _scale_ambient(2.0), None, 1e3),
    ("lights", "light colours dropped", _grey_lights, None, 1e3),
    ("lights", "k_d where k_a belongs", _edit_material("ka", lambda m: m["kd"]), None, 1e3),
    ("lights", "abs(n.l)", None, _abs_cosine, 1e3),
    ("lights", "the specular term of the first light only", None, _specular_of_the_first_light_only, 1e3),
]


@pytest.mark.slow
@pytest.mark.parametrize("name,mistake,edit,patch,margin", MISTAKES, ids=[f"{m[0]}: {m[1]}" for m in MISTAKES])
def test_each_new_check_fails_its_mistakes(name, mistake, edit, patch, margin, monkeypatch):
    if patch is not None:
        patch(monkeypatch)
    res, foreign = _judged(name, edit)
    print(f"\n| {name} | {mistake} | {_margin(res):.2g} | {100 * _error(res):.2g}% |")   # docs/validation.md's table
    assert res.status == compare.FAIL and _margin(res) > margin, (mistake, _margin(res))
    assert not foreign.passed, mistake


@pytest.mark.slow
def test_the_occlusion_check_judges_the_intersection_curve(monkeypatch):
    """A z-buffer of 16 bits keeps the interior (one surface in front by far) and moves the sphere's
    intersection with the floor: only the edge tests see it, and they fail."""
    _depth_key(monkeypatch, _depth_16_bits)
    res, _ = _judged("occlusion")
    bad = [t for t in res.tests if not t.passed]
    assert bad and all(t.family in ("edges", "bias", "excess") and ("edges" in t.name) for t in bad), bad
    assert _margin(res) < 1


def test_the_magnified_texture_is_mid_tone_and_magnified():
    """The mosaic's codes are mid-tones (a missing decode changes every one) and each texel covers
    several pixels (nearest and bilinear differ across the interior)."""
    sc = validate.check_scene(CHECKS["magnify"])
    from raster import image
    codes = np.rint(image.read(sc.objects[0].material.texture)[0][..., :3] * 255)
    assert codes.min() >= 48 and codes.max() <= 207 and codes.shape[:2] == (8, 8)
    assert sc.objects[0].material.filter == "bilinear"
    assert tomllib.loads(CHECKS["magnify"].read_text())["objects"][0]["material"]["texture"].endswith("mosaic.png")


def _pixel_size(sc, depth: float) -> float:
    """The world size of a pixel at this view depth (the camera's vertical field of view)."""
    return 2 * depth * np.tan(np.radians(sc.camera.fov) / 2) / sc.film.height


def test_the_clip_card_lies_where_opengl_and_direct3d_clip_apart():
    """clip_wrap's card is past the near plane but in front of 2 n f / (n + f), where GL's clip z turns
    negative; its edges are off the pixel grid's axes (a regular grid quantises an axis-aligned edge the
    same way all along it); the quad's UVs leave [0, 1] under repeat; its diagonal runs through the film's
    centre at 45 degrees (on a sample of every regular grid's pixels along it)."""
    sc = validate.check_scene(CHECKS["clip_wrap"])
    quad, card = sc.objects
    eye, target = np.array(sc.camera.eye), np.array(sc.camera.target)
    view = (target - eye) / np.linalg.norm(target - eye)
    depth_ = float((np.array(card.translate) - eye) @ view)
    n, f = sc.camera.near, sc.camera.far
    assert n < depth_ < 2 * n * f / (n + f)
    assert card.rotate[2] % 90 != 0
    from raster import geometry
    m = geometry.object_mesh(quad)
    assert m.uv.min() < 0 and m.uv.max() > 1 and quad.material.wrap == "repeat"
    diagonal = m.positions[m.faces[0]][[0, 2]]                     # the edge both triangles share
    assert np.allclose(diagonal[:, 0], diagonal[:, 1]) and np.allclose(diagonal.sum(0), 0)
    assert sc.film.width == sc.film.height and np.allclose(eye[:2], 0) and np.allclose(target[:2], 0)
    half = float(np.abs(m.positions[:, 0]).max())
    assert half > np.linalg.norm(eye) * np.tan(np.radians(sc.camera.fov) / 2)   # the quad fills the film


def test_the_alias_board_aliases_at_16_samples_and_resolves_at_the_checks_own():
    """alias's texels are 0.15 pixels wide (a board period of 0.3 pixels beats against the 16-sample
    pattern: numpy over D3D's pattern gives 2.6 times an unbiased renderer's variance at 0.14 to 0.17);
    at 16 spp a sample's footprint (1/4 pixel) reads levels 0 and 1, and level 1 of one-texel squares
    is their mean; at the check's spp the samples are under half a texel apart."""
    sc = validate.check_scene(CHECKS["alias"])
    (plane,) = sc.objects
    from raster import image
    tex = image.read(plane.material.texture)[0]
    assert tex.shape[:2] == (512, 512) and set(np.unique(tex[..., 0])) == {0.0, 1.0}
    assert (tex[::2, ::2, 0] == tex[1::2, 1::2, 0]).all() and (tex[::2, ::2, 0] != tex[1::2, ::2, 0]).all()
    texel = plane.size / 512 / _pixel_size(sc, float(np.linalg.norm(sc.camera.eye)))
    assert 0.14 < texel < 0.17
    lam16 = np.log2((1 / 4) / texel)
    assert 0 < lam16 < 1 and plane.material.filter == "trilinear"
    assert 1 / np.sqrt(sc.render.spp) < texel / 2
    assert plane.size / 2 > np.linalg.norm(sc.camera.eye) * np.tan(np.radians(sc.camera.fov) / 2)


# --------------------------------------------------------------------------- the edge rule knows m
def _edge_image(rng, m: int, how: str, n: int = 48):
    """A reference with an interior half (uniform) and an edge half (cut pixels: a boundary of contrast
    1 covering a random fraction f of each), and a test image of it: ``how`` = "unbiased" (m random
    samples: binomial(m, f) / m) or "unresolved" (one sample at the centre: f > 1/2)."""
    f = rng.uniform(0.02, 0.98, (n, n))
    f[: n // 2] = 0.5                       # interior: uniform grey 0.5
    edge = np.zeros((n, n), bool)
    edge[n // 2 + 1:] = True
    value = np.where(edge, f, 0.5)
    spread = np.where(edge, np.sqrt(f * (1 - f)), 0.0)
    se = np.full((n, n), 1e-4)
    ref = np.stack([value] * 3 + [np.ones((n, n))] + [se] * 3 + [spread] * 3 + [np.zeros((n, n))] * 2 +
                   [np.ones((n, n)), np.where(edge, 1.0, 0.0)], -1).astype(np.float32)
    if how == "unbiased":
        t = np.where(edge, rng.binomial(m, f) / m, 0.5)
    else:
        t = np.where(edge, (f > 0.5).astype(float), 0.5)
    return np.stack([t] * 3, -1).astype(np.float32), ref


def _edges_past(t, ref, m) -> compare.Test:
    res = compare.compare(t, list("RGB"), ref, store.CHANNELS, compare.Options(),
                          {"raster:batches": 64, "raster:spp": 64}, test_meta={"raster:spp": m})
    return next(x for x in res.tests if x.name.startswith("edges past"))


def test_the_edge_limit_is_derived_from_the_samples_per_pixel():
    rng = np.random.default_rng(4)
    for m in (4, 16, 64):
        t, ref = _edge_image(rng, m, "unbiased")
        past = _edges_past(t, ref, m)
        assert past.passed and past.value < 0.02, (m, past)
        assert f"sqrt({m})" in past.threshold
    # the fixed limit alone (m taken as huge) fails an unbiased 16-spp image: the finding
    t, ref = _edge_image(rng, 16, "unbiased")
    assert not _edges_past(t, ref, 1 << 20).passed
    # an unresolved edge said to hold 16 samples fails; said to hold one, it is one sample's noise
    t, ref = _edge_image(rng, 16, "unresolved")
    assert not _edges_past(t, ref, 16).passed
    res = compare.compare(t, list("RGB"), ref, store.CHANNELS, compare.Options(),
                          {"raster:batches": 64, "raster:spp": 64}, test_meta={"raster:spp": 16})
    assert any(x.family == "excess" and "edges" in x.name and not x.passed for x in res.tests)
    assert _edges_past(t, ref, 1).passed


def test_one_sample_on_a_sliver_is_no_edge_failure():
    """A corner pixel a boundary covers by f = 1/2000: an unbiased 16-sample renderer's one hit there
    (probability 16 f) moves it by 1/16, |z| = 11 under the normal's s^2 / m. The sample's own quantum
    (the contrast / m) is in an edge pixel's sigma: that passes, and an unresolved edge still fails."""
    rng = np.random.default_rng(5)
    t, ref = _edge_image(rng, 16, "unbiased")
    ref[-1, 5, :3], ref[-1, 5, 7:10] = 0.0005, np.sqrt(0.0005 * 0.9995)
    t[-1, 5] = 1 / 16
    res = compare.compare(t, list("RGB"), ref, store.CHANNELS, compare.Options(),
                          {"raster:batches": 64, "raster:spp": 64}, test_meta={"raster:spp": 16})
    edges = next(x for x in res.tests if x.name == "edges: max |z|")
    assert edges.passed, edges                       # 11.1 without the quantum
    t, ref = _edge_image(rng, 16, "unresolved")
    res = compare.compare(t, list("RGB"), ref, store.CHANNELS, compare.Options(),
                          {"raster:batches": 64, "raster:spp": 64}, test_meta={"raster:spp": 16})
    assert res.status > compare.WARN


@pytest.mark.slow
def test_an_unbiased_16_spp_renderer_passes_the_checkerboard_with_judge_edges(tmp_path):
    """Mitsuba with the independent sampler at the export's 16 spp: 0.3 of its edge pixels were past
    the fixed limit (0.1) before the limit knew m."""
    import sys
    from pathlib import Path
    mitsuba = f"{sys.executable} {Path(__file__).resolve().parents[1] / 'examples' / 'mitsuba_renderer.py'}"
    (o,) = suite.run(f"{mitsuba} --spp 16 {{scene}} {{out}}", [CHECKS["checkerboard"]], folder=tmp_path,
                     judge_edges=True)
    assert o.passed, o.note
    row = next(r for r in o.rows if r.metric.startswith("edges past"))
    assert row.passed and row.value < 0.02
