"""`raster suite run`: someone else's renderer on every check, judged against the stored references.

For each check the exported scene (references/export.py) is handed to the renderer's command,
``CMD {scene} {out}``, which must write the image ``{out}``. The image is judged against the
check's stored Mitsuba reference with validate's statistics (raster.compare, docs/statistics.md),
with what is not known about a foreign renderer modelled, not assumed:

- its integration error is not measured (validate renders ours again at a quarter of the
  samples): every pixel, interior or edge, is judged as m independent samples of the pixel, the
  reference's within-pixel spread s adding s^2 / m to sigma^2. m is the image's ``raster:spp``
  attribute, else ``--spp``, else the export's samples_per_pixel. A renderer that samples the
  pixel centre only says m = 1, and is judged fairly at interior pixels: there the pixel's
  radiance varies smoothly, and its centre lies within s of the average;
- edges (silhouettes, the specular cut, texel boundaries) hold what antialiasing decides: their
  tests are reported apart, and judged only with ``judge_edges``;
- a PNG (read by OpenImageIO, 8 or 16 bits) is taken as sRGB, decoded to linear by the curve's
  formula; its rounding, up to half a code step (q / 2, q the step's linear size at that pixel),
  is allowed as an error of TEST of one sign (a flat region rounds every pixel the same way), and
  a pixel stored at the top code (255) may hide any value above 1 (the reference's excess over 1
  is allowed there). At 8 bits q / 2 is 0.1% to 0.7% of the linear value from bright to dark: a
  PNG cannot show an error smaller than that;
- a highlight check's peak position, peak value and half-peak area are measured on the image
  against the true sphere's, as validate measures its gated variant.

Exit codes as validate: 0 every check passes, 1 one fails (a renderer that crashed, timed out
or wrote no image fails its check), 2 bad input.
"""
from __future__ import annotations

import dataclasses
import math
import os
import shlex
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from raster import compare
from raster.texture import srgb_to_linear
from raster.errors import RasterError

from . import diagnosis, export, minify, store, validate

OUTPUT_FORMATS = ("exr", "pfm", "png")
DEFAULT_TIMEOUT = 300.0


@dataclasses.dataclass
class Rendered:
    """A renderer's image of one check, or why there is none."""
    rgb: np.ndarray | None          # (H, W, 3) float64, linear
    spp: int | None                 # samples per pixel it says it took (raster:spp), None: not said
    rounding: np.ndarray | None     # (H, W, 3) half a code step of its encoding (PNG), linear; None: float
    clipped: np.ndarray | None      # (H, W) bool: stored at the encoding's maximum (PNG's 255)
    seconds: float
    error: str = ""


def command(template: str, scene: Path, out: Path) -> str:
    """The renderer's command line for one check: {scene} and {out} quoted for the shell."""
    for key in ("{scene}", "{out}"):
        if key not in template:
            raise RasterError(f"--renderer must contain {key} (for example 'my_renderer {{scene}} {{out}}')")
    return template.replace("{scene}", shlex.quote(str(scene))).replace("{out}", shlex.quote(str(out)))


