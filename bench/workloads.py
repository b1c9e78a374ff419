"""`raster bench`: the lecture's workloads timed on our pipeline and, alternately in the same process,
on Mesa's llvmpipe (bench/llvmpipe.py), with the same shading and resolution, both reading the
image back. Warm frames (median, min, max) and the cold first frame are reported apart.
"""
from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path

import numpy as np

from raster import pipeline, profile, scene as scene_mod

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "scenes" / "assets"
SIZES = {"512": (512, 512), "1024": (1024, 1024), "1080p": (1920, 1080)}

MATERIAL = {"kd": [0.6, 0.6, 0.6], "ks": [0.4, 0.4, 0.4], "p": 32.0}
LIGHTS = [{"type": "point", "position": [2.0, 2.0, 3.0], "intensity": [10.0, 10.0, 10.0]},
          {"type": "ambient", "intensity": [0.05, 0.05, 0.05]}]


def workloads() -> dict:
    """name -> (scene dict, spp). Each is Phong-frequency Blinn-Phong under one point light; RATES
    names the workloads shaded at pixel rate."""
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
            "sphere 81,920 4 spp": (sphere(6), 4), "sphere 81,920 4x MSAA": (sphere(6), 4),
            "sphere 81,920 8x MSAA": (sphere(6), 8), "sphere 81,920 16 spp": (sphere(6), 16)}


# Pixel shading rate (MSAA: coverage and depth per sample, the shader once per pixel and triangle),
# against GL's plain MSAA; every other multi-sample workload shades per sample, against GL's sample
# shading.
RATES = {"sphere 81,920 4x MSAA": "pixel", "sphere 81,920 8x MSAA": "pixel"}


def make(doc: dict, size: tuple, spp: int, rate: str | None = None, backend: str = "llvm"):
    d = copy.deepcopy(doc)
    d["lights"] = copy.deepcopy(LIGHTS)
    d["film"] = {"width": size[0], "height": size[1]}
    d["render"] = {"spp": spp, "backend": backend, **({"shading_rate": rate} if rate else {})}
    return scene_mod.parse(d, "bench", ROOT)


def _time(fn, repeats):
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, times


def stages(sc) -> dict:
    """Seconds of kernel execution per pipeline stage (one extra, profiled render of the timed frame)."""
    profile.PROFILE = []
    try:
        pipeline.render(sc, z=False)
        prof = profile.PROFILE
    finally:
        profile.PROFILE = None
    out = {}
    for name, secs in prof:
        out[name] = out.get(name, 0.0) + secs
    return out


def _stats(prefix: str, times: list) -> dict:
    med = statistics.median(times)
    return {f"{prefix}_ms": 1e3 * med, f"{prefix}_ms_min": 1e3 * min(times), f"{prefix}_ms_max": 1e3 * max(times)}


BLOCKS = 3     # turns of each side alone (run_one)


