"""Image comparison: TEST against REF, with metrics and a verdict (idiff's exit codes).

Metrics come from OpenImageIO's ``ImageBufAlgo.compare`` (mean, RMS and max error and
its pixel), plus the relative MSE, mean((t - r)^2 / (r^2 + 0.01)), and NVIDIA FLIP
where the ``flip-evaluator`` package is installed.

When REF carries per-pixel standard errors (channels se.R, se.G, se.B, written by
``raster reference build``), the verdict is statistical:

- interior pixels: z = |t - r| / sigma, judged against Student's t with K - 1 degrees of
  freedom (K batches made se) at the Sidak-corrected level 1 - (1 - alpha)^(1/n) for n
  tests, so that alpha is the chance of any false failure. sigma^2 = se^2 + s^2 / m +
  (floor r)^2: when TEST says it averaged m samples per pixel (its raster:spp), it is
  itself an estimate of the pixel's area average, whose error is modelled as that of m
  independent samples of the pixel's radiance, of variance s^2 = se^2 K n_ref (the
  reference's own measure of the radiance's spread inside the pixel). That spread is
  large only where the pixel holds an edge (of texture, shading or occlusion), so smooth
  pixels keep the reference's full sharpness;
- a global bias z-score over the interior, sum(t - r) / sqrt(sum(se^2 + (floor r)^2)
  + (bias_floor sum |r|)^2), which catches a small uniform bias no single pixel shows
  (a 0.5% bias fails; bias_floor = 0.05% leaves room for the rasterizer's own
  fixed-pattern integration of each pixel, measured at 0.01% on the falloff check);
- silhouette and depth-discontinuity pixels (from REF's A, shape and depth channels,
  dilated by one pixel) are judged apart: the fraction of them whose error exceeds
  edge_threshold x the image's peak must stay under edge_fraction.

Without standard errors, a pixel fails past ``fail`` and warns past ``warn`` (absolute),
and the images fail when more than ``failpercent`` % of pixels fail, as idiff does.

NaN or Inf anywhere in TEST always fails (OpenImageIO's compare lets NaN through).
Images of different sizes or colour channels are a mismatch, never padded.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import OpenImageIO as oiio

from .errors import RasterError, quiet_stderr

PASS, WARN, FAIL, MISMATCH, FILE_ERROR = 0, 1, 2, 3, 4
STATUS = {PASS: "PASS", WARN: "WARNING", FAIL: "FAILURE", MISMATCH: "MISMATCH", FILE_ERROR: "FILE ERROR"}
COLOUR = ("R", "G", "B")
SE = ("se.R", "se.G", "se.B")


@dataclasses.dataclass
class Options:
    alpha: float = 0.01          # family-wise significance of the per-pixel test
    floor: float = 2e-3          # relative noise floor added to the reference's standard error
    bias_z: float = 5.0          # fail past this global bias z-score (warn past 3)
    bias_floor: float = 5e-4     # relative floor of the bias test: the rasterizer's own sampling error
    edge_threshold: float = 0.05
    edge_fraction: float = 0.1
    fail: float = 0.01           # without standard errors: absolute per-pixel thresholds
    warn: float = 0.001
    failpercent: float = 0.0
    dof: int | None = None       # degrees of freedom of se (K - 1); None: read from REF, else normal
    test_spp: int | None = None  # samples per pixel of TEST; None: read from TEST, else TEST is exact


@dataclasses.dataclass
class Result:
    status: int
    metrics: dict
    reasons: list
    error: np.ndarray            # (H, W, 3) |t - r|
    edge: np.ndarray | None      # (H, W) bool, pixels judged apart

    @property
    def verdict(self) -> str:
        return STATUS[self.status]


class FileError(RasterError):
    pass


class Mismatch(RasterError):
    pass


def read(path) -> tuple[np.ndarray, list[str], dict]:
    """(H, W, C) float32 pixels, channel names and the metadata of an image file."""
    with quiet_stderr():
        buf = oiio.ImageBuf(str(path))
        if buf.has_error or buf.spec().width == 0:
            raise FileError(f"cannot read the image: {buf.geterror() or 'unknown format'}", str(path))
        px = buf.get_pixels(oiio.FLOAT)
    if px is None or buf.has_error:
        raise FileError(f"cannot read the image: {buf.geterror()}", str(path))
    spec = buf.spec()
    meta = {a.name: a.value for a in spec.extra_attribs}
    return np.asarray(px, np.float32).reshape(spec.height, spec.width, spec.nchannels), list(spec.channelnames), meta


def channels(pixels, names, wanted, where) -> np.ndarray:
    missing = [c for c in wanted if c not in names]
    if missing:
        raise Mismatch(f"has no channel {', '.join(missing)} (channels: {', '.join(names)})", where)
    return pixels[..., [names.index(c) for c in wanted]]


def edge_mask(ref, names) -> np.ndarray | None:
    """Silhouette and depth-discontinuity pixels of REF (from A, shape, depth), dilated by one pixel."""
    if "A" not in names:
        return None
    a = ref[..., names.index("A")]
    edge = (a > 1e-6) & (a < 1 - 1e-6)
    if "shape" in names:
        s = ref[..., names.index("shape")]
        edge |= np.abs(s - np.round(s)) > 1e-4                 # a pixel average across two shapes
        edge |= _neighbour_diff(s) > 0.5
    if "depth" in names:
        d = ref[..., names.index("depth")]
        edge |= _neighbour_diff(d) > 0.05 * np.maximum(np.abs(d), 1e-6)   # a jump, not a slope
    grown = edge.copy()
    grown[1:] |= edge[:-1]; grown[:-1] |= edge[1:]
    grown[:, 1:] |= edge[:, :-1]; grown[:, :-1] |= edge[:, 1:]
    return grown


def _neighbour_diff(x):
    d = np.zeros_like(x)
    d[1:] = np.maximum(d[1:], np.abs(x[1:] - x[:-1])); d[:-1] = np.maximum(d[:-1], np.abs(x[1:] - x[:-1]))
    d[:, 1:] = np.maximum(d[:, 1:], np.abs(x[:, 1:] - x[:, :-1]))
    d[:, :-1] = np.maximum(d[:, :-1], np.abs(x[:, 1:] - x[:, :-1]))
    return d


def _oiio_metrics(t, r, fail, warn) -> dict:
    def buf(a):
        b = oiio.ImageBuf(oiio.ImageSpec(a.shape[1], a.shape[0], a.shape[2], oiio.FLOAT))
        b.set_pixels(oiio.ROI(), np.ascontiguousarray(a, np.float32))
        return b
    c = oiio.ImageBufAlgo.compare(buf(t), buf(r), fail, warn)
    return {"mean_error": c.meanerror, "rms_error": c.rms_error, "max_error": c.maxerror,
            "max_pixel": [int(c.maxx), int(c.maxy)], "max_channel": COLOUR[int(c.maxc)] if 0 <= c.maxc < 3 else None,
            "psnr": c.PSNR, "n_fail": int(c.nfail), "n_warn": int(c.nwarn)}


def _flip(t, r):
    try:
        import flip_evaluator as flip
    except ImportError:
        return None
    try:   # HDR FLIP with a pinned exposure range, so runs are comparable
        _, value, _ = flip.evaluate(np.ascontiguousarray(r, np.float32), np.ascontiguousarray(t, np.float32), "HDR",
                                    parameters={"startExposure": -4.0, "stopExposure": 2.0, "numExposures": 4})
        return float(value)
    except BaseException:   # FLIP calls sys.exit on arguments it rejects
        return None


def t_sf(z, dof):
    """Two-sided tail probability of |z| under Student's t (dof None: the normal)."""
    from scipy import stats
    return 2 * (stats.norm.sf(z) if dof is None else stats.t.sf(z, dof))


