"""`raster validate`: every check scene rendered by the rasterizer and judged against its reference.

Each check (docs/statistics.md):

1. renders the scene as written, at its own [render] spp, which a check sets high enough for
   the rasterizer's integration error to be far below the reference's noise ("converged");
2. measures that error rather than assuming it: the same render at a quarter of the samples
   (and, against an analytic reference, at the next coarser tessellation of each sphere)
   gives signed estimates of it, which raster.compare adds to sigma. The row "integration
   error / se" is their 99th percentile over the interior pixels, held under CONVERGED;
3. judges the image with raster.compare's four families of tests at the check's alpha;
4. where the scene has a closed form (references/analytic.py: planes and spheres), compares
   the rasterizer's pixel centres and the reference's pixel averages with it too;
5. for ``kind = "highlight"``, renders every shading frequency x tessellation of [check]
   shadings x subdivisions and reports the highlight's peak position, peak value and
   half-peak area against the true sphere's (its closed form); the scene as written is gated
   against it, every other variant against the closed form of that variant on its own triangles;
6. for ``bands`` (a minified texture), judges each band's contrast against a closed-form trilinear
   mip-map (references/minify.py), whose mip-map error is also the band means' allowance in place
   of the renderer's own spp difference.

``thorough`` adds heavier statistics: a fresh Mitsuba render with other seeds (the stored
reference must agree with it, and the rasterizer must pass against it too), and the
convergence measured again at four times the samples.
"""
from __future__ import annotations

import copy
import dataclasses
import html
import math
from pathlib import Path

import numpy as np

from raster import compare, image, pipeline, scene as scene_mod
from raster.errors import RasterError

from . import analytic, minify, store, tables
from .topics import grades

CONVERGED = 0.5       # the rasterizer's measured integration error, / the reference's se, 99th percentile


@dataclasses.dataclass
class Row:
    check: str
    metric: str
    value: float
    threshold: str
    passed: bool | None       # None: reported, not judged

    @property
    def verdict(self) -> str:
        return {True: "pass", False: "FAIL", None: "info"}[self.passed]


@dataclasses.dataclass
class Outcome:
    name: str
    rows: list
    images: dict              # label -> (H, W, 3) linear RGB for the report
    passed: bool
    note: str = ""
    result: object = None     # the image comparison (raster.compare.Result), where there is one
    diagnosis: str = ""       # which mistakes of the catalogue a failing image matches (references/score.py)
    topics: list = dataclasses.field(default_factory=list)    # the check's lecture topics
    rendered: object = None   # a foreign renderer's image as read (references/suite.Rendered), for the diagnosis


def options(sc) -> compare.Options:
    c = tables.ensure(sc).check or {}
    return compare.Options(**{k: c[k] for k in compare.CHECK_OPTIONS if c.get(k) is not None})


def edge_test(t: compare.Test) -> bool:
    """Whether a test is of the edge pixels (reported apart in the suite, ignored by a diagnosis)."""
    return t.family == "edges" or t.name.endswith(" edges")


