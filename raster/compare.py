"""Image comparison: TEST against REF, with metrics and a verdict (idiff's exit codes).

Metrics come from OpenImageIO's ``ImageBufAlgo.compare`` (mean, RMS and max error and
its pixel), plus the relative MSE, mean((t - r)^2 / (r^2 + 0.01)), and NVIDIA FLIP
where the ``flip-evaluator`` package is installed.

When REF carries per-pixel standard errors (se.R, se.G, se.B, written by
``raster reference build``), the verdict is statistical (docs/statistics.md gives the
reasoning and the measured power). Every pixel is either an *edge* (a silhouette or depth
jump, from REF's A, shape and depth channels, or a jump of the radiance inside the pixel,
from REF's cut channel: the specular term's cut at n.l = 0, a nearest-filtered texel
boundary; dilated by one pixel) or *interior*. With t and r the two images, se REF's standard error, q TEST's own
integration error where it is known (``test_error``: TEST minus the same render at a
quarter of the samples, or at a coarser tessellation; else taken as 0, TEST converged),
and a float32 floor f = floor |r| + floor_abs peak:

    interior:  sigma^2 = se^2 + q^2 + f^2
    edge:      sigma^2 = se^2 + s^2 / m + q^2 + f^2 + (c / N)^2

(s: REF's radiance spread inside the pixel, m: TEST's samples per pixel, read from its
``raster:spp``, 1 if unknown: TEST judged as m independent samples there; c: the range of
r over the pixel's 3x3 neighbourhood, N: REF's samples per pixel, so that a sliver REF's
samples all missed is allowed). z = (t - r) / sigma is judged against Student's t with K - 1
degrees of freedom (se is estimated from K batches; the other terms, fixed, only thin the
tails, so this is conservative), or the normal where se = 0. Four families of tests, each
at alpha / 4, so that alpha bounds the chance that a correct TEST fails at all:

- pixels: every interior pixel and channel, Sidak-corrected over their number;
- edges: every edge pixel and channel as the pixels test, with the edge sigma; and at most
  ``edge_fraction`` of them may differ by more than ``edge_threshold`` x the image's peak
  beyond z s / sqrt(m), what TEST's m samples explain at the family's level (z: the normal's
  two-sided critical value at alpha / 4);
- bias: per channel, per region of the interior (dim, lit, highlight: REF's ``region``
  channel, from Mitsuba's own partial renders) and over the edge pixels, sum(t - r)
  against sqrt(sum(sigma^2 - f^2) + (|sum q| + sum f)^2): the floors and TEST's
  integration error counted as if they all had one sign, the rest as independent;
- excess: per channel and the same groups (of at least EXCESS_MIN pixels with se > 0),
  sum(z^2) against its distribution under t_(K-1), a scaled chi-square of matched mean
  and variance (a change too small for any one pixel, spread over many, of either sign).

Without standard errors, a pixel fails past ``fail`` and warns past ``warn`` (absolute),
and the images fail when more than ``failpercent`` % of pixels fail, as idiff does.

NaN or Inf anywhere in TEST always fails (OpenImageIO's compare lets NaN through).
Images of different sizes or colour channels are a mismatch, never padded. A comparison
that tests no pixel fails: it would pass with nothing tested.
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
SPREAD = ("spread.R", "spread.G", "spread.B")
REGIONS = ("dim", "lit", "highlight")
FAMILIES = ("pixels", "edges", "bias", "excess")


@dataclasses.dataclass
class Options:
    """The thresholds of a comparison: the one place their defaults are written (the scene's
    [check] table, ``raster compare`` and ``raster validate`` all start from these)."""
    alpha: float = 0.01          # chance that a correct TEST fails any test (split over the four families)
    floor: float | None = None   # relative floor (float32 rounding); None: REF's raster:floor, else FLOOR
    floor_abs: float | None = None   # absolute floor, x REF's peak; None: REF's raster:floor_abs, else FLOOR_ABS
    spread: float = 0.05         # radiance std / mean inside a pixel above which it holds an edge
    edge_threshold: float = 0.05  # edge pixels: error allowed, as a fraction of the image's peak ...
    edge_fraction: float = 0.1   # ... by at most this fraction of them
    fail: float = 0.01           # without standard errors: absolute per-pixel thresholds
    warn: float = 0.001
    failpercent: float = 0.0
    dof: int | None = None       # degrees of freedom of se (K - 1); None: read from REF, else normal
    test_spp: int | None = None  # samples per pixel of TEST; None: read from TEST, else 1 at edges
    bands: int | None = None     # judge the means of this many bands of distance instead of pixels (see BANDS)


CHECK_OPTIONS = ("alpha", "floor", "floor_abs", "spread", "edge_threshold", "edge_fraction", "bands")
FLOOR, FLOOR_ABS = 1e-6, 1e-7
SPREAD_ROUNDING = math.sqrt(2.0 ** -23)   # the relative spread REF's float32 moments cannot resolve
EXCESS_MIN = 30        # pixels: below that the excess test's approximation is poor; the pixel test judges them


def float_floor(p: float = 0.0) -> tuple[float, float]:
    """(floor, floor_abs) for a scene whose largest specular exponent is p (0: none).

    Both renderers work in float32: positions, normals and n.h carry rounding of a few 1e-7,
    and the lobe (n.h)^p turns a rounding delta of n.h into a relative error p delta. Measured
    against the float64 closed form on the same triangles (the highlight checks, pixel
    centres): at most 6e-6 at p = 10, 2e-5 at p = 100, 1.5e-4 at p = 1000, relative to the
    pixel; so the relative floor is 1e-6 + 2.5e-7 p (docs/statistics.md).
    """
    return FLOOR + 2.5e-7 * p, FLOOR_ABS


@dataclasses.dataclass
class Test:
    """One statistical test of a comparison, for tables and reports."""
    family: str
    name: str                    # e.g. "bias R lit"
    value: float                 # its statistic (a z-score, or a fraction)
    threshold: str
    passed: bool
    n: int                       # pixel channels it covers


@dataclasses.dataclass
class Result:
    status: int
    metrics: dict
    reasons: list
    error: np.ndarray            # (H, W, 3) |t - r|
    edge: np.ndarray | None      # (H, W) bool, pixels judged apart
    tests: list = dataclasses.field(default_factory=list)
    failing: np.ndarray | None = None   # (H, W) 0 pass, 1 interior pixel fails, 2 edge pixel fails
    floor: np.ndarray | None = None     # (H, W, 3) the float floor f the statistics used

    @property
    def verdict(self) -> str:
        return STATUS[self.status]


class FileError(RasterError):
    pass


class Mismatch(RasterError):
    pass


def read(path) -> tuple[np.ndarray, list[str], dict]:
    """(H, W, C) float32 pixels, channel names and the metadata of an image file."""
    from .image import image_buf, oiio_path
    with quiet_stderr(), oiio_path(path) as name:
        buf = image_buf(name)
        buf.read(force=True)                # now: the name may not outlive this block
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


def _dilate(mask: np.ndarray) -> np.ndarray:
    grown = mask.copy()
    grown[1:] |= mask[:-1]; grown[:-1] |= mask[1:]
    grown[:, 1:] |= mask[:, :-1]; grown[:, :-1] |= mask[:, 1:]
    return grown


def edge_mask(ref, names, spread: float | None = None) -> np.ndarray | None:
    """The pixels judged as edges, dilated by one pixel: silhouettes and depth discontinuities
    (from REF's A, shape and depth), and the pixels where the radiance jumps inside the pixel
    otherwise: REF's ``cut`` channel where it has one (the reference marks the specular cut at
    n.l = 0 and nearest-filtered texel boundaries), else, with ``spread``, the pixels whose
    radiance varies inside them by more than that fraction of their mean. None without A."""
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
    if "cut" in names:
        edge |= ref[..., names.index("cut")] > 0.5
    elif spread is not None and all(c in names for c in SPREAD):
        s = channels(ref, names, SPREAD, "REF").astype(np.float64)
        r = np.abs(channels(ref, names, COLOUR, "REF").astype(np.float64))
        edge |= (s > spread * (r + FLOOR_ABS * max(float(r.max()), 1e-30))).any(-1)
    return _dilate(edge)


def distance_bands(ref, names, n: int) -> np.ndarray:
    """(H, W) band of each pixel, 0 nearest to n - 1 farthest, -1 for none: the pixels fully covered
    by a surface (REF's A = 1; a receding plane's depth slope, which edge_mask calls a jump near the
    horizon, stays in), split at quantiles of log depth into n bands of equal pixel counts."""
    if "A" not in names or "depth" not in names:
        raise Mismatch("judging bands of distance needs REF's A and depth channels", "REF")
    a, d = ref[..., names.index("A")], ref[..., names.index("depth")]
    cov = (a > 1 - 1e-6) & (d > 0)
    out = np.full(a.shape, -1, np.int64)
    if cov.sum() < n:
        return out
    ld = np.log(d[cov])
    cuts = np.quantile(ld, np.linspace(0, 1, n + 1)[1:-1])
    out[cov] = np.searchsorted(cuts, ld, side="right")
    return out


def _neighbour_diff(x):
    d = np.zeros_like(x)
    d[1:] = np.maximum(d[1:], np.abs(x[1:] - x[:-1])); d[:-1] = np.maximum(d[:-1], np.abs(x[1:] - x[:-1]))
    d[:, 1:] = np.maximum(d[:, 1:], np.abs(x[:, 1:] - x[:, :-1]))
    d[:, :-1] = np.maximum(d[:, :-1], np.abs(x[:, 1:] - x[:, :-1]))
    return d


def _local_range(r: np.ndarray) -> np.ndarray:
    """max - min of r over each pixel's 3x3 neighbourhood, per channel."""
    p = np.pad(r, ((1, 1), (1, 1), (0, 0)), mode="edge")
    H, W = r.shape[:2]
    win = [p[i:i + H, j:j + W] for i in range(3) for j in range(3)]
    return np.max(win, axis=0) - np.min(win, axis=0)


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
    """Two-sided tail probability of |z| under Student's t (dof None or inf: the normal)."""
    from scipy import stats
    if dof is None:
        return 2 * stats.norm.sf(z)
    dof = np.minimum(np.asarray(dof, np.float64), 1e7)      # past that, t is the normal to 1e-7
    return 2 * stats.t.sf(z, dof)


