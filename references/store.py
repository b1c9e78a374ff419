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

import contextlib
import dataclasses
import fcntl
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


def render(sc: scene_mod.Scene, progress=None, seed: int | None = None, runner=None) -> dict:
    """The reference of ``sc`` as its [reference] renderer gives it: Mitsuba's batches
    (mitsuba_scene.render_batches, on ``runner``) or the closed form's (analytic.render_batches)."""
    from . import analytic, mitsuba_scene
    if (sc.reference or {}).get("renderer") == "closed_form":
        why = analytic.unsupported(sc)
        if why:
            raise RasterError(f"[reference] renderer = \"closed_form\": {why}", str(sc.path or "scene"))
        return analytic.render_batches(sc, progress, seed=seed)
    return mitsuba_scene.render_batches(sc, progress, seed=seed, runner=runner)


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
    # the seed is no part of it, nor the renderer where it is the default (the references built
    # before the key existed keep their identity)
    ref = {k: v for k, v in (sc.reference or {}).items()
           if k != "seed" and not (k == "renderer" and v == "mitsuba")}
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
    state: str                   # "ok" | "missing" | "stale" | "damaged" (its file is not the one built)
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
        text = json.dumps({"harness": HARNESS_VERSION, "references": refs}, indent=1, sort_keys=True) + "\n"
        image.atomic_write_bytes(self.manifest, text)

    @contextlib.contextmanager
    def locked(self):
        """The store's writers one at a time: an exclusive lock (flock) on ``.lock`` in the folder,
        held while a writer reads the manifest, adds its entry and writes it back, so that two
        builds into one store each keep their entry. Released when the process ends, however."""
        self.folder.mkdir(parents=True, exist_ok=True)
        with open(self.folder / ".lock", "a") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def update(self, change) -> dict:
        """``change(refs)`` edits the {hash: entry} of the manifest as it is now, under the lock;
        the result is written back. Returns it."""
        with self.locked():
            refs = self.load()
            change(refs)
            self._write(refs)
        return refs

    def verify(self, h: str, entry: dict) -> str | None:
        """Why the reference file of entry ``h`` is not the one built (None: it is): missing, not
        the content hash the manifest holds, or (an entry written before hashes) not a whole EXR of
        that identity. Reads the whole file: 0.1-1 ms per reference here."""
        path = self.folder / entry["file"]
        if not path.is_file():
            return f"its reference file {entry['file']} is missing from {self.folder}"
        if "sha256" in entry:
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            if digest != entry["sha256"]:
                return (f"its reference file {entry['file']} is damaged or replaced (its content hash is not "
                        f"the manifest's)")
            return None
        try:
            _, names, meta = compare.read(path)
        except RasterError as e:
            return f"its reference file {entry['file']} does not read ({e.message})"
        if sorted(names) != sorted(CHANNELS):
            return f"its reference file {entry['file']} lacks the reference channels"
        if meta.get("raster:identity") != h:
            return f"its reference file {entry['file']} was built for another scene (its raster:identity)"
        return None

    def lookup(self, path: Path, sc: scene_mod.Scene | None = None) -> Lookup:
        sc = sc or scene_mod.load(path)
        doc = identity(sc)
        h = identity_hash(doc)
        data = self._read()
        refs = self._references(data)
        rebuild = f"`raster reference build --overwrite{self.option()} {path}`"
        if h in refs:
            damaged = self.verify(h, refs[h])
            if damaged is None:
                return Lookup("ok", self.folder / refs[h]["file"], refs[h], "ok")
            state = "missing" if not (self.folder / refs[h]["file"]).is_file() else "damaged"
            return Lookup(state, None, refs[h], f"{damaged}: rebuild it with {rebuild}")
        key = _scene_key(path)
        old = [e for e in refs.values() if e.get("scene") == key]
        if old:
            what = changes(old[0]["identity"], doc)
            if not what:                  # the scene is the one built: its entry's key is not its identity
                return Lookup("damaged", None, old[0], f"the manifest's entry for this scene is filed under a key "
                              f"that is not its identity's hash (the manifest was edited): rebuild it with {rebuild}")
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
        closed = sc.reference.get("renderer") == "closed_form"
        if closed:                                     # refused before anything is written
            from . import analytic
            why = analytic.unsupported(sc)
            if why:
                raise RasterError(f"[reference] renderer = \"closed_form\": {why}", str(path))
        doc = identity(sc)
        h = identity_hash(doc)
        refs = self.load()
        key = _scene_key(path)
        replaced = [k for k, e in refs.items() if e.get("scene") == key or k == h]
        there = [k for k in replaced if (self.folder / refs[k]["file"]).is_file()]     # (a deleted one: none)
        if there and not overwrite:
            replaced = there
            state = "up to date" if h in refs else "stale"
            raise RasterError(f"a reference exists ({state}: {refs[replaced[0]]['file']}); pass --overwrite to "
                              f"replace it", str(path))
        self.folder.mkdir(parents=True, exist_ok=True)
        r = render(sc, progress, seed=seed, runner=runner)
        pixels = planes(r)
        settings = r["settings"]
        name = f"{sc.name}-{h[:12]}.exr"
        entry = {"name": sc.name, "scene": key, "file": name, "identity": doc, "mitsuba": mi.__version__,
                 "drjit": dr.__version__, "variant": settings["variant"], "sampler": settings["sampler"],
                 "spp": settings["spp"], "batches": settings["batches"], "seeds": settings["seeds"],
                 "renderer": "closed_form" if closed else "mitsuba",
                 "bsdf": "closed form" if closed else
                 "diffuse" if mitsuba_scene.uses_mitsuba_diffuse(sc) else "blinn_phong"}
        if settings.get("machines"):
            entry["machines"] = settings["machines"]
        attributes = dict(metadata(sc, settings), **{"raster:identity": h, "raster:harness": HARNESS_VERSION})
        self.commit(h, key, name, entry, lambda path: image.write_channels(path, pixels, CHANNELS, attributes),
                    overwrite, str(path))
        return self.folder / name

    def commit(self, h: str, key: str, name: str, entry: dict, write, overwrite: bool, where: str) -> None:
        """Put the EXR ``write(path)`` writes and its manifest entry into the store, as one step:
        under the store's lock (concurrent builds each keep their entry), against the manifest as it
        is then (not as it was when the render began), the EXR first (to a temporary name, renamed:
        the previous one stays whole until then), then the manifest, then the files no entry names;
        a signal meanwhile waits until all of it is done (errors.committing)."""
        from raster.errors import committing
        with self.locked():
            refs = self.load()
            replaced = [k for k, e in refs.items() if e.get("scene") == key or k == h]
            if not overwrite and any((self.folder / refs[k]["file"]).is_file() for k in replaced):
                raise RasterError(f"a reference was written meanwhile by another build ({refs[replaced[0]]['file']}); "
                                  f"pass --overwrite to replace it", where)
            tmp = self.folder / f".building-{os.getpid()}-{name}"
            try:
                write(tmp)
                digest = hashlib.sha256(tmp.read_bytes()).hexdigest()
                entry = dict(entry, sha256=digest,
                             built=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
                old_files = {refs[k]["file"] for k in replaced} - {name}
                for k in replaced:
                    refs.pop(k)
                refs[h] = entry
                text = json.dumps({"harness": HARNESS_VERSION, "references": refs}, indent=1, sort_keys=True) + "\n"
                with committing():
                    os.replace(tmp, self.folder / name)
                    self._write_text(text)           # the manifest last: a reference exists once it is complete
                    for f in old_files - {e["file"] for e in refs.values()}:
                        (self.folder / f).unlink(missing_ok=True)
            finally:
                tmp.unlink(missing_ok=True)

    def _write_text(self, text: str) -> None:
        image.atomic_write_bytes(self.manifest, text)

    def size(self) -> int:
        return sum(p.stat().st_size for p in self.folder.glob("*") if p.is_file()) if self.folder.exists() else 0


def reference(path: Path, sc: scene_mod.Scene | None = None, store: Store | None = None) -> Path:
    """The reference EXR of a check scene; a one-line error naming the command when missing or stale."""
    found = (store or Store()).lookup(path, sc)
    if found.state != "ok":
        raise RasterError(found.message, str(path))
    return found.path
