"""Fuzzed input: mutated scene files, truncated meshes and images. Every case renders or fails with
exit code 2 and one line: never a traceback, never a partial output file.

The full tier tries 10,000 cases: seeds 0..199 in the quick tier, 200..9,999 in the slow test (about
8 minutes on this project's 2-core machine; CI runs it). RASTER_FUZZ_CASES=N changes the full count,
and a failure names its seed.
"""
from __future__ import annotations

import copy
import json
import math
import os
import random
import shutil
from pathlib import Path

import numpy as np
import pytest

from cli.main import main

ROOT = Path(__file__).resolve().parents[1]
CASES = int(os.environ.get("RASTER_FUZZ_CASES", "10000"))
QUICK = min(200, CASES)           # the quick tier's seeds; the slow test runs the rest

BASE = {
    "camera": {"eye": [2.5, 1.0, -2.0], "target": [0.0, 0.1, 0.15], "up": [0.0, 1.0, 0.0], "fov": 38.0,
               "near": 0.1, "far": 100.0},
    "film": {"width": 16, "height": 12},
    "render": {"spp": 1, "shading": "phong", "backend": "llvm", "cull_backfaces": False},
    "lights": [{"type": "point", "position": [3.0, 4.0, -1.0], "intensity": [30.0, 30.0, 30.0]},
               {"type": "directional", "direction": [0.0, -1.0, 0.0], "irradiance": [1.0, 1.0, 1.0]},
               {"type": "ambient", "intensity": [0.1, 0.1, 0.1]}],
    "objects": [{"mesh": "spot.obj", "material": {"texture": "spot.png", "ks": [0.2, 0.2, 0.2], "p": 32.0}},
                {"shape": "sphere", "subdivisions": 1, "translate": [0.0, -1.0, 0.0], "scale": 0.5,
                 "material": {"kd": [0.5, 0.5, 0.5]}}],
}

WEIRD = ["", "ü†f-8 ☃", "\x00", "nan", "-1", "1e400", True, False, 0, -1, 2 ** 63 - 1, -2 ** 63, 1e300, -1e300,
         math.inf, -math.inf, math.nan, 1e-320, 0.5, [], [1], [1, 2, 3, 4], ["a", "b", "c"], [[1, 2, 3]], {},
         {"x": 1}, {"a": {"b": {"c": {"d": {"e": [1, {"f": 2}]}}}}}, "sphere", "phong", "assets/none.obj"]


def toml(v) -> str:
    """A value as TOML (inline tables throughout, which any document can be written as)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml(x) for x in v) + "]"
    return "{" + ", ".join(f"{toml_string(str(k))} = {toml(x)}" for k, x in v.items()) + "}"


def toml_string(v: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped, everything else as it
    is (json.dumps spells a character past U+FFFF as a surrogate pair, which TOML rejects)."""
    out = []
    for ch in v:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def document(d: dict) -> str:
    return "\n".join(f"{toml_string(str(k))} = {toml(v)}" for k, v in d.items()) + "\n"


def paths(d, prefix=()):
    yield prefix
    if isinstance(d, dict):
        for k, v in d.items():
            yield from paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from paths(v, prefix + (i,))


def mutate(rng: random.Random, d: dict) -> dict:
    d = json.loads(json.dumps(d))
    for _ in range(rng.randint(1, 3)):
        p = rng.choice([p for p in paths(d) if p])
        parent = d
        for k in p[:-1]:
            parent = parent[k]
        op = rng.random()
        if op < 0.25 and isinstance(parent, dict):
            del parent[p[-1]]                                       # a missing key
        elif op < 0.35 and isinstance(parent, dict):
            parent[rng.choice(["fvo", "ümlaut", "x" * 300, "shape", "mesh"])] = copy.deepcopy(rng.choice(WEIRD))
        else:
            parent[p[-1]] = copy.deepcopy(rng.choice(WEIRD))        # a wrong type or an extreme value
    return d


def setup_assets(tmp: Path, rng: random.Random):
    obj = (ROOT / "scenes" / "assets" / "spot_triangulated.obj").read_bytes()
    png = (ROOT / "scenes" / "assets" / "spot_texture.png").read_bytes()
    if rng.random() < 0.2:
        obj = obj[: rng.randint(0, len(obj))]                       # a truncated mesh
    if rng.random() < 0.2:
        png = png[: rng.randint(0, len(png))]                       # a truncated image
    if rng.random() < 0.05:
        obj = bytes(rng.randrange(256) for _ in range(2000))        # garbage
    (tmp / "spot.obj").write_bytes(obj)
    (tmp / "spot.png").write_bytes(png)


# A user shader's body that raises (or returns what is not a colour): the user's error, exit 2
# naming the shader's file and line, never exit 70 (issue 36)
RAISING = ["return frag.no_such_field", "return 1 / 0", "raise ValueError('mine')", "return None",
           "return 'red'", "return [frag.position] * 7", "return mat.kd + lights", "import no_such_module"]


