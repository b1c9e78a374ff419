"""examples/: the turntable runs as documented, and its vertex shader really moves the mesh."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

import raster

ROOT = Path(__file__).resolve().parents[1]


def load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_the_turntable_turns_and_wobbles(tmp_path):
    tt = load("turntable")
    a, b = tt.frames(2, 64)
    assert a.alpha.sum() > 300 and np.abs(a.alpha - b.alpha).sum() > 50      # the cow turned
    still = tt.scene(64)
    still.render.vertex_shader = None
    still.render.shader = "blinn_phong"
    plain = raster.render(still)
    moved = np.abs(plain.alpha - a.alpha) > 0.5
    assert moved.sum() >= 3, "the vertex shader's wave does not show in the silhouette"
    tt.main(["--frames", "2", "--size", "32", "--out", str(tmp_path / "sheet.png")])
    assert (tmp_path / "sheet.png").stat().st_size > 1000
