"""raster compare: the right exit code on a matching pair, a biased pair, a NaN image, a size
mismatch and a file error; and the statistical test's parts: its size (false failures of a correct
image, on synthetic data whose truth is known), its power, and the pixel classes."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from cli.main import main
from raster import compare, image, pipeline, scene
from references import store, validate

ROOT = Path(__file__).resolve().parents[1]
CHECK = ROOT / "scenes" / "checks" / "falloff_angle.toml"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The rasterizer's image of a check scene (at the check's spp), the same at a quarter of the
    samples, and the stored reference."""
    ref = store.reference(CHECK)
    d = tmp_path_factory.mktemp("cmp")
    sc = scene.load(CHECK)
    image.write(d / "test.exr", pipeline.render(sc))
    image.write(d / "coarse.exr", pipeline.render(validate._with(sc, validate.coarser_spp(sc.render.spp))))
    return d / "test.exr", ref, d / "coarse.exr"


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


def test_matching_pair_passes_with_and_without_the_coarse_image(rendered, capsys):
    test, ref, coarse = rendered
    code, out, _ = run(["compare", test, ref], capsys)
    assert code == 0, out
    assert out.strip().endswith("PASS") and "taken as converged" in out
    code, out, _ = run(["compare", test, ref, "--coarse", coarse], capsys)
    assert code == 0 and "measured from --coarse" in out


