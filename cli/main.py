"""raster: render scene files with the lecture's rasterization pipeline."""
from __future__ import annotations

if __name__ == "__main__":         # python -m cli.main: a signal during the imports below is noted
    import cli
    cli.starting()

import contextlib
import gc
import os
import signal
import sys
from pathlib import Path

import click

import raster
from raster.compare import Options
from raster.errors import RasterError
from raster.scene import BACKENDS, PRECISIONS, SHADINGS

SCENE = click.Path(dir_okay=False, path_type=Path)


class _Stop(Exception):
    """A command stopped by a signal, carried past click's main (which prints a blank line for a
    KeyboardInterrupt, before our one line)."""

    def __init__(self, terminated: bool):
        super().__init__("stopped")
        self.terminated = terminated


class _App(click.Group):
    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as e:
            raise _Stop(isinstance(e, Terminated)) from None


@click.group(cls=_App, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(raster.__version__, prog_name="raster")
def app():
    """A physically-checked rasterizer: the shading lecture's pipeline in Dr.Jit.

    Scene files are TOML (docs/scene-format.md). Every command exits with
    code 2 and a one-line message on bad input.
    """


@app.command()
@click.argument("scene", type=SCENE)
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="Output image: .exr (linear float32 R,G,B,A,Z [+AOVs]) or .png (8-bit sRGB preview). "
                   "[default: SCENE's name + .exr, in the current folder]")
@click.option("--width", type=int, help="Film width in pixels (overrides [film] width).")
@click.option("--height", type=int, help="Film height in pixels (overrides [film] height).")
@click.option("--spp", type=int, help="Samples per pixel: 1, 2, 4, 8, 16 or a square (overrides [render] spp).")
@click.option("--shading", type=click.Choice(SHADINGS), help="Shading frequency (overrides [render] shading).")
@click.option("--backend", type=click.Choice(BACKENDS), help="llvm (CPU) or cuda (GPU) (overrides [render] backend).")
@click.option("--precision", type=click.Choice(PRECISIONS),
              help="Float32 or Float64 geometry and shading (overrides [render] precision).")
@click.option("--aov", "aovs", default="", metavar="LIST",
              help="Extra EXR channels, comma-separated: position (P.X,P.Y,P.Z), normal (N.X,N.Y,N.Z), uv (uv.U,uv.V), "
                   "triangle (index + 1 in raster's content-sorted order, 0 where empty); point samples at the pixel centre.")
def render(scene, output, width, height, spp, shading, backend, precision, aovs):
    """Render SCENE to an image.

    The last line printed gives the output path, its size and the time, split into
    Dr.Jit's kernel compilation (JIT, cached on disk after the first run) and the rest.

    \b
    Examples:
      raster render scenes/default.toml
      raster render scenes/default.toml -o preview.png --spp 16 --width 1024 --height 1024
    """
    if _ONE_COMMAND:
        # one frame, then the process ends: no cyclic collection, where the imports of Dr.Jit, the
        # pipeline and trimesh made 36, each traversing what had been imported so far
        gc.disable()
    from raster import backend as backend_mod, image, pipeline
    from raster import scene as scene_mod

    sc = scene_mod.load(scene)
    scene_mod.override(sc, width=width, height=height, spp=spp, shading=shading, backend=backend,
                       precision=precision)
    aov_list = tuple(a.strip() for a in aovs.split(",") if a.strip())
    out = image.check_output(output or Path(sc.name + ".exr"))     # before the render, not after it
    if not sc.objects:
        click.echo(f"raster: warning: {scene}: the scene has no [[objects]]: the image is empty", err=True)
    # the process's only render (run, not main called in a process that renders on): its compile
    # may be the larger cost (backend.ONE_RENDER_SAMPLES)
    samples = sc.film.width * sc.film.height * sc.render.spp if _ONE_COMMAND else 0
    with backend_mod.fast_gathers_everywhere(sc.render.backend, samples):
        img = pipeline.render(sc, aovs=aov_list)
    _signal_check()
    image.write(out, img)
    st = img.stats
    click.echo(f"wrote {out} ({sc.film.width}x{sc.film.height}, {sc.render.spp} spp, "
               f"{st['triangles']:,} triangles): render {st['total_s']:.3f} s = "
               f"compile {st['compile_s']:.3f} s + run {st['run_s']:.3f} s")
    _QUICK_EXIT.append(True)       # its image written and closed, nothing left to clean up


@app.command()
@click.argument("scene", type=SCENE)
@click.option("--aov", "aovs", default="", metavar="LIST", help="AOVs the render would be asked for (as for render).")
def info(scene, aovs):
    """Print what rendering SCENE will simulate, and why.

    Each effect of the pipeline (light types, ambient, diffuse and specular terms,
    texture fetches, shading frequencies, culling, antialiasing, AOVs) is listed as
    simulated or not, with the object or light that calls for it. What is not listed
    as simulated is not traced into the kernels at all. With a user shader program
    ("module:function"), the shading terms it may compute are listed as unknown.
    """
    from raster import effects, geometry
    from raster import scene as scene_mod

    sc = scene_mod.load(scene)
    aov_list = tuple(a.strip() for a in aovs.split(",") if a.strip())
    meshes = [geometry.object_mesh(o) for o in sc.objects]
    tris = sum(len(m.faces) for m in meshes)
    click.echo(f"{scene}: {len(sc.objects)} object(s), {tris:,} triangles, {len(sc.lights)} light(s), "
               f"{sc.film.width}x{sc.film.height} at {sc.render.spp} spp, shader {sc.render.shader}, "
               f"backend {sc.render.backend} ({sc.render.precision} precision)")
    fx = effects.analyse(sc, aov_list)
    width = max(len(e.name) for e in fx.values())
    for title, on in (("simulated:", True), ("not simulated:", False),
                      ("unknown (decided by the user's shader program):", None)):
        rows = [e for e in fx.values() if e.on == on]
        if rows:
            click.echo(title)
            for e in rows:
                click.echo(f"  {e.name:<{width}}  {e.why}")


STORE_OPTION = click.option("--store", "store_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
                            help="The reference store folder. [default: RASTER_STORE, else the shipped references/store]")


class CheckParam(click.ParamType):
    """A check scene: a path to its TOML, or the name of a shipped check (scenes/checks/NAME.toml)."""
    name = "CHECK"

    def convert(self, value, param, ctx):
        if isinstance(value, Path):
            return value
        p = Path(value)
        if p.is_file():
            return p
        if p.suffix != ".toml" and "/" not in value:
            from references import store
            named = {c.stem: c for c in store.check_scenes()}
            if value in named:
                return named[value]
            self.fail(f"no check named {value!r} and no such file (checks: {', '.join(sorted(named))})", param, ctx)
        self.fail(f"file {value!r} does not exist", param, ctx)


CHECK = CheckParam()
VERBOSE_OPTION = click.option("-v", "--verbose", is_flag=True,
                              help="Also print every check's table of tests (metric, value, threshold, verdict).")
DIAGNOSIS_OPTION = click.option("--diagnosis/--no-diagnosis", default=True, show_default=True,
                                help="For a failing check, name the catalogue's mistakes (references/mistakes.py) "
                                     "that its image is consistent with.")


SCHEDULER_OPTION = click.option("--scheduler", default=None, metavar="ADDRESS",
                                help="Run the work units on this Dask scheduler, e.g. tcp://host:8786 "
                                     "(pip install '.[distributed]'). [default: in this process]")
