"""The reference store: one EXR per check scene, found by the scene's identity, and a manifest.

A reference depends on what the scene depicts, not on the name of its file: its
*identity* is the canonical description of everything the Mitsuba render reads (camera,
film, lights, objects with their effective shading and normal mode, materials, the
contents of every mesh and texture file, the [reference] settings but its seed) and the
harness version (:data:`HARNESS_VERSION`, bumped whenever the translation to Mitsuba
changes). Its SHA-256 names the reference: ``NAME-<hash>.exr`` in the store, and
``manifest.json`` maps each hash to what was built (scene, identity, Mitsuba and Dr.Jit
versions, variant, sampler, spp, K, seeds). A check scene whose identity is in the
manifest has a reference; one whose file has an entry under another identity is *stale*
(the message says what changed and names ``raster reference build --overwrite``); else it
is *missing*. The seed is no part of the identity: any seeds give an equally valid
reference, and ``raster false-failures`` rebuilds them with others.

Each EXR holds R, G, B (the mean over K batches), se.R, se.G, se.B (the standard error of
that mean, from the spread of the K batches), spread.R, spread.G, spread.B (the standard
deviation of the radiance inside each pixel), A (fraction of rays that hit), shape and
depth (Mitsuba's shape_index and depth AOVs), region (0 dim, 1 lit, 2 highlight) and cut (1
where the radiance jumps inside the pixel other than at a silhouette), pixel averages under a
box filter. The EXR is written first and the manifest last, each to a
temporary file renamed into place, so an interrupted build leaves the store as it was.

The store is ``references/store`` beside this file (package data in a non-editable
install), or the folder in ``RASTER_STORE``, or one given with ``--store``. The check
scenes are ``scenes/checks`` of the source tree, or of the installed ``raster_scenes``
package data.
"""
from __future__ import annotations

import dataclasses
import datetime
import hashlib
import importlib.util
import json
import os
from pathlib import Path

import numpy as np

from raster import compare, image, scene as scene_mod
from raster.errors import RasterError

from . import tables

ROOT = Path(__file__).resolve().parents[1]
STORE = ROOT / "references" / "store"
HARNESS_VERSION = 4        # bump when the translation to Mitsuba changes: every reference goes stale
CHANNELS = ["R", "G", "B", "A", "se.R", "se.G", "se.B", "spread.R", "spread.G", "spread.B", "shape", "depth",
            "region", "cut"]


def scenes_root() -> Path:
    """The scenes folder: the source tree's, else the installed package data's."""
    src = ROOT / "scenes"
    if (src / "checks").is_dir():
        return src
    spec = importlib.util.find_spec("raster_scenes")
    if spec is not None and spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0])
    return src


CHECKS = scenes_root() / "checks"


def check_scenes(folder: Path | None = None) -> list[Path]:
    """Every check scene (``*.toml``) in ``folder`` (default: the shipped checks); none is an error."""
    folder = Path(folder or CHECKS)
    found = sorted(folder.glob("*.toml")) if folder.is_dir() else []
    if not found:
        raise RasterError("no check scenes found (looked for *.toml); give check scenes as arguments, or "
                          "run from a source checkout or an installation that ships them", str(folder))
    return found


def planes(r: dict) -> np.ndarray:
    """A rendered reference (mitsuba_scene.render_batches) as one float32 array in CHANNELS order."""
    return np.concatenate([r["mean"], r["alpha"][..., None], r["se"], r["spread"], r["shape"][..., None],
                           r["depth"][..., None], r["region"][..., None], r["cut"][..., None]], -1).astype(np.float32)


def metadata(sc: scene_mod.Scene, settings: dict) -> dict:
    """The EXR attributes raster.compare reads from a reference of ``sc`` rendered with ``settings``
    (mitsuba_scene.render_batches'): K, spp per batch and the scene's float floor."""
    floor, floor_abs = compare.float_floor(specular_exponent(sc))
    return {"raster:batches": settings["batches"], "raster:spp": settings["spp"], "raster:floor": floor,
            "raster:floor_abs": floor_abs}


def specular_exponent(sc: scene_mod.Scene) -> float:
    """The largest Blinn-Phong exponent p among the objects with a specular term (0: none)."""
    return max([o.material.p for o in sc.objects if max(o.material.ks) > 0], default=0.0)