def read_image(path: Path) -> Rendered:
    """An output image as linear float RGB (PNG: 8-bit sRGB decoded, its rounding and clipping noted)."""
    import OpenImageIO as oiio
    from raster.image import image_buf, oiio_path
    from raster.errors import quiet_stderr
    with quiet_stderr(), oiio_path(path) as name:
        buf = image_buf(name)
        buf.read(force=True)
        if buf.has_error or buf.spec().width == 0:
            raise compare.FileError(f"cannot read the image: {buf.geterror() or 'unknown format'}", str(path))
        spec = buf.spec()
        meta = {a.name: a.value for a in spec.extra_attribs}
        names = list(spec.channelnames)
        # integer pixels (PNG, 8 or 16 bits) are sRGB-encoded, float ones (EXR, PFM) linear
        encoded = spec.format.basetype in (oiio.UINT8, oiio.UINT16)
        top = 255 if spec.format.basetype == oiio.UINT8 else 65535
        rounding = clipped = None
        if encoded:
            # decoded by the curve's formula: OpenImageIO's colorconvert keeps 8 bits (then rounds the
            # linear values to 1/255) or, in float, differs from the curve by up to 2.4e-5
            codes = np.asarray(buf.get_pixels(oiio.UINT16 if top > 255 else oiio.UINT8))
            codes = codes.reshape(spec.height, spec.width, spec.nchannels)
            px = srgb_to_linear(codes / top, np.float64)
        else:
            px = np.asarray(buf.get_pixels(oiio.FLOAT)).reshape(spec.height, spec.width, spec.nchannels)
    if spec.nchannels < 3:
        raise compare.Mismatch(f"has {spec.nchannels} channel(s): R, G, B are needed", str(path))
    idx = [names.index(c) for c in compare.COLOUR] if all(c in names for c in compare.COLOUR) else [0, 1, 2]
    rgb = px[..., idx].astype(np.float64)
    if encoded:
        c = codes[..., idx].astype(np.float64)
        step = srgb_to_linear(np.minimum(c + 0.5, top) / top, np.float64) - \
            srgb_to_linear(np.maximum(c - 0.5, 0) / top, np.float64)
        rounding = step / 2
        clipped = (codes[..., idx] == top).any(-1)
    spp = meta.get("raster:spp")
    try:
        spp = int(spp) if spp is not None else None
    except (TypeError, ValueError):
        raise compare.FileError(f"raster:spp = {spp!r} is not a whole number of samples", str(path)) from None
    return Rendered(rgb, spp if spp and spp > 0 else None, rounding, clipped, 0.0)


# A renderer exits with this (EX_UNAVAILABLE) and one line on stderr when it cannot run on this
# machine at all (a missing optional dependency): suite run stops there with that line, exit 2,
# rather than failing every check with it (examples/gl_renderer.py does; docs/suite.md).
UNAVAILABLE = 69


