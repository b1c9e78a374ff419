"""The checks' power: which small, real errors each check catches, and the smallest that fails.

A mutation edits one value of a check scene's TOML (never its reference): one channel of
k_d by 0.5%, k_s by 2%, p by 3%, a point light's intensity by 0.5% or its position by 0.5%
of its distance to the camera's target (along each axis), a directional light turned by
0.25 degrees (about two axes across it), I_a by 1%, the texture filter, the shading
frequency, the vertex-normal mode, the field of view by 0.1 degrees; each in both
directions. The mutated scene is judged against the *unmutated* scene's reference, by
``raster validate`` (the rasterizer's integration error measured) and by ``raster
compare`` (the image alone, taken as converged); a check has the power the issue asks
for when both fail.

A mutation that cannot show in a check is skipped, with the reason, decided from the
scene and its reference alone (never from the rasterizer under test): a parameter the
scene does not have (k_s where no object is specular, I_a without an ambient light, a
filter without a texture, k_d where it is 0 or comes from a texture), or one the exact
image does not depend on (the shading frequency and normal mode of planes, whose normal
is the same at every vertex; the field of view where the reference is uniform).

``smallest_failing`` bisects the size of a continuous mutation for the smallest relative
error that fails (``raster power`` writes the table, docs/power.md).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import tempfile
import tomllib
from pathlib import Path
from typing import Callable

import numpy as np

from raster import compare, scene as scene_mod
from raster.lights import TYPES

from . import store, validate


@dataclasses.dataclass
class Mutation:
    param: str                   # the parameter, e.g. "k_d G", "position", "shading"
    label: str                   # this mutation, e.g. "k_d G -0.5%", "shading gouraud"
    size: float | None           # its size, in ``unit`` (None: a discrete change)
    edit: Callable               # edit(doc, scale): mutates the TOML document; scale multiplies size
    skip: str | None = None      # why it cannot show in this check (then it is not counted)
    unit: str = "%"              # "%" (relative; for a position, of its distance to the camera's target) or "deg"


def _objects(doc):
    return doc.get("objects", [])


def _lights(doc, kind):
    return [l for l in doc.get("lights", []) if l.get("type") == kind]


def _rgb(table: dict, key: str, default) -> list:
    """A TOML colour as 3 numbers (one number is grey), the scene schema's default when absent."""
    v = table.get(key, default)
    return [float(v)] * 3 if isinstance(v, (int, float)) else [float(x) for x in v]


def _scale_lights(d, kind: str, key: str, factor: float) -> None:
    """Multiply the ``key`` colour of every ``kind`` light of the document by ``factor``."""
    for l in _lights(d, kind):
        l[key] = [x * factor for x in _rgb(l, key, TYPES[kind].KEYS[key][0])]


def _rotate(v, axis, deg):
    """v rotated about the unit axis by deg degrees (Rodrigues)."""
    v, k = np.asarray(v, float), np.asarray(axis, float) / np.linalg.norm(axis)
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return v * c + np.cross(k, v) * s + k * (k @ v) * (1 - c)


def _uniform(ref, names) -> bool:
    rgb = ref[..., :3].astype(np.float64)
    a = ref[..., names.index("A")] if "A" in names else np.ones(rgb.shape[:2])
    return bool((a == 1).all() and np.ptp(rgb.reshape(-1, 3), axis=0).max() <= 1e-6 * max(float(rgb.max()), 1e-30))


def _planar(o) -> bool:
    """Whether an object's triangles all lie in one plane (then every vertex normal mode gives the face
    normal: a flat mesh)."""
    from raster import geometry
    m = geometry.object_mesh(o)
    P, F = np.asarray(m.positions, np.float64), np.asarray(m.faces)
    n = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return bool(np.all(np.abs(n @ n[0]) > 1 - 1e-9) and np.allclose((P - P[F[0, 0]]) @ n[0], 0, atol=1e-9))


