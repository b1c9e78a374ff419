"""The mutation score of the checks against the catalogue of mistakes, and the diagnosis of a failing check.

Scoring (`raster mistakes`): every mistake of references/mistakes.py, rendered by raster on every
check, judged in two settings:

- ``validate``: as `raster validate` judges raster's own image (references/validate.judge): the
  check rendered with the mistake at its own [render] spp, its integration error measured at a
  quarter of the samples, every row of validate (image tests, closed form, highlight gates);
- ``suite``: as `raster suite run` judges a foreign renderer's image (references/suite.judge): the
  check rendered with the mistake at the suite's 16 spp (export.DEFAULT_SPP), judged as 16
  samples of each pixel, edges reported apart.

A mistake is *caught* by a check in a setting when the check fails; its failing rows (value
against threshold) say by how much. The mutation score of a setting is the mistakes caught by at
least one check over those counted (an ``equivalent`` mistake is not counted). Results are cached
per (setting, mistake, check) under RASTER_MISTAKES_CACHE (default ~/.cache/raster/mistakes),
keyed by the source of raster/ and references/ and the check's scene, so a rerun after an
unrelated edit of docs costs nothing.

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
import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from raster import compare, pipeline

from . import export, mistakes as M, store, suite, validate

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


# --------------------------------------------------------------------------- scoring
def _failing_rows(o: validate.Outcome) -> list[dict]:
    return [{"metric": r.metric, "value": _num(r.value), "threshold": r.threshold}
            for r in o.rows if r.passed is False]


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else str(v)


def judge_mistake(m: M.Mistake, path: Path, setting: str, ref_store=None, cache: bool = True) -> dict:
    """One mistake on one check in one setting: {"caught", "failing": rows, "seconds", "skip"}."""
    sc = validate.check_scene(path)
    ref_path = store.reference(path, sc, ref_store or store.Store())
    key = _key("score", setting, m.id, scene_key(sc))
    f = cache_dir() / f"{key}.json"
    if cache and f.is_file():
        return json.loads(f.read_text())
    t0 = time.perf_counter()
    why = m.needs(sc)
    if m.equivalent:
        out = {"caught": False, "failing": [], "skip": "equivalent"}
    elif why:                  # the image is the correct one by construction: nothing to render
        out = {"caught": False, "failing": [], "skip": why}
    else:
        with M.active(m, copy.deepcopy(sc)) as s2, np.errstate(all="ignore"):     # (a NaN image is a verdict)
            if setting == "validate":
                o = validate.judge(path, s2, ref_path)
            else:
                s2.render.spp = SUITE_SPP
                rgb = pipeline.render(s2).rgb.astype(np.float64)
                o = suite.judge(sc, suite.Rendered(rgb, SUITE_SPP, None, None, 0.0), ref_path, SUITE_SPP)
        out = {"caught": not o.passed, "failing": _failing_rows(o)}
    out["seconds"] = time.perf_counter() - t0
    if cache:
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(out))
    return out


def score(mistake_ids=None, checks=None, settings=SETTINGS, ref_store=None, progress=None, cache=True) -> dict:
    """Every (mistake, check, setting) judged; the per-setting mutation scores. JSON-ready."""
    ms = M.select(mistake_ids)
    paths = checks or store.check_scenes()
    t0 = time.perf_counter()
    results = {s: {} for s in settings}
    for m in [M.NONE] + ms:
        for s in settings:
            for p in paths:
                name = Path(p).stem
                results[s].setdefault(m.id, {})[name] = judge_mistake(m, Path(p), s, ref_store, cache)
                if progress:
                    progress(m.id, s, name)
    return summarise(ms, paths, settings, results, time.perf_counter() - t0)


def summarise(ms, paths, settings, results, seconds) -> dict:
    """The JSON of a scoring: the mistakes, per setting the results and the mutation score."""
    scores = {}
    for s in settings:
        counted = [m for m in ms if not m.equivalent]
        # a check that fails the correct renderer in this setting catches nothing there
        broken = {c for c, r in results[s][M.NONE.id].items() if r["caught"]}
        for mid in results[s]:
            for c in broken:
                if mid != M.NONE.id and c in results[s][mid]:
                    results[s][mid][c] = dict(results[s][mid][c], caught=False, void="the correct renderer fails "
                                              "this check in this setting")
        caught = [m.id for m in counted if any(r["caught"] for r in results[s][m.id].values())]
        scores[s] = {"caught": len(caught), "counted": len(counted),
                     "missed": [m.id for m in counted if m.id not in caught]}
    return {"checks": [Path(p).stem for p in paths], "settings": list(settings), "suite_spp": SUITE_SPP,
            "mistakes": [{"id": m.id, "stage": m.stage, "says": m.says, "topics": list(m.topics), "how": m.how,
                          "equivalent": m.equivalent} for m in ms],
            "baseline": {s: [c for c, r in results[s][M.NONE.id].items() if r["caught"]] for s in settings},
            "results": results, "scores": scores, "seconds": seconds}


def merge(old: dict, new: dict) -> dict:
    """``old`` (a scoring's JSON) with ``new``'s results in place of its own (the same checks and settings):
    the mistakes in the catalogue's order, the scores recomputed, the seconds summed."""
    if old["checks"] != new["checks"] or old["settings"] != new["settings"]:
        from raster.errors import RasterError
        raise RasterError("--update: the file was scored on other checks or settings; score it whole instead")
    results = {s: {**old["results"][s], **new["results"][s]} for s in old["settings"]}
    ids = [m.id for m in M.CATALOGUE if m.id in results[old["settings"][0]]]
    for s in old["settings"]:         # (the control's verdicts were voided into the results: recompute them)
        for mid in ids:
            for c, r in results[s][mid].items():
                if r.pop("void", None):
                    r["caught"] = bool(r["failing"])
    paths = [store.CHECKS / f"{c}.toml" for c in old["checks"]]
    return summarise(M.select(ids), paths, old["settings"], results, old["seconds"] + new["seconds"])


def _short(row: dict) -> str:
    v = row["value"]
    v = f"{v:.3g}" if isinstance(v, float) else str(v)
    metric = row["metric"].replace(" [edges: reported apart]", "")
    text = f"{metric} = {v} ({row['threshold']})" if row["threshold"] else f"{metric} = {v}"
    return text.replace("|", "\\|")


def markdown(data: dict) -> str:
    """The mistakes table of docs/power.md: per mistake, the checks that catch it in each setting, and by how much
    (the first failing row of the check that fails it most plainly)."""
    lines = []
    for s in data["settings"]:
        sc = data["scores"][s]
        lines.append(f"- {s}: {sc['caught']} of {sc['counted']} mistakes caught"
                     + (f"; missed: {', '.join(sc['missed'])}" if sc["missed"] else ""))
    lines += ["", "| mistake | stage | caught by (`raster validate`) | caught by (`raster suite run`, 16 spp) | "
              "by how much (first failing row) |", "|---|---|---|---|---|"]
    for m in data["mistakes"]:
        if m["equivalent"]:
            lines.append(f"| {m['id']} | {m['stage']} | equivalent: {m['equivalent']} | | |")
            continue
        cells, how = [], ""
        for s in ("validate", "suite"):
            res = data["results"].get(s, {}).get(m["id"], {})
            caught = [c for c, r in res.items() if r["caught"]]
            cells.append(", ".join(caught) if caught else ("**none**" if res else "not run"))
            if not how and caught:
                r = res[caught[0]]["failing"]
                how = f"{caught[0]} ({s}): {_short(r[0])}" if r else ""
        if "**none**" in cells and m["id"] in M.NO_CHECK_YET:
            how = (how + "; " if how else "") + f"calls for a check: {M.NO_CHECK_YET[m['id']]}"
        lines.append(f"| {m['id']} | {m['stage']} | {cells[0]} | {cells[1]} | {how} |")
    lines += ["", "Which mistakes each check catches (validate; suite run at 16 spp where it differs):", "",
              "| check | mistakes caught | count |", "|---|---|---|"]
    for c in data["checks"]:
        got = {s: [m["id"] for m in data["mistakes"]
                   if data["results"].get(s, {}).get(m["id"], {}).get(c, {}).get("caught")] for s in data["settings"]}
        v, u = got.get("validate", []), got.get("suite", [])
        extra = ""
        if "suite" in got and set(u) != set(v):
            only_v, only_u = [x for x in v if x not in u], [x for x in u if x not in v]
            extra = "; suite run: " + ", ".join([f"not {x}" for x in only_v] + [f"also {x}" for x in only_u])
        lines.append(f"| {c} | {', '.join(v) or 'none'}{extra} | {len(v)} / {len(u)} |")
    return "\n".join(lines)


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
    judged = [x for x in res.tests if x.family in JUDGED_FAMILIES and not suite._edge_test(x)]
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


# --------------------------------------------------------------------------- grades per lecture topic
def grades(outcomes) -> list[dict]:
    """Per lecture topic: the checks naming it, how many pass, and the failing checks' diagnoses."""
    out = []
    for tid, name in M.TOPICS.items():
        named = [o for o in outcomes if tid in (o.topics or [])]
        if not named:
            out.append({"topic": tid, "name": name, "passed": 0, "checks": 0, "failing": []})
            continue
        bad = [o for o in named if not o.passed]
        out.append({"topic": tid, "name": name, "passed": len(named) - len(bad), "checks": len(named),
                    "failing": [{"check": o.name, "diagnosis": o.diagnosis or o.note} for o in bad]})
    return out


def grade_lines(table: list[dict]) -> list[str]:
    w = max(len(g["name"]) for g in table)
    lines = []
    for g in table:
        share = f"{g['passed']} of {g['checks']}" if g["checks"] else "no check"
        fails = ("; failing: " + ", ".join(f["check"] for f in g["failing"])) if g["failing"] else ""
        lines.append(f"  {g['name']:<{w}}  {share}{fails}")
    return lines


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