def sigma2(se, floor, errors=()):
    """A pixel's variance under the test: the reference's se^2, the float floor^2 and each known
    error term's square (TEST's own integration errors, another reference's se). The one place this
    sum is written: compare's z, validate's convergence row and its reference-against-reference row."""
    return se ** 2 + floor ** 2 + sum((np.asarray(e, np.float64) ** 2 for e in errors), 0.0)


def t_isf(level: float, dof) -> float:
    """The critical |z|: the two-sided tail t_sf(|z|, dof) equals ``level`` there (dof None: the normal)."""
    from scipy import stats
    if dof is None or not np.isfinite(dof):
        return float(stats.norm.isf(level / 2))
    return float(stats.t.isf(level / 2, min(float(dof), 1e7)))


def sidak(alpha: float, n: int) -> float:
    """The per-test level 1 - (1 - alpha)^(1/n) that keeps the chance of any false failure at alpha."""
    return -math.expm1(math.log1p(-alpha) / max(n, 1))


def _t_moments(dof: float) -> tuple[float, float]:
    """Mean and variance of z^2 for z ~ t_dof (dof > 4); the normal's (1, 2) for dof None."""
    if dof is None or not math.isfinite(dof):
        return 1.0, 2.0
    return dof / (dof - 2), 2 * dof ** 2 * (dof - 1) / ((dof - 2) ** 2 * (dof - 4))


