"""`raster validate`: every check scene rendered by the rasterizer and judged against its reference.

Two kinds of check ([check] kind in the scene):

- ``image``: the whole image, with raster.compare's statistical test (interior pixels
  against the reference's noise, a global bias z-score, edge pixels apart);
- ``highlight``: a Blinn-Phong sphere under every shading frequency and tessellation of
  [check] shadings x subdivisions, against an analytic-sphere reference: the peak's
  position (pixels), its value and the area above half the peak (relative). Only the
  ``gate`` variant is held to the tolerances; the others measure, and report, what
  tessellation and shading frequency cost.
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

from . import store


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


def options(sc) -> compare.Options:
    c = sc.check or {}
    return compare.Options(alpha=c.get("alpha", 0.01), floor=c.get("floor", 2e-3), bias_z=c.get("bias_z", 5.0),
                           bias_floor=c.get("bias_floor", 5e-4),
                           edge_threshold=c.get("edge_threshold", 0.05), edge_fraction=c.get("edge_fraction", 0.1))


def load_reference(path: Path):
    ref = store.reference_path(path)
    if not ref.exists():
        raise RasterError(f"no stored reference: build it with `raster reference build {path}`", str(ref))
    return compare.read(ref)


def image_check(path: Path, sc) -> Outcome:
    ref, names, meta = load_reference(path)
    img = pipeline.render(sc)
    pixels, tnames = image.exr_channels(img)
    res = compare.compare(pixels, tnames, ref, names, options(sc), meta, (f"render of {path.name}", "reference"),
                          {"raster:spp": sc.render.spp})
    m, o, name = res.metrics, options(sc), path.stem
    rows = [Row(name, "max interior z", m.get("z_max", float("nan")), f"Sidak level {m.get('z_level', 0):.1e}",
                m.get("z_failing", 0) == 0),
            Row(name, "global bias z", m.get("bias_z", float("nan")), f"|z| <= {o.bias_z:g}",
                abs(m.get("bias_z", 0)) <= o.bias_z),
            Row(name, "relative bias", m.get("bias_relative", float("nan")), "", None)]
    if "edge_fail_fraction" in m:
        rows.append(Row(name, "edge pixels failing", m["edge_fail_fraction"], f"<= {o.edge_fraction:g}",
                        m["edge_fail_fraction"] <= o.edge_fraction))
    rows.append(Row(name, "rel MSE", m["rel_mse"], "", None))
    rows.append(Row(name, "NaN/Inf pixels", m["nonfinite_pixels"], "0", m["nonfinite_pixels"] == 0))
    err = res.error
    return Outcome(name, rows, {"rasterizer": img.rgb, "reference": ref[..., :3], "difference": err,
                                "failing": _failing(res, ref, names, meta, o)}, res.status <= compare.WARN,
                   "; ".join(res.reasons))


def _failing(res, ref, names, meta, o):
    """A mask image: the pixels that fail (red: interior z-test, yellow: edge threshold)."""
    se = compare.channels(ref, names, compare.SE, "reference").astype(np.float64)
    r = ref[..., :3].astype(np.float64)
    spread = 0.0
    if res.metrics.get("test_spp") and meta.get("raster:spp") and meta.get("raster:batches"):
        spread = se ** 2 * meta["raster:batches"] * meta["raster:spp"] / res.metrics["test_spp"]
    z = res.error / np.sqrt(se ** 2 + spread + (o.floor * np.abs(r)) ** 2 + 1e-12)
    level = res.metrics.get("z_level", 1e-9)
    p = compare.t_sf(z, res.metrics.get("dof"))
    out = np.zeros(r.shape)
    edge = res.edge if res.edge is not None else np.zeros(r.shape[:2], bool)
    out[(p < level).any(-1) & ~edge] = (1, 0, 0)
    out[(res.error.max(-1) > o.edge_threshold * r.max()) & edge] = (1, 1, 0)
    return out


def highlight_metrics(rgb: np.ndarray, half_of: float) -> tuple[tuple, float, int]:
    lum = rgb.mean(-1)
    peak = np.unravel_index(np.argmax(lum), lum.shape)
    return peak, float(lum.max()), int((lum >= 0.5 * half_of).sum())


def highlight_check(path: Path, sc) -> Outcome:
    ref, names, _ = load_reference(path)
    c = sc.check
    rpeak, rvalue, rarea = highlight_metrics(ref[..., :3], ref[..., :3].mean(-1).max())
    rows, images, ok = [], {"reference": ref[..., :3]}, True
    for shading in c["shadings"]:
        for sub in c["subdivisions"]:
            v = copy.deepcopy(sc)
            v.objects[0].subdivisions = sub
            v.objects[0].shading = shading
            v.objects[0].data = None
            img = pipeline.render(v)
            peak, value, area = highlight_metrics(img.rgb, rvalue)
            label = f"{shading}:{sub}"
            gate = label == c["gate"]
            dpos = math.hypot(peak[0] - rpeak[0], peak[1] - rpeak[1])
            dval = value / rvalue - 1
            darea = area / max(rarea, 1) - 1
            name = f"{path.stem} [{label}]"
            rows += [Row(name, "peak position error (px)", dpos, f"<= {c['peak_pixels']:g}" if gate else "",
                         dpos <= c["peak_pixels"] if gate else None),
                     Row(name, "peak value error", dval, f"|.| <= {c['peak_value']:g}" if gate else "",
                         abs(dval) <= c["peak_value"] if gate else None),
                     Row(name, "half-peak area error", darea, f"|.| <= {c['half_area']:g}" if gate else "",
                         abs(darea) <= c["half_area"] if gate else None)]
            if gate:
                ok = all(r.passed for r in rows[-3:])
            images[label] = img.rgb
    return Outcome(path.stem, rows, images, ok)


def run(paths: list[Path] | None = None, progress=None) -> list[Outcome]:
    out = []
    paths = paths or store.check_scenes()
    for i, p in enumerate(paths):
        sc = scene_mod.load(p)
        if sc.check is None or sc.reference is None:
            raise RasterError("is not a check scene (it needs [reference] and [check] tables)", str(p))
        if sc.reference["shadows"] or sc.reference["bounces"]:
            out.append(Outcome(p.stem, [], {}, True, "reference-only effects (shadows/bounces): not rasterized"))
        elif sc.check["kind"] == "highlight":
            out.append(highlight_check(p, sc))
        else:
            out.append(image_check(p, sc))
        if progress:
            progress(i + 1, len(paths))
    return out


def _png(rgb: np.ndarray, path: Path, scale: float = 1.0) -> str:
    image.write_channels(path, image.srgb8(np.nan_to_num(rgb) * scale), ["R", "G", "B"])
    return path.name


def _false_colour(err: np.ndarray, peak: float) -> np.ndarray:
    """|t - r| on a black-red-yellow-white ramp, 1 = 5% of the image's peak."""
    x = np.clip(err.max(-1) / max(0.05 * peak, 1e-12), 0, 1)[..., None]
    return np.concatenate([np.clip(3 * x, 0, 1), np.clip(3 * x - 1, 0, 1), np.clip(3 * x - 2, 0, 1)], -1)


