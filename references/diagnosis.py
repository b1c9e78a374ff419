"""The diagnosis of a failing check: the catalogue's mistakes (references/mistakes.py) its image is
consistent with, within the check's statistics.

Diagnosis (:func:`diagnose`): for a failing check, the catalogue's mistakes that can show in it
(those its scoring caught there, where docs/data/mistakes.json has the check; else those whose
``needs`` the scene meets; and of those, the ones whose rendering fails against the reference itself: a mistake
the check cannot see would fit any failure) are rendered at a modest spp (the check's own for a mip-mapped one,
whose level of detail depends on it) and the failing image is judged against each rendering, as
the reference: the stored reference's se and the float floor, plus the rendering's integration
error measured at a quarter of its samples (and, for a foreign image, its m samples a pixel), at
the interior pixels, with the check's own tests but the edges'. The mistakes whose rendering the
image passes against are the ones it is consistent with; none: "no mistake of the catalogue fits".
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from raster import compare, pipeline

from . import export, mistakes as M, store, validate

SETTINGS = ("validate", "suite")
SUITE_SPP = export.DEFAULT_SPP
DATA = Path(__file__).resolve().parents[1] / "docs" / "data" / "mistakes.json"
JUDGED_FAMILIES = ("pixels", "bias", "excess", "bands")     # a diagnosis ignores edges (marked on the true image)


def cache_dir() -> Path:
    return Path(os.environ.get("RASTER_MISTAKES_CACHE", Path.home() / ".cache" / "raster" / "mistakes"))


_CODE = None
# the modules of references/ whose code decides a mistake's image and verdict (the report's and the terminal's
# code is not keyed: editing it keeps the cache; nor is the catalogue's text: a mistake is keyed by its id, so
# after changing how one renders, run `raster mistakes --fresh --mistake ID`)
KEYED = ("analytic", "store", "tables", "mitsuba_scene", "plugins")


def code_key() -> str:
    """A hash of the code a mistake's rendering and judging depend on (raster/, KEYED, the store's manifest)."""
    global _CODE
    if _CODE is None:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        files = sorted((root / "raster").glob("*.py")) + [root / "references" / f"{n}.py" for n in KEYED] + \
            [root / "references" / "store" / "manifest.json"]
        for f in files:
            if f.is_file():
                h.update(f.name.encode() + f.read_bytes())
        _CODE = h.hexdigest()[:16]
    return _CODE


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps([code_key(), *parts], default=str).encode()).hexdigest()[:24]


def scene_key(sc) -> str:
    return store.identity_hash(store.identity(sc))


# --------------------------------------------------------------------------- diagnosis
def _modest_spp(sc, setting: str) -> int:
    if setting == "suite":
        return SUITE_SPP
    if (sc.check or {}).get("bands"):
        return sc.render.spp            # a mip-mapped check's level of detail follows the spp
    return min(sc.render.spp, 64)


def mistake_render(m: M.Mistake, sc, spp: int, cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(image, its integration error: a quarter of the samples minus it) of ``sc`` with ``m`` at ``spp``."""
    key = _key("render", m.id, scene_key(sc), spp)
    f = cache_dir() / f"{key}.npz"
    if cache and f.is_file():
        with np.load(f) as z:
            return z["img"], z["err"]
    low = validate.coarser_spp(spp) or 1
    out = []
    with M.active(m, copy.deepcopy(sc)) as s2:
        for n in (spp, low):
            v = copy.deepcopy(s2)
            v.render.spp = n
            out.append(pipeline.render(v).rgb.astype(np.float64))
    with np.errstate(invalid="ignore"):          # (a mistake's NaN pixels stay NaN: diagnose() reads them)
        img, err = out[0], out[1] - out[0]
    if cache:
        f.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(f, img=img, err=err)
    return img, err


def candidates(sc) -> list[M.Mistake]:
    """The mistakes that can show in check ``sc``: those its scoring caught (docs/data/mistakes.json), else those
    whose needs the scene meets."""
    caught = None
    if DATA.is_file():
        try:
            data = json.loads(DATA.read_text())
            if sc.name in data.get("checks", []):
                caught = {mid for s in data["results"].values() for mid, res in s.items()
                          if res.get(sc.name, {}).get("caught")}
        except (ValueError, KeyError):
            caught = None
    return [m for m in M.CATALOGUE if not m.equivalent and m.needs(sc) is None
            and (caught is None or m.id in caught)]