class Statistics:
    """The statistical part of a comparison, once per pair (see the module's docstring).

    Arrays: t, r, se (H, W, 3) float64; spread (H, W, 3) or None; region (H, W) ints;
    edge (H, W) bool; test_error: a list of (H, W, 3) signed estimates of TEST's own error.
    """

    def __init__(self, t, r, se, opts: Options, dof, n_ref, m, edge, spread=None, region=None, test_error=(),
                 floors=(FLOOR, FLOOR_ABS), sampled_interior=False, bands=None):
        self.opts, self.dof = opts, dof
        self.t, self.r, self.se = t, r, se
        H, W, _ = t.shape
        self.edge = edge if edge is not None else np.zeros((H, W), bool)
        self.region = region if region is not None else np.ones((H, W), np.int64)
        peak = max(float(np.abs(r).max()), 1e-30)
        self.f = opts.floor if opts.floor is not None else floors[0]
        self.fa = opts.floor_abs if opts.floor_abs is not None else floors[1]
        self.floor = self.f * np.abs(r) + self.fa * peak
        d = [np.asarray(e, np.float64) for e in test_error]
        self.d = d
        # only se^2 is estimated (from K batches, K - 1 degrees of freedom); everything else is fixed
        est = se ** 2
        base = sigma2(se, self.floor, d) + np.zeros_like(t)
        known = base - est
        # at edges TEST is judged as m independent samples of the pixel (a conservative model of a
        # fixed sample pattern), and REF may have missed a sliver smaller than 1/N of the pixel;
        # ``sampled_interior`` judges the interior so too (a renderer whose own integration error is
        # not measured: `raster suite run`)
        s = spread if spread is not None else se * math.sqrt(n_ref or 1)
        if spread is not None:
            # REF's spread is sqrt(E[L^2] - E[L]^2) of float32 moments: below about SPREAD_ROUNDING |r|
            # that difference is rounding, and a pixel whose radiance varies a little reads 0 (a
            # magnified bilinear texture's flat corners). There it is taken as at least that, but no
            # more than the pixel's 3x3 neighbourhood varies, so that a uniform region keeps 0
            s = np.maximum(s, np.minimum(SPREAD_ROUNDING * np.abs(r), _local_range(r)))
        sampling = s ** 2 / max(m or 1, 1)
        self.m, self.sampling = max(m or 1, 1), sampling
        sliver = _local_range(r) / max(n_ref or 1, 1)
        # and TEST may have caught a sliver with one of its m samples: where a boundary covers f < 1/m of
        # a pixel, one hit moves it by the contrast / m, a binomial tail that s^2 / m (the normal's
        # spread, f (1 - f) / m) puts at |z| ~ 1 / sqrt(m f); the pixel's 3x3 range stands for the contrast
        quantum = _local_range(r) / self.m
        self.sigma2_interior = base + sampling if sampled_interior else base
        self.sigma2_edge = est + sampling + known + sliver ** 2 + quantum ** 2
        self.z = (t - r) / np.sqrt(np.where(self.edge[..., None], self.sigma2_edge, self.sigma2_interior) + 1e-300)
        self.nu = self._dof(est)
        self.bands = bands

    def _dof(self, estimated):
        """Per pixel: K - 1 where sigma has an estimated part, else (exact: the floors and TEST's own
        error only) the normal's. Not the Welch-Satterthwaite value: that trusts the estimate, so a
        pixel whose se came out low by chance would get a normal tail where it needs Student's."""
        if self.dof is None:
            return None
        return np.where(estimated > 0, float(self.dof), np.inf)

    def bias(self, m, c: int, edge: bool = False) -> tuple[float, float | None]:
        """(z, its degrees of freedom): sum(t - r) over the pixels ``m`` in channel c against its sigma."""
        sigma2 = (self.sigma2_edge if edge else self.sigma2_interior)[..., c][m]
        diff = (self.t - self.r)[..., c][m]
        # every term of sigma^2 as independent from pixel to pixel, but the floors: those, and once
        # more TEST's own error, are counted as if they all had one sign over the group
        sys_ = sum(abs(e[..., c][m].sum()) for e in self.d) + self.floor[..., c][m].sum()
        total = float((sigma2 - self.floor[..., c][m] ** 2).sum()) + sys_ ** 2
        zb = float(diff.sum() / math.sqrt(total + 1e-300))
        est4 = float((self.se[..., c][m] ** 4).sum())
        return zb, (None if self.dof is None or est4 == 0 else total ** 2 / (est4 / self.dof))

    def _run_bands(self) -> tuple[list[Test], np.ndarray]:
        """Options.bands: per band of distance and channel, the band's mean against the reference's,
        by the bias test, at alpha over all of them (Sidak). A mip-map of exact area averages keeps
        a region's mean however much it blurs, so the means are judged at full precision where the
        pixels themselves (biased by the filter's blur, by design) are not."""
        groups = [(b, c, self.bands == b) for b in range(int(self.bands.max()) + 1) for c in range(3)]
        groups = [(b, c, m) for b, c, m in groups if m.any()]
        failing = np.zeros(self.edge.shape, np.int8)
        if not groups:
            return [], failing
        level = sidak(self.opts.alpha, len(groups))
        tests = []
        for b, c, m in groups:
            zb, nub = self.bias(m, c)
            ok = float(t_sf(abs(zb), nub)) >= level
            tests.append(Test("bands", f"band {b} mean {COLOUR[c]}", zb,
                              f"|z| <= {t_isf(level, nub):.3g} (p >= {level:.1e})", ok, int(m.sum())))
            if not ok:
                failing[m] = 1
        return tests, failing

    def run(self) -> tuple[list[Test], np.ndarray]:
        if self.bands is not None:
            return self._run_bands()
        o = self.opts
        a = o.alpha / len(FAMILIES)
        tests, failing = [], np.zeros(self.edge.shape, np.int8)
        inner = ~self.edge
        absz = np.abs(self.z)
        for family, mask in (("pixels", inner), ("edges", self.edge)):
            n = int(mask.sum()) * 3
            if not n:
                continue
            level = sidak(a, n)
            nu = None if self.nu is None else self.nu[mask]
            p = t_sf(absz[mask], nu)
            bad = p < level
            worst = float(absz[mask].max())
            # the critical value for the pixels with the fewest degrees of freedom (the estimated se's)
            crit = t_isf(level, None if nu is None else float(np.min(nu)))
            tests.append(Test(family, f"{family}: max |z|", worst, f"|z| <= {crit:.3g} (p >= {level:.1e}, Sidak)",
                              not bad.any(), n))
            fail_px = np.zeros(self.edge.shape, bool)
            fail_px[mask] = bad.any(-1)
            failing[fail_px] = 1 if family == "pixels" else 2
        # per channel and region of the interior, and over the edge pixels: a bias, and an excess of z^2
        groups = [(REGIONS[g], c, inner & (self.region == g)) for g in range(len(REGIONS)) for c in range(3)]
        groups += [("edges", c, self.edge) for c in range(3)]
        groups = [(g, c, m) for g, c, m in groups if m.any()]
        excess = self.dof is None or self.dof > 4           # z^2 has a variance under t_dof only past 4
        mu, var = _t_moments(self.dof) if excess else (0.0, 0.0)
        lb = sidak(a, len(groups))
        from scipy import stats
        for g, c, m in groups:
            zb, nub = self.bias(m, c, g == "edges")
            tests.append(Test("bias", f"bias {COLOUR[c]} {g}", zb, f"|z| <= {t_isf(lb, nub):.3g} (p >= {lb:.1e})",
                              float(t_sf(abs(zb), nub)) >= lb, int(m.sum())))
            if not excess:
                continue
            # pixels whose sigma is all floor (se = 0: the reference is exact there) have no t_(K-1)
            # distribution of z^2 to test against; the pixel test judges them
            z2 = self.z[..., c][m & (self.se[..., c] > 0)] ** 2
            if z2.size < EXCESS_MIN:
                continue
            # sum(z^2) as c chi2_nu with its mean and variance under t_(K-1) (Welch-Satterthwaite): the
            # skew of a sum of squares is the chi-square's, not the normal's
            scale, nu = var / (2 * mu), 2 * z2.size * mu ** 2 / var
            px = float(stats.chi2.sf(z2.sum() / scale, nu))
            zx = float((z2.sum() - mu * z2.size) / math.sqrt(var * z2.size))
            crit = (float(stats.chi2.isf(lb, nu)) * scale - mu * z2.size) / math.sqrt(var * z2.size)
            tests.append(Test("excess", f"excess {COLOUR[c]} {g}", zx, f"z <= {crit:.3g} (p >= {lb:.1e})", px >= lb,
                              int(z2.size)))
        if self.edge.any():
            # an edge pixel is past when it is off by more than edge_threshold x peak beyond what TEST's
            # m samples of the pixel explain at the family's level: z s / sqrt(m), s REF's spread (at a
            # boundary of contrast C covering f of the pixel, s = C sqrt(f (1 - f)), the binomial
            # spread of the coverage). A converged TEST (validate: m = its spp) is held to nearly
            # edge_threshold alone; an unbiased one at 16 spp is not failed by its own noise
            peak = max(float(self.r.max()), 1e-30)
            z = t_isf(a, None)
            allowed = o.edge_threshold * peak + z * np.sqrt(self.sampling)
            past = (np.abs(self.t - self.r) > allowed)[self.edge].any(-1)
            frac = float(np.mean(past))
            tests.append(Test("edges", f"edges past {o.edge_threshold:g} x peak", frac,
                              f"<= {o.edge_fraction:g} (beyond {z:.3g} s / sqrt({self.m:g}))",
                              frac <= o.edge_fraction, int(self.edge.sum())))
        return tests, failing