WORKERS_OPTION = click.option("--workers", type=click.IntRange(1, 1024), default=None,
                              help="Run the work units on a local Dask cluster of N worker processes.")


@contextlib.contextmanager
def _cluster(scheduler, workers):
    """The references' runner on the cluster asked for, or None (in-process)."""
    from references import distributed
    with distributed.cluster(scheduler, workers) as client:
        if client is not None:
            n = len(client.scheduler_info()["workers"])
            click.echo(f"Dask: {n} worker(s) at {client.scheduler.address}", err=True)
        yield distributed.runner(client) if client is not None else None


@app.group()
def reference():
    """Build and check the stored Mitsuba references (references/store)."""


@reference.command("build")
@click.argument("scenes", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--overwrite", is_flag=True, help="Replace references that exist (never done without it).")
@click.option("--seed", type=click.IntRange(0, 1 << 30), default=None,
              help="First seed of the K batches (batch k uses seed + k). [default: the scene's [reference] seed]")
@STORE_OPTION
@SCHEDULER_OPTION
@WORKERS_OPTION
def reference_build(scenes, overwrite, seed, store_dir, scheduler, workers):
    """Render the Mitsuba reference of each check SCENE (default: every shipped check scene).

    K batches of spp samples ([reference] batches, spp, sampler) give each pixel's mean and
    standard error; the EXR is written first and the manifest last, each atomically. A
    reference is found again by the scene's identity (what it depicts), not by its file name.
    With --scheduler or --workers the batches render on a Dask cluster, combined in the same
    order: the same reference, bit for bit (docs/distributed.md).
    """
    from references import store
    st = store.Store(store_dir)
    paths = list(scenes) or store.check_scenes()
    if not overwrite:           # before any cluster starts
        exists = [p for p, look in st.status(paths) if look.state != "missing"]
        if exists:
            raise RasterError(f"{len(exists)} reference(s) exist ({', '.join(p.stem for p in exists)}); "
                              f"pass --overwrite to replace them")
    with _cluster(scheduler, workers) as runner:
        _build(paths, overwrite, seed, st, runner)


def _build(paths, overwrite, seed, st, runner):
    from raster import scene as scene_mod
    for i, p in enumerate(paths):
        K = (scene_mod.load(p).reference or {}).get("batches", 1)
        with click.progressbar(length=K, label=f"{p.stem:<24}", show_pos=True) as bar:
            last = [0]
            def step(k, n):
                bar.update(k - last[0]); last[0] = k
            out = st.build(p, overwrite=overwrite, progress=step, seed=seed, runner=runner)
        click.echo(f"wrote {out}")
        if i < len(paths) - 1:
            _signal_check()       # a signal during its commit: this reference is whole, stop before the next
    click.echo(f"store: {st.size() / 1e6:.2f} MB in {st.folder}")


@reference.command("check")
@click.argument("scenes", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@STORE_OPTION
def reference_check(scenes, store_dir):
    """List the references that are missing or stale (their scene, its files or the harness changed); exit 1 if any."""
    from references import store
    bad = 0
    st = store.Store(store_dir)
    for p, look in st.status(list(scenes) or None):
        click.echo(f"{look.state:<8} {p}" + ("" if look.state == "ok" else f": {look.message}"))
        bad += look.state != "ok"
    if bad:
        click.echo(f"{bad} reference(s) to build: raster reference build --overwrite{st.option()} SCENE...")
    return 1 if bad else 0


@reference.command("samplers")
@click.argument("scenes", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--spp", type=click.IntRange(1, 1 << 16), default=None,
              help="Mitsuba samples per pixel in each batch. [default: the scene's [reference] spp]")
def reference_samplers(scenes, spp):
    """For each check SCENE (default: every shipped one), build its reference in memory with each of
    Mitsuba's samplers (independent, stratified, multijitter, ldsampler) and print how sharp it is
    (median se / r over the interior pixels), how long its K batches took, and how converged the
    rasterizer is against it (validate's "integration error / se" row; it must stay <= 0.5).
    Nothing is written. docs/statistics.md's choice of sampler comes from this table.
    """
    from references import power as pw, store
    rows = pw.samplers(list(scenes) or store.check_scenes(),
                       progress=lambda name, s: click.echo(f"  {name}: {s}", err=True), spp=spp)
    click.echo(f"{'check':<18} {'sampler':<12} {'se / r':>9} {'batches s':>10} {'raster error / se':>18}")
    for r in rows:
        click.echo(f"{r['check']:<18} {r['sampler']:<12} {r['se_rel']:>9.2g} {r['seconds']:>10.2f} "
                   f"{r['converged']:>18.3g}")
    return 0


_CMP_DEFAULTS = Options()


@app.command("compare")
@click.argument("test", type=click.Path(path_type=Path))
@click.argument("ref", type=click.Path(path_type=Path), required=False)
@click.option("--check", "check", metavar="NAME", default=None,
              help="Judge TEST against the stored reference of check NAME (e.g. spot; `raster reference check` "
                   "lists them) instead of a REF file.")
@STORE_OPTION
@click.option("--coarse", "coarse", type=click.Path(path_type=Path), default=None,
              help="TEST's renderer at a quarter of the samples: TEST's own integration error is measured from "
                   "it. [default: none, TEST is taken as converged at interior pixels]")
@click.option("--diff", "diff_out", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the error map |TEST - REF| to this EXR.")
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON instead of text.")
@click.option("--alpha", type=float, default=_CMP_DEFAULTS.alpha, show_default=True,
              help="Chance that a correct TEST fails any of the tests (split over the four families).")
@click.option("--floor", type=float, default=None,
              help="Relative float32 floor added to REF's standard error. [default: REF's raster:floor, "
                   "written by raster reference build, else 1e-6]")
@click.option("--floor-abs", type=float, default=None,
              help="Absolute floor, as a fraction of REF's peak. [default: REF's raster:floor_abs, else 1e-7]")
@click.option("--spread", type=float, default=_CMP_DEFAULTS.spread, show_default=True,
              help="A pixel whose radiance varies inside it by more than this (std / mean) is an edge.")
@click.option("--edge-threshold", type=float, default=_CMP_DEFAULTS.edge_threshold, show_default=True,
              help="Edge pixels: error allowed, as a fraction of the image's peak.")
@click.option("--edge-fraction", type=float, default=_CMP_DEFAULTS.edge_fraction, show_default=True,
              help="Edge pixels: fraction allowed past --edge-threshold.")
@click.option("--fail", "fail_t", type=float, default=_CMP_DEFAULTS.fail, show_default=True,
              help="Without standard errors in REF: a pixel fails past this absolute error.")
@click.option("--warn", "warn_t", type=float, default=_CMP_DEFAULTS.warn, show_default=True,
              help="Without standard errors in REF: a pixel warns past this absolute error.")
@click.option("--failpercent", type=float, default=_CMP_DEFAULTS.failpercent, show_default=True,
              help="Without standard errors in REF: the images fail when more than this % of pixels fail.")
def compare_cmd(test, ref, check, store_dir, coarse, diff_out, as_json, alpha, floor, floor_abs, spread,
                edge_threshold, edge_fraction, fail_t, warn_t, failpercent):
    """Compare image TEST against REF, or against check NAME's stored reference with --check NAME
    (R, G, B channels), with idiff's exit codes.

    0 pass, 1 warning, 2 failure, 3 size or channel mismatch, 4 file error. NaN or Inf
    in TEST always fails. When REF holds standard errors (a stored reference), the
    verdict is statistical (docs/statistics.md): every interior pixel, a bias and an
    excess-scatter test per channel and region, and the edge pixels apart, all together
    at --alpha; else absolute thresholds as idiff's.
    """
    import json as json_mod
    from raster import compare as cmp
    if (ref is None) == (check is None):
        raise click.UsageError("give REF or --check NAME (one of them)")
    if check is not None:
        from references import store
        ref = store.Store(store_dir).named(check)
    opts = cmp.Options(alpha=alpha, floor=floor, floor_abs=floor_abs, spread=spread, edge_threshold=edge_threshold,
                       edge_fraction=edge_fraction, fail=fail_t, warn=warn_t, failpercent=failpercent)
    try:
        res = cmp.compare_files(test, ref, opts, coarse)
    except cmp.FileError as e:
        click.echo(f"raster compare: error: {e}", err=True)
        return cmp.FILE_ERROR
    except cmp.Mismatch as e:
        click.echo(f"raster compare: {cmp.STATUS[cmp.MISMATCH]}: {e}", err=True)
        return cmp.MISMATCH
    if diff_out:
        from raster import image
        image.write_channels(diff_out, res.error, ["R", "G", "B"])
    if as_json:
        click.echo(json_mod.dumps({"verdict": res.verdict, "status": res.status, "reasons": res.reasons,
                                   **res.metrics}, indent=2))
    else:
        m = res.metrics
        click.echo(f"{test} vs {ref}: {m['width']}x{m['height']}")
        click.echo(f"  mean error {m['mean_error']:.6g}, RMS {m['rms_error']:.6g}, max {m['max_error']:.6g} "
                   f"at x={m['max_pixel'][0]} y={m['max_pixel'][1]} ({m['max_channel']}), rel MSE {m['rel_mse']:.6g}"
                   + (f", FLIP {m['flip']:.6g}" if "flip" in m else ""))
        if "tests" in m:
            click.echo(f"  {m['interior_pixels']} interior / {m['edge_pixels']} edge pixels; TEST "
                       + ("integration error measured from --coarse" if m["test_error_known"] else
                          "taken as converged (give --coarse to measure its integration error)"))
            for t in res.tests:
                click.echo(f"  {t.name:<26} {t.value:>10.4g}  {t.threshold:<22} {'pass' if t.passed else 'FAIL'}")
        for r in res.reasons:
            click.echo(f"  {r}")
        click.echo(res.verdict)
    return res.status


@app.command()
@click.argument("checks", nargs=-1, type=CHECK)
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("validate-report"),
              show_default=True, help="Folder for the HTML report (index.html) and its images.")
@STORE_OPTION
@click.option("--reference", "reference", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Judge the one CHECK against this reference EXR, whatever scene it was built from (to measure "
                   "what a changed scene does against an unchanged reference).")
@click.option("--thorough", is_flag=True,
              help="Heavier statistics: a fresh Mitsuba reference with other seeds (it must agree with the stored "
                   "one, and the render must pass against it), and convergence at 4x the samples.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write every row (check, metric, value, threshold, verdict), each check's diagnosis and "
                   "the grade table per lecture topic as JSON here.")
@VERBOSE_OPTION
@DIAGNOSIS_OPTION
def validate(checks, report_dir, store_dir, reference, thorough, json_out, verbose, diagnosis):
    """Render every check scene (default: the shipped checks; CHECKS by name or path) and judge it
    against its reference.

    Prints the summary, one line per check (a failing one with the catalogue's mistakes its image
    matches, references/mistakes.py) and the grade table per lecture topic; -v adds every check's
    table (metric, value, threshold, verdict). Writes an HTML report with the rasterizer image, the
    reference, the difference and the failing pixels of each check (failures first); exits 0 when
    every check passes, 1 otherwise, 2 on bad input: a missing or stale reference, no check scenes,
    a check that tests nothing.
    """
    from references import store, validate as val
    from raster import compare as cmp, scene as scene_mod
    st = store.Store(store_dir)
    paths = list(checks) or store.check_scenes()
    click.echo(f"{len(paths)} check(s) from {paths[0].parent if not checks else 'the command line'}, references from "
               f"{reference or st.folder}", err=True)
    if reference is not None and len(paths) == 1:
        built_from = cmp.read(reference)[2].get("raster:identity")
        if built_from != store.identity_hash(store.identity(scene_mod.load(paths[0]))):
            click.echo(f"note: {reference} was built from another scene than {paths[0]}; judging against it as "
                       f"asked (--reference)", err=True)
    with click.progressbar(length=len(paths), label="checks", show_pos=True, file=sys.stderr) as bar:
        outcomes = val.run(paths, progress=lambda k, n: bar.update(1), ref_store=st, reference=reference,
                           thorough=thorough)
    _signal_check()
    _annotate(outcomes, paths, st, "validate", diagnosis, reference)
    page = val.report(outcomes, report_dir)
    if json_out:
        _rows_json(outcomes, json_out)
    return _summary(outcomes, verbose, page)


@app.group()
def suite():
    """The checks as a reference test suite for any renderer: export them, run a renderer, judge it."""


@suite.command("export")
@click.argument("folder", type=click.Path(file_okay=False, path_type=Path))
@click.argument("checks", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--format", "formats", default="json,gltf,obj", show_default=True, metavar="LIST",
              help="Comma-separated: json (arrays, matrices, conventions), gltf (.glb with KHR_lights_punctual "
                   "and the Blinn-Phong constants in extras), obj (.obj + .mtl, the camera and lights as "
                   "'# raster' comments).")
@click.option("--overwrite", is_flag=True, help="Replace files that exist in FOLDER (never done without it).")
def suite_export(folder, checks, formats, overwrite):
    """Write every check scene (default: the shipped checks) into FOLDER as NAME.json, NAME.glb and
    NAME.obj + NAME.mtl, with its textures. Each file is complete on its own: geometry in world space,
    the camera's exact view and projection matrices, the lights with their units, the Blinn-Phong
    constants, the shading frequency, the sample count and the output conventions (docs/suite.md).
    """
    from references import export, store, validate as val
    fmts = [f.strip() for f in formats.split(",") if f.strip()]
    bad = [f for f in fmts if f not in export.FORMATS]
    if bad or not fmts:
        raise click.BadParameter(f"{', '.join(bad) or 'nothing'}: choose from {', '.join(export.FORMATS)}",
                                 param_hint="--format")
    if folder.exists() and not folder.is_dir():
        raise RasterError("is not a folder", str(folder))
    paths = list(checks) or store.check_scenes()
    scenes = [val.check_scene(p) for p in paths]
    if not overwrite:
        there = [folder / f"{sc.name}{export.SUFFIX[f]}" for sc in scenes for f in fmts]
        there = [p for p in there if p.exists()]
        if there:
            raise RasterError(f"{len(there)} file(s) exist ({there[0].name}{', ...' if len(there) > 1 else ''}); "
                              f"pass --overwrite to replace them", str(folder))
    for sc in scenes:
        files = export.export(sc, folder, fmts)
        click.echo("  ".join(str(p) for p in files.values()))
    click.echo(f"{len(scenes)} check(s) exported to {folder}")


@suite.command("run")
@click.argument("checks", nargs=-1, type=CHECK)
@click.option("--renderer", "template", required=True, metavar="'CMD {scene} {out}'",
              help="The renderer's command line, run by the shell once per check: {scene} is the exported scene "
                   "file, {out} the image it must write.")
@click.option("--format", "fmt", type=click.Choice(["json", "gltf", "obj"]), default="json", show_default=True,
              help="Which export {scene} is.")
@click.option("--output-format", type=click.Choice(["exr", "pfm", "png"]), default="exr", show_default=True,
              help="The extension of {out}. PNG (8 or 16 bits) is read as sRGB (its rounding is allowed for).")
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("suite-report"),
              show_default=True, help="Folder of the HTML report, the exported scenes and the images.")
@click.option("--timeout", type=click.FloatRange(0.1, 86400), default=300.0, show_default=True,
              help="Seconds one render may take; past it the check fails.")
@click.option("--spp", type=click.IntRange(1, 1 << 20), default=None,
              help="Samples per pixel the renderer takes, where its image does not say (EXR attribute raster:spp). "
                   "[default: the export's samples_per_pixel, 16]")
@click.option("--judge-edges", is_flag=True,
              help="Judge edge pixels too (silhouettes, cuts, texel boundaries). The limit knows m, the renderer's "
                   "samples per pixel: an edge pixel may be off by 5% of the peak beyond what m samples explain at "
                   "the check's alpha, z s / sqrt(m) (s: the reference's spread in the pixel; a boundary of "
                   "contrast C over a fraction f of it has s = C sqrt(f (1 - f))). So an unbiased renderer is not "
                   "failed by its own noise at 16 spp, and an image that says 16 spp but leaves its edges "
                   "unresolved fails; one that says m = 1 is judged as one sample's noise. [default: reported apart]")
@click.option("--power", is_flag=True,
              help="Also find, per check, the smallest brightness error (a gain 1 +- e on the renderer's own image) "
                   "that the check catches: what the suite can tell about this renderer, given its noise.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path),
              help="Write every row, each check's diagnosis and the grade table per lecture topic as JSON.")
@STORE_OPTION
@VERBOSE_OPTION
@DIAGNOSIS_OPTION
def suite_run(checks, template, fmt, output_format, report_dir, timeout, spp, judge_edges, power, json_out,
              store_dir, verbose, diagnosis):
    """Run another renderer on every check (default: the shipped checks) and judge its images
    against the stored Mitsuba references, with validate's statistics: each pixel as the renderer's
    spp samples of the pixel's area average (docs/suite.md). Prints a table and writes the HTML
    report; exits 0 when every check passes, 1 otherwise (a renderer that fails, times out or writes
    no image fails its check), 2 on bad input.

    Example: raster suite run --renderer '.venv/bin/python examples/gl_renderer.py {scene} {out}'
    """
    from references import store, suite as su, validate as val
    st = store.Store(store_dir)
    paths = list(checks) or store.check_scenes()
    su.command(template, Path("scene"), Path("out"))     # both placeholders, before the bar starts
    with click.progressbar(length=len(paths), label="checks", show_pos=True, file=sys.stderr) as bar:
        outcomes = su.run(template, paths, report_dir, fmt, output_format, timeout, spp, judge_edges, st,
                          progress=lambda k, n: bar.update(1), power=power)
    _annotate(outcomes, paths, st, "suite", diagnosis)
    page = val.report(outcomes, report_dir, "raster suite run", "renderer")
    if json_out:
        _rows_json(outcomes, json_out, renderer=template, format=fmt, output_format=output_format)
    return _summary(outcomes, verbose, page)


def _annotate(outcomes, paths, st, setting: str, diagnosis: bool, reference=None) -> None:
    """Each outcome's lecture topics and, for a failing one, which mistakes of the catalogue its image matches."""
    from references import diagnosis as diag, store, validate as val
    scenes = {}
    refs = {}
    for p in paths:
        sc = val.check_scene(p)
        scenes[sc.name] = sc
        refs[sc.name] = Path(reference) if reference is not None else store.reference(p, sc, st)
    failing = [o for o in outcomes if not o.passed]
    if diagnosis and failing:
        click.echo(f"diagnosing {len(failing)} failing check(s) against the catalogue of mistakes "
                   f"(references/mistakes.py; --no-diagnosis skips it)", err=True)
    diag.annotate(outcomes, scenes, refs, setting, diagnosis)


def _summary(outcomes, verbose: bool, page) -> int:
    """The summary first, then one line per check (a failing one with its diagnosis), the grade table per lecture
    topic, and under -v every check's table; the exit code."""
    from references import topics
    failed = [o.name for o in outcomes if not o.passed]
    click.echo(f"{len(outcomes) - len(failed)} of {len(outcomes)} checks pass"
               + (f"; failing: {', '.join(failed)}" if failed else "") + f". Report: {page}")
    click.echo(_check_lines(outcomes))
    if any(o.topics for o in outcomes):
        click.echo("by lecture topic (checks passed of those naming it):")
        click.echo("\n".join(topics.grade_lines(topics.grades(outcomes))))
    if verbose:
        _table(outcomes)     # the threshold names the critical value of each statistic, and its p-value
    return 1 if failed else 0


def _check_lines(outcomes) -> str:
    """One line per check: its name, its verdict, and for a failing one how many tests failed and what it matches."""
    w = max([len(o.name) for o in outcomes] + [5])
    lines = []
    for o in outcomes:
        if o.passed:
            lines.append(f"  {o.name:<{w}}  pass")
            continue
        n = sum(r.passed is False for r in o.rows)
        what = o.diagnosis or o.note
        lines.append(f"  {o.name:<{w}}  FAIL ({n} test{'s' * (n != 1)})" + (f": {what}" if what else ""))
    return "\n".join(lines)


def _table(outcomes) -> None:
    """validate's table: check, metric, value, threshold (its critical value), verdict."""
    w = max([len(r.check) for o in outcomes for r in o.rows] + [5])
    m = max([len(r.metric) for o in outcomes for r in o.rows] + [6])
    c = max([len(r.threshold) for o in outcomes for r in o.rows] + [9])
    click.echo(f"{'check':<{w}}  {'metric':<{m}} {'value':>12}  {'threshold':<{c}} verdict")
    for o in outcomes:
        for r in o.rows:
            click.echo(f"{r.check:<{w}}  {r.metric:<{m}} {r.value:>12.4g}  {r.threshold:<{c}} {r.verdict}")
        if o.note and not o.passed:
            click.echo(f"{o.name:<{w}}  {o.note}")


def _rows_json(outcomes, path: Path, **about) -> None:
    """Every row as JSON, with what produced it (``about``: the command, for `raster suite run`)."""
    import json as json_mod
    from raster.image import atomic_write_bytes
    rows = [{"check": r.check, "metric": r.metric, "value": r.value, "threshold": r.threshold,
             "verdict": r.verdict} for o in outcomes for r in o.rows]
    checks = {o.name: "pass" if o.passed else "FAIL" for o in outcomes}
    from references import topics
    data = dict(about, checks=checks, diagnoses={o.name: o.diagnosis for o in outcomes if not o.passed},
                topics={o.name: list(o.topics) for o in outcomes}, grades=topics.grades(outcomes), rows=rows)
    atomic_write_bytes(path, json_mod.dumps(data, indent=1))


@app.command()
@click.argument("checks", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", "out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the table as Markdown here (docs/power.md is made this way). [default: print it only]")
@STORE_OPTION
def power(checks, out, store_dir):
    """Measure what each check catches: every mutation of the harness-power list (one channel of
    k_d by 0.5%, k_s by 2%, p by 3%, a point light's intensity by 0.5% and its position by 0.5% of its
    distance, a directional light turned 0.25 deg, I_a by 1%, the texture filter, the shading
    frequency, the vertex-normal mode, fov by 0.1 deg) judged against the unmutated scene's
    reference by validate's and compare's statistics, and, bisected, the smallest error of each
    parameter that still fails. Mutations a check cannot show are listed with the reason.

    Takes about 25 minutes for all checks (each bisection step renders the check twice).
    Exits 1 if a mutation at the listed size is not caught.
    """
    from references import power as pw, store
    paths = list(checks) or store.check_scenes()
    shown = [0]
    tty = sys.stderr.isatty()

    def step(name, param):          # a status line on a terminal, quiet otherwise
        shown[0] += 1
        if tty:
            click.echo(f"\r\033[K  {shown[0]} measured, last: {name}: {param}", err=True, nl=False)
    rows = pw.table(paths, progress=step, ref_store=store.Store(store_dir))
    if tty and shown[0]:
        click.echo("", err=True)
    command = "raster power" + (" " + " ".join(str(c) for c in checks) if checks else "") + \
        (f" --out {out}" if out else "")
    text = pw.markdown(rows, command)
    click.echo(text)
    if out:
        from raster.image import atomic_write_bytes
        atomic_write_bytes(out, text)          # whole or not at all (image.atomic_write)
        click.echo(f"wrote {out}", err=True)
    missed = [f"{r['check']} {r['param']}" for r in rows if r.get("caught") is False]
    if missed:
        click.echo(f"not caught: {', '.join(missed)}", err=True)
    return 1 if missed else 0


@app.command("mistakes")
@click.option("--mistake", "ids", multiple=True, metavar="ID", help="Only this mistake (repeatable). [default: all]")
@click.option("--check", "checks", multiple=True, type=CHECK, help="Only this check, by name or path (repeatable).")
@click.option("--setting", type=click.Choice(["validate", "suite", "both"]), default="both", show_default=True,
              help="validate: raster's own render at the check's spp, judged as `raster validate` does; suite: "
                   "rendered at 16 spp and judged as a foreign image, as `raster suite run` does.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the results as JSON here (docs/data/mistakes.json feeds docs/power.md's table).")
@click.option("--update", is_flag=True,
              help="Merge these results into the --json file's (scored on the same checks), recomputing the scores.")
@click.option("--fresh", is_flag=True, help="Ignore the cache of earlier results (RASTER_MISTAKES_CACHE).")
@click.option("--list", "list_only", is_flag=True, help="List the catalogue (id, stage, topics, how) and stop.")
@STORE_OPTION
def mistakes_cmd(ids, checks, setting, json_out, update, fresh, list_only, store_dir):
    """Score the checks against the catalogue of implementation mistakes (references/mistakes.py):
    each mistake rendered by raster on each check and judged in both settings; prints, per mistake,
    the checks that catch it and by how much, and the mutation score (caught / counted) of each
    setting. An equivalent mistake (no scene of the format can show it) is listed, not counted.
    Results are cached per mistake, check and setting; all of it took 38 minutes cold on this
    shared 2-core machine (540 renders judged; a mistake that cannot show in a check is not
    rendered there), seconds warm. Exits 1 if a counted mistake is caught by no check.
    """
    from references import mistakes as mist, score, store
    if list_only:
        for m in mist.CATALOGUE:
            click.echo(f"{m.id:<24} {m.stage:<13} {','.join(m.topics):<24} {m.how:<6} "
                       f"{'(equivalent) ' if m.equivalent else ''}{m.says}")
        return 0
    mist.select(list(ids))                           # an unknown id: one line, before any render
    settings = score.SETTINGS if setting == "both" else (setting,)
    tty = sys.stderr.isatty()
    n = [0]

    def step(mid, s, check):
        n[0] += 1
        if tty:
            click.echo(f"\r\033[K  {n[0]} judged, last: {mid} / {check} ({s})", err=True, nl=False)
    if update and not (json_out and json_out.is_file()):
        raise RasterError("--update needs --json FILE, an earlier scoring to merge into")
    data = score.score(list(ids) or None, list(checks) or None, settings, store.Store(store_dir), step, not fresh)
    if update:
        import json as json_mod
        data = score.merge(json_mod.loads(json_out.read_text()), data)
    if tty and n[0]:
        click.echo("", err=True)
    for s in settings:
        base = data["baseline"][s]
        if base:
            click.echo(f"warning: the correct renderer fails {', '.join(base)} in the {s} setting: those checks "
                       f"catch nothing there", err=True)
    click.echo(score.markdown(data))
    click.echo(f"({data['seconds']:.0f} s)", err=True)
    if json_out:
        from raster.image import atomic_write
        import json as json_mod
        atomic_write(json_out, lambda tmp: Path(tmp).write_text(json_mod.dumps(data, indent=1)))
        click.echo(f"wrote {json_out}", err=True)
    missed = sorted({m for sc in data["scores"].values() for m in sc["missed"]})
    return 1 if missed else 0


@app.command("false-failures")
@click.argument("checks", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--sets", type=click.IntRange(1, 1000), default=20, show_default=True,
              help="How many references to rebuild per check, each with other seeds.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), help="Write the result as JSON.")
def false_failures(checks, sets, json_out):
    """Measure the checks' false-failure rate: every unmutated check (default: all) against SETS
    references rebuilt in memory with other seeds, judged by validate's statistics (its integration
    error measured) and by compare's (the image taken as converged). Nothing is written to the store.
    The rate must stay at or below each check's alpha; exits 1 if it does not.
    """
    import json as json_mod
    from references import power as pw, store, validate as val
    from raster import scene as scene_mod
    paths = list(checks) or store.check_scenes()
    with click.progressbar(length=len(paths) * sets, label="references", show_pos=True, file=sys.stderr) as bar:
        r = pw.false_failures(paths, sets, progress=lambda *a: bar.update(1))
    click.echo(f"{'check':<20} {'alpha':>6} {'validate':>9} {'compare':>9}  failing tests")
    total = {"validate": 0, "compare": 0}
    alphas = []
    for p in paths:
        name = scene_mod.load(p).name
        f = r["checks"][name]
        alpha = val.options(scene_mod.load(p)).alpha            # the check's, else compare.Options'
        alphas.append(alpha)
        tests = sorted({t for how in f for x in f[how] for t in x["tests"]})
        click.echo(f"{name:<20} {alpha:>6g} {len(f['validate']):>5}/{sets:<3} {len(f['compare']):>5}/{sets:<3}  "
                   f"{', '.join(tests) or '-'}")
        for how in total:
            total[how] += len(f[how])
    n = len(paths) * sets
    allowed = sum(alphas) * sets
    click.echo(f"false failures: validate {total['validate']} of {n} ({100 * total['validate'] / n:.2f}%), compare "
               f"{total['compare']} of {n} ({100 * total['compare'] / n:.2f}%); alpha {100 * allowed / n:.2g}% "
               f"(at most {allowed:.3g} expected)")
    if json_out:
        from raster.image import atomic_write_bytes
        atomic_write_bytes(json_out, json_mod.dumps(r, indent=1))
    return 1 if max(total.values()) > allowed else 0


@app.command()
@click.argument("scene", type=SCENE)
@click.option("--axis", "axes", multiple=True, metavar="NAME=V1,V2,...",
              help="A setting to sweep, repeatable; their product is swept. Names: spp, shading, tessellation "
                   "(sphere subdivisions or uv_sphere segments), precision, filter, normals, shading_rate (sample "
                   "or pixel: MSAA, the shader once per pixel and triangle), coverage_samples (N coverage samples a "
                   "pixel, the shader once per pixel and visible triangle; 0: off), shading_samples (under "
                   "coverage_samples: 1, 4 or 16 shading samples a fragment, one a cell of the pixel). NAME alone takes "
                   "its standard values. [default: spp, shading and, for spheres, tessellation]")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for sweep.csv, sweep.json and sweep.png. [default: sweep-SCENE]")
@click.option("--repeats", type=click.IntRange(1, 100), default=5, show_default=True,
              help="Warm renders timed per combination (their median and spread are reported).")
@click.option("--mitsuba-spp", default="1,4,16,64,256", show_default=True, metavar="LIST",
              help="Mitsuba's own renders of the scene in the same table (empty: none).")
@click.option("--mitsuba-samplers", default="independent,stratified,multijitter,ldsampler", show_default=True,
              metavar="LIST", help="Mitsuba's samplers to try; the one with the lowest error per millisecond "
                                   "stands for Mitsuba on the Pareto front and in the plot.")
@SCHEDULER_OPTION
@WORKERS_OPTION
@click.option("--pool-machines", is_flag=True,
              help="On a cluster: one Pareto front over rows timed on different machines. [default: one per machine]")
def sweep(scene, axes, out_dir, repeats, mitsuba_spp, mitsuba_samplers, scheduler, workers, pool_machines):
    """Show what accuracy costs in time: error against a converged Mitsuba reference versus the
    measured time per frame, for every combination of the swept settings, and for Mitsuba itself.

    Error: relative MSE and mean absolute error, interior and edge pixels apart (FLIP where
    the flip-evaluator package is installed). Cost: warm time per frame of the image alone (RGBA, no Z,
    as Mitsuba's frame holds; median of --repeats
    renders, with min and max), the first render's JIT compile time apart, peak Dr.Jit memory.
    Mitsuba is timed with each of its samplers, and the one with the lowest error per
    millisecond (rel MSE x time, over the spp levels all samplers have) stands for it, so that "faster for the same error"
    compares renderers, not samplers. The Pareto front has a tolerance: a row must be 10%
    faster or 10% more accurate than another to beat it. Writes a table, a CSV, a JSON and a
    log-log plot with the Pareto front marked. Ctrl-C stops early and keeps the rows so far.

    With --scheduler or --workers the reference's batches and each setting's image render on a
    Dask cluster; the timings follow, one at a time per machine, each row naming where it ran
    (docs/distributed.md).

    \b
    Examples:
      raster sweep scenes/highlight.toml
      raster sweep scenes/spot.toml --axis spp=1,4,16 --axis shading
    """
    from references import sweep as sw
    parsed = dict(sw.parse_axis(a) for a in axes) if axes else None
    try:
        m_spp = [int(x) for x in mitsuba_spp.split(",") if x.strip()]
    except ValueError:
        raise RasterError(f"--mitsuba-spp {mitsuba_spp!r}: expected integers separated by commas") from None
    samplers = [x.strip() for x in mitsuba_samplers.split(",") if x.strip()]
    for x in samplers:
        if x not in sw.MITSUBA_SAMPLERS:
            raise RasterError(f"--mitsuba-samplers: unknown sampler {x!r} (choose from: {', '.join(sw.MITSUBA_SAMPLERS)})")
    folder = out_dir or Path(f"sweep-{scene.stem}")
    from raster import scene as scene_mod
    sc = scene_mod.load(scene)
    n = sw.steps(sc, parsed, m_spp, samplers)     # the converged reference's batches count, one step each
    header = f"{'renderer':<8} {'settings':<44} {'time ms':>9} {'(min-max)':>15} {'compile ms':>10} " \
             f"{'peak MB':>8} {'relMSE':>10} {'interior':>10} {'edge':>10}"
    lines = []

    def show(r):
        swept = parsed or sw.default_axes(sc)
        settings = ", ".join(f"{a}={r[a]}" for a in sw.AXES if r.get(a) is not None and
                             (a in swept if r["renderer"] == "raster" else a == "spp"))
        if r["renderer"] == "mitsuba":
            settings += f", {r['sampler']}"
        lines.append(f"{r['renderer']:<8} {settings:<44} {r['time_ms']:>9.2f} "
                     f"{'(' + format(r['time_ms_min'], '.1f') + '-' + format(r['time_ms_max'], '.1f') + ')':>15} "
                     f"{r['compile_ms']:>10.1f} {r['peak_mb']:>8.1f} {r['rel_mse']:>10.3g} "
                     f"{r['rel_mse_interior']:>10.3g} {r['rel_mse_edge']:>10.3g}")

    from references import distributed
    with distributed.cluster(scheduler, workers) as client, \
            click.progressbar(length=n, label="sweep", show_pos=True, file=sys.stderr,
                              hidden=not sys.stderr.isatty()) as bar:     # (else a stray 'sweep' line)
        rows, meta, interrupted = sw.run(scene, parsed, folder, repeats, m_spp, progress=bar.update,
                                         on_row=show, samplers=samplers, client=client,
                                         pool_machines=pool_machines)
    if not rows:
        raise RasterError("interrupted before any row was finished; nothing written")
    paths = sw.write_outputs(rows, meta, folder, f"{scene.name}: error vs time ({meta['machine']})")
    click.echo(header)
    for line, r in zip(lines, rows):
        click.echo(line + ("  *" if r.get("pareto") else ""))
    click.echo(f"* on the Pareto front (10% tolerance in time and error); Mitsuba's best sampler here: "
               f"{meta.get('mitsuba_sampler')} (lowest rel MSE x time). {len(rows)} rows"
               + (" (interrupted: the rows finished so far)" if interrupted else "") +
               f"; wrote {paths['csv']}, {paths['json']}, {paths['png']}")
    return 130 if interrupted else 0


# bench.workloads.workloads()'s names, here so that --help needs no import of the pipeline (a test
# keeps the two equal)
WORKLOADS = ("sphere 81,920", "sphere 327,680", "spot", "bunny", "full-screen quad", "sphere 81,920 4 spp",
             "sphere 81,920 4x MSAA", "sphere 81,920 8x MSAA", "sphere 81,920 16 spp")


@app.command()
@click.option("--compare-llvmpipe", is_flag=True,
              help="Time the same workloads in OpenGL on Mesa's llvmpipe, with a program specialised to each "
                   "(needs pip install '.[bench]' and Debian's libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), help="Write every row as JSON.")
@click.option("--baseline", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="A stored run (--json output, e.g. docs/bench.json): print each row's change against it, "
                   "flagging changes of 15% or more (these machines are noisy).")
@click.option("--repeats", type=click.IntRange(1, 1000), default=7, show_default=True,
              help="Warm frames timed per workload and phase (median, min and max reported).")
@click.option("--workload", "names", multiple=True, metavar="NAME",
              help="Only these workloads (repeatable; quote the name): "
                   + ", ".join(f"'{w}'" for w in WORKLOADS) + ". [default: all]")
@click.option("--size", "sizes", multiple=True, type=click.Choice(["512", "1024", "1080p"]),
              help="Only these resolutions (repeatable). [default: 512, 1024, 1080p]")
@click.option("--cold-start", is_flag=True,
              help="Also measure the first render in a fresh process with an empty kernel cache (scenes/spot.toml), "
                   "and what its imports take.")
@click.option("--backend", "backend_name", type=click.Choice(BACKENDS), default="llvm", show_default=True,
              help="Dr.Jit backend our frames run on: llvm (this CPU) or cuda (an NVIDIA GPU). On cuda the limit "
                   "column is left out (its peaks are this CPU's), and a --baseline row of the other backend is "
                   "not compared.")
def bench(compare_llvmpipe, json_out, baseline, repeats, names, sizes, cold_start, backend_name):
    """Time the lecture's workloads: icospheres of 81,920 and 327,680 triangles, the textured Spot,
    the Stanford Bunny, a full-screen quad, and 4 spp, 4x and 8x MSAA (pixel shading rate) and 16
    spp on the 81,920-triangle sphere, each at 512x512, 1024x1024 and 1920x1080, with per-pixel
    Blinn-Phong under a point light.

    A frame is RGBA, the output GL's frame has (render(z=False)); 'with Z' is the frame with Z as
    well, what `raster render` writes (at spp > 1 it adds the pixel-centre slot to the z-buffer).
    Reports warm frame times (median, min-max) with the cold first frame apart, Mtriangles/s,
    Mfragments/s, the time per pipeline stage (kernel execution, from Dr.Jit's kernel history), and
    the fraction of this machine's limit reached (a roofline bound from its measured peak FLOP/s and
    memory bandwidth: bench/limits.py).

    With --compare-llvmpipe, the same frame in OpenGL on llvmpipe at its honest best: lights and
    texture use compiled in, RGBA32F, a 4-channel read-back, the same culling (face culling on for
    a closed mesh seen from outside, whose back faces both skip), the same shading rate (sample
    shading or plain MSAA). Each side is timed alone, then alternating frame by frame
    (which slows GL: both thread pools share the cores); the ratio ours / GL is from each alone,
    the alternating one is shown beside it. GL with RGBA8 and back-face culling is information.
    """
    import json as json_mod
    from bench import workloads as b, limits
    from raster import backend as backend_mod
    backend_mod.get(backend_name)              # no such backend here: one line, before any work
    gl = None
    if compare_llvmpipe:
        from bench.llvmpipe import LLVMpipe
        gl = LLVMpipe()
    base = {}
    if baseline:
        try:
            stored = json_mod.loads(baseline.read_text())
            base = {(r["workload"], r["size"]): r for r in stored["rows"]}
        except (ValueError, KeyError, TypeError) as e:
            raise RasterError(f"not a bench run written by --json ({e.__class__.__name__}: {e})",
                              str(baseline)) from None
    wl = b.workloads()
    chosen = [n for n in wl if not names or n in names]
    unknown = [n for n in names if n not in wl]
    if unknown:
        raise RasterError(f"unknown workload {unknown[0]!r} (workloads: {', '.join(wl)})")
    peaks = limits.measure() if backend_name == "llvm" else None
    if peaks:
        click.echo(f"this machine's limit: {peaks['gflops']:.0f} GFLOP/s (float32 matrix product), "
                   f"{peaks['gbytes']:.1f} GB/s (Dr.Jit y = 2x + 1)")
    else:
        click.echo(f"backend {backend_name}: no limit column (the limit is measured for this CPU)")
    rows = []
    click.echo(f"{'workload':<22} {'size':>5} {'ours ms':>8} {'(min-max)':>15} {'cold ms':>8} {'with Z':>7}"
               + (f" {'GL ms':>7} {'(min-max)':>13} {'ratio':>6} {'alternating':>15} {'GL rgba8':>8}"
                  f" {'img diff':>8}" if gl else "")
               + f" {'Mtri/s':>7} {'Mfrag/s':>8} {'limit':>6}" + (f" {'vs base':>8}" if base else ""))
    try:
        for name in chosen:
            doc, spp = wl[name]
            for size in sizes or ("512", "1024", "1080p"):
                r = b.run_one(name, doc, spp, size, repeats, gl, b.RATES.get(name), backend_name)
                if peaks:
                    r.update(limits.frame_limit_ms(r, peaks=peaks))
                    r["fraction_of_limit"] = r["limit_ms"] / r["ours_ms"]
                rows.append(r)
                line = (f"{name:<22} {size:>5} {r['ours_ms']:>8.1f} "
                        f"{'(' + format(r['ours_ms_min'], '.1f') + '-' + format(r['ours_ms_max'], '.1f') + ')':>15} "
                        f"{r['ours_cold_ms']:>8.0f} {r['ours_z_ms']:>7.1f}")
                if gl:
                    if r.get("gl_ms") is not None:
                        alt = (f"{r['ours_alternating_ms']:.0f}/{r['gl_alternating_ms']:.0f}="
                               f"{r['ratio_alternating']:.2f}")
                        line += (f" {r['gl_ms']:>7.1f} "
                                 f"{'(' + format(r['gl_ms_min'], '.1f') + '-' + format(r['gl_ms_max'], '.1f') + ')':>13} "
                                 f"{r['ratio']:>6.2f} {alt:>15} {r['gl_rgba8_cull_ms']:>8.1f}"
                                 f" {100 * r['image_mean_rel_diff']:>7.2f}%")
                    else:
                        line += f" {'n/a':>7} {'':>13} {'':>6} {'':>15} {'':>8} {'':>8}"
                limit = f"{100 * r['fraction_of_limit']:>5.1f}%" if peaks else f"{'n/a':>6}"
                line += f" {r['mtris_per_s']:>7.1f} {r['mfrags_per_s']:>8.1f} {limit}"
                if base:
                    line += " " + _versus(r, base.get((name, size)))
                click.echo(line)
    except KeyboardInterrupt:
        click.echo("interrupted: the rows so far")
    if rows:
        click.echo("\nper stage (ms of kernel execution, one profiled frame):")
        names_ = list(dict.fromkeys(k for r in rows for k in r["stages_ms"]))
        click.echo(f"{'workload':<22} {'size':>5} " + " ".join(f"{n[:12]:>12}" for n in names_))
        for r in rows:
            click.echo(f"{r['workload']:<22} {r['size']:>5} " +
                       " ".join(f"{r['stages_ms'].get(n, 0.0):>12.1f}" for n in names_))
    if gl:
        click.echo(f"llvmpipe: {gl.renderer}")
    if base:
        flagged = [r for r in rows if _change(r, base.get((r["workload"], r["size"])), "ours_ms") is not None
                   and abs(_change(r, base[(r["workload"], r["size"])], "ours_ms")) >= REGRESSION]
        click.echo(f"against {baseline}: {len(flagged)} of {len(rows)} rows changed by 15% or more (marked !)")
    cold = None
    if cold_start:
        cold = b.cold_start(b.ROOT / "scenes" / "spot.toml")
        if "error" in cold:
            click.echo(f"cold start: failed ({cold['error'][0]})")
        else:
            click.echo(f"cold start (fresh process, empty kernel cache, raster render scenes/spot.toml): render "
                       f"{cold['render_s']:.3f} s = compile {cold['compile_s']:.3f} s + run {cold['run_s']:.3f} s; "
                       f"whole process {cold['process_s']:.2f} s (with -X importtime); imports: "
                       + ", ".join(f"{k} {v:.2f} s" for k, v in cold["imports_s"].items()))
    if json_out:
        from raster.image import atomic_write_bytes
        atomic_write_bytes(json_out, json_mod.dumps({"llvmpipe": gl.renderer if gl else None, "machine": peaks,
                                            "rows": rows, "cold_start": cold}, indent=2))
        click.echo(f"wrote {json_out}")
    return 0


REGRESSION = 0.15      # a change smaller than this is within these machines' noise


def _change(row, old, key):
    if not old or old.get(key) in (None, 0) or row.get(key) is None:
        return None
    if old.get("backend", "llvm") != row.get("backend", "llvm"):
        return None                  # another backend's row (stored runs before --backend were llvm's)
    if key == "ours_ms" and row.get("output") == "RGBA" and old.get("output") != "RGBA":
        key_new = "ours_z_ms"        # a stored run from before RGBA-only frames timed RGBA + Z: like with like
        return row[key_new] / old[key] - 1.0 if row.get(key_new) else None
    return row[key] / old[key] - 1.0


def _versus(row, old) -> str:
    """'+23% !' for our time against the stored row (! at 15% or more), 'new' where it has none,
    'other' where it is another backend's."""
    c = _change(row, old, "ours_ms")
    if c is None:
        other = old and old.get("backend", "llvm") != row.get("backend", "llvm")
        return f"{'other' if other else 'new':>8}"
    return f"{100 * c:>+6.0f}%" + ("!" if abs(c) >= REGRESSION else " ")


def main(argv=None) -> int:
    """Entry point: user errors become one line on stderr and exit code 2, never a traceback; an
    unexpected exception (a bug) one line and exit code 70, its traceback only with RASTER_DEBUG=1."""
    for stream in (sys.stdout, sys.stderr):
        # a file name that is not UTF-8 (Linux names are bytes) prints as \udcff, not as a traceback
        try:
            stream.reconfigure(errors="backslashreplace")
        except (AttributeError, ValueError, OSError):
            pass
    _QUICK_EXIT.clear()            # each command decides for itself (tests call main in one process)
    try:
        code = app.main(args=argv, prog_name="raster", standalone_mode=False)
    except RasterError as e:
        click.echo(f"raster: error: {e}", err=True)
        return 2
    except click.UsageError as e:
        where = e.ctx.command_path if e.ctx else "raster"
        click.echo(f"{where}: error: {e.format_message()} (see '{where} --help')", err=True)
        return 2
    except click.ClickException as e:
        click.echo(f"raster: error: {e.format_message()}", err=True)
        return 2
    except _Stop as e:
        return _stopped(e.terminated)
    except (click.Abort, KeyboardInterrupt) as e:
        # click turns KeyboardInterrupt (and so SIGTERM's Terminated) into Abort, keeping it as the cause
        return _stopped(isinstance(e, Terminated) or isinstance(e.__cause__, Terminated))
    except Exception as e:     # the last line of defence: a bug, said in one line (RASTER_DEBUG=1: traceback)
        if _SIGNALLED:
            # a library caught the signal's exception and failed in its own way (trimesh keeps a
            # KeyboardInterrupt raised during its import and then fails with a TypeError): the
            # signal, not a bug, stopped the command
            return _stopped(_SIGNALLED[-1] != signal.SIGINT)
        from raster.errors import classify
        err = classify(e)            # the user's input or the machine's limits: exit 2 (errors.classify)
        if err is not None:
            click.echo(f"raster: error: {err}", err=True)
            return 2
        if os.environ.get("RASTER_DEBUG") == "1":
            raise
        detail = " ".join(str(e).split()) or "no detail"
        click.echo(f"raster: internal error: {e.__class__.__name__}: {detail[:300]} -- this is a bug in raster; "
                   f"please report it with the scene and the command (RASTER_DEBUG=1 shows the traceback)",
                   err=True)
        return 70                  # EX_SOFTWARE
    return code if isinstance(code, int) else 0


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, so that every clean-up (temporary files, the store's
    lock) runs as it does for Ctrl-C."""


_SIGNALLED: list = []       # the signals received, for main's last line of defence


def _signal_check() -> None:
    """Before a command writes what it made: a signal that reached the process but whose exception
    a library caught on the way (trimesh catches BaseException; raster.errors.signals_held holds
    signals around it, this is for any other) stops the command here, before its output exists."""
    from raster.errors import DEFERRED
    if DEFERRED and not _SIGNALLED:
        _SIGNALLED.extend(DEFERRED)          # arrived while an output was committed (errors.committing)
    if _SIGNALLED:
        raise Terminated() if _SIGNALLED[-1] != signal.SIGINT else KeyboardInterrupt()


def _stopped(terminated: bool) -> int:
    """The one line and exit code of a command stopped by SIGTERM (143) or Ctrl-C (130).

    The process then ends without Python's teardown (run): the command's clean-up has run as the
    signal's exception unwound it. A stopped validate once printed its line and still died by
    SIGINT (exit status -2), in CI, not reproduced here in 40 tries; ended at once, no teardown
    (which gives SIGINT back its default action) is left to turn 130 into a death by signal."""
    hup = getattr(signal, "SIGHUP", None)
    if terminated and _SIGNALLED and _SIGNALLED[-1] == hup:
        click.echo("raster: hung up (SIGHUP)", err=True)
        _QUICK_EXIT.append(True)
        return 129
    click.echo("raster: terminated (SIGTERM)" if terminated else "raster: interrupted", err=True)
    _QUICK_EXIT.append(True)
    return 143 if terminated else 130


def _terminate(signum, frame):
    _SIGNALLED.append(signum)
    raise Terminated()


def _interrupt(signum, frame):
    _SIGNALLED.append(signum)
    raise KeyboardInterrupt()


# Commands with nothing left to clean up once they have returned (render: its image written and
# closed) note it here, and run() then ends the process without Python's teardown, which collected
# every module's objects for 0.12-0.19 s after a render here, of a cold start of about 1.5 s
# (perf: gc_collect_main; docs/performance.md, cold start). Dr.Jit has written its kernel cache when
# it compiled.
_QUICK_EXIT: list = []
_ONE_COMMAND: list = []         # run() drives this process: one command, then the process ends


def run() -> None:
    """Run the command line (from the console script's cli.run, or python -m cli.main). A signal
    noted during the imports stops it before it starts; from here SIGTERM unwinds like Ctrl-C, and
    both are remembered, so that a library that catches their exception cannot turn them into an
    internal error. (A file-size limit is already a write error with a message: Python ignores
    SIGXFSZ from start-up.)"""
    import cli
    if not gc.isenabled():         # paused for the imports (cli.starting)
        gc.freeze()
        gc.enable()
    _ONE_COMMAND.append(True)
    from raster import errors
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, _interrupt)
    if hasattr(signal, "SIGHUP") and signal.getsignal(signal.SIGHUP) is signal.SIG_DFL:
        signal.signal(signal.SIGHUP, _terminate)     # a closed terminal: clean up as for SIGTERM (exit 129)
    errors.DEFER[0] = True         # a signal during an output's commit: acted on at the command's next step
    if cli.EARLY_SIGNALS:          # received during the imports: the command never started
        _SIGNALLED.extend(cli.EARLY_SIGNALS)
        code = _stopped(cli.EARLY_SIGNALS[-1] == signal.SIGTERM)
    else:
        code = main()
    # the command is over and its exit code decided: a signal now would only garble it (a death by
    # SIGINT with no output, or "Exception ignored in atexit callback" and exit 0)
    for k in errors._SIGNALS:
        signal.signal(k, signal.SIG_IGN)
    if _QUICK_EXIT:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except (OSError, ValueError):       # a closed pipe: let Python's exit say so as it would
            _teardown(code)
        os._exit(code)
    _teardown(code)


def _teardown(code: int) -> None:
    """Exit through Python's teardown, the collector on and nothing frozen: what cli.starting froze
    or render left uncollected would stay alive past it, and nanobind reports such objects as
    leaked (an OpenImageIO write error's exit listed 269)."""
    gc.unfreeze()
    gc.enable()
    sys.exit(code)


if __name__ == "__main__":
    run()