def _file_digest(path: Path) -> dict:
    return {"file": Path(path).name, "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()}


def identity(sc: scene_mod.Scene) -> dict:
    """The canonical description of what the reference of ``sc`` depicts (see the module's docstring)."""
    tables.ensure(sc)
    objects = []
    for o in sc.objects:
        d = {k: getattr(o, k) for k in ("shape", "radius", "subdivisions", "segments", "size", "translate",
                                         "rotate", "scale", "normals")}
        d["shading"] = sc.shading_of(o)
        if o.mesh is not None:
            d["mesh"] = _file_digest(o.mesh)
        if o.data is not None:
            h = hashlib.sha256()
            for a in (o.data.positions, o.data.faces, o.data.normals, o.data.uv):
                if a is not None:
                    h.update(np.ascontiguousarray(a).tobytes())
            d["data"] = h.hexdigest()
        m = o.material
        d["material"] = {"ka": m.ka, "kd": m.kd, "ks": m.ks, "p": m.p, "filter": m.filter, "wrap": m.wrap,
                         "texture": _file_digest(m.texture) if m.texture is not None else None}
        objects.append(d)
    ref = {k: v for k, v in (sc.reference or {}).items() if k != "seed"}
    doc = {"harness": HARNESS_VERSION, "camera": dataclasses.asdict(sc.camera), "film": dataclasses.asdict(sc.film),
           "lights": [{k: v for k, v in dataclasses.asdict(l).items() if v is not None} for l in sc.lights],
           "objects": objects, "reference": ref}
    return json.loads(json.dumps(doc))          # tuples -> lists: the form it has in the manifest


def identity_hash(doc: dict) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _flatten(x, prefix="") -> dict:
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else k))
        return out
    if isinstance(x, list) and x and isinstance(x[0], dict):
        out = {}
        for i, v in enumerate(x):
            out.update(_flatten(v, f"{prefix}[{i}]"))
        out[f"{prefix}#"] = len(x)
        return out
    return {prefix: x}


def changes(old: dict, new: dict) -> list[str]:
    """The keys in which two identities differ, e.g. ['objects[0].material.ks']."""
    a, b = _flatten(old), _flatten(new)
    keys = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    return [k[:-len(".sha256")] + " (its contents)" if k.endswith(".sha256") else k for k in keys]


def _scene_key(path: Path) -> str:
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


@dataclasses.dataclass
class Lookup:
    state: str                   # "ok" | "missing" | "stale"
    path: Path | None            # the reference's EXR (when ok)
    entry: dict | None           # its manifest entry (ok), or the stale one
    message: str