def compare(test, test_names, ref, ref_names, opts: Options = Options(), ref_meta: dict | None = None,
            where=("TEST", "REF"), test_meta: dict | None = None, test_error=(),
            sampled_interior: bool = False) -> Result:
    """Compare two images given as arrays with channel names.

    ``test_error``: signed estimates of TEST's own integration error, (H, W, 3) each (for
    example TEST minus the same render at a quarter of the samples); none: TEST is taken as
    converged at interior pixels. ``sampled_interior``: interior
    pixels too are judged as TEST's m samples of the pixel (s^2 / m added to sigma^2), for a
    renderer whose integration error is not measured.
    """
    if test.shape[:2] != ref.shape[:2]:
        raise Mismatch(f"sizes differ: TEST is {test.shape[1]}x{test.shape[0]}, REF is {ref.shape[1]}x{ref.shape[0]}")
    t = channels(test, test_names, COLOUR, where[0]).astype(np.float64)
    r = channels(ref, ref_names, COLOUR, where[1]).astype(np.float64)
    reasons, status = [], PASS
    ref_bad = ~np.isfinite(r).all(-1)
    if ref_bad.any():          # a reference with NaN or Inf judges nothing there: refuse it, never pass
        y, x = np.argwhere(ref_bad)[0]
        raise FileError(f"the reference has {int(ref_bad.sum())} NaN/Inf pixels (first at x={x}, y={y}) of "
                        f"{ref_bad.size}: it cannot judge them", where[1])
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
    edge, tests, failing, floor = None, [], None, None
    if all(c in ref_names for c in SE):
        meta = ref_meta or {}
        se = channels(ref, ref_names, SE, where[1]).astype(np.float64)
        spread = channels(ref, ref_names, SPREAD, where[1]).astype(np.float64) \
            if all(c in ref_names for c in SPREAD) else None
        region = np.rint(ref[..., ref_names.index("region")]).astype(np.int64) if "region" in ref_names else None
        edge = edge_mask(ref, ref_names, opts.spread)
        dof = opts.dof
        if dof is None and "raster:batches" in meta:
            dof = int(meta["raster:batches"]) - 1
        m = opts.test_spp or (test_meta or {}).get("raster:spp")
        K, n = meta.get("raster:batches"), meta.get("raster:spp")
        n_ref = K * n if K and n else None
        floors = (float(meta.get("raster:floor", FLOOR)), float(meta.get("raster:floor_abs", FLOOR_ABS)))
        bands = distance_bands(ref, ref_names, opts.bands) if opts.bands else None
        stats_ = Statistics(t, r, se, opts, dof, n_ref, m, edge, spread, region,
                            [e for e in test_error if e is not None], floors, sampled_interior, bands)
        tests, failing = stats_.run()
        floor = stats_.floor
        interior = ~stats_.edge
        worst = np.unravel_index(np.argmax(np.where(interior[..., None], np.abs(stats_.z), -1)), t.shape)
        metrics.update({"interior_pixels": int(interior.sum()), "edge_pixels": int((~interior).sum()), "dof": dof,
                        "floor": stats_.f, "floor_abs": stats_.fa,
                        "test_spp": int(m) if m else None, "test_error_known": bool(stats_.d),
                        "z_max": float(np.abs(stats_.z)[interior].max()) if interior.any() else float("nan"),
                        "z_max_pixel": [int(worst[1]), int(worst[0])],
                        "bias_relative": float(np.sum((t - r)[interior]) / max(np.sum(np.abs(r[interior])), 1e-30)),
                        "tests": [dataclasses.asdict(x) for x in tests]})
        if not interior.any():
            reasons.append("no interior pixel to test: every pixel is an edge (nothing was judged at full precision)")
            status = FAIL
        for x in tests:
            if not x.passed:
                reasons.append(_reason(x, metrics))
                status = FAIL
        metrics["z_failing"] = int((failing == 1).sum())
        if bands is not None:
            d = ref[..., ref_names.index("depth")]
            metrics["bands"] = [{"depth": [float(d[bands == b].min()), float(d[bands == b].max())],
                                 "pixels": int((bands == b).sum()),
                                 "mean_error": float((t - r)[bands == b].sum() / max(np.abs(r[bands == b]).sum(), 1e-30)),
                                 "mae": float(np.abs(t - r)[bands == b].mean() / max(np.abs(r[bands == b]).mean(), 1e-30))}
                                for b in range(opts.bands) if (bands == b).any()]
    else:
        npix = t.shape[0] * t.shape[1]
        fail_pct = 100.0 * metrics["n_fail"] / npix
        if metrics["n_fail"] and fail_pct > opts.failpercent:
            reasons.append(f"{metrics['n_fail']} pixels ({fail_pct:.3g}%) differ by more than {opts.fail:g}")
            status = max(status, FAIL)
        elif metrics["n_warn"] or metrics["n_fail"]:
            reasons.append(f"{metrics['n_warn']} pixels differ by more than {opts.warn:g}")
            status = max(status, WARN)
    return Result(status, metrics, reasons, err.astype(np.float32), edge, tests, failing, floor)