def compare(test, test_names, ref, ref_names, opts: Options = Options(), ref_meta: dict | None = None,
            where=("TEST", "REF"), test_meta: dict | None = None) -> Result:
    """Compare two images given as arrays with channel names."""
    if test.shape[:2] != ref.shape[:2]:
        raise Mismatch(f"sizes differ: TEST is {test.shape[1]}x{test.shape[0]}, REF is {ref.shape[1]}x{ref.shape[0]}")
    t = channels(test, test_names, COLOUR, where[0]).astype(np.float64)
    r = channels(ref, ref_names, COLOUR, where[1]).astype(np.float64)
    reasons, status = [], PASS
    bad = ~np.isfinite(t)
    metrics = {"width": test.shape[1], "height": test.shape[0], "nonfinite_pixels": int(bad.any(-1).sum())}
    if bad.any():
        y, x = np.argwhere(bad.any(-1))[0]
        reasons.append(f"TEST has {int(bad.any(-1).sum())} NaN/Inf pixels (first at x={x}, y={y})")
        status = FAIL
        t = np.where(bad, 0.0, t)
    err = np.abs(t - r)
    metrics.update(_oiio_metrics(t, r, opts.fail, opts.warn))
    metrics["rel_mse"] = float(np.mean((t - r) ** 2 / (r ** 2 + 1e-2)))
    flip = _flip(t, r)
    if flip is not None:
        metrics["flip"] = flip
    edge = None
    if all(c in ref_names for c in SE):
        se = channels(ref, ref_names, SE, where[1]).astype(np.float64)
        edge = edge_mask(ref, ref_names)
        interior = ~edge if edge is not None else np.ones(t.shape[:2], bool)
        dof = opts.dof
        if dof is None and ref_meta and "raster:batches" in ref_meta:
            dof = int(ref_meta["raster:batches"]) - 1
        m = opts.test_spp or (test_meta or {}).get("raster:spp")
        n_ref = (ref_meta or {}).get("raster:spp")
        K = (ref_meta or {}).get("raster:batches")
        spread = se ** 2 * (K * n_ref / m) if m and n_ref and K else 0.0
        sigma = np.sqrt(se ** 2 + spread + (opts.floor * np.abs(r)) ** 2 + 1e-12)
        z = err / sigma
        n = int(interior.sum()) * 3
        metrics.update({"interior_pixels": int(interior.sum()), "edge_pixels": int((~interior).sum()), "dof": dof,
                        "test_spp": int(m) if m else None})
        if n:
            level = -math.expm1(math.log1p(-opts.alpha) / n)            # Sidak: 1 - (1 - alpha)^(1/n)
            zi = z[interior]
            p = t_sf(zi, dof)
            failing = int((p < level).sum())
            worst = np.unravel_index(np.argmax(np.where(interior[..., None], z, -1)), z.shape)
            bias = float(np.sum((t - r)[interior]) / math.sqrt(np.sum(sigma[interior] ** 2)
                                                                + (opts.bias_floor * np.sum(np.abs(r[interior]))) ** 2))
            metrics.update({"z_max": float(zi.max()), "z_max_pixel": [int(worst[1]), int(worst[0])],
                            "z_level": level, "z_failing": failing, "bias_z": bias,
                            "bias_relative": float(np.sum((t - r)[interior]) / max(np.sum(np.abs(r[interior])), 1e-30))})
            if failing:
                reasons.append(f"{failing} interior pixel channels differ beyond the reference's noise "
                               f"(max z = {zi.max():.2f} at x={worst[1]}, y={worst[0]}; Sidak level {level:.1e})")
                status = max(status, FAIL)
            if abs(bias) > opts.bias_z:
                reasons.append(f"global bias z = {bias:+.2f} (|z| > {opts.bias_z:g}): TEST is "
                               f"{'brighter' if bias > 0 else 'darker'} by {100 * metrics['bias_relative']:+.3f}%")
                status = max(status, FAIL)
            elif abs(bias) > 3:
                reasons.append(f"global bias z = {bias:+.2f} (warning past 3)")
                status = max(status, WARN)
        if edge is not None and edge.any():
            peak = max(float(r.max()), 1e-30)
            frac = float(np.mean(err[edge].max(-1) > opts.edge_threshold * peak))
            metrics["edge_fail_fraction"] = frac
            if frac > opts.edge_fraction:
                reasons.append(f"{100 * frac:.1f}% of edge pixels differ by more than "
                               f"{opts.edge_threshold:g} x peak (allowed {100 * opts.edge_fraction:g}%)")
                status = max(status, FAIL)
    else:
        npix = t.shape[0] * t.shape[1]
        fail_pct = 100.0 * metrics["n_fail"] / npix
        if metrics["n_fail"] and fail_pct > opts.failpercent:
            reasons.append(f"{metrics['n_fail']} pixels ({fail_pct:.3g}%) differ by more than {opts.fail:g}")
            status = max(status, FAIL)
        elif metrics["n_warn"] or metrics["n_fail"]:
            reasons.append(f"{metrics['n_warn']} pixels differ by more than {opts.warn:g}")
            status = max(status, WARN)
    return Result(status, metrics, reasons, err.astype(np.float32), edge)


def compare_files(test_path, ref_path, opts: Options = Options()) -> Result:
    t, tn, tmeta = read(test_path)
    r, rn, meta = read(ref_path)
    return compare(t, tn, r, rn, opts, meta, (str(test_path), str(ref_path)), tmeta)
