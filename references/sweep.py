"""`raster sweep`: what accuracy costs in time. Error against a converged Mitsuba reference versus
the measured time per frame, for every combination of the chosen settings, with Mitsuba itself
(rendering the same scene at 1, 4, 16, ... spp) in the same table.

Timing follows the project's rule: warm frames (median and spread of repeated renders) and the
JIT compile of the first render are reported apart, measured side by side in one run.
"""
from __future__ import annotations

import contextlib
import copy
import csv
import io
import itertools
import json
import math
import platform
import socket
import statistics
import time
from pathlib import Path

import numpy as np

from raster import compare, image, pipeline, scene as scene_mod
from raster.errors import RasterError

from . import distributed, tables

AXES = {
    "spp": ("int", [1, 4, 16, 64]),
    "shading": ("str", ["flat", "gouraud", "phong"]),
    "tessellation": ("int", [1, 2, 3, 4, 5]),
    "precision": ("str", ["single", "double"]),
    "filter": ("str", ["nearest", "bilinear", "trilinear", "anisotropic"]),
    "normals": ("str", ["average", "area", "angle", "analytic"]),
    "shading_rate": ("str", ["sample", "pixel"]),
    "coverage_samples": ("int", [16, 64]),     # 0: off (coverage at spp)
    "shading_samples": ("int", [1, 4, 16]),    # under coverage_samples: the shader once per cell a fragment touches
}
MITSUBA_SPP = [1, 4, 16, 64, 256]      # Mitsuba on the scene's own triangles, the ray-tracing alternative
# Mitsuba's samplers: every one is tried, and the rows of the one with the lowest error per millisecond
# (rel MSE x time, Monte Carlo's inverse efficiency, over the spp levels all have) stand for Mitsuba
MITSUBA_SAMPLERS = ["independent", "stratified", "multijitter", "ldsampler"]
PARETO_TIME, PARETO_ERROR = 0.10, 0.10    # a row must be this much faster, or this much more accurate, to count
COLUMNS = ["renderer", "sampler", "spp", "shading", "tessellation", "precision", "filter", "normals", "shading_rate",
           "coverage_samples", "shading_samples",
           "time_ms", "time_ms_min", "time_ms_max", "compile_ms", "peak_mb",
           "rel_mse", "rel_mse_interior", "rel_mse_edge", "mae_interior", "mae_edge", "flip", "pareto", "host",
           "machine"]


def parse_axis(text: str) -> tuple[str, list]:
    """'spp=1,4,16' -> ('spp', [1, 4, 16]); a one-line RasterError for anything else."""
    name, sep, values = text.partition("=")
    name = name.strip()
    if name not in AXES:
        raise RasterError(f"unknown axis {name!r} (axes: {', '.join(AXES)})", f"--axis {text}")
    kind, allowed = AXES[name]
    if not sep:
        return name, list(allowed)
    out = []
    for v in values.split(","):
        v = v.strip()
        if not v:
            continue
        if kind == "int":
            try:
                out.append(int(v))
            except ValueError:
                raise RasterError(f"{v!r} is not an integer", f"--axis {text}") from None
        else:
            if v not in allowed:
                raise RasterError(f"unknown value {v!r} (choose from: {', '.join(allowed)})", f"--axis {text}")
            out.append(v)
    if not out:
        raise RasterError("no values", f"--axis {text}")
    return name, out


def default_axes(sc) -> dict:
    axes = {"spp": AXES["spp"][1], "shading": AXES["shading"][1]}
    if any(o.shape in ("sphere", "uv_sphere") for o in sc.objects):
        axes["tessellation"] = AXES["tessellation"][1] if any(o.shape == "sphere" for o in sc.objects) \
            else [8, 16, 32, 64, 128]
    return axes


def _cells_fit(c: dict) -> bool:
    """Whether a combination's shading cells fit its coverage pattern; True for a coverage count that has no
    pattern (apply's error names it)."""
    try:
        n = scene_mod.coverage_samples(c["coverage_samples"])
    except scene_mod.Invalid:
        return True
    return scene_mod.cells_fit(n, c.get("shading_samples", 1))