def mutations(sc: scene_mod.Scene, doc: dict, ref=None, names=None) -> list[Mutation]:
    """Every mutation of the issue's list for one check scene, with skip reasons."""
    out = []
    objs = sc.objects
    direct = any(l.direct for l in sc.lights)
    textured = [o for o in objs if o.material.texture is not None]
    specular = direct and any(max(o.material.ks) > 0 for o in objs)
    planes = all(o.shape == "plane" for o in objs)
    planar = all(o.shape == "plane" or _planar(o) for o in objs)   # every vertex normal mode: the face normal
    uniform = ref is not None and _uniform(ref, names)
    bands = bool((sc.check or {}).get("bands"))     # judged by band means (compare.Options.bands)

    for c, ch in enumerate("RGB"):
        why = None
        if textured:
            why = "k_d comes from the texture"
        elif not direct:
            why = "no point or directional light: no diffuse term"
        elif all(o.material.kd[c] == 0 for o in objs):
            why = f"k_d {ch} is 0"
        for sign in (+1, -1):
            def edit(d, scale, c=c, sign=sign):
                for o in _objects(d):
                    m = o.setdefault("material", {})
                    kd = _rgb(m, "kd", scene_mod.MATERIAL_KEYS["kd"][0])
                    kd[c] *= 1 + sign * 0.005 * scale
                    m["kd"] = kd
            out.append(Mutation(f"k_d {ch}", f"k_d {ch} {sign * 0.5:+g}%", 0.5, edit, why))
    for name, key, size in (("k_s", "ks", 0.02), ("p", "p", 0.03)):
        why = None if specular else "no specular term (no object has k_s > 0 under a direct light)"
        for sign in (+1, -1):
            def edit(d, scale, key=key, size=size, sign=sign):
                f = 1 + sign * size * scale
                for o in _objects(d):
                    m = o.setdefault("material", {})
                    default = scene_mod.MATERIAL_KEYS[key][0]
                    m[key] = [x * f for x in _rgb(m, key, default)] if key == "ks" else m.get(key, default) * f
            out.append(Mutation(name, f"{name} {sign * size * 100:+g}%", size * 100, edit, why))
    points = [i for i, l in enumerate(doc.get("lights", [])) if l.get("type") == "point"]
    why = None if points else "no point light"
    for sign in (+1, -1):
        def edit(d, scale, sign=sign):
            _scale_lights(d, "point", "intensity", 1 + sign * 0.005 * scale)
        out.append(Mutation("intensity", f"intensity {sign * 0.5:+g}%", 0.5, edit, why))
    target = np.asarray(sc.camera.target, float)
    for axis in range(3):
        for sign in (+1, -1):
            def edit(d, scale, axis=axis, sign=sign):
                for l in _lights(d, "point"):
                    p = np.asarray(l["position"], float)
                    p[axis] += sign * 0.005 * scale * np.linalg.norm(p - target)
                    l["position"] = p.tolist()
            out.append(Mutation("position", f"position {'+-'[sign < 0]}{'xyz'[axis]} 0.5%", 0.5, edit, why))
    dirs = _lights(doc, "directional")
    why = None if dirs else "no directional light"
    for k in range(2):
        for sign in (+1, -1):
            def edit(d, scale, k=k, sign=sign):
                for l in _lights(d, "directional"):
                    v = np.asarray(l["direction"], float)
                    e = np.eye(3)[int(np.argmin(np.abs(v)))]
                    a1 = np.cross(v, e)
                    axis = a1 if k == 0 else np.cross(v, a1)
                    l["direction"] = _rotate(v, axis, sign * 0.25 * scale).tolist()
            out.append(Mutation("direction", f"direction {sign * 0.25:+g} deg about axis {k + 1}", 0.25, edit, why,
                                "deg"))
    amb = _lights(doc, "ambient")
    why = None if amb else "no ambient light"
    if amb and all(max(o.material.ka) == 0 for o in objs):
        why = "k_a is 0"
    for sign in (+1, -1):
        def edit(d, scale, sign=sign):
            _scale_lights(d, "ambient", "intensity", 1 + sign * 0.01 * scale)
        out.append(Mutation("I_a", f"I_a {sign:+d}%", 1.0, edit, why))
    for f in ("nearest", "bilinear"):
        why = None if textured else "no texture"
        if textured and bands:
            why = "judged here by band means, which every filter keeps (each averages the same texels); " \
                  "validate's per-band contrast (references/minify.py) tells the filters apart"
        if textured and all(o.material.filter == f for o in textured):
            continue
        def edit(d, scale, f=f):
            for o in _objects(d):
                if "texture" in o.get("material", {}):
                    o["material"]["filter"] = f
        out.append(Mutation("filter", f"filter {f}", None, edit, why))
    for s in scene_mod.SHADINGS:
        if all(sc.shading_of(o) == s for o in objs):
            continue
        why = "a plane's normal is the same at every vertex, and the reference is uniform" if planes and uniform \
            else None
        def edit(d, scale, s=s):
            for o in _objects(d):
                o["shading"] = s
        out.append(Mutation("shading", f"shading {s}", None, edit, why))
    for n in scene_mod.NORMALS:
        if n == "file" or all(o.normals == n for o in objs):
            continue
        if n == "analytic" and not all(o.shape in ("sphere", "uv_sphere") for o in objs):
            continue
        why = "a plane's vertex normals are its face normal in every mode" if planar else None
        if all(sc.shading_of(o) == "flat" for o in objs):
            why = "flat shading uses the face normal"
        def edit(d, scale, n=n):
            for o in _objects(d):
                o["normals"] = n
        out.append(Mutation("normals", f"normals {n}", None, edit, why))
    why = "the reference is uniform: every pixel sees the same radiance" if uniform else None
    for sign in (+1, -1):
        def edit(d, scale, sign=sign):
            cam = d.setdefault("camera", {})
            cam["fov"] = cam.get("fov", scene_mod.CAMERA_KEYS["fov"][0]) + sign * 0.1 * scale
        out.append(Mutation("fov", f"fov {sign * 0.1:+g} deg", 0.1, edit, why, "deg"))
    return out