def coarser_spp(spp: int) -> int | None:
    """The pattern with about a quarter of the samples (for the integration error), None below 4."""
    if spp < 4:
        return None
    for n in range(spp // 4, 0, -1):
        if n in (1, 2, 4, 8, 16) or math.isqrt(n) ** 2 == n:
            return n
    return None


def _with(sc, spp=None, coarser_tessellation=False):
    v = copy.deepcopy(sc)
    if spp is not None:
        v.render.spp = spp
        if v.render.coverage_samples:           # a coverage render's samples are its coverage samples
            v.render.coverage_samples = spp if spp > 1 else None
            # (and its cells as many as the coarser pattern fills: 16 cells need 64 samples)
            while v.render.coverage_samples and v.render.shading_samples > 1 and \
                    not scene_mod.cells_fit(v.render.coverage_samples, v.render.shading_samples):
                v.render.shading_samples //= 4
    if coarser_tessellation:
        for o in v.objects:
            if o.shape == "sphere":
                o.subdivisions = max(o.subdivisions - 1, 0)
            elif o.shape == "uv_sphere":
                o.segments = max((o.segments or 32) // 2, 3)
    return v


def converged(sc) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    """The rasterizer's image of ``sc`` and signed estimates of its own error: (label, coarser - image)."""
    img = pipeline.render(sc).rgb.astype(np.float64)
    if (sc.check or {}).get("bands") and minify.unsupported(sc) is None:
        # a mip-map's error grows as spp falls: the renderer's own spp difference would widen the band
        # test with a mistake that changes with spp; the closed form's mip-map error cannot
        return img, [(f"closed form's mip-map error at spp {sc.render.spp}", minify.mip_bias(sc, sc.render.spp))]
    errors = []
    low = coarser_spp(sc.render.coverage_samples or sc.render.spp)
    if low is None:
        raise RasterError(f"[render] spp = {sc.render.spp} leaves no coarser pattern to measure the integration "
                          f"error with: a check needs spp >= 4 (and far more to be converged)", str(sc.path))
    errors.append((f"spp {low}", pipeline.render(_with(sc, low)).rgb - img))
    if (sc.reference or {}).get("geometry") == "analytic" and any(o.shape in ("sphere", "uv_sphere")
                                                                  for o in sc.objects):
        errors.append(("coarser tessellation", pipeline.render(_with(sc, coarser_tessellation=True)).rgb - img))
    return img, errors


def _rows(name, res: compare.Result) -> list[Row]:
    rows = []
    for t in res.tests:
        v = t.value
        rows.append(Row(name, t.name, v, t.threshold, t.passed))
    m = res.metrics
    rows += band_rows(name, m)
    rows.append(Row(name, "relative bias (interior)", m.get("bias_relative", float("nan")), "", None))
    rows.append(Row(name, "rel MSE", m["rel_mse"], "", None))
    rows.append(Row(name, "NaN/Inf pixels", m["nonfinite_pixels"], "0", m["nonfinite_pixels"] == 0))
    return rows


def band_rows(name, metrics: dict) -> list[Row]:
    """Each band of distance's pixel error (a check judged by bands): what the filter's blur costs."""
    return [Row(name, f"band {b} (depth {band['depth'][0]:.3g} to {band['depth'][1]:.3g}): mean |t - r| / mean r",
                band["mae"], "", None) for b, band in enumerate(metrics.get("bands", []))]


def _convergence(name, metric, q, ref, names, res) -> Row:
    """The rasterizer's measured integration error q (H, W, 3) against the reference's noise: its
    99th percentile over the interior pixels that are lit (dim and empty ones, mostly exact, would
    make any percentile look good), held under CONVERGED."""
    se = compare.channels(ref, names, compare.SE, "reference").astype(np.float64)
    inner = ~res.edge if res.edge is not None else np.ones(q.shape[:2], bool)
    if "region" in names and (inner & (ref[..., names.index("region")] >= 1)).any():
        inner = inner & (ref[..., names.index("region")] >= 1)
    ratio = (q / np.sqrt(compare.sigma2(se, res.floor)))[inner]
    value = float(np.quantile(ratio, 0.99)) if ratio.size else float("nan")
    return Row(name, metric, value, f"<= {CONVERGED:g}", bool(value <= CONVERGED))


def _band_convergence(name, metric, errors, ref, names, res, o) -> Row:
    """For a check judged by bands of distance: the rasterizer's measured integration error of each
    band's mean against the reference's se of it, the largest over bands and channels. Reported,
    not held under CONVERGED: a mip-map is engaged only at low spp, where the band means' se
    (thousands of pixels) is far below that error, and the band test has the error in its sigma,
    counted as of one sign (docs/validation.md gives the smallest error it catches)."""
    se = compare.channels(ref, names, compare.SE, "reference").astype(np.float64)
    bands = compare.distance_bands(ref, names, o.bands)
    worst = 0.0
    for b in range(o.bands):
        m = bands == b
        if not m.any():
            continue
        for c in range(3):
            q = math.sqrt(sum(float(e[..., c][m].mean()) ** 2 for _, e in errors))
            worst = max(worst, q / max(math.sqrt(float((se[..., c][m] ** 2).sum())) / m.sum(), 1e-30))
    return Row(name, metric, worst, "reported (in sigma)", None)


def image_check(path: Path, sc, ref_path: Path, thorough: bool = False) -> tuple:
    """(rows, images, the comparison, the reference's pixels and channel names) of one check."""
    ref, names, meta = compare.read(ref_path)
    img, errors = converged(sc)
    o = options(sc)
    name = sc.name
    res = compare.compare(img, ["R", "G", "B"], ref, names, o, meta, (f"render of {path.name}", "reference"),
                          {"raster:spp": sc.render.spp}, [e for _, e in errors])
    q = np.sqrt(sum(e ** 2 for _, e in errors))
    label = ", ".join(l for l, _ in errors)
    rows = _rows(name, res) + [_band_convergence(name, f"integration error / se of the band means (max; {label})",
                                                 errors, ref, names, res, o) if o.bands else
                               _convergence(name, f"integration error / se (p99; {label})", q, ref, names, res)]
    if o.bands and minify.unsupported(sc) is None:
        rows += [Row(*r) for r in minify.contrast_rows(name, sc, img, ref, names, sc.render.spp, o.alpha)]
    if thorough:
        rows += _thorough(path, sc, img, errors, ref, names, res, o)
    images = {"rasterizer": img, "reference": ref[..., :3], "difference": res.error, "failing": _failing(res)}
    return rows, images, res, ref, names


def _thorough(path, sc, img, errors, ref, names, first: compare.Result, o) -> list[Row]:
    """A fresh reference with other seeds: it must agree with the stored one, and judge the image the same."""
    rows, name = [], sc.name
    fresh = copy.deepcopy(sc)
    fresh.reference = dict(fresh.reference, batches=16, seed=fresh.reference["seed"] + 100_000)
    r = store.render(fresh)
    se_old = compare.channels(ref, names, compare.SE, "reference").astype(np.float64)
    inner = ~first.edge
    z = (r["mean"] - ref[..., :3]) / np.sqrt(compare.sigma2(r["se"], first.floor, [se_old]) + 1e-300)
    n = int(inner.sum()) * 3
    p = compare.t_sf(np.abs(z[inner]), 15)
    level = compare.sidak(o.alpha, n)
    rows.append(Row(name, "stored vs fresh reference: max |z|", float(np.abs(z[inner]).max()) if n else float("nan"),
                    f"p >= {level:.1e} (Sidak)", bool(n and (p >= level).all())))
    res = compare.compare(img, ["R", "G", "B"], store.planes(r), store.CHANNELS, o,
                          store.metadata(sc, r["settings"]),
                          (f"render of {path.name}", "fresh reference"), {"raster:spp": sc.render.spp},
                          [e for _, e in errors])
    rows.append(Row(name, "against a fresh reference (other seeds)", float(sum(not t.passed for t in res.tests)),
                    "0 tests failing", res.status <= compare.WARN))
    hi = sc.render.spp * 4
    if hi <= 4096 and math.isqrt(hi) ** 2 == hi and not o.bands:
        img4 = pipeline.render(_with(sc, hi)).rgb.astype(np.float64)
        rows.append(_convergence(name, f"integration error / se at spp {hi} (p99)", np.abs(img - img4), ref, names,
                                 first))
    return rows


def _failing(res: compare.Result) -> np.ndarray:
    """A mask image: the pixels that fail (red: an interior pixel's test, yellow: an edge pixel's)."""
    f = res.failing if res.failing is not None else np.zeros(res.error.shape[:2], np.int8)
    out = np.zeros(res.error.shape)
    out[f == 1] = (1, 0, 0)
    out[f == 2] = (1, 1, 0)
    return out


def analytic_rows(sc, ref, names, res: compare.Result, o: compare.Options) -> list[Row]:
    """The closed form (references/analytic.py) against the rasterizer's pixel centres and the
    reference's pixel averages, at interior pixels. Against the rasterizer, the tolerance is its
    measured tessellation error at the pixel centres (the same check at the next coarser
    tessellation) and the float floor; against Mitsuba, its se, the closed form's own grid error
    (16 x 16 points against 8 x 8) and the floor."""
    name, rows = sc.name, []
    edge = res.edge
    floors = (res.metrics["floor"], res.metrics["floor_abs"])
    inner = ~edge if edge is not None else np.ones((sc.film.height, sc.film.width), bool)
    spheres = any(ob.shape in ("sphere", "uv_sphere") for ob in sc.objects)
    A1, _ = analytic.render(sc, 1, surface="mesh")
    centre = _with(sc, 1)
    t1 = pipeline.render(centre).rgb.astype(np.float64)
    zero = np.zeros_like(A1)
    st = compare.Statistics(t1, A1, zero, o, None, None, None, ~inner, floors=floors)
    tests, _ = st.run()
    for t in tests:
        if t.family in ("pixels", "bias"):
            rows.append(Row(name, f"closed form at pixel centres vs raster: {t.name}", t.value, t.threshold, t.passed))
    if spheres and sc.reference["geometry"] == "mesh":
        return rows        # pixel averages over a tessellated sphere: too slow in numpy for every run
    A, _ = analytic.render(sc, 16)
    A8, _ = analytic.render(sc, 8)
    se = compare.channels(ref, names, compare.SE, "reference").astype(np.float64)
    dof = int(res.metrics["dof"]) if res.metrics.get("dof") else None
    st = compare.Statistics(ref[..., :3].astype(np.float64), A, se, o, dof, None, None, ~inner, test_error=[A8 - A],
                            floors=floors)
    tests, _ = st.run()
    for t in tests:
        if t.family in ("pixels", "bias"):
            rows.append(Row(name, f"closed form (pixel averages) vs Mitsuba: {t.name}", t.value, t.threshold,
                            t.passed))
    return rows


def highlight_metrics(rgb: np.ndarray, half_of: float) -> tuple[tuple, float, int]:
    lum = rgb.mean(-1)
    peak = np.unravel_index(np.argmax(lum), lum.shape)
    return peak, float(lum.max()), int((lum >= 0.5 * half_of).sum())


def own_variant(sc) -> str:
    o = sc.objects[0]
    return f"{sc.shading_of(o)}:{o.subdivisions}"


def true_highlight(sc) -> tuple[np.ndarray, tuple]:
    """The true sphere's image (the closed form's pixel averages, 16 x 16 points a pixel,
    references/analytic.py) and its highlight's (peak, peak value, half-peak area)."""
    exact = copy.deepcopy(sc)
    exact.objects[0].shading = "phong"
    truth, _ = analytic.render(exact, 16)
    return truth, highlight_metrics(truth, truth.mean(-1).max())


def highlight_gate_rows(name: str, c: dict, rgb: np.ndarray, true: tuple, gated: bool = True,
                        prefix: str = "", tag: str = "") -> list[Row]:
    """The highlight of ``rgb`` against the true one: its peak position, peak value and half-peak
    area errors, held to the check's tolerances where ``gated``."""
    (rpeak, rvalue, rarea) = true
    peak, value, area = highlight_metrics(rgb, rvalue)
    dpos = math.hypot(peak[0] - rpeak[0], peak[1] - rpeak[1])
    dval, darea = value / rvalue - 1, area / max(rarea, 1) - 1
    return [Row(name, f"{prefix}peak position error (px){tag}", dpos, f"<= {c['peak_pixels']:g}" if gated else "",
                dpos <= c["peak_pixels"] if gated else None),
            Row(name, f"{prefix}peak value error{tag}", dval, f"|.| <= {c['peak_value']:g}" if gated else "",
                abs(dval) <= c["peak_value"] if gated else None),
            Row(name, f"{prefix}half-peak area error{tag}", darea, f"|.| <= {c['half_area']:g}" if gated else "",
                abs(darea) <= c["half_area"] if gated else None)]


def mesh_highlight(v) -> tuple:
    """The highlight (peak, peak value, half-peak area) of the closed form of variant ``v`` on its
    own triangles at its own shading frequency (analytic.render, surface = "mesh"), at pixel centres."""
    own, _ = analytic.render(v, 1, surface="mesh")
    return highlight_metrics(own, own.mean(-1).max())


def highlight_rows(sc, ref) -> tuple[list, dict]:
    """Every shading x tessellation of the check, its highlight against the true sphere's
    (true_highlight): gated for the scene as written, reported for the others. Each of the others
    is gated against the closed form of that same variant on its own triangles instead (the
    rasterizer's pixel centres against the closed form's, mesh_highlight), with the check's
    tolerances: a flat or Gouraud highlight is judged as what flat or Gouraud shading of those
    triangles gives, not as the true sphere's. The reference (Mitsuba on the scene's own
    triangles) is measured against the true sphere too, for comparison."""
    c = sc.check
    truth, true = true_highlight(sc)
    _, rvalue, rarea = true
    rows, images = [], {"true sphere (closed form)": truth}
    peak, value, area = highlight_metrics(ref[..., :3], rvalue)
    rows += [Row(f"{sc.name} [Mitsuba, {own_variant(sc)}]", "peak value error", value / rvalue - 1, "", None),
             Row(f"{sc.name} [Mitsuba, {own_variant(sc)}]", "half-peak area error", area / max(rarea, 1) - 1, "", None)]
    gate = own_variant(sc)
    for shading in c["shadings"]:
        for sub in c["subdivisions"]:
            v = copy.deepcopy(sc)
            v.objects[0].subdivisions = sub
            v.objects[0].shading = shading
            v.objects[0].data = None
            v.render.spp = min(v.render.spp, 64)      # against the true sphere: 64 spp is enough
            img = pipeline.render(v)
            label = f"{shading}:{sub}"
            rows += highlight_gate_rows(f"{sc.name} [{label}]", c, img.rgb, true, gated=label == gate)
            images[label] = img.rgb
            if label != gate:
                centres = pipeline.render(_with(v, 1)).rgb
                rows += highlight_gate_rows(f"{sc.name} [{label}]", c, centres, mesh_highlight(v),
                                            prefix="vs its own triangles' closed form (pixel centres): ")
    return rows, images


def check_scene(path: Path) -> scene_mod.Scene:
    """Load a check scene and refuse what cannot be judged, in one line."""
    sc = tables.ensure(scene_mod.load(path))
    if sc.check is None or sc.reference is None:
        raise RasterError("is not a check scene (it needs [reference] and [check] tables)", str(path))
    if sc.render.shader != "blinn_phong":
        raise RasterError(f"[render] shader = {sc.render.shader!r}: the reference knows only the lecture's "
                          f"Blinn-Phong", str(path))
    if sc.render.vertex_shader:
        raise RasterError(f"[render] vertex_shader = {sc.render.vertex_shader!r}: the reference renders the scene's "
                          f"meshes as they are, it cannot run a vertex shader", str(path))
    if any(o.attributes for o in sc.objects):
        raise RasterError("custom attributes: only a user shader reads them, and the reference knows only the "
                          "lecture's Blinn-Phong", str(path))
    if sc.reference["shadows"] or sc.reference["bounces"]:
        raise RasterError("asks the reference for shadows or bounces, which the rasterizer has none of: it "
                          "cannot be judged (remove them, or the scene from the checks)", str(path))
    if sc.check["kind"] == "highlight":
        variants = [f"{s}:{n}" for s in sc.check["shadings"] for n in sc.check["subdivisions"]]
        if len(sc.objects) != 1 or sc.objects[0].shape != "sphere":
            raise RasterError("[check] kind = \"highlight\" needs one object, a sphere", str(path))
        if own_variant(sc) not in variants:
            raise RasterError(f"[check]: the scene as written ({own_variant(sc)}) is the gated variant, but shadings "
                              f"x subdivisions ({', '.join(variants)}) does not include it", str(path))
        gate = sc.check.get("gate")
        if gate is not None and gate != own_variant(sc):
            raise RasterError(f"[check] gate = {gate!r} selects no variant that is judged: the gated variant is the "
                              f"scene as written, {own_variant(sc)!r}", str(path))
    return sc


def run(paths: list[Path] | None = None, progress=None, ref_store: store.Store | None = None,
        reference: Path | None = None, thorough: bool = False, analytic_oracle: bool = True) -> list[Outcome]:
    """Judge check scenes; ``reference`` forces the reference file of a single scene (its identity
    is then not checked: for measuring what a changed scene does against an unchanged reference)."""
    out = []
    paths = paths or store.check_scenes()
    ref_store = ref_store or store.Store()
    if reference is not None and len(paths) != 1:
        raise RasterError("--reference judges one check scene: give exactly one")
    for i, p in enumerate(paths):
        sc = check_scene(p)
        ref_path = Path(reference) if reference is not None else store.reference(p, sc, ref_store)
        out.append(judge(p, sc, ref_path, thorough, analytic_oracle))
        if progress:
            progress(i + 1, len(paths))
    return out


def judge(p: Path, sc, ref_path: Path, thorough: bool = False, analytic_oracle: bool = True) -> Outcome:
    """One check scene ``sc`` (from ``p``) rendered and judged against the reference at ``ref_path``."""
    rows, images, res, ref, names = image_check(p, sc, ref_path, thorough)
    if analytic_oracle and analytic.unsupported(sc) is None:
        rows += analytic_rows(sc, ref, names, res, options(sc))
    if sc.check["kind"] == "highlight":
        hrows, himages = highlight_rows(sc, ref)
        rows += hrows
        images.update(himages)
    judged = [r for r in rows if r.passed is not None]
    if not judged:
        raise RasterError("no test judged anything (a check must fail or pass on something)", str(p))
    return Outcome(sc.name, rows, images, all(r.passed for r in judged), "; ".join(res.reasons), res)


def _png(rgb: np.ndarray, path: Path, scale: float = 1.0) -> str:
    image.write_channels(path, image.srgb8(np.nan_to_num(rgb) * scale), ["R", "G", "B"])
    return path.name


def _scale(rgb: np.ndarray, label: str) -> str:
    """What an image's pixels and shades stand for: its size and zoom on the page, and its range of
    values (sRGB-encoded as shown, 1 = white), so that a flat image reads as a number, not a blank."""
    h, w = rgb.shape[:2]
    size = f"{w} x {h} px, shown {192 / w:.3g}x"
    if label in ("difference", "failing"):
        return size
    v = np.nan_to_num(np.asarray(rgb, np.float64))
    return f"{size}; values {v.min():.3g} to {v.max():.3g} (1 = white)"


def _false_colour(err: np.ndarray, peak: float) -> np.ndarray:
    """|t - r| on a black-red-yellow-white ramp, 1 = 5% of the image's peak."""
    x = np.clip(err.max(-1) / max(0.05 * peak, 1e-12), 0, 1)[..., None]
    return np.concatenate([np.clip(3 * x, 0, 1), np.clip(3 * x - 1, 0, 1), np.clip(3 * x - 2, 0, 1)], -1)


_STYLE = ("body{font:14px sans-serif;margin:2em}table{border-collapse:collapse}td,th{padding:2px 8px;"
          "border-bottom:1px solid #ddd;text-align:left}.FAIL{color:#b00;font-weight:bold}.pass{color:#070}"
          "img{image-rendering:pixelated;width:192px;margin:4px}figure{display:inline-block;margin:0;"
          "vertical-align:top}figcaption{font-size:12px;max-width:200px}"
          # an outline (outside the box: no change to the layout or to a screenshot of the image) so that
          # an image as white as the page (a cosine check's lit plane) is seen to be there
          "figure.image img,.slider{outline:1px solid #999}"
          ".slider{position:relative;width:192px;margin:4px}.slider img{position:absolute;left:0;top:0;margin:0}"
          "img.ramp{width:192px;height:12px;margin:4px 4px 0 4px}.legend span{font-size:12px}")
# the slider: the rasterizer's image over the reference's, clipped at the slider's position
_SCRIPT = ("document.querySelectorAll('figure.flip').forEach(f=>{const top=f.querySelector('img.top');"
           "const r=f.querySelector('input');const set=()=>{top.style.clipPath='inset(0 '+(100-r.value)+'% 0 0)'};"
           "r.addEventListener('input',set);set();});")


def report(outcomes: list[Outcome], folder: Path, title: str = "raster validate", test: str = "rasterizer") -> Path:
    """An HTML page: a summary (failing checks first), then per check its table, a slider between
    the rasterizer's image and the reference's, the difference map with its legend and the
    failing pixels. ``test``: the images' key and caption of the image judged (the rasterizer's, or
    another renderer's for `raster suite run`).

    Every file is written into a staging folder beside ``folder`` first, and moved into ``folder``
    only once all are written and read back, index.html last: a full disk or a signal leaves the
    previous report whole (and no partial one)."""
    import os
    import shutil
    import tempfile
    from raster.errors import committing
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".raster-report-", dir=folder.parent))
    try:
        _report(outcomes, staging, title, test)
        names = sorted(os.listdir(staging), key=lambda n: n == "index.html")     # the page last
        with committing():
            for n in names:
                os.replace(staging / n, folder / n)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return folder / "index.html"


