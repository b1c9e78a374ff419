"""`raster bench`: the lecture's workloads timed on our pipeline and, alternately in the same process,
on Mesa's llvmpipe (references/llvmpipe.py), with the same shading and resolution, both reading the
image back. Warm frames (median, min, max) and the cold first frame are reported apart.
"""
from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path

import numpy as np

from raster import pipeline, scene as scene_mod

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "scenes" / "assets"
SIZES = {"512": (512, 512), "1024": (1024, 1024), "1080p": (1920, 1080)}

MATERIAL = {"kd": [0.6, 0.6, 0.6], "ks": [0.4, 0.4, 0.4], "p": 32.0}
LIGHTS = [{"type": "point", "position": [2.0, 2.0, 3.0], "intensity": [10.0, 10.0, 10.0]},
          {"type": "ambient", "intensity": [0.05, 0.05, 0.05]}]


def workloads() -> dict:
    """name -> (scene dict, spp). Each is Phong-frequency Blinn-Phong under one point light."""
    sphere = lambda sub: {"camera": {"eye": [0, 0, 3], "target": [0, 0, 0], "fov": 45.0},
                          "objects": [{"shape": "sphere", "subdivisions": sub, "material": MATERIAL}]}
    spot = {"camera": {"eye": [2.5, 1.0, -2.0], "target": [0.0, 0.1, 0.15], "fov": 38.0},
            "objects": [{"mesh": str(ASSETS / "spot_triangulated.obj"),
                         "material": {"texture": str(ASSETS / "spot_texture.png"), "ks": [0.25] * 3, "p": 64.0}}]}
    bunny = {"camera": {"eye": [-0.017, 0.11, 0.42], "target": [-0.017, 0.11, 0.0], "fov": 30.0, "near": 0.01},
             "objects": [{"mesh": str(ASSETS / "stanford-bunny.obj"), "material": MATERIAL}]}
    quad = {"camera": {"eye": [0, 0, 1], "target": [0, 0, 0], "fov": 90.0},
            "objects": [{"shape": "plane", "size": 2.5, "rotate": [90.0, 0.0, 0.0], "material": MATERIAL}]}
    return {"sphere 81,920": (sphere(6), 1), "sphere 327,680": (sphere(7), 1), "spot": (spot, 1),
            "bunny": (bunny, 1), "full-screen quad": (quad, 1),
            "sphere 81,920 4 spp": (sphere(6), 4), "sphere 81,920 16 spp": (sphere(6), 16)}


def make(doc: dict, size: tuple, spp: int):
    d = copy.deepcopy(doc)
    d["lights"] = copy.deepcopy(LIGHTS)
    d["film"] = {"width": size[0], "height": size[1]}
    d["render"] = {"spp": spp}
    return scene_mod.parse(d, "bench", ROOT)


def _time(fn, repeats):
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, times


def stages(sc) -> dict:
    """Seconds of kernel execution per pipeline stage (one extra, profiled render)."""
    pipeline.PROFILE = []
    try:
        pipeline.render(sc)
        prof = pipeline.PROFILE
    finally:
        pipeline.PROFILE = None
    out = {}
    for name, secs in prof:
        out[name] = out.get(name, 0.0) + secs
    return out


def run_one(name, doc, spp, size_name, repeats, gl=None) -> dict:
    sc = make(doc, SIZES[size_name], spp)
    t0 = time.perf_counter()
    first = pipeline.render(sc)
    cold = time.perf_counter() - t0
    row = {"workload": name, "size": size_name, "width": sc.film.width, "height": sc.film.height, "spp": spp,
           "triangles": first.stats["triangles"], "ours_cold_ms": 1e3 * cold,
           "ours_compile_ms": 1e3 * first.stats["compile_s"]}
    ours_t, gl_t = [], []
    prep = gl.prepare(sc) if gl else None
    if gl and prep:
        gl.render(prep)                                 # GL's cold frame (shader compile), not timed
    img = glimg = None
    for _ in range(repeats):                            # alternate, so both see the same machine state
        img, t = _time(lambda: pipeline.render(sc), 1)
        ours_t += t
        if prep:
            glimg, t = _time(lambda: gl.render(prep), 1)
            gl_t += t
    covered = float((img.alpha * sc.render.spp).sum())
    med = statistics.median(ours_t)
    row.update({"ours_ms": 1e3 * med, "ours_ms_min": 1e3 * min(ours_t), "ours_ms_max": 1e3 * max(ours_t),
                "mtris_per_s": row["triangles"] / med / 1e6, "mfrags_per_s": covered / med / 1e6,
                "stages_ms": {k: 1e3 * v for k, v in stages(sc).items()}})
    if prep:
        gmed = statistics.median(gl_t)
        row.update({"gl_ms": 1e3 * gmed, "gl_ms_min": 1e3 * min(gl_t), "gl_ms_max": 1e3 * max(gl_t),
                    "ratio": med / gmed})
        inside = img.alpha == 1
        diff = np.abs(img.rgb - glimg)[inside]
        row["image_mean_rel_diff"] = float(diff.mean() / max(float(glimg[inside].mean()), 1e-12))
        row["image_p99_abs_diff"] = float(np.percentile(diff, 99)) if diff.size else 0.0
    elif gl:
        row["gl_ms"] = None
        row["note"] = f"llvmpipe has no {spp}x MSAA (max {gl.ctx.max_samples})"
    return row


def cold_start(scene_path: Path) -> dict:
    """`raster render` of a scene in a fresh process with an empty Dr.Jit kernel cache (HOME -> a new
    folder): the render line's time, and the whole process's wall time (Python start and imports too)."""
    import os
    import re
    import subprocess
    import sys
    import tempfile
    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home)
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "cli.main", "render", str(scene_path), "-o",
                            str(Path(home) / "cold.exr")], capture_output=True, text=True, env=env, cwd=ROOT)
        wall = time.perf_counter() - t0
    m = re.search(r"render ([0-9.]+) s = compile ([0-9.]+) s \+ run ([0-9.]+) s", r.stdout)
    if r.returncode or not m:
        return {"error": (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]}
    return {"render_s": float(m.group(1)), "compile_s": float(m.group(2)), "run_s": float(m.group(3)),
            "process_s": wall}