def run_one(name, doc, spp, size_name, repeats, gl=None, rate: str | None = None, backend: str = "llvm") -> dict:
    """One row: our warm frames, and with ``gl`` llvmpipe's, timed three ways.

    Each side alone, in BLOCKS turns (a block of ours, then one of GL's, BLOCKS times; each block's
    first frame wakes that side's threads and is not timed), then alternating frame by frame.
    Alternating slowed GL by up to 1.6x here (the full-screen quad: 11 ms alone, 18 alternating),
    and ours by little: Dr.Jit's worker threads and llvmpipe's share the same cores. The ratio is
    therefore taken from each side alone, each at its best; the alternating one is kept beside it.
    The turns give both sides the same drift of this shared machine: one block each, seconds apart,
    put GL's Spot at 1080p at 28.7-45.3 ms from run to run with our frame unchanged.
    GL's RGBA8 + back-face-culling frame is timed too, as information.
    """
    sc = make(doc, SIZES[size_name], spp, rate, backend)
    # Our frame is the output GL's is: RGBA (render(z=False)); the frame with Z as well, what `raster
    # render` writes, is timed after it (ours_z_ms).
    frame = lambda: pipeline.render(sc, kernel_stats=False, z=False)
    t0 = time.perf_counter()
    first = pipeline.render(sc, z=False)
    cold = time.perf_counter() - t0
    row = {"workload": name, "size": size_name, "backend": backend, "width": sc.film.width, "height": sc.film.height,
           "spp": spp,
           "shading_rate": sc.render.shading_rate, "output": "RGBA",
           "triangles": first.stats["triangles"], "ours_cold_ms": 1e3 * cold,
           "ours_compile_ms": 1e3 * first.stats["compile_s"]}
    prep = gl.prepare(sc) if gl else None
    if prep:
        per = -(-repeats // BLOCKS)
        ours_t, gl_alone = [], []
        for _ in range(BLOCKS):
            frame()                                     # wakes our threads after GL's turn: not timed
            img, t = _time(frame, per)
            ours_t += t
            gl.render(prep)                             # GL's first frame of its turn (the first time,
            glimg, t = _time(lambda: gl.render(prep), per)  # its shader compile): not timed
            gl_alone += t
    else:
        img, ours_t = _time(frame, repeats)
    if prep:
        ours_alt, gl_alt = [], []
        for _ in range(repeats):                        # alternate, so both see the same machine state
            img, t = _time(frame, 1)
            ours_alt += t
            glimg, t = _time(lambda: gl.render(prep), 1)
            gl_alt += t
        fast = gl.prepare(sc, fast=True)
        gl.render(fast)
        _, gl_fast = _time(lambda: gl.render(fast), repeats)
    pipeline.render(sc)                                 # with Z: its own kernels, compiled first
    _, ours_z = _time(lambda: pipeline.render(sc, kernel_stats=False), repeats)
    covered = float((img.alpha * sc.render.spp).sum())
    med = statistics.median(ours_t)
    row.update({**_stats("ours", ours_t), "ours_z_ms": 1e3 * statistics.median(ours_z),
                "mtris_per_s": row["triangles"] / med / 1e6,
                "mfrags_per_s": covered / med / 1e6, "fragments": covered,
                "stages_ms": {k: 1e3 * v for k, v in stages(sc).items()}})
    if prep:
        row.update({**_stats("gl", gl_alone), "gl_alternating_ms": 1e3 * statistics.median(gl_alt),
                    "ours_alternating_ms": 1e3 * statistics.median(ours_alt),
                    "gl_rgba8_cull_ms": 1e3 * statistics.median(gl_fast),
                    "ratio": statistics.median(ours_t) / statistics.median(gl_alone),
                    "ratio_alternating": statistics.median(ours_alt) / statistics.median(gl_alt)})
        inside = img.alpha == 1
        diff = np.abs(img.rgb - glimg[..., :3])[inside]
        row["image_mean_rel_diff"] = float(diff.mean() / max(float(glimg[..., :3][inside].mean()), 1e-12))
        row["image_p99_abs_diff"] = float(np.percentile(diff, 99)) if diff.size else 0.0
    elif gl:
        row["gl_ms"] = None
        row["note"] = f"llvmpipe has no {spp}x MSAA (max {gl.ctx.max_samples})"
    return row


def cold_start(scene_path: Path) -> dict:
    """`raster render` of a scene in a fresh process with an empty Dr.Jit kernel cache (HOME -> a new
    folder): the render line's time, the whole process's wall time, and where it went: each
    top-level package's import (python -X importtime, cumulative) and the render's compile and run."""
    import os
    import re
    import subprocess
    import sys
    import tempfile
    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home)
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-X", "importtime", "-m", "cli.main", "render", str(scene_path), "-o",
                            str(Path(home) / "cold.exr")], capture_output=True, text=True, env=env, cwd=ROOT)
        wall = time.perf_counter() - t0
    m = re.search(r"render ([0-9.]+) s = compile ([0-9.]+) s \+ run ([0-9.]+) s", r.stdout)
    if r.returncode or not m:
        return {"error": (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]}
    imports = {}
    for line in r.stderr.splitlines():                  # "import time: self | cumulative | name"
        parts = line.split("|")
        if len(parts) == 3 and parts[1].strip().isdigit():
            name = parts[2].rstrip()
            depth = len(name) - len(name.lstrip())
            if depth == 1:                              # imported by the program itself (top level)
                top = name.strip().split(".")[0]
                imports[top] = imports.get(top, 0.0) + int(parts[1]) / 1e6
    return {"render_s": float(m.group(1)), "compile_s": float(m.group(2)), "run_s": float(m.group(3)),
            "process_s": wall, "imports_s": dict(sorted(imports.items(), key=lambda kv: -kv[1])[:8])}
