"""The reference store: one EXR per check scene, and a manifest.

Each ``references/store/NAME.exr`` holds, for ``scenes/checks/NAME.toml``:
R, G, B (the mean over K Mitsuba batches), se.R, se.G, se.B (the standard error of
that mean, from the spread of the K batches with different seeds), A (fraction of rays
that hit), shape (Mitsuba's shape_index AOV) and depth (its depth AOV), pixel averages
under a box filter. ``manifest.json`` records, per reference, the hash of the scene
file and of every file it uses, the Mitsuba and Dr.Jit versions, variant, spp, K and
seeds. A reference is stale when its hash no longer matches.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from raster import image, scene as scene_mod
from raster.errors import RasterError

ROOT = Path(__file__).resolve().parents[1]
STORE = ROOT / "references" / "store"
CHECKS = ROOT / "scenes" / "checks"
MANIFEST = STORE / "manifest.json"
HARNESS_VERSION = 2        # bump when the translation to Mitsuba changes: every reference goes stale
CHANNELS = ["R", "G", "B", "A", "se.R", "se.G", "se.B", "shape", "depth"]


def check_scenes() -> list[Path]:
    return sorted(CHECKS.glob("*.toml"))


def reference_path(scene_path: Path) -> Path:
    return STORE / f"{Path(scene_path).stem}.exr"


def scene_hash(sc: scene_mod.Scene) -> str:
    """SHA-256 of the scene file, every mesh and texture it names, and the harness version."""
    h = hashlib.sha256(f"harness {HARNESS_VERSION}\n".encode())
    files = [sc.path] + [o.mesh for o in sc.objects if o.mesh] + \
            [o.material.texture for o in sc.objects if o.material.texture]
    for f in files:
        h.update(Path(f).name.encode())
        h.update(Path(f).read_bytes())
    return h.hexdigest()


def load_manifest() -> dict:
    if not MANIFEST.exists():
        return {}
    try:
        return json.loads(MANIFEST.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise RasterError(f"the reference manifest is unreadable ({e}); rebuild with --overwrite", str(MANIFEST))


def _write_json_atomic(path: Path, data: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".manifest.", suffix=".json", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def status(paths: list[Path] | None = None) -> list[tuple[Path, str]]:
    """(scene, 'ok' | 'missing' | 'stale' | 'untracked') for every check scene (or those given)."""
    manifest = load_manifest()
    out = []
    for p in paths or check_scenes():
        sc = scene_mod.load(p)
        ref = reference_path(p)
        entry = manifest.get(Path(p).stem)
        if not ref.exists():
            out.append((p, "missing"))
        elif entry is None:
            out.append((p, "untracked"))
        elif entry.get("scene_hash") != scene_hash(sc):
            out.append((p, "stale"))
        else:
            out.append((p, "ok"))
    return out


def build(path: Path, overwrite: bool = False, progress=None) -> Path:
    """Render the reference of one check scene into the store; refuses to overwrite unless asked."""
    from . import mitsuba_scene
    import drjit as dr
    import mitsuba as mi

    sc = scene_mod.load(path)
    if sc.reference is None:
        raise RasterError("has no [reference] table: it is not a check scene", str(path))
    out = reference_path(path)
    if out.exists() and not overwrite:
        raise RasterError(f"a reference exists ({out}); pass --overwrite to replace it", str(path))
    STORE.mkdir(parents=True, exist_ok=True)
    r = mitsuba_scene.render_batches(sc, progress)
    planes = [r["mean"], r["alpha"][..., None], r["se"], r["shape"][..., None], r["depth"][..., None]]
    pixels = np.concatenate(planes, -1).astype(np.float32)
    settings = r["settings"]
    image.write_channels(out, pixels, CHANNELS,
                         {"raster:batches": settings["batches"], "raster:spp": settings["spp"],
                          "raster:scene_hash": scene_hash(sc)})
    manifest = load_manifest()
    manifest[Path(path).stem] = {
        "scene": str(Path(path).resolve().relative_to(ROOT)) if Path(path).resolve().is_relative_to(ROOT) else str(path),
        "scene_hash": scene_hash(sc), "mitsuba": mi.__version__, "drjit": dr.__version__,
        "variant": settings["variant"], "spp": settings["spp"], "batches": settings["batches"],
        "seeds": settings["seeds"], "geometry": sc.reference["geometry"],
        "bsdf": "diffuse" if mitsuba_scene.uses_mitsuba_diffuse(sc) else "blinn_phong",
        "built": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    _write_json_atomic(MANIFEST, manifest)
    return out


def store_size() -> int:
    return sum(p.stat().st_size for p in STORE.glob("*") if p.is_file()) if STORE.exists() else 0