def render(template: str, scene_file: Path, out: Path, timeout: float) -> Rendered:
    """Run the renderer on one exported scene; the image it wrote, or why there is none."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()             # an image left by an earlier run must not pass for this one's
    cmd = command(template, scene_file, out)
    t0 = time.perf_counter()
    # its own process group, so that a timeout stops the shell and everything it started
    p = subprocess.Popen(cmd, shell=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, env=dict(os.environ, RASTER_SUITE_CHECK=scene_file.stem))
    try:
        stdout, stderr = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        return Rendered(None, None, None, None, timeout, f"timed out after {timeout:g} s: {cmd}")
    except BaseException:          # Ctrl-C: take the renderer down too
        os.killpg(p.pid, signal.SIGKILL)
        raise
    dt = time.perf_counter() - t0
    if p.returncode == UNAVAILABLE:        # the renderer cannot run here (a missing dependency): say its line, once
        line = ((stderr or stdout).strip().splitlines() or [f"exit code {UNAVAILABLE}, no output"])[-1]
        raise RasterError(f"the renderer cannot run here: {line}", cmd)
    if p.returncode != 0:
        tail = " | ".join((stderr or stdout).strip().splitlines()[-3:])
        return Rendered(None, None, None, None, dt, f"exit code {p.returncode}: {tail or 'no output'}")
    if not out.is_file():
        return Rendered(None, None, None, None, dt, f"wrote no image at {out}")
    try:
        r = read_image(out)
    except RasterError as e:
        return Rendered(None, None, None, None, dt, str(e))
    r.seconds = dt
    return r


def judge(sc, rendered: Rendered, ref_path: Path, spp: int, judge_edges: bool = False,
          highlight: bool = True) -> validate.Outcome:
    """One check's image against its reference: validate's statistics, TEST as ``spp`` samples a pixel."""
    if rendered.rgb is None:
        return validate.Outcome(sc.name, [validate.Row(sc.name, "renderer wrote an image", 0.0, "yes", False)], {},
                                False, rendered.error)
    return _judge(sc, rendered, compare.read(ref_path), spp, judge_edges, highlight)


def _judge(sc, rendered: Rendered, reference: tuple, spp: int, judge_edges: bool, highlight: bool):
    """judge, with the reference read: (pixels, channel names, metadata)."""
    name = sc.name
    ref, names, meta = reference
    rgb = rendered.rgb
    if rgb.shape[:2] != ref.shape[:2]:
        return validate.Outcome(name, [validate.Row(name, "image size is the film's", 0.0, "yes", False)], {}, False,
                                f"the image is {rgb.shape[1]}x{rgb.shape[0]}, the film {ref.shape[1]}x{ref.shape[0]}")
    errors = []
    if rendered.rounding is not None:
        # the encoding's rounding, up to half a code step: a bound, counted as of one sign over a
        # region (a flat region rounds every pixel the same way), and at the top code the truth may
        # be anything above 1
        r = ref[..., :3].astype(np.float64)
        errors.append(rendered.rounding + np.where(rendered.clipped[..., None], np.maximum(r - 1.0, 0.0), 0.0))
    o = validate.options(sc)
    minified = bool(o.bands) and minify.unsupported(sc) is None
    if minified:              # a mip-map's own error at m spp, from the closed form (validate.converged)
        errors.append(minify.mip_bias(sc, spp))
    res = compare.compare(rgb.astype(np.float32), ["R", "G", "B"], ref, names, o, meta,
                          ("renderer", "reference"), {"raster:spp": spp}, errors, sampled_interior=True)
    rows = validate._rows(name, res)          # one row per test first, in the tests' order
    if minified:
        rows += [validate.Row(*r) for r in minify.contrast_rows(name, sc, rgb.astype(np.float64), ref, names, spp,
                                                                 o.alpha)]
    for r, t in zip(rows, res.tests):
        if validate.edge_test(t) and not judge_edges:
            r.metric, r.passed = r.metric + " [edges: reported apart]", None
    rows.append(validate.Row(name, f"samples per pixel judged ({'image' if rendered.spp else 'assumed'})", spp, "",
                             None))
    rows.append(validate.Row(name, "render time (s)", rendered.seconds, "", None))
    if highlight and sc.check["kind"] == "highlight":
        rows += highlight_rows(sc, rgb, rendered.clipped is not None and bool(rendered.clipped.any()))
    judged = [r for r in rows if r.passed is not None]
    images = {"renderer": rgb, "reference": ref[..., :3], "difference": res.error,
              "failing": validate._failing(res)}
    reasons = [x for x in res.reasons if judge_edges or not x.startswith("edges")]
    return validate.Outcome(name, rows, images, all(r.passed for r in judged), "; ".join(reasons), res,
                            rendered=rendered)


def smallest_gain(sc, rendered: Rendered, ref_path: Path, spp: int, judge_edges: bool = False,
                  steps: int = 14) -> tuple[float, float]:
    """The power of one check on this renderer's image: the smallest brightness errors, a gain
    1 + e and 1 - e on the image itself, that its statistical tests catch (bisected in log e
    between 1e-6 and 1, to 7%; 1e-6 where even that fails, as where the reference is exact, 1.0
    where no gain fails). The renderer's own noise and antialiasing are
    in the image, so this is what the check can tell about *this* renderer."""
    reference = compare.read(ref_path)

    def fails(g):
        r = dataclasses.replace(rendered, rgb=rendered.rgb * g)
        return not _judge(sc, r, reference, spp, judge_edges, highlight=False).passed
    out = []
    for sign in (1, -1):
        lo, hi = math.log(1e-6), math.log(1.0)
        if not fails(1 + sign * 1.0 * (0.999 if sign < 0 else 1)):
            out.append(1.0)
            continue
        if fails(1 + sign * 1e-6):
            out.append(1e-6)
            continue
        for _ in range(steps):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if fails(1 + sign * math.exp(mid)) else (mid, hi)
        out.append(math.exp(hi))
    return out[0], out[1]


def highlight_rows(sc, rgb: np.ndarray, clipped: bool = False) -> list:
    """The highlight's peak position, peak value and half-peak area against the true sphere's, as
    validate gates them; reported, not judged, where the image clipped its peak (a PNG stores
    nothing above 1)."""
    _, true = validate.true_highlight(sc)
    return validate.highlight_gate_rows(sc.name, sc.check, rgb, true, gated=not clipped, prefix="highlight ",
                                        tag=" [clipped at 1: reported]" if clipped else "")


def run(template: str, paths: list[Path] | None = None, folder: Path = Path("suite-report"), fmt: str = "json",
        output_format: str = "exr", timeout: float = DEFAULT_TIMEOUT, spp: int | None = None,
        judge_edges: bool = False, ref_store: store.Store | None = None, progress=None,
        power: bool = False) -> list[validate.Outcome]:
    """Export every check, run the renderer on each and judge its image; the outcomes in check order."""
    if fmt not in export.FORMATS:
        raise RasterError(f"--format {fmt!r}: choose from {', '.join(export.FORMATS)}")
    if output_format not in OUTPUT_FORMATS:
        raise RasterError(f"output format {output_format!r}: choose from {', '.join(OUTPUT_FORMATS)}")
    paths = paths or store.check_scenes()
    ref_store = ref_store or store.Store()
    command(template, Path("scene"), Path("out"))          # both placeholders, before anything runs
    scenes = []
    for p in paths:          # every check and its reference first: bad input stops before any render
        sc = validate.check_scene(p)
        scenes.append((sc, store.reference(p, sc, ref_store)))
    out = []
    for i, (sc, ref_path) in enumerate(scenes):
        out.append(one(sc, ref_path, template, folder, fmt, output_format, timeout, spp, judge_edges, power))
        if progress:
            progress(i + 1, len(scenes))
    return out


def one(sc, ref_path: Path, template: str, folder: Path, fmt: str = "json", output_format: str = "exr",
        timeout: float = DEFAULT_TIMEOUT, spp: int | None = None, judge_edges: bool = False,
        power: bool = False) -> validate.Outcome:
    """Export one check, run the renderer on it and judge the image (``power``: and the smallest
    brightness error the check would catch on it, :func:`smallest_gain`)."""
    files = export.export(sc, folder / "scenes", (fmt,))
    rendered = render(template, files[fmt].resolve(), (folder / "images" / f"{sc.name}.{output_format}").resolve(),
                      timeout)
    m = rendered.spp or spp or export.DEFAULT_SPP
    o = judge(sc, rendered, ref_path, m, judge_edges)
    if power and rendered.rgb is not None and o.images:
        up, down = smallest_gain(sc, rendered, ref_path, m, judge_edges)
        o.rows += [validate.Row(sc.name, "smallest brightness error caught: gain 1 + e", up, "", None),
                   validate.Row(sc.name, "smallest brightness error caught: gain 1 - e", down, "", None)]
    return o


class Renderer:
    """A renderer's command line and the suite options it is judged under."""

    def __init__(self, template, fmt="json", output_format="exr", spp=None, timeout=300.0, judge_edges=False,
                 folder=Path("suite-report")):
        self.template, self.fmt, self.output_format = template, fmt, output_format
        self.spp, self.timeout, self.judge_edges, self.folder = spp, timeout, judge_edges, Path(folder)