def _absolute(doc: dict, folder: Path) -> dict:
    """The document with its mesh and texture paths made absolute (it is written elsewhere)."""
    for o in doc.get("objects", []):
        if "mesh" in o:
            o["mesh"] = str((folder / o["mesh"]).resolve())
        m = o.get("material", {})
        if "texture" in m:
            m["texture"] = str((folder / m["texture"]).resolve())
    return doc


def judge_both(sc, img, errors, ref, names, meta) -> dict:
    """The check ``sc``'s image judged against a reference twice: by raster validate's statistics
    (its integration error ``errors`` measured) and by raster compare's (the image alone, taken as
    converged), both with the check's own options. {"validate": Result, "compare": Result}."""
    o = validate.options(sc)
    return {how: compare.compare(img, list("RGB"), ref, names, o, meta, test_meta={"raster:spp": sc.render.spp},
                                 test_error=te)
            for how, te in (("validate", [e for _, e in errors]), ("compare", []))}


class Judge:
    """Mutated copies of one check scene, judged against the unmutated scene's reference."""

    def __init__(self, path: Path, ref_store: store.Store | None = None, folder: Path | None = None):
        self.path = Path(path)
        self.sc = validate.check_scene(self.path)
        self.doc = _absolute(tomllib.loads(self.path.read_text()), self.path.parent)
        self.ref_path = store.reference(self.path, self.sc, ref_store or store.Store())
        self.ref, self.names, self.meta = compare.read(self.ref_path)
        self._tmp = None if folder else tempfile.TemporaryDirectory(prefix="raster-power-")
        self.folder = Path(folder or self._tmp.name)

    def mutations(self) -> list[Mutation]:
        return mutations(self.sc, self.doc, self.ref, self.names)

    def unseen(self, m: Mutation) -> str | None:
        """Why a texture filter's mutation cannot show here, found by rendering (so not in mutations(),
        which decides from the scene alone): it gives the check's image bit for bit, as trilinear does
        at a spp whose samples all read level 0 (their footprint under a texel). None: it shows."""
        if m.param != "filter" or m.skip is not None:
            return m.skip
        from raster import pipeline
        if not hasattr(self, "_image"):              # the unmutated image, once for all of a check's filters
            self._image = pipeline.render(self.sc, z=False)
        a = self._image
        b = pipeline.render(validate.check_scene(self.write(m)), z=False)
        if np.array_equal(a.rgb, b.rgb) and np.array_equal(a.alpha, b.alpha):
            return "the same image bit for bit at the check's spp: every sample's footprint is under a texel, " \
                   "so the mip-map reads level 0"
        return None

    def write(self, m: Mutation, scale: float = 1.0) -> Path:
        import tomli_w
        d = copy.deepcopy(self.doc)
        m.edit(d, scale)
        safe = "".join(ch if ch.isalnum() else "_" for ch in m.label)
        out = self.folder / f"{self.sc.name}__{safe}__{scale:.6g}.toml"
        out.write_text(tomli_w.dumps(d))
        return out

    def verdicts(self, m: Mutation, scale: float = 1.0) -> dict:
        """{'validate': passed?, 'compare': passed?} for the mutation at ``scale`` x its size: the
        image statistics of raster validate (integration error measured) and of raster compare
        (the image alone, with the check's own options, as `raster compare` reads them from REF)."""
        mutated = validate.check_scene(self.write(m, scale))
        img, errors = validate.converged(mutated)
        res = judge_both(mutated, img, errors, self.ref, self.names, self.meta)
        return {"validate": res["validate"].status <= compare.WARN, "compare": res["compare"].status <= compare.WARN,
                "reasons": res["validate"].reasons or res["compare"].reasons}

    LOWEST = 1e-3        # smallest_failing searches down to this fraction of a mutation's size

    def smallest_failing(self, m: Mutation, steps: int = 7) -> float | None:
        """The smallest error of a continuous mutation (in its unit) that makes validate and compare
        both fail, bisected in log scale between LOWEST and 4 times its size; None if even 4x passes,
        LOWEST x size if that already fails (the table then says "<=")."""
        lo, hi = self.LOWEST, 4.0
        fails = lambda s: not any(v for k, v in self.verdicts(m, s).items() if k != "reasons")
        if not fails(hi):
            return None
        if fails(lo):
            return lo * m.size
        for _ in range(steps):
            mid = math.sqrt(lo * hi)
            if fails(mid):
                hi = mid
            else:
                lo = mid
        return hi * m.size


