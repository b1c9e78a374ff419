"""The lecture's topics, which every check names in its ``[check] topics`` (references/tables.py):
id -> human name, in the lecture's order. A check names the topics its verdict depends on (a
mistake in that stage of the pipeline can fail it); every topic is named by at least one check
(tests/test_new_checks.py)."""
from __future__ import annotations

TOPICS: dict[str, str] = {
    "transforms": "transforms and the camera",
    "coverage": "coverage and antialiasing",
    "zbuffer": "the z-buffer",
    "perspective": "perspective-correct interpolation",
    "diffuse": "diffuse and the falloff",
    "specular": "the specular term",
    "frequencies": "the three shading frequencies",
    "normals": "vertex normals",
    "texture": "texture mapping",
    "filtering": "texture filtering and mip-maps",
    "ambient": "ambient light",
}


def grades(outcomes) -> list[dict]:
    """Per lecture topic: the checks naming it, how many pass, and the failing checks' diagnoses."""
    out = []
    for tid, name in TOPICS.items():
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