def combinations(axes: dict) -> list[dict]:
    """Every combination of the axes' values, but one row where coverage samples are set for what spp and
    shading_rate would vary (they do not apply there: the scene format's coverage_samples): their first;
    one where they are not set for what shading_samples would vary (it applies under them only); and none
    for shading samples whose cells the coverage pattern leaves empty (16 cells of 16 samples)."""
    names = list(axes)
    out = []
    for values in itertools.product(*(axes[n] for n in names)):
        c = dict(zip(names, values))
        if c.get("coverage_samples") and any(c[n] != axes[n][0] for n in ("spp", "shading_rate") if n in c):
            continue
        if not c.get("coverage_samples") and "shading_samples" in c and c["shading_samples"] != axes["shading_samples"][0]:
            continue
        if c.get("coverage_samples") and not _cells_fit(c):
            continue
        out.append(c)
    return out


def apply(sc, combo: dict):
    """A copy of the scene with one combination of settings."""
    v = copy.deepcopy(sc)
    for name, value in combo.items():
        if name == "spp":
            if value not in (1, 2, 4, 8, 16) and math.isqrt(value) ** 2 != value:
                raise RasterError(f"spp = {value} has no sample pattern", "--axis spp")
            v.render.spp = value
        elif name == "shading":
            v.render.shading = value
            for o in v.objects:
                o.shading = None
        elif name == "precision":
            v.render.precision = value
        elif name == "shading_rate":
            v.render.shading_rate = value
        elif name == "coverage_samples":
            try:
                v.render.coverage_samples = scene_mod.coverage_samples(value) if value else None
            except scene_mod.Invalid as e:
                raise RasterError(f"coverage_samples = {value} {e}", "--axis coverage_samples") from None
        elif name == "shading_samples":
            try:
                v.render.shading_samples = scene_mod.shading_samples(value)
            except scene_mod.Invalid as e:
                raise RasterError(f"shading_samples = {value} {e}", "--axis shading_samples") from None
        elif name == "tessellation":
            for o in v.objects:
                if o.shape == "sphere":
                    o.subdivisions = value
                elif o.shape == "uv_sphere":
                    o.segments = value
        elif name == "filter":
            for o in v.objects:
                o.material.filter = value
        elif name == "normals":
            for o in v.objects:
                if value != "analytic" or o.shape in ("sphere", "uv_sphere"):
                    o.normals = value
    if not v.render.coverage_samples:
        v.render.shading_samples = 1              # (it applies under coverage samples only)
    return v


def errors(rgb: np.ndarray, ref: dict) -> dict:
    r = ref["mean"]
    edge = ref["edge"]
    d2 = (rgb - r) ** 2 / (r ** 2 + 1e-2)
    ad = np.abs(rgb - r)
    out = {"rel_mse": float(d2.mean()),
           "rel_mse_interior": float(d2[~edge].mean()) if (~edge).any() else float("nan"),
           "rel_mse_edge": float(d2[edge].mean()) if edge.any() else float("nan"),
           "mae_interior": float(ad[~edge].mean()) if (~edge).any() else float("nan"),
           "mae_edge": float(ad[edge].mean()) if edge.any() else float("nan")}
    flip = compare._flip(rgb, r)
    out["flip"] = flip if flip is not None else float("nan")
    return out


def reference_settings(sc) -> dict:
    """The [reference] the sweep's converged reference is rendered with: the scene's, or 256 spp x 16 batches."""
    tables.ensure(sc)
    if sc.reference is not None:
        return dict(sc.reference)
    ref = tables.defaults()
    ref.update(spp=256, batches=16)
    return ref


def converged_reference(sc, cache: Path, progress=None, runner=None) -> dict:
    """The scene's converged Mitsuba reference (reference_settings), cached by hash; ``progress(k, K)``
    after each of its K batches (all K at once when it comes from the cache); ``runner``: where its
    units render (mitsuba_scene.render_batches)."""
    from . import mitsuba_scene, store
    ref_sc = copy.deepcopy(sc)
    ref_sc.reference = reference_settings(sc)
    key = store.identity_hash(store.identity(sc)) + json.dumps(ref_sc.reference, sort_keys=True)
    digest = __import__("hashlib").sha256(key.encode()).hexdigest()[:16]
    path = cache / f"reference-{digest}.npz"
    if path.exists():
        d = dict(np.load(path))
        if progress:
            progress(ref_sc.reference["batches"], ref_sc.reference["batches"])
    else:
        d = mitsuba_scene.render_batches(ref_sc, progress, runner=runner)
        d = {k: v for k, v in d.items() if k != "settings"}
        image.atomic_write(path, lambda tmp: np.savez_compressed(tmp, **d), _npz_whole)
    names = ["R", "G", "B", "A", "se.R", "se.G", "se.B", "shape", "depth"]
    stack = np.concatenate([d["mean"], d["alpha"][..., None], d["se"], d["shape"][..., None],
                            d["depth"][..., None]], -1)
    d["edge"] = compare.edge_mask(stack, names)
    return d


