"""raster bench: its workloads are the issue's, its rows carry what it reports, and the OpenGL
comparison draws the same image as ours (two independent implementations of the same pipeline).
Timings are measurements and are not asserted."""
from __future__ import annotations

import numpy as np
import pytest

from raster import pipeline
from references import bench as b


def test_workloads_are_the_lecture_ones():
    wl = b.workloads()
    assert set(wl) == {"sphere 81,920", "sphere 327,680", "spot", "bunny", "full-screen quad",
                       "sphere 81,920 4 spp", "sphere 81,920 16 spp"}
    tris = {n: pipeline.render(b.make(d, (16, 16), 1)).stats["triangles"] for n, (d, _) in wl.items()
            if "spp" not in n}
    assert tris == {"sphere 81,920": 81920, "sphere 327,680": 327680, "spot": 5856, "bunny": 69451,
                    "full-screen quad": 2}
    assert wl["sphere 81,920 4 spp"][1] == 4 and wl["sphere 81,920 16 spp"][1] == 16


def test_a_row_reports_times_rates_and_stages():
    doc, spp = b.workloads()["full-screen quad"]
    b.SIZES["tiny"] = (64, 48)
    row = b.run_one("full-screen quad", doc, spp, "tiny", 2)
    for key in ("ours_ms", "ours_ms_min", "ours_ms_max", "ours_cold_ms", "mtris_per_s", "mfrags_per_s"):
        assert row[key] > 0
    assert row["ours_ms_min"] <= row["ours_ms"] <= row["ours_ms_max"]
    assert {"vertex", "clip", "setup", "coverage + z-buffer", "shading", "resolve"} <= set(row["stages_ms"])
    covered = pipeline.render(b.make(doc, (64, 48), spp)).alpha.sum() * spp
    assert abs(row["mfrags_per_s"] * row["ours_ms"] * 1e3 - covered) < 1e-3 * covered   # fragments / time


@pytest.mark.parametrize("workload", ["sphere 81,920 4 spp", "spot", "full-screen quad"])
def test_llvmpipe_draws_the_same_image(workload):
    pytest.importorskip("moderngl")
    from references.llvmpipe import LLVMpipe
    try:
        gl = LLVMpipe()
    except Exception as e:
        pytest.skip(f"no EGL context here: {e}")
    doc, spp = b.workloads()[workload]
    sc = b.make(doc, (96, 80), spp)
    ours = pipeline.render(sc)
    theirs = gl.render(gl.prepare(sc))
    covered = ours.alpha == 1                               # and away from the silhouette, where the
    inside = covered.copy()                                 # two sample patterns differ
    inside[1:] &= covered[:-1]; inside[:-1] &= covered[1:]
    inside[:, 1:] &= covered[:, :-1]; inside[:, :-1] &= covered[:, 1:]
    assert inside.sum() > 500
    rel = np.abs(ours.rgb - theirs)[inside].mean() / theirs[inside].mean()
    assert rel < 2e-3, rel                                  # same shading, float32 both
    assert np.abs(ours.rgb - theirs)[inside].max() < 0.05   # texel-filter rounding at most
    outside = ours.alpha == 0
    if outside.any():
        assert (theirs[outside] == 0).mean() > 0.97         # the same silhouette, up to edge pixels