def table(paths: list[Path], progress=None, ref_store: store.Store | None = None) -> list[dict]:
    """Per check and parameter: the mutations' verdicts at the issue's sizes, and the smallest failing size."""
    rows = []
    for p in paths:
        j = Judge(p, ref_store)
        by_param: dict[str, list] = {}
        for m in j.mutations():
            by_param.setdefault(m.param, []).append(m)
        for param, ms in by_param.items():
            why = [j.unseen(m) for m in ms]
            if all(why):
                rows.append({"check": j.sc.name, "param": param, "skip": why[0]})
                continue
            ms = [m for m, w in zip(ms, why) if not w]
            caught = all(not any(v for k, v in j.verdicts(m).items() if k != "reasons") for m in ms)
            row = {"check": j.sc.name, "param": param, "size": ms[0].size, "unit": ms[0].unit, "caught": caught,
                   "mutations": [m.label for m in ms]}
            if ms[0].size is not None:
                smallest = [j.smallest_failing(m) for m in ms]
                row["smallest"] = None if any(s is None for s in smallest) else max(smallest)
                row["at_lowest"] = row["smallest"] is not None and row["smallest"] <= Judge.LOWEST * ms[0].size
            rows.append(row)
            if progress:
                progress(j.sc.name, param)
    return rows


def markdown(rows: list[dict], command: str) -> str:
    lines = ["# What each check catches", "",
             f"Generated by `{command}` (references/power.py; the mutations and the rule for skipping them are "
             "described there and in docs/statistics.md). *caught*: every mutation of the parameter at the size "
             "below, in both directions (and along every axis), fails both `raster validate` and `raster compare` "
             "against the unmutated scene's reference. *smallest failing*: the smallest relative error of the "
             "parameter that still fails both, bisected down to 1/1000 of the mutation's size (\"<=\": that already "
             "fails), for the worst direction: relative (a light's move as a fraction of its distance to the "
             "camera's target) or in degrees (turns, the field of view). Skipped: cannot show in that check, "
             "for the reason given; not counted.", "",
             "| check | parameter | mutation | caught | smallest failing |", "|---|---|---|---|---|"]
    for r in rows:
        if "skip" in r:
            lines.append(f"| {r['check']} | {r['param']} | skipped: {r['skip']} | | |")
            continue
        unit = " deg" if r.get("unit") == "deg" else "%"
        small = "" if r["size"] is None else ("not within 4x" if r.get("smallest") is None
                                              else f"{'<= ' if r.get('at_lowest') else ''}{r['smallest']:.2g}{unit}")
        lines.append(f"| {r['check']} | {r['param']} | {', '.join(r['mutations'])} | "
                     f"{'yes' if r['caught'] else '**NO**'} | {small} |")
    return "\n".join(lines) + "\n" + mistakes_section()


