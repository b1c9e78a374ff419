"""The mutation suite: one value of a check scene edited (never its reference), and the check must
fail, by `raster validate`'s statistics and by `raster compare`'s. It covers every check and every
parameter of the harness-power list the check can see; the ones it cannot are skipped with the
reason, decided from the scene and its reference (references/power.py), and not counted.
`raster power --out docs/power.md` measures, besides, the smallest error of each that still fails."""
from __future__ import annotations

import pytest

from cli.main import main
from references import power, store

CHECKS = store.check_scenes()
_JUDGES: dict = {}


def judge(path):
    if path not in _JUDGES:
        _JUDGES[path] = power.Judge(path)
    return _JUDGES[path]


def _cases():
    """Every mutation a check can see (those it cannot are not tests: their reasons are checked
    below): one of every second check's in the quick tier (the i-th check's i-th, so that they differ
    in kind), the rest in the full tier."""
    out = []
    for i, p in enumerate(CHECKS):
        seen = [m for m in judge(p).mutations() if m.skip is None]
        for k, m in enumerate(seen):
            out.append(pytest.param(p, m.label, id=f"{p.stem}: {m.label}",
                                    marks=[] if i % 2 == 0 and k == i % len(seen) else [pytest.mark.slow]))
    return out


@pytest.mark.parametrize("path,label", _cases())
def test_the_check_catches_the_mutation(path, label):
    j = judge(path)
    (m,) = [m for m in j.mutations() if m.label == label]
    why = j.unseen(m)
    if why:
        pytest.skip(f"cannot show in {path.stem}: {why}")
    v = j.verdicts(m)
    assert not v["validate"] and not v["compare"], f"passed: validate {v['validate']}, compare {v['compare']}"


def test_every_check_has_mutations_it_must_catch_and_says_why_it_skips_the_rest():
    for p in CHECKS:
        ms = judge(p).mutations()
        assert any(m.skip is None for m in ms), p.stem
        assert all(m.skip is None or m.skip.strip() for m in ms)
    kinds = {m.param for p in CHECKS for m in judge(p).mutations() if m.skip is None}
    assert kinds == {"k_d R", "k_d G", "k_d B", "k_s", "p", "intensity", "position", "direction", "I_a", "filter",
                     "shading", "normals", "fov"}


def test_the_command_line_fails_a_mutated_scene(tmp_path, capsys):
    """Through the real commands: raster validate --reference (exit 1) and raster render + raster compare
    (exit 2) on Spot with k_s 2% high; the unmutated scene passes both."""
    j = power.Judge(store.CHECKS / "spot.toml", folder=tmp_path)
    (m,) = [m for m in j.mutations() if m.label == "k_s +2%"]
    mutated = j.write(m)
    assert main(["validate", str(mutated), "--reference", str(j.ref_path), "--report", str(tmp_path / "r")]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out
    for scene_path, code in ((mutated, 2), (store.CHECKS / "spot.toml", 0)):
        exr = tmp_path / f"{scene_path.stem}.exr"
        assert main(["render", str(scene_path), "-o", str(exr)]) == 0
        assert main(["compare", str(exr), str(j.ref_path)]) == code
    assert "FAILURE" in capsys.readouterr().out


@pytest.mark.slow
def test_a_filter_mutation_that_renders_the_same_image_cannot_show():
    """alias at 4096 spp: its samples read level 0 only, so bilinear for trilinear is the same image bit
    for bit (not counted), where nearest differs (counted, and caught)."""
    j = judge(store.CHECKS / "alias.toml")
    by = {m.label: m for m in j.mutations()}
    assert "level 0" in j.unseen(by["filter bilinear"])
    assert j.unseen(by["filter nearest"]) is None
    assert not any(v for k, v in j.verdicts(by["filter nearest"]).items() if k != "reasons")
