"""Every scene in scenes/ renders (small) to finite, non-empty images; raster info explains each;
user shader programs load from the scene's folder."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from raster import pipeline, scene

SCENES = sorted((Path(__file__).resolve().parents[1] / "scenes").glob("*.toml"))


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_scene_renders_finite_and_visible(path):
    sc = scene.override(scene.load(path), width=48, height=32, spp=1)
    img = pipeline.render(sc)
    assert np.isfinite(img.rgb).all() and (img.rgb >= 0).all()
    assert img.alpha.sum() > 20 and img.rgb.max() > 0.01


def _sections(out: str) -> dict:
    """raster info's output split into its sections: {title: [effect lines]}."""
    sections, current = {}, None
    for line in out.splitlines()[1:]:
        if not line.startswith("  "):
            current = line.rstrip(":").split(" (")[0]
            sections[current] = []
        else:
            sections[current].append(line.strip())
    return sections


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_info_explains_the_scene(path, capsys):
    """Every effect sits in exactly one section, and the shading frequency the scene uses is simulated."""
    assert main(["info", str(path)]) == 0
    sec = _sections(capsys.readouterr().out)
    assert set(sec) <= {"simulated", "not simulated", "unknown"} and sec.get("simulated")
    lines = [l for rows in sec.values() for l in rows]
    names = [l.split("  ")[0] for l in lines]
    assert len(names) == len(set(names)) and any(n.startswith("point lights") for n in names)
    sc = scene.load(path)
    for freq in {sc.shading_of(o) for o in sc.objects}:
        assert any(l.startswith(f"{freq} shading") for l in sec["simulated"]), freq


def test_info_with_a_user_shader_says_what_it_cannot_know(capsys):
    """toon.toml's shader is user code: the terms the scene offers are unknown, not listed as simulated."""
    path = Path(__file__).resolve().parents[1] / "scenes" / "toon.toml"
    assert main(["info", str(path)]) == 0
    sec = _sections(capsys.readouterr().out)
    unknown = " ".join(sec.get("unknown", []))
    assert "diffuse term" in unknown and "user code" in unknown
    assert not any(l.startswith(("diffuse term", "specular term", "ambient term")) for l in sec["simulated"])


def test_info_says_why_a_term_is_off(capsys, tmp_path):
    p = tmp_path / "d.toml"
    p.write_text('[[lights]]\ntype = "point"\nposition = [0, 2, 0]\n[[objects]]\nshape = "sphere"\n'
                 '[objects.material]\nkd = 0.5\nks = 0.0\n')
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    simulated, not_simulated = out.split("not simulated:")
    assert "diffuse term" in simulated and "objects[0]" in simulated
    assert "specular term" in not_simulated and "no object has k_s > 0" in not_simulated
    assert "ambient term" in not_simulated and "no ambient light" in not_simulated
    assert "texture fetch" in not_simulated


def test_user_shader_runs_once_per_fragment(tmp_path):
    (tmp_path / "mine.py").write_text(
        "def flat_red(frag, mat, lights):\n"
        "    return type(frag.position)(1.0, 0.0, 0.0) + 0 * frag.depth\n")
    p = tmp_path / "s.toml"
    p.write_text('[render]\nspp = 1\nshader = "mine:flat_red"\n[film]\nwidth = 16\nheight = 16\n'
                 '[[objects]]\nshape = "sphere"\n')
    img = pipeline.render(scene.load(p))
    covered = img.alpha > 0
    assert covered.sum() > 10
    assert (img.rgb[covered] == [1, 0, 0]).all() and (img.rgb[~covered] == 0).all()


def test_builtin_normal_and_depth_shaders(tmp_path):
    base = dict(film={"width": 24, "height": 24})
    from conftest import make_scene
    sc = make_scene([{"shape": "sphere"}], render={"spp": 1, "shader": "normal"}, **base)
    img = pipeline.render(sc, aovs=("normal",))
    m = img.alpha > 0
    np.testing.assert_allclose(img.rgb[m], 0.5 * (img.aovs["normal"][m] + 1), atol=1e-6)
    sc = make_scene([{"shape": "sphere"}], render={"spp": 1, "shader": "depth"}, **base)
    img = pipeline.render(sc, aovs=("position",))
    assert (img.rgb[m][:, 0] > 1.0).all() and (img.rgb[m][:, 0] < img.z[m] + 1e-5).all()


@pytest.mark.parametrize("shader,message", [("nope", "unknown shader 'nope'"),
                                            ("missing:fn", "shader module 'missing' not found"),
                                            ("mine:absent", "has no function 'absent'"),
                                            ("broken:fn", "failed to import (ZeroDivisionError")])
def test_shader_errors_are_one_line(tmp_path, capsys, shader, message):
    (tmp_path / "mine.py").write_text("def f(frag, mat, lights):\n    return frag.normal\n")
    (tmp_path / "broken.py").write_text("x = 1 / 0\n")
    p = tmp_path / "s.toml"
    p.write_text(f'[render]\nshader = "{shader}"\n[[objects]]\nshape = "sphere"\n')
    assert main(["render", str(p), "-o", str(tmp_path / "o.exr")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "[render] shader" in err[0]
    assert not (tmp_path / "o.exr").exists()