def families(rng: random.Random, d: dict, tmp: Path, monkeypatch, pick: str | None = None) -> tuple[dict, str]:
    """Issue 36's families, each in about one case in a hundred: a texture declaring a huge image
    (a valid PNG of up to 30000 x 30000 texels in a few MB; the memory guard must refuse it from its
    header), values nested hundreds deep, an output name too long for the file system, a user
    shader that raises. Returns the document and the output's name. ``pick``: that family, always."""
    out = "o.exr"
    x = rng.random()
    if pick is not None:
        x = {"huge": 0.005, "deep": 0.015, "long": 0.025, "shader": 0.035}[pick]
    if x < 0.01:
        from test_hostile import huge_png
        w, h = rng.choice([(30000, 30000), (16384, 16384), (65535, 8192), (8192, 65535)])
        huge_png(tmp / "spot.png", w, h)
        monkeypatch.setenv("RASTER_MEMORY_LIMIT", "1G")
    elif x < 0.02:
        deep = 1
        for _ in range(rng.randint(100, 3000)):
            deep = [deep] if rng.random() < 0.5 else {"k": deep}
        p = rng.choice([p for p in paths(d) if p])
        parent = d
        for k in p[:-1]:
            parent = parent[k]
        parent[p[-1]] = deep
    elif x < 0.03:
        out = "o" * rng.randint(250, 400) + rng.choice([".exr", ".png"])
    elif x < 0.04:
        (tmp / "user.py").write_text(f"def shade(frag, mat, lights):\n    {rng.choice(RAISING)}\n")
        d.setdefault("render", {})["shader"] = "user:shade"
    return d, out


def one_case(seed: int, tmp: Path, capsys, monkeypatch=None) -> None:
    rng = random.Random(seed)
    for f in tmp.iterdir():
        f.unlink()
    setup_assets(tmp, rng)
    doc = mutate(rng, BASE) if rng.random() < 0.85 else json.loads(json.dumps(BASE))
    doc, out_name = families(rng, doc, tmp, monkeypatch or pytest.MonkeyPatch())
    try:
        text = document(doc)
    except RecursionError:                       # the fuzzer's own writer: nested past Python's limit
        text = "a = " + "[" * 5000 + "]" * 5000 + "\n"
    if rng.random() < 0.15:
        text = text[: rng.randint(0, len(text))]                    # truncated scene file
    if rng.random() < 0.05:
        text = "".join(rng.choice(["[", "]", "=", "\"", "\n", "☃", "a", "1", "{", ","]) for _ in range(60))
    scene = tmp / "s.toml"
    scene.write_text(text, encoding="utf-8")
    out = tmp / out_name
    try:
        code = main(["render", str(scene), "-o", str(out)])
    finally:
        if monkeypatch is not None:
            monkeypatch.delenv("RASTER_MEMORY_LIMIT", raising=False)
    err = capsys.readouterr().err
    assert code in (0, 2), f"seed {seed}: exit {code}\n{text}"
    if code == 2:
        assert len(err.strip().splitlines()) == 1, f"seed {seed}: {err}"
        assert not out_name.startswith("o.") or not out.exists(), f"seed {seed}: output left after an error"
    else:
        from raster import compare
        px, names, _ = compare.read(out)
        rgb = px[..., [names.index(c) for c in "RGB"]]
        assert np.isfinite(rgb).all(), f"seed {seed}: rendered NaN/Inf (silent garbage)\n{text}"
    left = {f.name for f in tmp.iterdir()} - {"spot.obj", "spot.png", "s.toml", "user.py", out_name}
    assert not left, f"seed {seed}: temporary files left: {left}"
    return code


def fuzz(seeds, tmp_path, capsys, monkeypatch):
    outcomes = {0: 0, 2: 0}
    for seed in seeds:
        outcomes[one_case(seed, tmp_path, capsys, monkeypatch)] += 1
    with capsys.disabled():                     # what was tried, in the test log
        print(f"\nfuzz: seeds {seeds.start}..{seeds.stop - 1}: {outcomes[0]} rendered, {outcomes[2]} refused "
              f"with exit 2, no traceback, no exit 70, nothing left behind")
    # the generator reaches both sides: some mutants still render, others are refused
    assert outcomes[0] > len(seeds) // 20 and outcomes[2] > len(seeds) // 4, outcomes


def test_fuzzed_scenes_never_traceback(tmp_path, capsys, monkeypatch):
    fuzz(range(QUICK), tmp_path, capsys, monkeypatch)


@pytest.mark.slow
def test_fuzzed_scenes_never_traceback_full_count(tmp_path, capsys, monkeypatch):
    if CASES > QUICK:
        fuzz(range(QUICK, CASES), tmp_path, capsys, monkeypatch)


@pytest.mark.parametrize("family,said", [("huge", "textures"), ("deep", "nested too deeply"),
                                         ("long", "too long"), ("shader", "user.py:")])
def test_each_family_is_refused_in_one_line(family, said, tmp_path, capsys, monkeypatch):
    """Each of issue 36's families (families()) on the unmutated scene: exit 2, one line saying why."""
    for seed in range(6):
        rng = random.Random(seed)
        shutil.copy(ROOT / "scenes" / "assets" / "spot_triangulated.obj", tmp_path / "spot.obj")
        shutil.copy(ROOT / "scenes" / "assets" / "spot_texture.png", tmp_path / "spot.png")
        doc, out = families(rng, json.loads(json.dumps(BASE)), tmp_path, monkeypatch, pick=family)
        try:
            text = document(doc)
        except RecursionError:
            text = "a = " + "[" * 5000 + "]" * 5000 + "\n"
        (tmp_path / "s.toml").write_text(text)
        code = main(["render", str(tmp_path / "s.toml"), "-o", str(tmp_path / out)])
        monkeypatch.delenv("RASTER_MEMORY_LIMIT", raising=False)
        err = capsys.readouterr().err
        assert code == 2 and said in err and len(err.strip().splitlines()) == 1, (seed, err)
        if family != "shader":
            break


def test_the_unmutated_base_renders(tmp_path, capsys):
    setup_assets(tmp_path, random.Random(0))
    shutil.copy(ROOT / "scenes" / "assets" / "spot_triangulated.obj", tmp_path / "spot.obj")
    shutil.copy(ROOT / "scenes" / "assets" / "spot_texture.png", tmp_path / "spot.png")
    (tmp_path / "s.toml").write_text(document(BASE))
    assert main(["render", str(tmp_path / "s.toml"), "-o", str(tmp_path / "o.exr")]) == 0