def _reason(x: Test, metrics: dict) -> str:
    if x.family in ("pixels", "edges") and x.name.endswith("|z|"):
        where = f" (at x={metrics['z_max_pixel'][0]}, y={metrics['z_max_pixel'][1]})" if x.family == "pixels" else ""
        return f"{x.family}: |z| up to {x.value:.3g}{where}, beyond the reference's noise ({x.threshold})"
    if x.family in ("bias", "bands"):
        return f"{x.name}: z = {x.value:+.3g} ({x.threshold}): TEST is {'brighter' if x.value > 0 else 'darker'}"
    if x.family == "excess":
        return f"{x.name}: z = {x.value:+.3g} ({x.threshold}): the pixels scatter more than the reference's noise"
    return f"{x.name}: {x.value:.3g} ({x.threshold})"


def compare_files(test_path, ref_path, opts: Options = Options(), coarse_path=None) -> Result:
    """Compare two image files; ``coarse_path``: TEST's renderer at a quarter of the samples
    (or any coarser setting), to measure TEST's own integration error."""
    t, tn, tmeta = read(test_path)
    r, rn, meta = read(ref_path)
    errors = ()
    if coarse_path is not None:
        c, cn, _ = read(coarse_path)
        if c.shape[:2] != t.shape[:2]:
            raise Mismatch(f"sizes differ: the coarse image is {c.shape[1]}x{c.shape[0]}, TEST is "
                           f"{t.shape[1]}x{t.shape[0]}", str(coarse_path))
        errors = (channels(c, cn, COLOUR, str(coarse_path)).astype(np.float64)
                  - channels(t, tn, COLOUR, str(test_path)).astype(np.float64),)
    res = compare(t, tn, r, rn, opts, meta, (str(test_path), str(ref_path)), tmeta, errors)
    kinds = {p: encoding(p) for p in (test_path, ref_path)}
    if len(set(kinds.values())) > 1:
        res.reasons.append(f"note: {test_path} is {kinds[test_path]} and {ref_path} is {kinds[ref_path]}: the values "
                           f"compared are the files' own (8-bit sRGB codes / 255 against linear radiance), not "
                           f"converted; compare like with like")
    return res


def encoding(path) -> str:
    """'8-bit sRGB' (PNG, JPEG and other 8-bit files) or 'linear float' (EXR, PFM, HDR)."""
    from .image import oiio_path
    with quiet_stderr(), oiio_path(path) as name:
        inp = oiio.ImageInput.open(name)
        if inp is None:
            return "unknown"
        basetype = inp.spec().format.basetype
        inp.close()
    return "linear float" if basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE) else "8-bit sRGB"
