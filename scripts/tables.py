"""Every table of figures in docs/ is generated here from the data file it comes from.

    .venv/bin/python scripts/tables.py            # rewrite the tables in place
    .venv/bin/python scripts/tables.py --check    # exit 1 and name each table that disagrees with its data

A table sits between ``<!-- table:NAME -->`` and ``<!-- /table -->`` in its Markdown file; the text
in between is this script's output and nothing else. The data files come from commands (named
in each table's caption in the docs), so a figure in the docs can always be traced and rerun.
tests/test_docs.py runs --check.
"""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _ratio_cell(cur, prev) -> str:
    if cur is None or cur[0] is None:
        return "n/a"
    ratio, with_z = cur
    return f"{ratio:.2f}" + (f" / {with_z:.2f}" if with_z is not None else "") + \
        (f" ({prev[0]:.2f})" if prev is not None and prev[0] is not None else "")


def bench_ratios() -> str:
    """Ours / GL per workload and size: the stored run's frame, with Z after a slash where the run
    timed it, and the run before it in brackets."""
    def load(name):
        path = DOCS / name
        if not path.exists():
            return {}
        out = {}
        for r in json.loads(path.read_text())["rows"]:
            with_z = r["ours_z_ms"] / r["gl_ms"] if r.get("ours_z_ms") and r.get("gl_ms") else None
            out[(r["workload"], r["size"])] = (r.get("ratio"), with_z)
        return out
    cur, prev = load("bench.json"), load("bench-previous.json")
    workloads = list(dict.fromkeys(w for (w, _), v in cur.items() if v[0] is not None))
    lines = ["| workload | 512 | 1024 | 1080p |", "|---|---|---|---|"]
    for w in workloads:
        lines.append(f"| {w} | " + " | ".join(_ratio_cell(cur.get((w, s)), prev.get((w, s)))
                                             for s in ("512", "1024", "1080p")) + " |")
    return "\n".join(lines)


def highlight_variants() -> str:
    """The highlight check's variants against the true sphere (raster validate --json)."""
    rows = json.loads((DOCS / "data" / "highlight_p100.json").read_text())["rows"]
    faces = {1: "80", 5: "20,480"}
    names = {"flat": "flat", "gouraud": "Gouraud", "phong": "Phong"}
    table = {}
    for r in rows:
        m = re.match(r".*\[(flat|gouraud|phong):(\d+)\]$", r["check"])
        if m and "Mitsuba" not in r["check"]:
            table.setdefault((int(m.group(2)), m.group(1)), {})[r["metric"]] = r["value"]
    lines = ["| variant | peak position error | peak value error | half-peak area error |", "|---|---|---|---|"]
    for (sub, shading), v in sorted(table.items(), key=lambda kv: (kv[0][0], list(names).index(kv[0][1]))):
        value = v["peak value error"]
        missed = " (the highlight is missed)" if value < -0.99 else ""
        lines.append(f"| {names[shading]}, {faces.get(sub, f'subdivision {sub}')} faces "
                     f"| {v['peak position error (px)']:.3g} px | {100 * value:+.3g}%{missed} "
                     f"| {100 * v['half-peak area error']:+.3g}% |")
    return "\n".join(lines)


def hard_cases() -> str:
    """Image error against the same scene at the origin, max |difference| / peak."""
    rows = json.loads((DOCS / "data" / "hard_cases.json").read_text())["rows"]
    cells = {}
    for r in rows:
        cells.setdefault((r["change"], r["by"]), {})[r["precision"]] = r["error"]
    fmt = lambda e: "0" if e == 0 else f"{e:.2g}"
    lines = ["| change | single precision | double precision |", "|---|---|---|"]
    for (change, by), v in cells.items():
        verb = {"translate": "translated", "scale": "scaled"}.get(change, change)
        lines.append(f"| {verb} by {by:g} | {fmt(v['single'])} | {fmt(v['double'])} |")
    return "\n".join(lines)


SUITE_RUNS = ["gl", "gl-gltf", "gl-obj", "gl-png", "gl-1spp", "mitsuba-64", "gl-bug-reflect", "gl-bug-no-falloff",
              "gl-bug-gouraud", "gl-srgb"]


def _suite(name: str) -> dict:
    return json.loads((DOCS / "data" / "suite" / f"{name}.json").read_text())


def suite_renderers() -> str:
    """Each renderer run through `raster suite run --json docs/data/suite/NAME.json`: what failed."""
    lines = ["| renderer (`--renderer`) | scene / image | checks failing | passing |", "|---|---|---|---|"]
    for name in SUITE_RUNS:
        d = _suite(name)
        bad = [c for c, v in d["checks"].items() if v != "pass"]
        lines.append(f"| `{d['renderer']}` | {d['format']} / {d['output_format']} | {', '.join(bad) or 'none'} | "
                     f"{len(d['checks']) - len(bad)} of {len(d['checks'])} |")
    return "\n".join(lines)


def suite_power() -> str:
    """The smallest brightness error each check catches on a renderer's own image (`--power`)."""
    runs = {"GL, 16 spp": _suite("gl"), "Mitsuba, 64 spp": _suite("mitsuba-64")}
    cells = {}
    for label, d in runs.items():
        for r in d["rows"]:
            if r["metric"].startswith("smallest brightness error caught"):
                cells.setdefault(r["check"], {}).setdefault(label, []).append(r["value"])
    fmt = lambda v: f"{100 * min(v):.2g}%"
    lines = ["| check | " + " | ".join(runs) + " |", "|---" * (len(runs) + 1) + "|"]
    for check, v in cells.items():
        lines.append(f"| {check} | " + " | ".join(fmt(v[k]) if k in v else "n/a" for k in runs) + " |")
    return "\n".join(lines)


