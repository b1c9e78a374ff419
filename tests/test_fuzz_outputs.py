"""Fuzzed writes: every kind of output (EXR, PNG, sweep files, the store, the report) on a disk
with a random few kB to a few hundred kB left, or under a random file-size limit, and store
writers at once in random numbers with random delays (issue 36). Each write is complete and reads
back, or it fails with a one-line RasterError and the previous file stays whole; no temporary is
left; every concurrent writer keeps its entry. A failure names its seed.

RASTER_OUTPUT_CASES=N changes the count (default 24 per disk kind)."""
from __future__ import annotations

import contextlib
import json
import os
import random
import resource
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from raster import errors, image
from references import store, sweep, validate
from test_hostile import _entry, _exr_writer, _mount_full, _outcome

ROOT = Path(__file__).resolve().parents[1]
CASES = int(os.environ.get("RASTER_OUTPUT_CASES", "24"))
KINDS = ["exr", "png", "sweep", "store", "report"]
SWEEP = json.loads((ROOT / "docs/sweeps/highlight/sweep.json").read_text())


def _refill(folder: Path, free: int) -> None:
    """Leave about ``free`` bytes on the tmpfs at ``folder``."""
    (folder / ".filler").unlink(missing_ok=True)
    st = os.statvfs(folder)
    with open(folder / ".filler", "wb") as f:
        f.write(b"\xff" * max(st.f_bavail * st.f_frsize - free, 0))


def _write(kind: str, folder: Path, rng: random.Random):
    """Write one output of ``kind`` into ``folder``: (the files it replaces, a check of them whole)."""
    n = rng.choice([8, 32, 96, 160])
    if kind in ("exr", "png"):
        path = folder / f"o.{kind}"
        px = np.random.default_rng(rng.randrange(1 << 30)).random((n, n, 3))
        px = (px * 255).astype(np.uint8) if kind == "png" else px.astype(np.float32)
        return [path], lambda: image.write_channels(path, px, ["R", "G", "B"]), lambda: image.verify_image(path)
    if kind == "sweep":
        names = [folder / f for f in ("sweep.csv", "sweep.json", "sweep.png")]
        return names, lambda: sweep.write_outputs(SWEEP["rows"], SWEEP["meta"], folder, "fuzz"), \
            lambda: (json.loads(names[1].read_text()), image.verify_image(names[2]))
    if kind == "store":
        st = store.Store(folder / "store")
        write = lambda: st.commit("h", "scenes/a.toml", "a.exr", _entry("a"), _exr_writer(rng.randrange(99), n),
                                  True, "a")
        return [st.folder / "a.exr", st.manifest], write, lambda: st.verify("h", st.load()["h"]) is None or 1 / 0
    report = folder / "report"
    outcomes = [_outcome(f"c{i}", n) for i in range(rng.randint(1, 4))]
    return [report / "index.html"], lambda: validate.report(outcomes, report), \
        lambda: "<h1>" in (report / "index.html").read_text() or 1 / 0


def _previous(paths: list[Path]) -> dict:
    return {p: p.read_bytes() for p in paths if p.exists()}


def _temporaries(folder: Path) -> list[str]:
    return [str(p.relative_to(folder)) for p in folder.rglob(".*")
            if p.name not in (".filler", ".lock") and (p.name.startswith(".raster") or p.name.startswith(".building"))]


def _cases(folder: Path, limit) -> dict:
    outcomes = {"written": 0, "refused": 0}
    for seed in range(CASES):
        rng = random.Random(seed)
        kind = rng.choice(KINDS)
        paths, write, whole = _write(kind, folder, rng)
        before = _previous(paths)
        with limit(rng):
            try:
                write()
                ok = True
            except errors.RasterError as e:
                ok = False
                assert len(str(e).splitlines()) == 1, f"seed {seed}: {e}"
        if ok:
            whole()
            outcomes["written"] += 1
        else:
            assert _previous(paths) == before, f"seed {seed} ({kind}): a previous file changed on a failed write"
            outcomes["refused"] += 1
        assert not _temporaries(folder), f"seed {seed} ({kind}): left {_temporaries(folder)}"
    return outcomes


def test_fuzzed_writes_under_a_file_size_limit(tmp_path):
    @contextlib.contextmanager
    def limit(rng):
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        resource.setrlimit(resource.RLIMIT_FSIZE, (rng.choice([0, 512, 2048, 8192, 40000, 200000]), hard))
        try:
            yield
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    outcomes = _cases(tmp_path, limit)
    assert outcomes["written"] and outcomes["refused"], outcomes        # both sides reached


def test_fuzzed_writes_on_a_full_disk(tmp_path):
    folder = tmp_path / "full"
    if not _mount_full(folder):
        pytest.skip("needs root and mount for a tmpfs")
    try:
        @contextlib.contextmanager
        def limit(rng):
            _refill(folder, rng.choice([0, 4096, 16384, 65536, 262144]))
            yield
        outcomes = _cases(folder, limit)
        assert outcomes["written"] and outcomes["refused"], outcomes
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


@pytest.mark.parametrize("seed", range(3))
def test_fuzzed_concurrent_store_writers(seed, tmp_path):
    """2 to 6 writers at once, new entries and overwrites of one another's, random delays: every
    writer's last entry is there and verifies."""
    rng = random.Random(seed)
    st = store.Store(tmp_path / "store")
    k = rng.randint(2, 6)
    names = [f"c{rng.randrange(k)}" for _ in range(k)]            # some write the same check
    errs = []

    def one(i, n):
        try:
            st.commit(f"h{n}", f"scenes/{n}.toml", f"{n}.exr", _entry(n), _exr_writer(i, 8, rng.random() * 0.1),
                      True, n)
        except BaseException as e:                                 # noqa: BLE001 (reported below)
            errs.append(e)
    threads = [threading.Thread(target=one, args=(i, n)) for i, n in enumerate(names)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errs
    refs = st.load()
    assert sorted(refs) == sorted({f"h{n}" for n in names})
    assert all(st.verify(h, e) is None for h, e in refs.items())
    assert sorted(os.listdir(st.folder)) == sorted({".lock", "manifest.json"} | {f"{n}.exr" for n in names})