def measure_raster(sc, repeats: int) -> tuple[np.ndarray, dict]:
    """The rasterizer's image and its cost: the frame Mitsuba's is timed against, the image alone (RGBA,
    no Z: the same bits, tests/test_sweep.py), each render's whole call on the wall clock."""
    import drjit as dr
    from raster import backend
    first = pipeline.render(sc, z=False)             # cold: compiles (or loads) the kernels
    T = backend.get(sc.render.backend, sc.render.precision)
    dr.sync_thread()
    dr.flush_malloc_cache()                          # else the watermark counts cached, freed blocks
    dr.detail.malloc_clear_statistics()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        img = pipeline.render(sc, kernel_stats=False, z=False)
        times.append(time.perf_counter() - t0)
    peak = dr.detail.malloc_watermark(T.backend)
    return img.rgb, {"time_ms": 1e3 * statistics.median(times), "time_ms_min": 1e3 * min(times),
                     "time_ms_max": 1e3 * max(times), "compile_ms": 1e3 * first.stats["compile_s"],
                     "peak_mb": peak / 2 ** 20}


@contextlib.contextmanager
def errors_only(mi):
    """Mitsuba's log held to errors: its warning that a sampler rounds the sample count (ldsampler:
    a square power of two) is known here, the row reports the spp taken, and printed it broke the table."""
    logger = mi.logger()
    level = logger.log_level()
    logger.set_log_level(mi.LogLevel.Error)
    try:
        yield
    finally:
        logger.set_log_level(level)


def spp_taken(sampler: str, spp: int) -> int:
    """The samples per pixel Mitsuba's ``sampler`` takes when asked for ``spp`` (ldsampler takes at least 4)."""
    from . import mitsuba_scene
    mi = mitsuba_scene.set_variant("llvm_ad_rgb")
    with errors_only(mi):
        return int(mi.load_dict({"type": sampler, "sample_count": spp}).sample_count())


def mitsuba_rows(samplers, mitsuba_spp) -> list[tuple[str, int]]:
    """(sampler, spp asked) of each Mitsuba row: an spp a sampler rounds up to one it already took
    would be the same row again, and is left out."""
    out = []
    for sampler in samplers:
        taken = set()
        for spp in mitsuba_spp:
            n = spp_taken(sampler, spp)
            if n not in taken:
                taken.add(n)
                out.append((sampler, spp))
    return out


def measure_mitsuba(sc, spp: int, repeats: int, sampler: str = "independent") -> tuple:
    """Mitsuba's image of the scene's own triangles and its cost."""
    import drjit as dr
    from . import mitsuba_scene
    mi = mitsuba_scene.set_variant((sc.reference or {}).get("variant", "llvm_ad_rgb"))
    ref_sc = copy.deepcopy(sc)
    ref_sc.reference = dict(ref_sc.reference or tables.defaults())
    ref_sc.reference["geometry"] = "mesh"      # the ray-tracing alternative renders the scene's own triangles
    with errors_only(mi):
        mscene = mi.load_dict(mitsuba_scene.to_dict(ref_sc, spp, sampler=sampler))
    # a sampler may take more samples than asked for (ldsampler takes at least 4): report what it took
    spp = int(mscene.sensors()[0].sampler().sample_count())
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    t0 = time.perf_counter()
    img = np.array(mi.render(mscene, seed=7777, spp=spp))
    cold = time.perf_counter() - t0
    hist = dr.kernel_history()
    compile_s = sum(h.get("codegen_time", 0) + h.get("backend_time", 0) for h in hist) / 1000
    dr.sync_thread()
    dr.flush_malloc_cache()
    dr.detail.malloc_clear_statistics()
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        img = np.array(mi.render(mscene, seed=8888 + k, spp=spp))
        times.append(time.perf_counter() - t0)
    peak = dr.detail.malloc_watermark(dr.JitBackend.CUDA if mi.variant().startswith("cuda") else dr.JitBackend.LLVM)
    return img[..., :3].astype(np.float64), {
        "spp": spp, "time_ms": 1e3 * statistics.median(times), "time_ms_min": 1e3 * min(times),
        "time_ms_max": 1e3 * max(times), "compile_ms": 1e3 * min(compile_s, cold), "peak_mb": peak / 2 ** 20}