def _report(outcomes: list[Outcome], folder: Path, title: str, test: str) -> Path:
    ordered = sorted(outcomes, key=lambda o: (o.passed, o.name))
    failing = sum(not o.passed for o in outcomes)
    parts = [f"<!doctype html><meta charset='utf-8'><title>{html.escape(title)}</title>", f"<style>{_STYLE}</style>",
             f"<h1>{html.escape(title)}: {failing} failing of {len(outcomes)} checks</h1>",
             "<table id='summary'><tr><th>check</th><th>verdict</th><th>failing tests</th><th>what it matches</th>"
             "<th>note</th></tr>"]
    for o in ordered:
        bad = [r.metric for r in o.rows if r.passed is False]
        parts.append(f"<tr><td><a href='#{html.escape(o.name)}'>{html.escape(o.name)}</a></td>"
                     f"<td class='{'pass' if o.passed else 'FAIL'}'>{'pass' if o.passed else 'FAIL'}</td>"
                     f"<td>{html.escape(', '.join(bad)) or '-'}</td><td class='diagnosis'>"
                     f"{html.escape(o.diagnosis) or '-'}</td><td>{html.escape(o.note)}</td></tr>")
    parts.append("</table>")
    if any(o.topics for o in outcomes):
        parts.append("<h2>By lecture topic</h2><table id='grades'><tr><th>topic</th><th>checks passed</th>"
                     "<th>failing checks: what they match</th></tr>")
        for g in grades(outcomes):
            share = f"{g['passed']} of {g['checks']}" if g["checks"] else "no check"
            fails = "; ".join(f"{f['check']}: {f['diagnosis']}" for f in g["failing"])
            parts.append(f"<tr><td>{html.escape(g['name'])}</td><td>{share}</td><td>{html.escape(fails) or '-'}"
                         f"</td></tr>")
        parts.append("</table>")
    # the difference map's ramp, through the same colouring and PNG encoding as the maps
    ramp = np.repeat(np.linspace(0.0, 0.05, 256)[None, :, None], 12, axis=0).repeat(3, axis=2)
    legend = _png(_false_colour(ramp, 1.0), folder / "legend.png")
    for o in ordered:
        parts.append(f"<h2 id='{html.escape(o.name)}' class='{'pass' if o.passed else 'FAIL'}'>"
                     f"{html.escape(o.name)}: {'pass' if o.passed else 'FAIL'}</h2>")
        if o.note:
            parts.append(f"<p>{html.escape(o.note)}</p>")
        parts.append("<table><tr><th>metric</th><th>value</th><th>threshold</th><th></th></tr>")
        for r in o.rows:              # (the heading names the check; a row of another says so)
            metric = r.metric if r.check == o.name else f"{r.check}: {r.metric}"
            parts.append(f"<tr><td>{html.escape(metric)}</td><td>{r.value:.4g}</td>"
                         f"<td>{html.escape(r.threshold)}</td><td class='{r.verdict}'>{r.verdict}</td></tr>")
        parts.append("</table><div>")
        peak = max(float(np.nan_to_num(v).max()) for v in o.images.values()) if o.images else 1.0
        pngs = {}
        for label, rgb in o.images.items():
            stem = f"{o.name}.{label.replace(':', '_')}"
            if label == "difference":
                rgb = _false_colour(rgb, peak)
            if label not in ("difference", "failing"):
                image.write_channels(folder / f"{stem}.exr", np.ascontiguousarray(rgb, np.float32), ["R", "G", "B"])
                link = f"<a href='{stem}.exr'>EXR</a>"
            else:
                link = ""
            pngs[label] = _png(rgb, folder / f"{stem}.png")
            parts.append(f"<figure class='image'><img src='{pngs[label]}' alt='{html.escape(label)}'>"
                         f"<figcaption>{html.escape(label)} {link}<br>{_scale(o.images[label], label)}</figcaption>"
                         f"</figure>")
            if label == "difference":
                parts.append(f"<figure class='legend'><img class='ramp' src='{legend}' alt='legend'><br>"
                             f"<span>|{test} - reference|: 0 (black) to {0.05 * peak:.3g} and above (white), "
                             f"5% of the image's peak</span></figure>")
        if test in pngs and "reference" in pngs:
            h, w = o.images[test].shape[:2]
            parts.append(f"<figure class='flip'><div class='slider' style='height:{192 * h / w:.0f}px'>"
                         f"<img class='bottom' src='{pngs['reference']}' alt='reference'>"
                         f"<img class='top' src='{pngs[test]}' alt='{test}'></div>"
                         f"<input type='range' min='0' max='100' value='50' aria-label='slider'>"
                         f"<figcaption>slide: the {test} left of the cut, the reference right of it</figcaption>"
                         f"</figure>")
        parts.append("</div>")
    parts.append(f"<script>{_SCRIPT}</script>")
    page = folder / "index.html"
    image.atomic_write_bytes(page, "\n".join(parts))
    return page
