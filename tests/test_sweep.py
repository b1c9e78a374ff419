"""raster sweep: its bookkeeping (axes, product, CSV, Pareto front), and the physical expectation that
error falls as spp and tessellation rise. The timings are measurements, not asserted."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from raster import scene
from raster.errors import RasterError
from references import sweep as sw

ROOT = Path(__file__).resolve().parents[1]


def test_axes_parse_with_values_or_defaults():
    assert sw.parse_axis("spp=1,4,16") == ("spp", [1, 4, 16])
    assert sw.parse_axis("shading") == ("shading", ["flat", "gouraud", "phong"])
    assert sw.parse_axis("precision=double") == ("precision", ["double"])
    for bad, msg in (("colour=1", "unknown axis 'colour'"), ("spp=a", "'a' is not an integer"),
                     ("shading=toon", "unknown value 'toon'"), ("spp=", "no values")):
        with pytest.raises(RasterError, match=msg):
            sw.parse_axis(bad)


def test_the_product_is_complete():
    combos = sw.combinations({"spp": [1, 4], "shading": ["flat", "phong"], "tessellation": [1, 2, 3]})
    assert len(combos) == 12
    assert len({tuple(sorted(c.items())) for c in combos}) == 12
    assert {c["tessellation"] for c in combos} == {1, 2, 3}


def test_coverage_samples_take_one_row_for_what_spp_would_vary():
    """Where coverage samples are set, spp and shading_rate do not apply (the image is the same at every
    spp): one row there, at their first values; with coverage off (0) the product is whole."""
    combos = sw.combinations({"spp": [1, 4, 16], "coverage_samples": [0, 16, 64], "shading_rate": ["sample", "pixel"]})
    off = [c for c in combos if not c["coverage_samples"]]
    on = [c for c in combos if c["coverage_samples"]]
    assert len(off) == 6 and len(on) == 2
    assert all(c["spp"] == 1 and c["shading_rate"] == "sample" for c in on)


def test_shading_samples_apply_under_coverage_samples_only():
    """Without coverage samples shading_samples does not apply: one row, and the scene keeps 1 whatever
    the axis's first value; under them each value is a row, which sets the scene's key."""
    combos = sw.combinations({"coverage_samples": [0, 64], "shading_samples": [4, 1, 16]})
    assert [(c["coverage_samples"], c["shading_samples"]) for c in combos] == [(0, 4), (64, 4), (64, 1), (64, 16)]
    base = scene.parse({"objects": [{"shape": "sphere"}]}, "s.toml")
    assert sw.apply(base, combos[0]).render.shading_samples == 1
    assert sw.apply(base, combos[3]).render.shading_samples == 16
    # 16 cells need the 64-sample pattern: no row where the 16-sample one leaves cells empty
    assert {(c["coverage_samples"], c["shading_samples"])
            for c in sw.combinations({"coverage_samples": [16, 64], "shading_samples": [16]})} == {(64, 16)}
    with pytest.raises(RasterError, match="shading_samples = 3"):
        sw.apply(base, {"coverage_samples": 16, "shading_samples": 3})


def test_pareto_front_of_a_hand_made_table():
    rows = [{"time_ms": t, "rel_mse": e} for t, e in [(1, 10), (2, 5), (3, 7), (4, 1), (5, 1), (0.5, 20), (6, 0.5)]]
    sw.pareto(rows)
    assert [r["pareto"] for r in rows] == [True, True, False, True, False, True, True]


def test_pareto_front_has_a_tolerance():
    """A row 20% slower for a 1e-6 relative gain is not on the front; 20% slower for half the error is;
    nearly equal rows do not knock each other off."""
    rows = [{"time_ms": 1.0, "rel_mse": 1e-3}, {"time_ms": 1.2, "rel_mse": 1e-3 * (1 - 1e-6)},
            {"time_ms": 1.2, "rel_mse": 0.5e-3}, {"time_ms": 1.02, "rel_mse": 1.01e-3}]
    sw.pareto(rows)
    assert [r["pareto"] for r in rows] == [True, False, True, True]


def test_mitsubas_best_sampler_stands_for_it():
    """The sampler with the lowest rel MSE x time; the others' rows are not on the front."""
    base = {c: None for c in sw.COLUMNS}
    rows = [dict(base, renderer="mitsuba", sampler=s, spp=n, time_ms=t * n, rel_mse=e / n ** k)
            for s, t, e, k in (("independent", 1.0, 1e-2, 1), ("multijitter", 1.1, 1e-2, 1.5))
            for n in (1, 4, 16)]
    assert sw.best_sampler(rows) == "multijitter"