def pareto(rows: list[dict], x="time_ms", y="rel_mse", tx: float = PARETO_TIME, ty: float = PARETO_ERROR) -> None:
    """Mark the rows on the Pareto front of time and error (smaller is better), with tolerances.

    Row b beats row a when it is no worse on either axis beyond the tolerance and clearly better
    on one: x_b <= x_a (1 + tx), y_b <= y_a (1 + ty), and x_b < x_a / (1 + tx) or y_b < y_a / (1 + ty).
    So a row 20% slower for a 1e-6 relative gain in error is not on the front. The relation is
    asymmetric (a row never beats one that beats it), so the front is never empty. Rows with
    ``pareto`` = None (not competing: other Mitsuba samplers) are left out.
    """
    comp = [r for r in rows if r.get("pareto", False) is not None]

    def beats(b, a):
        return (b[x] <= a[x] * (1 + tx) and b[y] <= a[y] * (1 + ty)
                and (b[x] < a[x] / (1 + tx) or b[y] < a[y] / (1 + ty)))
    for a in comp:
        a["pareto"] = not any(beats(b, a) for b in comp if b is not a)


def best_sampler(rows: list[dict]) -> str | None:
    """The Mitsuba sampler with the lowest rel MSE x time (Monte Carlo's inverse efficiency: for a 1/N
    estimator it does not depend on N), its geometric mean over the spp levels every sampler has."""
    eff = {}
    for r in rows:
        if r["renderer"] == "mitsuba":
            eff.setdefault(r["sampler"], {})[r["spp"]] = r["rel_mse"] * r["time_ms"]
    if not eff:
        return None
    common = set.intersection(*(set(v) for v in eff.values()))
    if not common:
        common = set.union(*(set(v) for v in eff.values()))
    score = {s: statistics.geometric_mean([v[n] for n in common if n in v] or [math.inf]) for s, v in eff.items()}
    return min(score, key=score.get)


def _npz_whole(tmp) -> None:
    """Raise unless the cache file ``tmp`` loads whole (a cut-short one would fail to load later)."""
    try:
        with np.load(tmp) as z:
            for k in z.files:
                z[k]
    except Exception as e:
        raise RasterError(f"the reference cache written does not read back ({e.__class__.__name__}: {e})",
                          str(tmp)) from None


