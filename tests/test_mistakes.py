"""The catalogue of mistakes (references/mistakes.py), its scoring and the diagnosis of failing checks
(references/score.py), the grade table per lecture topic and validate's one line per check."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from cli.main import _check_lines, main
from raster import pipeline
from references import diagnosis, mistakes as M, score, store, topics, validate

CHECKS = {p.stem: p for p in store.check_scenes()}


def _scene(name, spp=None):
    sc = validate.check_scene(CHECKS[name])
    if spp:
        sc.render.spp = spp
    return sc


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    """Each test renders afresh (a cache from another version of the code could hide a regression)."""
    monkeypatch.setenv("RASTER_MISTAKES_CACHE", str(tmp_path / "cache"))


def test_the_catalogue_covers_every_stage_with_at_least_24_mistakes():
    assert len(M.CATALOGUE) >= 24 and len(M.BY_ID) == len(M.CATALOGUE)
    assert {m.stage for m in M.CATALOGUE} == set(M.STAGES)
    for m in M.CATALOGUE:
        assert m.topics and set(m.topics) <= set(M.TOPICS), m.id
        assert m.how in ("shader", "scene", "patch") and m.says.strip(), m.id
    assert all(validate.check_scene(p).check.get("topics") for p in CHECKS.values())


def test_the_lecture_shader_with_no_knob_turned_is_the_builtin():
    """Every shader mistake is one knob of references.mistakes.lecture: untouched, it renders the built-in's image
    (so a mistake's image differs from the correct one by that knob alone)."""
    from raster import shade
    sc = _scene("spot", 4)
    ref = pipeline.render(sc).rgb
    fn = lambda f, m, l: M.lecture(f, m, l)
    assert np.allclose(pipeline.render(sc, shader=fn).rgb, ref, rtol=1e-5, atol=1e-6)
    assert shade.SHADERS["blinn_phong"] is shade.blinn_phong


def test_a_mistake_is_undone_when_it_ends():
    from raster import clip, depth, resolve, setup, shade, texture, vertex
    now = lambda: (shade.SHADERS["blinn_phong"], resolve.box, vertex.perspective, setup.viewport, depth.FROZEN_PASS,
                   clip.FROZEN_CLIP, clip.FROZEN_CULL, setup.FROZEN_TABLES, clip.clip_planes, texture.read_linear,
                   texture.Texture.fetch)
    before = now()
    sc = _scene("spot", 4)
    for m in M.CATALOGUE:
        with M.active(m, sc):
            pass
    assert before == now()


@pytest.mark.parametrize("mid,check", [("phong-reflect", "highlight_p10"), ("falloff-r", "falloff_above"),
                                       ("srgb-not-decoded", "spot")])
def test_a_few_mistakes_fail_a_check_in_both_settings(mid, check):
    for setting in score.SETTINGS:
        r = score.judge_mistake(M.BY_ID[mid], CHECKS[check], setting, cache=False)
        assert r["caught"] and r["failing"], (setting, r)


def _stored():
    return json.loads(diagnosis.DATA.read_text())


def test_the_stored_scoring_covers_the_catalogue_and_the_checks():
    """docs/data/mistakes.json (docs/power.md's table, the diagnosis's candidates) was scored on every check
    and every mistake of today's catalogue: a new check or mistake means `raster mistakes --json` again."""
    data = _stored()
    assert sorted(data["checks"]) == sorted(CHECKS)
    assert [m["id"] for m in data["mistakes"]] == [m.id for m in M.CATALOGUE]
    for s in score.SETTINGS:
        assert set(data["results"][s]) == {M.NONE.id} | {m.id for m in M.CATALOGUE}, s
        assert not data["baseline"][s], f"the correct renderer fails {data['baseline'][s]} in the {s} setting"


def _cost(name: str) -> float:
    sc = validate.check_scene(CHECKS[name])
    return sc.film.width * sc.film.height * sc.render.spp


@pytest.mark.slow
@pytest.mark.parametrize("m", [m for m in M.CATALOGUE if not m.equivalent], ids=lambda m: m.id)
def test_every_mistake_fails_a_check_in_both_settings(m):
    """The catalogue's promise: each counted mistake fails at least one check in validate and in suite run at
    16 spp, judged afresh here. The stored scoring only orders the checks tried (those it says catch the
    mistake first, cheapest first), so a stale file cannot make a mistake pass for caught."""
    data = _stored()
    for setting in score.SETTINGS:
        said = [c for c, r in data["results"][setting].get(m.id, {}).items() if r.get("caught") and c in CHECKS]
        order = sorted(said, key=_cost) + sorted((c for c in CHECKS if c not in said), key=_cost)
        caught = next((c for c in order if score.judge_mistake(m, CHECKS[c], setting)["caught"]), None)
        if caught is None and m.id in M.NO_CHECK_YET:
            pytest.xfail(f"no check sees {m.id} yet: {M.NO_CHECK_YET[m.id]}")
        assert caught, f"{m.id}: no check fails in the {setting} setting"


def test_the_correct_renderer_is_caught_by_nothing():
    """The scoring's control: no mistake, every check passes (here in the suite setting, the cheaper one)."""
    for name in ("falloff_above", "highlight_p10", "spot"):
        assert not score.judge_mistake(M.NONE, CHECKS[name], "suite", cache=False)["caught"], name


def _planted(mid, check, setting):
    sc = _scene(check)
    with M.active(M.BY_ID[mid], copy.deepcopy(sc)) as s2:
        if setting == "suite":
            s2.render.spp = score.SUITE_SPP
        img = pipeline.render(s2).rgb.astype(np.float64)
    return sc, img


@pytest.mark.slow
@pytest.mark.parametrize("mid,check,setting", [("phong-reflect", "highlight_p10", "validate"),
                                               ("falloff-r", "falloff_above", "suite"),
                                               ("srgb-not-decoded", "spot", "suite")])
def test_the_diagnosis_names_the_planted_mistake(mid, check, setting):
    sc, img = _planted(mid, check, setting)
    spp = sc.render.spp if setting == "validate" else score.SUITE_SPP
    sentence, ids = diagnosis.diagnose(sc, img, store.reference(CHECKS[check], sc), setting, spp)
    assert ids and ids[0] == mid and sentence.startswith(M.BY_ID[mid].says), (sentence, ids)


@pytest.mark.slow
def test_the_diagnosis_says_none_fits_for_a_gain_error():
    sc = _scene("falloff_above")
    img = pipeline.render(sc).rgb.astype(np.float64) * 1.03
    sentence, ids = diagnosis.diagnose(sc, img, store.reference(CHECKS["falloff_above"], sc), "validate",
                                   sc.render.spp)
    assert ids == [] and sentence.startswith("no mistake of the catalogue fits"), sentence


def _outcome(name, passed, topics, diagnosis=""):
    rows = [validate.Row(name, "pixels: max |z|", 1.0 if passed else 99.0, "|z| <= 6", passed),
            validate.Row(name, "bias R lit", 0.1 if passed else 9.0, "|z| <= 4", passed)]
    return validate.Outcome(name, rows, {}, passed, "", topics=topics, diagnosis=diagnosis)


def test_the_grade_table_counts_checks_per_topic():
    outs = [_outcome("a", True, ["diffuse", "specular"]), _outcome("b", False, ["specular"], "it matches X"),
            _outcome("c", False, ["diffuse"], "it matches Y")]
    g = {x["topic"]: x for x in topics.grades(outs)}
    assert (g["diffuse"]["passed"], g["diffuse"]["checks"]) == (1, 2)
    assert (g["specular"]["passed"], g["specular"]["checks"]) == (1, 2)
    assert g["specular"]["failing"] == [{"check": "b", "diagnosis": "it matches X"}]
    assert g["ambient"]["checks"] == 0 and list(g) == list(M.TOPICS)


def test_one_line_per_check_with_the_diagnosis():
    outs = [_outcome("cosine_00", True, []), _outcome("spot", False, [], "the texture is upside down")]
    lines = _check_lines(outs).splitlines()
    assert len(lines) == 2
    assert lines[0].split() == ["cosine_00", "pass"]
    assert lines[1].split()[:4] == ["spot", "FAIL", "(2", "tests):"] and lines[1].endswith("the texture is upside down")


def test_validate_takes_check_names_prints_a_line_per_check_and_grades(tmp_path, capsys):
    out_json = tmp_path / "v.json"
    assert main(["validate", "cosine_30", "--report", str(tmp_path / "r"), "--json", str(out_json)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("1 of 1 checks pass")
    assert out[1].split() == ["cosine_30", "pass"]
    assert "metric" not in "\n".join(out)                          # the detail table only under -v
    data = json.loads(out_json.read_text())
    g = {x["topic"]: x for x in data["grades"]}
    assert (g["diffuse"]["passed"], g["diffuse"]["checks"]) == (1, 1) and data["topics"]["cosine_30"]
    page = (tmp_path / "r" / "index.html").read_text()
    assert "id='grades'" in page and "diffuse and the falloff" in page
    assert main(["validate", "no_such_check", "--report", str(tmp_path / "r2")]) == 2


def test_validate_verbose_prints_the_table(tmp_path, capsys):
    assert main(["validate", "-v", "cosine_30", "--report", str(tmp_path / "r")]) == 0
    assert "pixels: max |z|" in capsys.readouterr().out


@pytest.mark.slow
def test_a_planted_mistake_is_diagnosed_by_validate(tmp_path, capsys, monkeypatch):
    """raster validate with 1/r falloff in the shader: the check fails, and its line names the mistake."""
    m = M.BY_ID["falloff-r"]
    import contextlib
    stack = contextlib.ExitStack()
    m.make(stack, None if m.how != "shader" else _scene("falloff_above"))
    try:
        code = main(["validate", "falloff_above", "--report", str(tmp_path / "r")])
    finally:
        stack.close()
    out = capsys.readouterr().out
    assert code == 1 and m.says in out, out


@pytest.mark.slow
def test_suite_run_by_name_names_the_mistake_of_a_foreign_image(tmp_path, capsys):
    """A 'renderer' that hands in raster's image of falloff_above with 1/r falloff at 16 spp: suite run, given the
    check by name, fails it and its line names the mistake; --json has the diagnosis and the grades."""
    from raster.image import write_channels
    _, img = _planted("falloff-r", "falloff_above", "suite")
    pre = tmp_path / "pre.exr"
    write_channels(pre, np.ascontiguousarray(img, np.float32), ["R", "G", "B"])
    code = main(["suite", "run", "falloff_above", "--renderer", f"cp {pre} {{out}} # {{scene}}",
                 "--report", str(tmp_path / "r"), "--json", str(tmp_path / "s.json")])
    out = capsys.readouterr().out
    assert code == 1 and M.BY_ID["falloff-r"].says in out, out
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["diagnoses"]["falloff_above"].startswith(M.BY_ID["falloff-r"].says)
    g = {x["topic"]: x for x in data["grades"]}
    assert (g["diffuse"]["passed"], g["diffuse"]["checks"]) == (0, 1)


def test_the_mistakes_command_lists_scores_and_filters(tmp_path, capsys):
    assert main(["mistakes", "--list"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == len(M.CATALOGUE)
    out = tmp_path / "m.json"
    assert main(["mistakes", "--mistake", "phong-reflect", "--check", "highlight_p10", "--setting", "suite",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["scores"]["suite"] == {"caught": 1, "counted": 1, "missed": []}
    assert data["results"]["suite"]["phong-reflect"]["highlight_p10"]["caught"]
    assert "| phong-reflect | shading |" in capsys.readouterr().out
    assert main(["mistakes", "--mistake", "no-such-mistake"]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("bug,check,mid", [("reflect", "highlight_p100", "phong-reflect"),
                                           ("no-falloff", "falloff_above", "no-falloff")])
def test_a_foreign_renderers_planted_bug_is_named(bug, check, mid, tmp_path):
    """An independent renderer (examples/gl_renderer.py, OpenGL on llvmpipe) with one of its planted bugs: suite
    run's diagnosis names the catalogue's mistake, though raster rendered the catalogue's image, not GL."""
    import sys
    from test_suite import needs_gl
    from references import suite
    needs_gl()
    from pathlib import Path
    example = Path(__file__).resolve().parents[1] / "examples" / "gl_renderer.py"
    gl = f"{sys.executable} {example} --bug {bug} {{scene}} {{out}}"
    sc = validate.check_scene(CHECKS[check])
    o = suite.run(gl, [CHECKS[check]], folder=tmp_path)[0]
    assert not o.passed
    diagnosis.annotate([o], {check: sc}, {check: store.reference(CHECKS[check], sc)}, "suite")
    assert o.diagnosis.startswith(M.BY_ID[mid].says), o.diagnosis