def checks() -> list[Path]:
    """The shipped check scenes (for parametrizing a user's own tests)."""
    return store.check_scenes()


def assert_passes(check: Path, renderer, ref_store: store.Store | None = None) -> validate.Outcome:
    """Run ``renderer`` (a Renderer, or a command line) on one check; AssertionError
    naming every failing test unless it passes. Writes the check's HTML report into the renderer's
    folder."""
    if isinstance(renderer, str):
        renderer = Renderer(renderer)
    command(renderer.template, Path("scene"), Path("out"))
    sc = validate.check_scene(Path(check))
    ref_path = store.reference(Path(check), sc, ref_store or store.Store())
    folder = renderer.folder / sc.name
    o = one(sc, ref_path, renderer.template, folder, renderer.fmt, renderer.output_format, renderer.timeout,
            renderer.spp, renderer.judge_edges)
    if not o.passed:
        diagnosis.annotate([o], {sc.name: sc}, {sc.name: ref_path}, "suite")
    page = validate.report([o], folder, "raster suite", "renderer")
    if not o.passed:
        bad = [f"{r.metric} = {r.value:.4g} ({r.threshold})" for r in o.rows if r.passed is False]
        raise AssertionError(f"{sc.name} fails: {'; '.join(bad)}" + (f". {o.note}" if o.note else "")
                             + (f". It matches: {o.diagnosis}" if o.diagnosis else "") + f". Report: {page}")
    return o