def report(outcomes: list[Outcome], folder: Path) -> Path:
    """An HTML page: per check its table and images, failures first."""
    folder.mkdir(parents=True, exist_ok=True)
    parts = ["<!doctype html><meta charset='utf-8'><title>raster validate</title>",
             "<style>body{font:14px sans-serif;margin:2em}table{border-collapse:collapse}td,th{padding:2px 8px;"
             "border-bottom:1px solid #ddd;text-align:left}.FAIL{color:#b00;font-weight:bold}.pass{color:#070}"
             "img{image-rendering:pixelated;width:192px;margin:4px}figure{display:inline-block;margin:0}"
             "figcaption{font-size:12px}</style>",
             f"<h1>raster validate: {sum(not o.passed for o in outcomes)} failing of {len(outcomes)} checks</h1>"]
    for o in sorted(outcomes, key=lambda o: (o.passed, o.name)):
        parts.append(f"<h2 class='{'pass' if o.passed else 'FAIL'}'>{html.escape(o.name)}: "
                     f"{'pass' if o.passed else 'FAIL'}</h2>")
        if o.note:
            parts.append(f"<p>{html.escape(o.note)}</p>")
        parts.append("<table><tr><th>check</th><th>metric</th><th>value</th><th>threshold</th><th></th></tr>")
        for r in o.rows:
            parts.append(f"<tr><td>{html.escape(r.check)}</td><td>{html.escape(r.metric)}</td><td>{r.value:.4g}</td>"
                         f"<td>{html.escape(r.threshold)}</td><td class='{r.verdict}'>{r.verdict}</td></tr>")
        parts.append("</table><div>")
        peak = max(float(np.nan_to_num(v).max()) for v in o.images.values()) if o.images else 1.0
        for label, rgb in o.images.items():
            stem = f"{o.name}.{label.replace(':', '_')}"
            if label == "difference":
                rgb = _false_colour(rgb, peak)
            if label not in ("difference", "failing"):
                image.write_channels(folder / f"{stem}.exr", np.ascontiguousarray(rgb, np.float32), ["R", "G", "B"])
                link = f"<a href='{stem}.exr'>EXR</a>"
            else:
                link = ""
            png = _png(rgb, folder / f"{stem}.png")
            parts.append(f"<figure><img src='{png}'><figcaption>{html.escape(label)} {link}</figcaption></figure>")
        parts.append("</div>")
    page = folder / "index.html"
    page.write_text("\n".join(parts))
    return page