def consistent(t: np.ndarray, sc, reference: tuple, rendering: np.ndarray, err, setting: str,
               spp_test: int | None, rounding=None) -> tuple[bool, float]:
    """Whether image ``t`` passes against ``rendering`` as the reference (the stored reference's se, spread and
    floors; the rendering's own error ``err``, one estimate or a list, added): (passes, the largest interior
    |z|)."""
    ref, names, meta = reference
    fake = np.array(ref, dtype=np.float32, copy=True)
    fake[..., :3] = rendering
    errors = (list(err) if isinstance(err, (list, tuple)) else [err]) + ([rounding] if rounding is not None else [])
    res = compare.compare(np.asarray(t, np.float32), list("RGB"), fake, names, validate.options(sc), meta,
                          test_meta={"raster:spp": spp_test or SUITE_SPP}, test_error=errors,
                          sampled_interior=setting == "suite")
    judged = [x for x in res.tests if x.family in JUDGED_FAMILIES and not validate.edge_test(x)]
    nonfinite = res.metrics["nonfinite_pixels"] > 0 and not np.isfinite(rendering).all()
    ok = (all(x.passed for x in judged) and res.metrics["nonfinite_pixels"] == 0) or \
        (nonfinite and all(x.passed for x in judged))
    return ok, float(res.metrics.get("z_max", float("nan")))


def diagnose(sc, t: np.ndarray, ref_path: Path, setting: str, spp_test: int | None = None, rounding=None,
             cache: bool = True) -> tuple[str, list[str]]:
    """The sentence for failing check ``sc``'s image ``t`` and the ids of the mistakes it is consistent with."""
    reference = compare.read(ref_path)
    spp = _modest_spp(sc, setting)
    fits = []
    tested = candidates(sc)
    right = reference[0][..., :3].astype(np.float64)        # the truth: the stored reference (raster may be broken)
    for m in tested:
        img, err = mistake_render(m, sc, spp, cache)
        if img.shape != t.shape:
            continue
        # a mistake whose image passes against the reference fits any failure equally: it is no diagnosis
        if np.isfinite(img).all() and consistent(img, sc, reference, right, err, "validate", spp)[0]:
            continue
        if not np.isfinite(img).all():
            # a rendering with NaN or Inf judges nothing as a reference: the image fits it where its own
            # non-finite pixels are the same ones (and then last, as the least specific fit)
            if np.array_equal(~np.isfinite(img).all(-1), ~np.isfinite(np.asarray(t)).all(-1)):
                fits.append((math.inf, m))
            continue
        ok, z = consistent(t, sc, reference, img, err, setting, spp_test, rounding)
        if ok:
            fits.append((z, m))
    fits.sort(key=lambda x: x[0])
    ids = [m.id for _, m in fits]
    if not fits:
        return (f"no mistake of the catalogue fits ({len(tested)} that can show here were tested)", [])
    first = fits[0][1]
    more = [m.says for _, m in fits[1:3]]
    return (first.says + (f" (also consistent: {'; '.join(more)})" if more else ""), ids)


def annotate(outcomes, scenes: dict, refs: dict, setting: str, diagnosis: bool = True, progress=None) -> None:
    """Give each outcome its topics and, where it failed, its diagnosis (``scenes``/``refs``: name -> scene, ref
    path). A foreign image is the outcome's ``rendered`` (suite), raster's own its "rasterizer" image."""
    for o in outcomes:
        sc = scenes.get(o.name)
        if sc is None:
            continue
        o.topics = M.check_topics(sc)
        if o.passed or not diagnosis:
            continue
        r = o.rendered
        t = r.rgb if r is not None else o.images.get("rasterizer")
        if t is None:
            o.diagnosis = "no image to diagnose"
            continue
        o.diagnosis, _ = diagnose(sc, t, refs[o.name], setting, r.spp or SUITE_SPP if r is not None else
                                  sc.render.spp, r.rounding if r is not None else None)
        if progress:
            progress(o.name)