class Store:
    """A folder of references and its manifest."""

    def __init__(self, folder: str | Path | None = None):
        self.folder = Path(folder or os.environ.get("RASTER_STORE") or STORE)
        self.given = folder is not None          # named by --store: the commands it suggests name it too
        self.manifest = self.folder / "manifest.json"

    def _read(self) -> dict:
        """The manifest as parsed ({} when there is none)."""
        if not self.manifest.exists():
            return {}
        try:
            data = json.loads(self.manifest.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise RasterError(f"the reference manifest is unreadable ({e}); rebuild with --overwrite",
                              str(self.manifest)) from None
        return data if isinstance(data, dict) else {}

    @staticmethod
    def _references(data: dict) -> dict:
        """{hash: entry} of a parsed manifest; none from a harness-2 manifest (keyed by file stem)."""
        return data.get("references", {}) if "harness" in data else {}

    def load(self) -> dict:
        """{hash: entry} of the references this store holds (an older harness's count as none)."""
        return self._references(self._read())

    def _write(self, refs: dict) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        def write(tmp):
            with open(tmp, "w") as f:
                json.dump({"harness": HARNESS_VERSION, "references": refs}, f, indent=1, sort_keys=True)
                f.write("\n")
        image.atomic_write(self.manifest, write)

    def lookup(self, path: Path, sc: scene_mod.Scene | None = None) -> Lookup:
        sc = sc or scene_mod.load(path)
        doc = identity(sc)
        h = identity_hash(doc)
        data = self._read()
        refs = self._references(data)
        rebuild = f"`raster reference build --overwrite{self.option()} {path}`"
        if h in refs and (self.folder / refs[h]["file"]).exists():
            return Lookup("ok", self.folder / refs[h]["file"], refs[h], "ok")
        key = _scene_key(path)
        old = [e for e in refs.values() if e.get("scene") == key]
        if old:
            what = changes(old[0]["identity"], doc)
            return Lookup("stale", None, old[0], f"the scene changed since its reference was built "
                          f"({', '.join(what[:4])}{', ...' if len(what) > 4 else ''}): rebuild it with {rebuild}")
        if "harness" not in data and Path(path).stem in data:          # harness 2 keyed its entries by stem
            return Lookup("stale", None, None, f"its reference was built by an older harness (version 2; now "
                          f"{HARNESS_VERSION}): rebuild it with {rebuild}")
        return Lookup("missing", None, None, f"no reference for this scene in {self.folder}: build it with "
                                             f"`raster reference build{self.option()} {path}`")

    def option(self) -> str:
        """' --store FOLDER' where this store was named by --store (a command it suggests must use it too)."""
        return f" --store {self.folder}" if self.given and self.folder.resolve() != STORE.resolve() else ""

    def named(self, name: str) -> Path:
        """The reference of the check called ``name`` (its scene's stem, as the manifest records it):
        looked up by the shipped check scene's identity where there is one, else by the manifest's name."""
        scene_path = CHECKS / f"{name}.toml"
        if scene_path.is_file():
            return reference(scene_path, store=self)
        found = [e for e in self.load().values() if e.get("name") == name and (self.folder / e["file"]).exists()]
        if len(found) != 1:
            names = sorted({e.get("name", "?") for e in self.load().values()})
            raise RasterError(f"no check called {name!r} in this store (checks: {', '.join(names) or 'none'})",
                              str(self.manifest))
        return self.folder / found[0]["file"]

    def status(self, paths: list[Path] | None = None) -> list[tuple[Path, Lookup]]:
        return [(p, self.lookup(p)) for p in (paths or check_scenes())]

    def build(self, path: Path, overwrite: bool = False, progress=None, seed: int | None = None,
              runner=None) -> Path:
        """Render the reference of one check scene into the store; refuses to replace one unless asked.
        ``runner``: where its units render (references.distributed.runner; default: here)."""
        from . import mitsuba_scene
        import drjit as dr
        import mitsuba as mi

        sc = scene_mod.load(path)
        if sc.reference is None:
            raise RasterError("has no [reference] table: it is not a check scene", str(path))
        doc = identity(sc)
        h = identity_hash(doc)
        refs = self.load()
        key = _scene_key(path)
        replaced = [k for k, e in refs.items() if e.get("scene") == key or k == h]
        if replaced and not overwrite:
            state = "up to date" if h in refs else "stale"
            raise RasterError(f"a reference exists ({state}: {refs[replaced[0]]['file']}); pass --overwrite to "
                              f"replace it", str(path))
        self.folder.mkdir(parents=True, exist_ok=True)
        r = mitsuba_scene.render_batches(sc, progress, seed=seed, runner=runner)
        pixels = planes(r)
        settings = r["settings"]
        name = f"{sc.name}-{h[:12]}.exr"
        image.write_channels(self.folder / name, pixels, CHANNELS,
                             dict(metadata(sc, settings), **{"raster:identity": h, "raster:harness": HARNESS_VERSION}))
        old_files = {refs[k]["file"] for k in replaced} - {name}
        for k in replaced:
            refs.pop(k)
        refs[h] = {"name": sc.name, "scene": key, "file": name, "identity": doc, "mitsuba": mi.__version__,
                   "drjit": dr.__version__, "variant": settings["variant"], "sampler": settings["sampler"],
                   "spp": settings["spp"], "batches": settings["batches"], "seeds": settings["seeds"],
                   "bsdf": "diffuse" if mitsuba_scene.uses_mitsuba_diffuse(sc) else "blinn_phong",
                   "built": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
        self._write(refs)                             # the manifest last: a reference exists once it is complete
        for f in old_files - {e["file"] for e in refs.values()}:
            (self.folder / f).unlink(missing_ok=True)
        return self.folder / name

    def size(self) -> int:
        return sum(p.stat().st_size for p in self.folder.glob("*") if p.is_file()) if self.folder.exists() else 0


def reference(path: Path, sc: scene_mod.Scene | None = None, store: Store | None = None) -> Path:
    """The reference EXR of a check scene; a one-line error naming the command when missing or stale."""
    found = (store or Store()).lookup(path, sc)
    if found.state != "ok":
        raise RasterError(found.message, str(path))
    return found.path