def test_check_names_the_stored_reference(rendered, capsys, tmp_path):
    """--check NAME judges TEST against that check's stored reference (found through the manifest):
    the same verdict as naming the file; a 1% gain fails it; an unknown name or both REF and --check
    is one line and exit 2; --store names another store."""
    test, ref, _ = rendered
    code, out, _ = run(["compare", test, "--check", CHECK.stem], capsys)
    assert code == 0 and f"vs {ref}:" in out and out.strip().endswith("PASS"), out
    brighter = variant(test, tmp_path / "g.exr", lambda p, n: p * np.where(
        np.isin(n, ["R", "G", "B"]), 1.01, 1.0).astype(np.float32))
    assert run(["compare", brighter, "--check", CHECK.stem], capsys)[0] == 2
    code, _, err = run(["compare", test, "--check", "no_such_check"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "no_such_check" in err and "cosine_30" in err, err
    code, _, err = run(["compare", test, ref, "--check", CHECK.stem], capsys)
    assert code == 2 and "one of them" in err
    code, _, err = run(["compare", test, "--check", CHECK.stem, "--store", tmp_path / "empty"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "build it with" in err, err


def test_a_bias_in_one_channel_fails_though_no_single_pixel_does(rendered, capsys, tmp_path):
    """The old global test pooled R, G and B, so a bias in one channel hid: it is tested per channel.
    2e-5 of G is about 0.4 se at a typical pixel of this check, so no pixel fails; the bias test does."""
    biased = variant(rendered[0], tmp_path / "b.exr", lambda p, n: p * np.where(
        np.array(n) == "G", 1.00002, 1.0).astype(np.float32))
    code, out, _ = run(["compare", biased, rendered[1], "--json"], capsys)
    m = json.loads(out)
    assert code == 2 and m["verdict"] == "FAILURE"
    failed = [t["name"] for t in m["tests"] if not t["passed"]]
    assert failed and all(name.split()[1] == "G" for name in failed), failed
    assert any(name.startswith("bias G") for name in failed)


def test_an_unconverged_image_fails_unless_its_error_is_measured(capsys, tmp_path):
    """16 spp of the falloff check is not converged against the reference's noise: judged as converged
    it fails; given its own quarter-spp render (its integration error measured), it passes."""
    sc = scene.load(CHECK)
    image.write(tmp_path / "t16.exr", pipeline.render(validate._with(sc, 16)))
    image.write(tmp_path / "t4.exr", pipeline.render(validate._with(sc, 4)))
    ref = store.reference(CHECK)
    assert run(["compare", tmp_path / "t16.exr", ref], capsys)[0] == 2
    assert run(["compare", tmp_path / "t16.exr", ref, "--coarse", tmp_path / "t4.exr"], capsys)[0] == 0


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
    code, out, _ = run(["compare", *rendered[:2], "--json", "--diff", tmp_path / "d.exr"], capsys)
    m = json.loads(out)
    assert code == 0 and set(m) >= {"mean_error", "rms_error", "max_error", "max_pixel", "rel_mse", "tests"}
    assert {t["family"] for t in m["tests"]} == {"pixels", "edges", "bias", "excess"}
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


NAMES = ["R", "G", "B", "A", "se.R", "se.G", "se.B", "spread.R", "spread.G", "spread.B", "shape", "depth", "region",
         "cut"]


def test_edge_mask_from_coverage_depth_and_the_references_cuts():
    H = W = 12
    ref = np.zeros((H, W, len(NAMES)), np.float32)
    ref[:, :6, 3] = 1.0
    ref[:, 6, 3] = 0.5                 # a silhouette column
    ref[:, :6, 11] = 2.0
    ref[:3, :6, 11] = 4.0              # a depth jump between rows 2 and 3
    ref[9, 2, 13] = 1.0                # a pixel the reference marked as holding a jump (a texel boundary)
    e = compare.edge_mask(ref, NAMES)
    assert e[:, 5:8].all() and not e[:, 9:].any()          # silhouette, dilated by one pixel
    assert e[1:5, 0].all() and not e[6, 0]                 # depth discontinuity, dilated
    assert e[8:11, 2].all() and e[9, 1:4].all() and not e[11, 2]


def synthetic(truth, se_pixel, K, rng):
    """A reference of K Gaussian batches around ``truth`` whose mean has standard error se_pixel."""
    b = truth[None] + rng.standard_normal((K,) + truth.shape) * se_pixel * math.sqrt(K)
    mean, se = b.mean(0), b.std(0, ddof=1) / math.sqrt(K)
    H, W, _ = truth.shape
    ref = np.zeros((H, W, len(NAMES)), np.float32)
    ref[..., :3], ref[..., 3], ref[..., 4:7] = mean, 1.0, se
    ref[..., 7:10] = se * math.sqrt(K * 64)
    ref[..., 10], ref[..., 11], ref[..., 12] = 1.0, 3.0, (np.arange(W)[None, :] * 3 // W)
    return ref, {"raster:batches": K, "raster:spp": 64}


def test_a_correct_image_fails_at_most_alpha_of_the_time():
    """The size of the whole test, all four families together, on synthetic references whose truth is
    known: a TEST equal to the truth fails in at most alpha of 400 trials (expected ~alpha or less)."""
    rng = np.random.default_rng(7)
    truth = 0.2 + rng.random((24, 24, 3))
    fails = 0
    for _ in range(400):
        ref, meta = synthetic(truth, 1e-3, 16, rng)
        res = compare.compare(truth.astype(np.float32), list("RGB"), ref, NAMES, compare.Options(), meta)
        fails += res.status > compare.WARN
    assert fails <= 0.01 * 400 + 3 * math.sqrt(0.01 * 400), fails     # alpha 1%, 3 sigma of binomial slack


def test_small_errors_of_each_kind_fail():
    """Power on the same synthetic data: a one-pixel error of 8 se (pixels), a 0.3% bias of one channel
    in one region (bias), and a random scatter of 1.5 se in every pixel of a region (excess)."""
    rng = np.random.default_rng(8)
    truth = 0.2 + rng.random((24, 24, 3))
    ref, meta = synthetic(truth, 1e-3, 16, rng)
    cases = {"pixels": truth.copy(), "bias": truth.copy(), "excess": truth.copy()}
    cases["pixels"][5, 5, 0] += 8 * 1e-3
    region = ref[..., NAMES.index("region")] == 1
    cases["bias"][..., 2][region] *= 1.003
    cases["excess"][..., 1][region] += rng.standard_normal(int(region.sum())) * 1.5e-3
    for family, t in cases.items():
        res = compare.compare(t.astype(np.float32), list("RGB"), ref, NAMES, compare.Options(), meta)
        failed = {x.family for x in res.tests if not x.passed}
        assert family in failed, (family, [(x.name, x.value) for x in res.tests if x.family == family])


def test_nothing_tested_is_a_failure():
    """A reference whose every pixel is an edge leaves no interior pixel: that fails, never passes."""
    rng = np.random.default_rng(9)
    truth = 0.5 + rng.random((8, 8, 3))
    ref, meta = synthetic(truth, 1e-3, 16, rng)
    ref[..., NAMES.index("cut")] = 1.0
    res = compare.compare(truth.astype(np.float32), list("RGB"), ref, NAMES, compare.Options(), meta)
    assert res.status == compare.FAIL and any("no interior pixel" in r for r in res.reasons)


def test_the_printed_critical_value_agrees_with_every_verdict():
    """Each test prints its critical value beside its statistic ("|z| <= c" or "z <= c"): over
    passing and failing synthetic cases, a verdict is a pass exactly when the statistic is within it.
    (A two-sided level in the excess test's one-sided critical value, or twice the bias test's level,
    fail this: tried.)"""
    import re
    rng = np.random.default_rng(11)
    truth = 0.2 + rng.random((24, 24, 3))
    seen = {True: 0, False: 0}
    near = {"bias": 0, "excess": 0}
    for k in range(150):
        ref, meta = synthetic(truth, 1e-3, 16, rng)
        t = truth.copy()
        region = ref[..., NAMES.index("region")] == 1
        t[..., k % 3][region] *= 1 + rng.uniform(0, 4e-4)                          # biases around the critical value
        t[..., 1][region] += rng.standard_normal(int(region.sum())) * rng.uniform(0, 8e-4)   # scatter likewise
        res = compare.compare(t.astype(np.float32), list("RGB"), ref, NAMES, compare.Options(), meta)
        for x in res.tests:
            m = re.match(r"(\|z\||z) <= ([-0-9.e+]+) ", x.threshold)
            if x.family == "edges" and m is None:
                continue
            assert m, x.threshold
            stat = abs(x.value) if m.group(1) == "|z|" else x.value
            crit = float(m.group(2))
            if abs(stat - crit) > 2e-3 * crit:                                     # the printed value's rounding
                assert x.passed == (stat <= crit), (x.name, x.value, x.threshold, x.passed)
                seen[x.passed] += 1
                if x.family in near and 0 < stat - crit < 0.3:
                    near[x.family] += 1
    assert seen[True] > 50 and seen[False] > 10, seen
    assert min(near.values()) >= 3, near          # statistics just past the critical value, in both families


def test_bands_judge_the_means_of_distance_bands_not_the_pixels():
    """Options.bands: a TEST blurred along each row (a mip-map's blur: every row's mean kept) fails the
    pixel tests and passes the band means; 1% more light in the farthest band fails that band alone."""
    rng = np.random.default_rng(5)
    H, W = 64, 64
    depth = np.repeat(np.geomspace(1.0, 20.0, H)[:, None], W, 1)
    r = 0.5 + 0.4 * (rng.random((H, W, 1)) > 0.5) * np.ones((1, 1, 3))
    se = np.full((H, W, 3), 1e-3)
    ref = np.concatenate([r, np.ones((H, W, 1)), se, np.zeros((H, W, 3)), np.zeros((H, W, 1)), depth[..., None]], -1)
    names = ["R", "G", "B", "A", "se.R", "se.G", "se.B", "spread.R", "spread.G", "spread.B", "shape", "depth"]
    bands = compare.distance_bands(ref, names, 4)
    assert sorted(np.bincount(bands.ravel())) == [H * W // 4] * 4 and (bands[0] == 0).all() and (bands[-1] == 3).all()
    blurred = r.mean(axis=1, keepdims=True) * np.ones((1, W, 1))        # each row's mean, everywhere in it
    meta = {"raster:batches": 16, "raster:spp": 64}
    pixels = compare.compare(blurred, ["R", "G", "B"], ref, names, compare.Options(), meta)
    assert pixels.status == compare.FAIL
    by_band = compare.compare(blurred, ["R", "G", "B"], ref, names, compare.Options(bands=4), meta)
    assert by_band.status == compare.PASS and {t.family for t in by_band.tests} == {"bands"}
    far = blurred.copy()
    far[bands == 3] *= 1.01
    res = compare.compare(far, ["R", "G", "B"], ref, names, compare.Options(bands=4), meta)
    assert {t.name for t in res.tests if not t.passed} == {"band 3 mean R", "band 3 mean G", "band 3 mean B"}
