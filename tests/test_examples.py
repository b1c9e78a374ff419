"""examples/: the turntable runs as documented, and its vertex shader really moves the mesh."""
from __future__ import annotations

import importlib.util
import os
import subprocess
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
    assert tt.main(["--frames", "2", "--size", "32", "--out", str(tmp_path / "sheet.png")]) == 0
    assert (tmp_path / "sheet.png").stat().st_size > 1000


def test_the_turntable_without_a_display_says_so(tmp_path):
    """No display (matplotlib on a file-only backend): one line naming --out and exit 2, before any
    frame renders, not exit 0 showing nothing."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    p = subprocess.run([sys.executable, str(ROOT / "examples" / "turntable.py")], cwd=tmp_path, capture_output=True,
                       text=True, env=dict(env, MPLBACKEND="agg"), timeout=120)
    assert p.returncode == 2 and p.stdout == "", p.stdout + p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "no display" in p.stderr and "--out" in p.stderr, p.stderr