def test_csv_json_and_plot_are_written(tmp_path):
    rows = [dict({c: None for c in sw.COLUMNS}, renderer="raster", sampler=None, spp=s, shading="phong", time_ms=t,
                 time_ms_min=t,
                 time_ms_max=t, compile_ms=1.0, peak_mb=2.0, rel_mse=e, rel_mse_interior=e, rel_mse_edge=e,
                 mae_interior=e, mae_edge=e, flip=float("nan")) for s, t, e in [(1, 1.0, 1e-2), (4, 3.0, 2e-3)]]
    rows.append(dict(rows[0], renderer="mitsuba", sampler="stratified", spp=1, time_ms=2.0, rel_mse=5e-3))
    rows.append(dict(rows[0], renderer="mitsuba", sampler="independent", spp=1, time_ms=2.0, rel_mse=9e-3))
    meta = {"axes": {"spp": [1, 4]}, "baseline": {"spp": 4}}
    paths = sw.write_outputs(rows, meta, tmp_path, "t")
    with open(paths["csv"]) as f:
        table = list(csv.DictReader(f))
    assert list(table[0]) == sw.COLUMNS and len(table) == 4
    assert [r["pareto"] for r in table] == ["True", "True", "True", ""]       # the slower sampler does not compete
    assert json.loads(paths["json"].read_text())["meta"]["mitsuba_sampler"] == "stratified"
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def small_highlight(tmp_path_factory):
    """The highlight scene, smaller: 64x64 and a 64 spp x 4 batch reference."""
    d = tmp_path_factory.mktemp("sweep")
    text = (ROOT / "scenes" / "highlight.toml").read_text()
    text = text.replace("width = 256", "width = 64").replace("height = 256", "height = 64")
    text = text.replace("spp = 256\nbatches = 16", "spp = 64\nbatches = 4")
    p = d / "highlight.toml"
    p.write_text(text)
    return p


def test_error_falls_as_spp_and_tessellation_rise(small_highlight, tmp_path):
    """(And the progress counts every batch of the converged reference, then every row: it adds up
    to what the progress bar is sized for, rendered or from the cache.)"""
    axes = {"spp": [1, 4, 16], "tessellation": [1, 2, 4]}
    total = sw.steps(scene.load(small_highlight), axes, [], sw.MITSUBA_SAMPLERS)
    assert total == 4 + 9                           # 4 reference batches (the scene's [reference]), 9 rows
    for _ in range(2):                              # rendered, then from the cache
        steps = []
        rows, _, interrupted = sw.run(small_highlight, axes, tmp_path, repeats=1, mitsuba_spp=[],
                                      progress=steps.append)
        assert sum(steps) == total and len(steps) >= 9
    assert not interrupted and len(rows) == 9
    err = {(r["spp"], r["tessellation"]): r["rel_mse"] for r in rows}
    assert err[(1, 4)] > err[(4, 4)] > err[(16, 4)]
    assert err[(4, 1)] > err[(4, 2)] > err[(4, 4)]
    for r in rows:
        assert r["time_ms"] > 0 and r["compile_ms"] >= 0 and r["peak_mb"] > 0


def test_interrupt_keeps_the_finished_rows(small_highlight, tmp_path):
    seen = []
    def stop_after_two(row):
        seen.append(row)
        if len(seen) == 2:
            raise KeyboardInterrupt
    rows, _, interrupted = sw.run(small_highlight, {"spp": [1, 4, 16]}, tmp_path, repeats=1, mitsuba_spp=[],
                                  on_row=stop_after_two)
    assert interrupted and len(rows) == 2


