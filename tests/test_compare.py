"""raster compare: the right exit code on a matching pair, a biased pair, a NaN image, a size
mismatch and a file error; and the statistical test's parts."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from cli.main import main
from raster import compare, image, pipeline, scene
from references import store

ROOT = Path(__file__).resolve().parents[1]
CHECK = ROOT / "scenes" / "checks" / "falloff_angle.toml"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The rasterizer's image of a check scene, and its stored reference."""
    ref = store.reference_path(CHECK)
    assert ref.exists(), f"no stored reference: run `raster reference build {CHECK}`"
    out = tmp_path_factory.mktemp("cmp") / "test.exr"
    img = pipeline.render(scene.load(CHECK))
    image.write(out, img)
    return out, ref


def variant(src, dst, fn):
    px, names, meta = compare.read(src)
    px = fn(px.copy(), names)
    image.write_channels(dst, np.ascontiguousarray(px, np.float32), names,
                         {k: v for k, v in meta.items() if k.startswith("raster:")})
    return dst


def run(args, capsys):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_matching_pair_passes(rendered, capsys):
    code, out, _ = run(["compare", *rendered], capsys)
    assert code == 0, out
    assert out.strip().endswith("PASS") and "interior z max" in out


def test_half_a_percent_bias_fails_though_no_single_pixel_does(rendered, capsys, tmp_path):
    biased = variant(rendered[0], tmp_path / "b.exr", lambda p, n: p * np.where(
        np.isin(n, ["R", "G", "B"]), 1.005, 1.0).astype(np.float32))
    code, out, _ = run(["compare", biased, rendered[1], "--json"], capsys)
    m = json.loads(out)
    assert code == 2 and m["verdict"] == "FAILURE"
    assert m["z_failing"] == 0, "the bias is below the per-pixel test's reach"
    assert m["bias_z"] > 5 and any("global bias" in r for r in m["reasons"])


def test_nan_fails_though_openimageio_lets_it_pass(rendered, capsys, tmp_path):
    def nan(p, n):
        p[10, 10, n.index("G")] = np.nan
        return p
    bad = variant(rendered[0], tmp_path / "n.exr", nan)
    a, b = oiio.ImageBuf(str(bad)), oiio.ImageBuf(str(rendered[1]))
    roi = oiio.ROI(0, a.spec().width, 0, a.spec().height, 0, 1, 0, 3)
    assert oiio.ImageBufAlgo.compare(a, b, 0.05, 0.05, roi=roi).nfail == 0      # OIIO alone: no failure
    code, out, _ = run(["compare", bad, rendered[1]], capsys)
    assert code == 2 and "NaN/Inf pixels (first at x=10, y=10)" in out


def test_size_and_channel_mismatch_exit_3(rendered, capsys, tmp_path):
    px, names, _ = compare.read(rendered[0])
    small = image.write_channels(tmp_path / "s.exr", np.ascontiguousarray(px[:-1]), names)
    code, _, err = run(["compare", small, rendered[1]], capsys)
    assert code == 3 and "sizes differ" in err
    rg = image.write_channels(tmp_path / "rg.exr", np.ascontiguousarray(px[..., :2]), names[:2])
    code, _, err = run(["compare", rg, rendered[1]], capsys)
    assert code == 3 and "no channel B" in err


def test_file_errors_exit_4(rendered, capsys, tmp_path):
    code, _, err = run(["compare", tmp_path / "none.exr", rendered[1]], capsys)
    assert code == 4 and "cannot read the image" in err
    (tmp_path / "junk.exr").write_bytes(b"not an image")
    code, _, err = run(["compare", rendered[0], tmp_path / "junk.exr"], capsys)
    assert code == 4 and len(err.strip().splitlines()) == 1


def test_diff_map_and_json(rendered, capsys, tmp_path):
    code, out, _ = run(["compare", *rendered, "--json", "--diff", tmp_path / "d.exr"], capsys)
    m = json.loads(out)
    assert code == 0 and set(m) >= {"mean_error", "rms_error", "max_error", "max_pixel", "rel_mse", "bias_z"}
    d, names, _ = compare.read(tmp_path / "d.exr")
    t, tn, _ = compare.read(rendered[0])
    r, rn, _ = compare.read(rendered[1])
    np.testing.assert_allclose(d, np.abs(t[..., :3] - r[..., :3]), atol=1e-6)
    assert abs(d.max() - m["max_error"]) < 1e-6


def test_plain_images_use_absolute_thresholds(tmp_path, capsys):
    a = np.full((8, 8, 3), 0.5, np.float32)
    pa = image.write_channels(tmp_path / "a.exr", a, ["R", "G", "B"])
    for delta, code in ((0.0, 0), (0.005, 1), (0.02, 2)):
        b = a.copy(); b[3, 4, 1] += delta
        pb = image.write_channels(tmp_path / "b.exr", b, ["R", "G", "B"])
        assert run(["compare", pb, pa], capsys)[0] == code
    b = a.copy(); b[3, 4, 1] += 0.02
    pb = image.write_channels(tmp_path / "b.exr", b, ["R", "G", "B"])
    assert run(["compare", pb, pa, "--failpercent", "5"], capsys)[0] == 1   # 1 of 64 pixels: under 5%


def test_edge_mask_from_coverage_and_depth():
    H = W = 12
    names = ["R", "G", "B", "A", "se.R", "se.G", "se.B", "shape", "depth"]
    ref = np.zeros((H, W, 9), np.float32)
    ref[:, :6, 3] = 1.0
    ref[:, 6, 3] = 0.5                 # a silhouette column
    ref[:, :6, 8] = 2.0
    ref[:3, :6, 8] = 4.0               # a depth jump between rows 2 and 3
    e = compare.edge_mask(ref, names)
    assert e[:, 5:8].all() and not e[:, 9:].any()          # silhouette, dilated by one pixel
    assert e[1:5, 0].all() and not e[7:, 0].any()          # depth discontinuity, dilated