def mistakes() -> str:
    """The catalogue of mistakes against the checks (`raster mistakes --json docs/data/mistakes.json`)."""
    sys.path.insert(0, str(ROOT))
    from references.score import markdown
    return markdown(json.loads((DOCS / "data" / "mistakes.json").read_text()))


# The sweeps compared with Mitsuba at equal error (docs/accuracy.md), in the page's order
ACCURACY_SWEEPS = ("highlight-coverage", "highlight-1024", "spot-coverage", "spot-1024", "horizon-coverage",
                  "horizon-1024")
TOLERANCE = 0.10            # references/sweep.py's PARETO_ERROR: as accurate within 10%


def _setting(row: dict, axes: dict) -> str:
    """A raster row's swept settings in words: "4 spp", "coverage 64, 4 cells", "1 spp, anisotropic"."""
    if row.get("coverage_samples"):
        out = f"coverage {row['coverage_samples']}"
        if (row.get("shading_samples") or 1) > 1:
            out += f", {row['shading_samples']} cells"
    else:
        out = f"{row['spp']} spp"
    return out + (f", {row['filter']}" if "filter" in axes and row.get("filter") else "")


def accuracy() -> str:
    """Per sweep and Mitsuba spp level (its most efficient sampler's rows): the fastest raster row on
    the same triangles as accurate (rel MSE within TOLERANCE), and how many times sooner it is there."""
    lines = ["| sweep | Mitsuba spp | Mitsuba ms (rel MSE) | ours: fastest as accurate | ms (rel MSE) | x |",
             "|---|---|---|---|---|---|"]
    for name in ACCURACY_SWEEPS:
        path = DOCS / "sweeps" / name / "sweep.json"
        if not path.exists():
            continue
        doc = json.loads(path.read_text())
        meta, rows = doc["meta"], doc["rows"]
        axes, sampler = meta["axes"], meta.get("mitsuba_sampler")
        tess = meta["baseline"].get("tessellation") if "tessellation" in axes else None
        ours = [r for r in rows if r["renderer"] == "raster" and (tess is None or r.get("tessellation") == tess)]
        theirs = sorted((r for r in rows if r["renderer"] == "mitsuba" and r["sampler"] == sampler),
                        key=lambda r: r["spp"])
        for m in theirs:
            good = [r for r in ours if r["rel_mse"] <= m["rel_mse"] * (1 + TOLERANCE)]
            cell = f"| {name} | {m['spp']} | {m['time_ms']:.1f} ({m['rel_mse']:.1e}) | "
            if good:
                best = min(good, key=lambda r: r["time_ms"])
                cell += (f"{_setting(best, axes)} | {best['time_ms']:.1f} ({best['rel_mse']:.1e}) | "
                         f"{m['time_ms'] / best['time_ms']:.1f} |")
            else:
                closest = min(ours, key=lambda r: r["rel_mse"])
                cell += f"none (least: {_setting(closest, axes)}) | {closest['time_ms']:.1f} ({closest['rel_mse']:.1e}) | |"
            lines.append(cell)
    return "\n".join(lines)


TABLES = {"bench-ratios": ("performance.md", bench_ratios), "accuracy": ("accuracy.md", accuracy),
          "highlight-p100": ("validation.md", highlight_variants), "hard-cases": ("hard-cases.md", hard_cases),
          "suite-renderers": ("suite.md", suite_renderers), "suite-power": ("suite.md", suite_power),
          "mistakes": ("power.md", mistakes)}
# an empty body too (the closing mark right after the opening one), never reaching past it into the
# next table: an empty table once swallowed the text up to the next table's end
MARK = re.compile(r"(<!-- table:(?P<name>[\w-]+) -->\n)(?P<body>(?:(?!<!-- /?table).)*?)(\n?<!-- /table -->)", re.S)


def render(text: str) -> tuple[str, list[str]]:
    """``text`` with every table regenerated, and the names of the tables it holds."""
    seen = []

    def sub(m):
        name = m.group("name")
        if name not in TABLES:
            raise SystemExit(f"scripts/tables.py: unknown table {name!r}")
        seen.append(name)
        return m.group(1) + TABLES[name][1]() + "\n<!-- /table -->"
    return MARK.sub(sub, text), seen


def run(check: bool) -> list[str]:
    """Regenerate (or, with ``check``, compare) every table; returns the names that differ."""
    differ, found = [], set()
    for md in sorted({f for f, _ in TABLES.values()}):
        path = DOCS / md
        text = path.read_text()
        new, seen = render(text)
        found.update(seen)
        if new != text:
            differ += [n for n in seen if render_one(text, n) != TABLES[n][1]()]
            if not check:
                path.write_text(new)
    missing = set(TABLES) - found
    if missing:
        raise SystemExit(f"scripts/tables.py: no place in docs/ for the table(s) {', '.join(sorted(missing))}")
    return differ


def render_one(text: str, name: str) -> str | None:
    for m in MARK.finditer(text):
        if m.group("name") == name:
            return m.group("body")
    return None


if __name__ == "__main__":
    check = "--check" in sys.argv
    differ = run(check)
    if check and differ:
        print(f"tables that disagree with their data: {', '.join(differ)} (run: .venv/bin/python scripts/tables.py)")
        sys.exit(1)
    print(("checked" if check else "wrote") + f" {len(TABLES)} tables" + (f"; rewrote {', '.join(differ)}" if differ and not check else ""))