def mistakes_section() -> str:
    """docs/power.md's second part: the checks against the catalogue of implementation mistakes, from
    docs/data/mistakes.json (`raster mistakes`; scripts/tables.py regenerates the table from it)."""
    from . import score
    body = score.markdown(json.loads(score.DATA.read_text())) if score.DATA.is_file() else ""
    return "\n".join([
        "", "## Implementation mistakes", "",
        "Generated by `raster mistakes --json docs/data/mistakes.json` (references/mistakes.py, the catalogue; "
        "references/score.py, the judging). Each mistake a student or an engineer makes is rendered by raster "
        "itself (a shader program, a scene edit or a function of raster monkeypatched from the catalogue) on "
        "every check, and judged in two settings: *validate*, raster's own image at the check's spp with its "
        "integration error measured, every row of `raster validate`; *suite run*, the image at the suite's 16 "
        "spp judged as a foreign renderer's by `raster suite run` (edges reported apart). A mistake is caught "
        "by a check that then fails; the last column is the first failing row of the first such check (its "
        "value against its threshold). *none*: no check fails it in that setting (the mistake calls for a new "
        "check). An equivalent mistake gives the same image in every scene the format can describe; it is "
        "not counted. A mistake that cannot show in a check (a specular mistake where nothing is specular, a "
        "texture's where there is none) is not rendered there. The correct renderer passes every check in "
        "both settings (the scoring's control). `--mistake ID --check NAME` rescores a part, and `--update` merges "
        "it into the JSON (no-falloff was added so). The mutation score of each setting:", "",
        "<!-- table:mistakes -->", body, "<!-- /table -->", ""])


def false_failures(paths: list[Path], sets: int = 20, progress=None, first_seed: int = 1_000_001) -> dict:
    """The checks' size: each unmutated check against ``sets`` references rebuilt with other seeds.

    The rasterizer's images do not depend on the seeds, so each check is rendered once (with
    its integration error measured, as validate does) and judged against every rebuilt
    reference, by validate's statistics and by compare's (the image taken as converged). Set j
    seeds its batches from first_seed + 10,000 j. Returns per check the failures of each.
    """
    out = {"sets": sets, "checks": {}}
    for p in paths:
        sc = validate.check_scene(p)
        img, errors = validate.converged(sc)
        fails = {"validate": [], "compare": []}
        for j in range(sets):
            seed = first_seed + 10_000 * j
            r = store.render(sc, seed=seed)
            judged = judge_both(sc, img, errors, store.planes(r), store.CHANNELS, store.metadata(sc, r["settings"]))
            for how, res in judged.items():
                if res.status > compare.WARN:
                    fails[how].append({"seed": seed, "tests": [t.name for t in res.tests if not t.passed]})
            if progress:
                progress(sc.name, j + 1, sets)
        out["checks"][sc.name] = fails
    return out


SAMPLERS = ("independent", "stratified", "multijitter", "ldsampler")


def samplers(paths: list[Path], progress=None, spp: int | None = None) -> list[dict]:
    """Per check and Mitsuba sampler: the reference the check's [reference] table would build with it
    (in memory), its median se / r over the interior pixels with r > 0, the time of its K batches, and
    how converged the rasterizer is against it: validate's "integration error / se" row (the 99th
    percentile over the lit interior pixels of the check's spp against a quarter of it). ``spp``
    replaces the [reference] spp of every batch."""
    import copy as copy_
    import time
    from . import mitsuba_scene
    out = []
    for p in paths:
        sc = validate.check_scene(p)
        img, errors = validate.converged(sc)
        q = np.sqrt(sum(e ** 2 for _, e in errors))
        for sampler in SAMPLERS:
            v = copy_.deepcopy(sc)
            v.reference["sampler"] = sampler
            if spp:
                v.reference["spp"] = spp
            t0 = time.perf_counter()
            r = mitsuba_scene.render_batches(v)
            seconds = time.perf_counter() - t0
            ref, names = store.planes(r), store.CHANNELS
            res = judge_both(v, img, errors, ref, names, store.metadata(v, r["settings"]))["validate"]
            lit = ~res.edge[..., None] & (r["mean"] > 0)
            rel = (r["se"] / np.maximum(r["mean"], 1e-30))[np.broadcast_to(lit, r["mean"].shape)]
            row = validate._convergence(sc.name, "", q, ref, names, res)
            out.append({"check": sc.name, "sampler": sampler, "seconds": seconds,
                        "se_rel": float(np.median(rel)) if rel.size else float("nan"), "converged": row.value})
            if progress:
                progress(sc.name, sampler)
    return out