def test_the_command_writes_its_outputs_and_rejects_bad_axes(small_highlight, tmp_path, capfd):
    """(Its output is the table alone: no line of Mitsuba's log, which ldsampler's rounding of 1 spp
    to 4 wrote over it in red, and no progress bar's label off a terminal; capfd sees the C++ log.)"""
    out = tmp_path / "o"
    assert main(["sweep", str(small_highlight), "--axis", "spp=1,4", "--repeats", "1", "--mitsuba-spp", "1,4",
                 "--mitsuba-samplers", "independent,ldsampler", "--out", str(out)]) == 0
    got = capfd.readouterr()
    text = got.out
    assert "mitsuba" in text and "Pareto" in text and "best sampler here:" in text and "ldsampler" in text
    lines = text.splitlines()
    assert lines[0].split()[:2] == ["renderer", "settings"] and lines[-1].startswith("* on the Pareto front"), text
    assert all(l.split()[0] in ("raster", "mitsuba") for l in lines[1:-1]), text
    assert got.err == "" and "WARN" not in text, got.err
    assert main(["sweep", str(small_highlight), "--mitsuba-samplers", "sobol"]) == 2
    assert "unknown sampler 'sobol'" in capfd.readouterr().err
    assert {p.name for p in out.iterdir()} >= {"sweep.csv", "sweep.json", "sweep.png"}
    assert main(["sweep", str(small_highlight), "--axis", "bogus=1"]) == 2
    assert "unknown axis 'bogus'" in capfd.readouterr().err


def test_shading_rate_is_an_axis_and_shows_its_accuracy_cost(small_highlight, tmp_path):
    """Pixel rate (MSAA) antialiases the silhouette as 4 spp does but shades the highlight once per
    pixel: its error lies between 1 spp and 4 spp at sample rate."""
    rows, _, _ = sw.run(small_highlight, {"spp": [1, 4], "shading_rate": ["sample", "pixel"]}, tmp_path,
                        repeats=1, mitsuba_spp=[])
    err = {(r["spp"], r["shading_rate"]): r for r in rows}
    assert err[(4, "sample")]["rel_mse"] < err[(4, "pixel")]["rel_mse"] < err[(1, "sample")]["rel_mse"]
    assert err[(4, "pixel")]["rel_mse_edge"] < 0.5 * err[(1, "sample")]["rel_mse_edge"]
    assert err[(1, "pixel")]["rel_mse"] == err[(1, "sample")]["rel_mse"]      # one sample: the same render


@pytest.mark.slow
def test_coverage_samples_is_an_axis_and_shows_its_accuracy_cost(small_highlight, tmp_path):
    """More coverage samples at one shading a pixel and triangle: the silhouette's error falls with N,
    and N = 16 is MSAA's 16 samples (the same image, so the same error)."""
    rows, _, _ = sw.run(small_highlight, {"spp": [1], "coverage_samples": [0, 16, 64]}, tmp_path, repeats=1,
                        mitsuba_spp=[])
    err = {r["coverage_samples"]: r for r in rows}
    assert err[16]["rel_mse_edge"] < 0.5 * err[0]["rel_mse_edge"]
    assert err[64]["rel_mse_edge"] < err[16]["rel_mse_edge"]
    msaa, _, _ = sw.run(small_highlight, {"spp": [16], "shading_rate": ["pixel"]}, tmp_path / "msaa", repeats=1,
                        mitsuba_spp=[])
    assert msaa[0]["rel_mse"] == err[16]["rel_mse"]
    with pytest.raises(RasterError, match="coverage_samples = 3"):
        sw.apply(scene.load(small_highlight), {"coverage_samples": 3})


def test_the_timed_frame_is_the_image_the_error_is_measured_on():
    """measure_raster times the image alone (no Z, as Mitsuba's frame has none): the same bits as the
    frame with Z, at 1 spp, at 4, and under coverage samples with and without cells."""
    from raster import pipeline
    base = scene.parse({"objects": [{"shape": "sphere", "material": {"ks": 0.5}}],
                        "lights": [{"type": "point", "position": [1, 2, 3]}],
                        "film": {"width": 32, "height": 24}}, "s.toml")
    for combo in ({"spp": 1}, {"spp": 4}, {"coverage_samples": 16}, {"coverage_samples": 64, "shading_samples": 4}):
        v = sw.apply(base, combo)
        rgb, cost = sw.measure_raster(v, 1)
        full = pipeline.render(v)
        np.testing.assert_array_equal(rgb, full.rgb)
        assert cost["time_ms"] > 0
