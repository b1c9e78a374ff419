"""raster bench: its workloads are the issue's, its rows carry what it reports, and the OpenGL
comparison draws the same image as ours (two independent implementations of the same pipeline).
Timings are measurements and are not asserted."""
from __future__ import annotations

import numpy as np
import pytest

from raster import pipeline
from bench import workloads as b


def test_workloads_are_the_lecture_ones():
    wl = b.workloads()
    assert set(wl) == {"sphere 81,920", "sphere 327,680", "spot", "bunny", "full-screen quad",
                       "sphere 81,920 4 spp", "sphere 81,920 16 spp", "sphere 81,920 4x MSAA",
                       "sphere 81,920 8x MSAA"}
    tris = {n: pipeline.render(b.make(d, (16, 16), 1)).stats["triangles"] for n, (d, _) in wl.items()
            if "spp" not in n and "MSAA" not in n}
    assert tris == {"sphere 81,920": 81920, "sphere 327,680": 327680, "spot": 5856, "bunny": 69451,
                    "full-screen quad": 2}
    assert wl["sphere 81,920 4 spp"][1] == 4 and wl["sphere 81,920 16 spp"][1] == 16
    assert wl["sphere 81,920 8x MSAA"][1] == 8 and b.RATES == {"sphere 81,920 4x MSAA": "pixel",
                                                               "sphere 81,920 8x MSAA": "pixel"}


def test_a_row_reports_times_rates_and_stages():
    doc, spp = b.workloads()["full-screen quad"]
    b.SIZES["tiny"] = (64, 48)
    row = b.run_one("full-screen quad", doc, spp, "tiny", 2)
    for key in ("ours_ms", "ours_ms_min", "ours_ms_max", "ours_cold_ms", "ours_z_ms", "mtris_per_s", "mfrags_per_s"):
        assert row[key] > 0
    assert row["output"] == "RGBA"                  # the timed frame is GL's output: no Z
    assert row["backend"] == "llvm"
    assert row["ours_ms_min"] <= row["ours_ms"] <= row["ours_ms_max"]
    assert {"vertex", "clip", "setup", "coverage + z-buffer", "shading", "resolve"} <= set(row["stages_ms"])
    covered = pipeline.render(b.make(doc, (64, 48), spp)).alpha.sum() * spp
    assert abs(row["mfrags_per_s"] * row["ours_ms"] * 1e3 - covered) < 1e-3 * covered   # fragments / time


@pytest.mark.parametrize("workload", ["sphere 81,920 4 spp", "sphere 81,920 4x MSAA", "spot", "full-screen quad"])
def test_llvmpipe_draws_the_same_image(workload):
    pytest.importorskip("moderngl")
    from bench.llvmpipe import LLVMpipe
    try:
        gl = LLVMpipe()
    except Exception as e:
        pytest.skip(f"no EGL context here: {e}")
    doc, spp = b.workloads()[workload]
    sc = b.make(doc, (96, 80), spp, b.RATES.get(workload))
    ours = pipeline.render(sc)
    rgba = gl.render(gl.prepare(sc))
    assert rgba.shape == (80, 96, 4) and rgba.dtype == np.float32     # RGBA32F, all four channels read
    theirs, their_alpha = rgba[..., :3], rgba[..., 3]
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
    assert np.abs(their_alpha - ours.alpha).mean() < 0.02     # A: the covered fraction, both sides
    assert (their_alpha[inside] == 1).all()


def test_the_gl_program_is_specialised_to_the_scene():
    """Lights unrolled as constants, and no texture or specular code the scene does not use."""
    from bench.llvmpipe import fragment_source
    doc, spp = b.workloads()["full-screen quad"]
    src = fragment_source(b.make(doc, (8, 8), spp), textured=False, specular=True, sample_rate=False)
    assert "n_lights" not in src and "sampler2D" not in src and src.count("inversesqrt(r2)") == 1
    assert "gl_SampleID" not in src and "pow(" in src
    diffuse_only = fragment_source(b.make(doc, (8, 8), spp), textured=True, specular=False, sample_rate=True)
    assert "pow(" not in diffuse_only and "texture(tex" in diffuse_only and "gl_SampleID" in diffuse_only


def test_a_change_against_a_stored_run_compares_the_same_output():
    """--baseline: a row's change is against the stored row's time for the same output. A run
    stored before frames were RGBA only timed RGBA + Z: it is compared with this run's frame with Z
    (ours_z_ms); an RGBA run with an RGBA run. 15% or more is flagged."""
    from cli.main import _change, _versus
    new = {"output": "RGBA", "ours_ms": 80.0, "ours_z_ms": 90.0}
    assert _change(new, {"ours_ms": 100.0}, "ours_ms") == pytest.approx(-0.10)      # 90 (with Z) / 100
    assert _change(new, {"output": "RGBA", "ours_ms": 100.0}, "ours_ms") == pytest.approx(-0.20)
    assert _versus(new, {"output": "RGBA", "ours_ms": 100.0}).strip() == "-20%!"
    assert _versus(new, {"ours_ms": 100.0}).strip() == "-10%"
    assert _versus(new, None).strip() == "new"


def test_the_bench_runs_on_a_chosen_backend_and_compares_like_with_like(capsys):
    """--backend: the rows say which backend ran them; a stored row of another backend (a stored run
    before --backend was llvm's) is not a change; a backend this machine lacks is one line, exit 2,
    before any work."""
    from cli.main import _change, _versus, main
    from conftest import _has
    assert b.make(b.workloads()["spot"][0], (8, 8), 1, None, "cuda").render.backend == "cuda"
    new = {"output": "RGBA", "backend": "cuda", "ours_ms": 5.0}
    assert _change(new, {"output": "RGBA", "ours_ms": 10.0}, "ours_ms") is None
    assert _versus(new, {"output": "RGBA", "ours_ms": 10.0}).strip() == "other"
    assert _change(new, {"output": "RGBA", "backend": "cuda", "ours_ms": 10.0}, "ours_ms") == pytest.approx(-0.5)
    if _has("cuda"):
        pytest.skip("this machine has cuda: the missing-backend error is not reachable")
    assert main(["bench", "--backend", "cuda", "--workload", "spot", "--size", "512"]) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and "backend 'cuda' needs an NVIDIA GPU" in err and "Traceback" not in err
    assert out == ""                             # no limit measured, no header: nothing done


def test_bench_help_lists_every_workload(capsys):
    """`raster bench --help` names each workload --workload takes, and only those (cli.main.WORKLOADS
    is kept beside the help so that it imports no pipeline)."""
    from cli import main as cli_main
    assert cli_main.WORKLOADS == tuple(b.workloads())
    assert cli_main.main(["bench", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert all(f"'{w}'" in text for w in b.workloads())
