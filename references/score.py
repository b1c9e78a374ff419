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
The diagnosis of a failing check is references/diagnosis.py's.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from raster import pipeline

from . import diagnosis as D, mistakes as M, store, suite, validate
from .diagnosis import DATA, SETTINGS, SUITE_SPP, _key, cache_dir, code_key, scene_key  # noqa: F401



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