def write_outputs(rows: list[dict], meta: dict, folder: Path, title: str) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    best = best_sampler(rows)
    meta["mitsuba_sampler"] = best
    for r in rows:
        r["pareto"] = None if r["renderer"] == "mitsuba" and r["sampler"] != best else False
    # times from different machines are not compared unless the sweep says so: one front per machine
    groups = {}
    for r in rows:
        groups.setdefault(None if meta.get("pool_machines") else r.get("machine"), []).append(r)
    for group in groups.values():
        pareto(group)
    if len(groups) > 1:
        meta["pareto"] = f"one front per machine ({len(groups)} machines; --pool-machines pools them)"
    paths = {"csv": folder / "sweep.csv", "json": folder / "sweep.json", "png": folder / "sweep.png"}

    table = io.StringIO(newline="")
    w = csv.DictWriter(table, fieldnames=COLUMNS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    # the three files complete and read back before any replaces its previous one (image.atomic_write_all)
    texts = {"csv": table.getvalue().encode(),
             "json": json.dumps({"meta": meta, "rows": rows}, indent=2, default=str).encode()}

    def same(key):
        def check(tmp):
            if Path(tmp).read_bytes() != texts[key]:
                raise RasterError("the file written does not read back as written", str(paths[key]))
        return check
    image.atomic_write_all([(paths[k], lambda tmp, k=k: Path(tmp).write_bytes(texts[k]), same(k)) for k in texts] +
                           [(paths["png"], lambda tmp: plot(rows, meta, Path(tmp), title),
                             lambda tmp: image.verify_image(tmp, paths["png"]))])
    return paths


def plot(rows, meta, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=110)
    ras = [r for r in rows if r["renderer"] == "raster"]
    ax.scatter([r["time_ms"] for r in ras], [r["rel_mse"] for r in ras], s=12, c="#bbbbbb", label="every combination")
    base = meta.get("baseline", {})
    for axis, values in meta.get("axes", {}).items():
        series = [r for r in ras if all(r.get(a) == v for a, v in base.items() if a != axis)]
        series.sort(key=lambda r: values.index(r[axis]) if r[axis] in values else 0)
        if len(series) > 1:
            ax.plot([r["time_ms"] for r in series], [r["rel_mse"] for r in series], "o-", ms=4,
                    label=f"{axis} ({', '.join(str(r[axis]) for r in series)})")
    best = meta.get("mitsuba_sampler")
    for sampler in dict.fromkeys(r["sampler"] for r in rows if r["renderer"] == "mitsuba"):
        mit = sorted([r for r in rows if r["renderer"] == "mitsuba" and r["sampler"] == sampler],
                     key=lambda r: r["spp"])
        ax.plot([r["time_ms"] for r in mit], [r["rel_mse"] for r in mit], "s--" if sampler == best else ":",
                color="black" if sampler == best else "#999999", ms=4 if sampler == best else 2, lw=1 if sampler == best
                else 0.7, label=f"Mitsuba 3, {sampler} ({', '.join(str(r['spp']) for r in mit)} spp)"
                + (": its most efficient sampler, the one compared" if sampler == best else ""))
    front = sorted([r for r in rows if r.get("pareto")], key=lambda r: r["time_ms"])
    ax.plot([r["time_ms"] for r in front], [r["rel_mse"] for r in front], color="red", lw=1, alpha=0.6,
            drawstyle="steps-post", label="Pareto front")
    ax.scatter([r["time_ms"] for r in front], [r["rel_mse"] for r in front], s=40, facecolors="none",
               edgecolors="red")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("warm time per frame (ms, median)")
    ax.set_ylabel("relative MSE against the converged Mitsuba reference")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def steps(sc, axes: dict | None, mitsuba_spp, samplers) -> int:
    """How many progress steps run() reports: the reference's batches, then one per row."""
    return reference_settings(sc)["batches"] + len(combinations(axes or default_axes(sc))) + \
        len(mitsuba_spp) * len(samplers)


def run(path: Path, axes: dict | None, folder: Path, repeats: int = 5, mitsuba_spp=MITSUBA_SPP,
        progress=None, on_row=None, samplers=MITSUBA_SAMPLERS, client=None,
        pool_machines: bool = False) -> tuple[list, dict, bool]:
    """Sweep; returns (rows, meta, interrupted). Ctrl-C keeps the rows finished so far.

    ``progress(steps)``: called as work finishes, with how many steps it was (one per batch of the
    converged reference, one per row); steps(sc, axes, ...) gives their total. ``client``: a Dask
    client (references.distributed): the reference's batches and each setting's image render on
    its workers, then the timings, one at a time per machine; ``pool_machines``: one Pareto front
    over rows timed on different machines (else one front per machine)."""
    sc = scene_mod.load(path)
    axes = axes or default_axes(sc)
    combos = combinations(axes)
    for c in combos:                    # bad settings fail before any time is spent
        apply(sc, c)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"scene": str(path), "axes": axes, "repeats": repeats, "machine": machine(),
            "baseline": {a: _baseline(sc, a, v) for a, v in axes.items()}, "pool_machines": pool_machines}
    done = [0]

    def batch(k, n):
        if progress:
            progress(k - done[0])
        done[0] = k
    if client is not None:
        rows, interrupted = on_cluster(client, sc, combos, folder, repeats, mitsuba_spp, samplers, batch, progress,
                                       on_row)
        meta["machines"] = sorted({r["machine"] for r in rows})
        return rows, meta, interrupted
    rows, interrupted = [], False
    here = {"host": platform.node(), "machine": meta["machine"]}
    try:
        ref = converged_reference(sc, folder, batch)
        for c in combos:
            v = apply(sc, c)
            rgb, cost = measure_raster(v, repeats)
            rows.append(raster_row(v, c, cost, errors(rgb, ref), here))
            if on_row:
                on_row(rows[-1])
            if progress:
                progress(1)
        kept = set(mitsuba_rows(samplers, mitsuba_spp))
        for sampler in samplers:
            for spp in mitsuba_spp:
                if (sampler, spp) in kept:
                    rgb, cost = measure_mitsuba(sc, spp, repeats, sampler)
                    rows.append(mitsuba_row(sampler, spp, cost, errors(rgb, ref), here))
                    if on_row:
                        on_row(rows[-1])
                if progress:
                    progress(1)
    except KeyboardInterrupt:
        interrupted = True
    return rows, meta, interrupted


def raster_row(v, combo: dict, cost: dict, err: dict, where: dict) -> dict:
    """A raster row: the setting, its cost and error, and where it was timed."""
    row = {"renderer": "raster", "sampler": None, **{a: None for a in AXES}, **combo, **cost, **err, **where}
    row.update({a: _value(v, a) for a in AXES if a not in combo})
    return row


def mitsuba_row(sampler: str, spp: int, cost: dict, err: dict, where: dict) -> dict:
    # cost["spp"]: the samples the sampler actually took
    return {"renderer": "mitsuba", "sampler": sampler, **{a: None for a in AXES}, "spp": spp, **cost, **err,
            **where}


def _value(sc, axis):
    o = sc.objects[0] if sc.objects else None
    return {"spp": sc.render.spp, "shading": sc.render.shading, "precision": sc.render.precision,
            "tessellation": (o.subdivisions if o and o.shape == "sphere" else o.segments if o and o.shape == "uv_sphere"
                             else None),
            "filter": o.material.filter if o and o.material.texture else None,
            "normals": o.normals if o else None, "shading_rate": sc.render.shading_rate,
            "coverage_samples": sc.render.coverage_samples,
            "shading_samples": sc.render.shading_samples if sc.render.coverage_samples else None}[axis]


def _baseline(sc, axis, values):
    """The value an axis keeps while another one varies: the scene's own, if swept, else the last."""
    own = _value(sc, axis)
    return own if own in values else values[-1]


def machine() -> str:
    try:
        model = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or "unknown CPU"
    import os
    return f"{model}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


# --------------------------------------------------------------------------- on a Dask cluster
def raster_image(path: str, identity: str, combo: dict):
    """The error side of one sweep setting: its image (untimed)."""
    return pipeline.render(apply(distributed._load(path, None, identity), combo)).rgb


def _where() -> dict:
    return {"host": socket.gethostname(), "machine": machine()}


def raster_timing(path: str, identity: str, combo: dict, repeats: int) -> dict:
    """One setting's timing, the machine's only timed render while it runs (a lock per host)."""
    v = apply(distributed._load(path, None, identity), combo)
    with distributed._import().Lock(f"raster-timing-{socket.gethostname()}"):
        _, cost = measure_raster(v, repeats)
    return dict(cost, **_where())


def mitsuba_timing(path: str, identity: str, sampler: str, spp: int, repeats: int):
    """A Mitsuba row: its image and timing, the machine's only timed render while it runs."""
    sc = distributed._load(path, None, identity)
    with distributed._import().Lock(f"raster-timing-{socket.gethostname()}"):
        rgb, cost = measure_mitsuba(sc, spp, repeats, sampler)
    return rgb, dict(cost, **_where())


def on_cluster(client, sc, combos, folder: Path, repeats: int, mitsuba_spp, samplers, batch, progress, on_row):
    """run() on a Dask cluster (references.distributed): first everything untimed (the converged reference's batches,
    each setting's image), then the timings, one at a time per machine. Rows in the serial order."""
    from . import store
    if sc.path is None:
        raise RasterError("a scene built in Python cannot be sent to workers: sweep it from a file")
    ident = store.identity_hash(store.identity(sc))
    path = str(Path(sc.path).resolve())
    rows, interrupted = [], False
    mitsuba = mitsuba_rows(samplers, mitsuba_spp)
    futures = []
    try:
        retries = distributed.RETRIES
        images = [client.submit(raster_image, path, ident, c, pure=False, retries=retries) for c in combos]
        futures += images
        ref = converged_reference(sc, folder, batch, distributed.runner(client))
        rgbs = distributed.gather(images, [("image", 0)] * len(images), sc.name)
        # the timings only now: no untimed unit runs beside them
        timed = [client.submit(raster_timing, path, ident, c, repeats, pure=False, retries=retries) for c in combos]
        timed += [client.submit(mitsuba_timing, path, ident, s, n, repeats, pure=False, retries=retries)
                  for s, n in mitsuba]
        futures += timed
        results = distributed.gather(timed, [("timing", 0)] * len(timed), sc.name)
        for c, rgb, cost in zip(combos, rgbs, results):
            rows.append(raster_row(apply(sc, c), c, cost, errors(rgb, ref), {}))
        for (s, n), (rgb, cost) in zip(mitsuba, results[len(combos):]):
            rows.append(mitsuba_row(s, n, cost, errors(rgb, ref), {}))
        for r in rows:
            if on_row:
                on_row(r)
            if progress:
                progress(1)
        if progress:           # the Mitsuba levels a sampler rounded up to one it took: no row, one step each
            progress(len(samplers) * len(mitsuba_spp) - len(mitsuba))
    except KeyboardInterrupt:
        for f in futures:
            f.cancel()
        interrupted = True
    return rows, interrupted
