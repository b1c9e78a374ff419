"""Hostile cases (issue 36): nothing reported written that is not, no memory blow-up, no silent
pass, no wrong blame. Each output kind (EXR, PNG, sweep files, the store, the report) on a full
disk and under a file-size limit: complete and read back, or the command fails and the previous
file stays whole. Concurrent store writers, signals at a commit, the memory guard on textures and
on the process's own limits, references that are damaged, the user's own code that raises."""
from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from raster import compare, errors, image, resources, scene as scene_mod
from references import store, validate
from test_cli import GOOD, run, write

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- full disks
def huge_png(path: Path, w: int, h: int) -> None:
    """A valid 8-bit RGB PNG of w x h black texels, about a thousandth of their size: one deflate
    block per 8 MB of rows, repeated (a full flush makes each the same bytes), and the Adler-32 of
    n zero bytes, (n mod 65521) << 16 | 1. 30000 x 30000 is 2.6 MB, as in issue 36."""
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xffffffff)
    row = 3 * w + 1
    rows = max(1, min(h, (1 << 23) // row))
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = lambda n: c.compress(b"\0" * (row * n)) + c.flush(zlib.Z_FULL_FLUSH)
    full, rest = divmod(h, rows)
    first = block(rows)
    body = first + (block(rows) * (full - 1) if full > 1 else b"") + (block(rest) if rest else b"")
    stream = b"\x78\xda" + body + c.flush() + struct.pack(">I", (row * h % 65521) << 16 | 1)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) +
                     chunk(b"IDAT", stream) + chunk(b"IEND", b""))


def _mount_full(folder: Path, free: int = 12 << 10) -> bool:
    """A 1 MB tmpfs at ``folder``, filled but for about ``free`` bytes (root only)."""
    folder.mkdir(exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(folder)], capture_output=True).returncode:
        return False
    st = os.statvfs(folder)
    with open(folder / ".filler", "wb") as f:
        f.write(os.urandom(max(st.f_bavail * st.f_frsize - free, 0)))
    return True


@pytest.fixture(params=["tmpfs", "fsize"])
def full(request, tmp_path):
    """A folder where writes fail past a few kB: a full 1 MB tmpfs (root), or RLIMIT_FSIZE (4 kB)
    around the test's call of ``limited()``. Yields (folder, limited)."""
    folder = tmp_path / "full"
    if request.param == "tmpfs":
        if not _mount_full(folder):
            pytest.skip("needs root and mount for a tmpfs")
        try:
            yield folder, contextlib.nullcontext
        finally:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)
    else:
        folder.mkdir()

        @contextlib.contextmanager
        def limited():
            soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
            resource.setrlimit(resource.RLIMIT_FSIZE, (4096, hard))
            try:
                yield
            finally:
                resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        yield folder, limited


def _left(folder: Path) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n != ".filler")


NOISE = GOOD.replace('shape = "sphere"\nsubdivisions = 2\n',
                     'shape = "plane"\nrotate = [60.0, 0.0, 0.0]\n[objects.material]\ntexture = "noise.png"\n') \
    .replace("width = 32", "width = 96").replace("height = 24", "height = 96")


def _noise_scene(tmp_path) -> Path:
    """A scene whose image is noise (a nearest-filtered texture of noise): its PNG does not compress
    below the few kB left."""
    rng = np.random.default_rng(3)
    image.write_channels(tmp_path / "noise.png", (rng.random((96, 96, 3)) * 255).astype(np.uint8), ["R", "G", "B"])
    return write(tmp_path, NOISE.replace('texture = "noise.png"', f'texture = "{tmp_path / "noise.png"}"\n'
                                                                  f'filter = "nearest"'))


@pytest.mark.parametrize("ext", ["png", "exr"])
def test_an_image_on_a_full_disk_fails_and_keeps_the_previous_one(ext, full, tmp_path, capsys):
    """A PNG on a full disk was reported written, truncated (no IEND), over the previous image."""
    folder, limited = full
    scene = _noise_scene(tmp_path)
    out = folder / f"o.{ext}"
    out.write_bytes(b"before")
    with limited():
        code, stdout, err = run(["render", scene, "-o", out], tmp_path, capsys)
    assert code == 2, err
    assert "wrote" not in stdout and len(err.strip().splitlines()) == 1 and str(out) in err, err
    assert out.read_bytes() == b"before"
    assert _left(folder) == [f"o.{ext}"]                # no temporary


def test_the_sweep_files_on_a_full_disk_fail_and_keep_the_previous_ones(full):
    from references import sweep
    folder, limited = full
    doc = json.loads((ROOT / "docs/sweeps/highlight/sweep.json").read_text())
    for name in ("sweep.csv", "sweep.json", "sweep.png"):
        (folder / name).write_bytes(b"before")
    with limited(), pytest.raises(errors.RasterError, match="cannot write|read back"):
        sweep.write_outputs(doc["rows"], doc["meta"], folder, "hostile")
    assert all((folder / n).read_bytes() == b"before" for n in ("sweep.csv", "sweep.json", "sweep.png"))
    assert _left(folder) == ["sweep.csv", "sweep.json", "sweep.png"]


def _outcome(name: str, n: int = 64) -> validate.Outcome:
    rng = np.random.default_rng(len(name))
    imgs = {k: rng.random((n, n, 3)).astype(np.float32) for k in ("rasterizer", "reference", "difference", "failing")}
    return validate.Outcome(name, [validate.Row(name, "bias", 0.1, "|z| <= 3", True)], imgs, True)


def test_the_report_on_a_full_disk_fails_and_keeps_the_previous_one(full):
    """validate on a full disk left 77 files and no index.html."""
    folder, limited = full
    report = folder / "report"
    report.mkdir()
    (report / "index.html").write_text("before")
    with limited(), pytest.raises(errors.RasterError):
        validate.report([_outcome(f"c{i}") for i in range(6)], report)
    assert os.listdir(report) == ["index.html"] and (report / "index.html").read_text() == "before"
    assert _left(folder) == ["report"]                   # no staging folder left


def test_the_report_is_whole_when_it_fits(tmp_path):
    report = tmp_path / "report"
    page = validate.report([_outcome("a"), _outcome("b")], report)
    assert page == report / "index.html" and "a: pass" in page.read_text()
    for n in os.listdir(report):
        if n.endswith(".png") or n.endswith(".exr"):
            image.verify_image(report / n)
    assert sorted(os.listdir(tmp_path)) == ["report"]


def _entry(name: str) -> dict:
    return {"name": name, "scene": f"scenes/{name}.toml", "file": f"{name}.exr", "identity": {"n": name}}


def _exr_writer(seed: int, n: int = 64, delay: float = 0.0):
    def write(path):
        time.sleep(delay)
        px = np.random.default_rng(seed).random((n, n, len(store.CHANNELS))).astype(np.float32)
        image.write_channels(path, px, store.CHANNELS)
    return write


def test_the_store_on_a_full_disk_fails_and_keeps_the_previous_reference(full):
    folder, limited = full
    st = store.Store(folder / "store")
    st.folder.mkdir()
    (st.folder / "a.exr").write_bytes(b"before")
    st._write({"h": _entry("a")})
    manifest = st.manifest.read_bytes()
    with limited(), pytest.raises(errors.RasterError):
        st.commit("h", "scenes/a.toml", "a.exr", _entry("a"), _exr_writer(1), True, "a.toml")
    assert (st.folder / "a.exr").read_bytes() == b"before" and st.manifest.read_bytes() == manifest
    assert sorted(os.listdir(st.folder)) == [".lock", "a.exr", "manifest.json"]


# --------------------------------------------------------------------------- concurrent writers
def test_concurrent_store_writers_each_keep_their_entry(tmp_path):
    """Two `raster reference build`s into one store: one manifest entry was lost (each read the
    manifest before its render and wrote it back after). Each commit now reads it under the lock."""
    st = store.Store(tmp_path / "store")
    names = [f"c{i}" for i in range(4)]
    threads = [threading.Thread(target=st.commit, args=(f"h{n}", f"scenes/{n}.toml", f"{n}.exr", _entry(n),
                                                        _exr_writer(i, 16, 0.2), False, n))
               for i, n in enumerate(names)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    refs = st.load()
    assert sorted(refs) == [f"h{n}" for n in names]
    assert all(st.verify(h, e) is None for h, e in refs.items())


def test_concurrent_overwrites_each_keep_their_new_entry(tmp_path):
    """With --overwrite on two checks at once, one entry kept its old `built` time."""
    st = store.Store(tmp_path / "store")
    for i, n in enumerate(("a", "b")):
        st.commit(f"h{n}", f"scenes/{n}.toml", f"{n}.exr", _entry(n), _exr_writer(i, 16), False, n)
    old = {h: e["sha256"] for h, e in st.load().items()}
    threads = [threading.Thread(target=st.commit, args=(f"h{n}", f"scenes/{n}.toml", f"{n}.exr", _entry(n),
                                                        _exr_writer(10 + i, 16, 0.2), True, n))
               for i, n in enumerate(("a", "b"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    new = st.load()
    assert all(new[h]["sha256"] != old[h] for h in old)
    assert all(st.verify(h, e) is None for h, e in new.items())


# --------------------------------------------------------------------------- signals at a commit
def test_a_signal_inside_a_commit_waits_for_it():
    done = []
    with pytest.raises(KeyboardInterrupt):
        with errors.committing():
            signal.raise_signal(signal.SIGINT)
            done.append(True)                 # not cut short
    assert done == [True]
    errors.DEFER[0] = True
    try:
        with errors.committing():
            signal.raise_signal(signal.SIGINT)
        assert errors.DEFERRED == [signal.SIGINT]
    finally:
        errors.DEFER[0] = False
        errors.DEFERRED.clear()


def test_a_signal_while_the_store_commits_leaves_it_consistent(tmp_path, monkeypatch):
    """SIGINT while the EXR was renamed: the EXR was replaced while the manifest still described the
    old one. The signal now waits for the manifest."""
    st = store.Store(tmp_path / "store")
    st.commit("ha", "scenes/a.toml", "a.exr", _entry("a"), _exr_writer(1, 16), False, "a")
    real = os.replace

    def replace(a, b):
        real(a, b)
        if str(b).endswith("a.exr"):
            signal.raise_signal(signal.SIGINT)            # just after the EXR's rename
    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        st.commit("ha", "scenes/a.toml", "a.exr", _entry("a"), _exr_writer(2, 16), True, "a")
    monkeypatch.undo()
    e = st.load()["ha"]
    assert st.verify("ha", e) is None                      # the manifest describes the EXR there


@pytest.fixture
def tiny(tiny_store):
    return tiny_store


def test_a_signal_during_the_builds_commit_says_what_was_written(tiny, monkeypatch, capsys):
    """`reference build` stopped at its commit: exit 130 although the store was updated, and no word
    of it. Now the reference is written whole, said, and the build stops before the next scene."""
    real = store.Store._write_text

    def write_text(self, text):
        signal.raise_signal(signal.SIGINT)
        real(self, text)
    monkeypatch.setattr(store.Store, "_write_text", write_text)
    monkeypatch.setattr(errors, "DEFER", [True])
    try:
        code = main(["reference", "build", str(tiny), str(tiny)])
    finally:
        errors.DEFERRED.clear()
        import cli.main as cm
        cm._SIGNALLED.clear()
    out, err = capsys.readouterr()
    assert code == 130 and out.count("wrote") == 1, (out, err)
    assert err.strip().splitlines() == ["raster: interrupted"]
    assert store.Store().lookup(tiny).state == "ok"
    # at the last scene's commit nothing is left to stop: it is written, said, and exit 0
    monkeypatch.setattr(errors, "DEFER", [True])
    try:
        code = main(["reference", "build", "--overwrite", str(tiny)])
    finally:
        errors.DEFERRED.clear()
        cm._SIGNALLED.clear()
    out, err = capsys.readouterr()
    assert code == 0 and out.count("wrote") == 1 and not err, (out, err)
    assert store.Store().lookup(tiny).state == "ok"


def test_a_signal_at_the_images_rename_does_not_call_it_interrupted(tmp_path, monkeypatch, capsys):
    """`render` said "interrupted" after it had replaced the file."""
    scene = write(tmp_path, GOOD)
    real = os.replace

    def replace(a, b):
        real(a, b)
        signal.raise_signal(signal.SIGINT)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(errors, "DEFER", [True])
    try:
        code, out, err = run(["render", scene, "-o", tmp_path / "o.exr"], tmp_path, capsys)
    finally:
        errors.DEFERRED.clear()
    assert code == 0 and "wrote" in out and not err, err
    image.verify_image(tmp_path / "o.exr")


def test_sighup_during_the_write_leaves_no_temporary(tmp_path):
    """SIGHUP during a render's write left `.raster-XXXX.exr` (0 B) behind: it now unwinds as SIGTERM
    does (exit 129, one line), and the previous file stays."""
    from test_cli import _run_patched
    scene = write(tmp_path, GOOD)
    (tmp_path / "o.exr").write_bytes(b"before")
    # (SIGHUP at its default, as in a terminal: under nohup it is ignored, and raster then leaves it so)
    setup = ("import os, signal\nsignal.signal(signal.SIGHUP, signal.SIG_DFL)\nimport raster.image as im\n"
             "real = im.verify_image\n"
             "def hup(*a, **k):\n    signal.raise_signal(signal.SIGHUP)\n    return real(*a, **k)\n"
             "im.verify_image = hup")
    r = _run_patched(setup, ["render", scene, "-o", tmp_path / "o.exr"], tmp_path)
    assert r.returncode == 129, r.stderr
    assert r.stderr.strip().splitlines() == ["raster: hung up (SIGHUP)"]
    assert sorted(os.listdir(tmp_path)) == ["o.exr", "s.toml"] and (tmp_path / "o.exr").read_bytes() == b"before"


def test_a_signal_after_the_command_changes_nothing(tmp_path):
    """A signal just after the command (its output written): exit -2 with no output, or exit 0 with
    "Exception ignored in atexit callback". The exit code stands."""
    from test_cli import _run_patched
    scene = write(tmp_path, GOOD)
    setup = "import atexit, signal\natexit.register(lambda: signal.raise_signal(signal.SIGINT))"
    r = _run_patched(setup, ["info", scene], tmp_path)
    assert r.returncode == 0 and "Exception ignored" not in r.stderr and not r.stderr, r.stderr


def test_interrupted_is_one_line(tmp_path, monkeypatch, capsys):
    """Every SIGINT/SIGTERM stop printed an empty line (click's) before "raster: interrupted"."""
    from raster import pipeline

    def stop(*a, **k):
        raise KeyboardInterrupt()
    monkeypatch.setattr(pipeline, "render", stop)
    code, out, err = run(["render", write(tmp_path, GOOD)], tmp_path, capsys)
    assert code == 130 and err == "raster: interrupted\n" and out == ""


# --------------------------------------------------------------------------- memory
def test_a_huge_declared_texture_is_refused_before_it_decodes(tmp_path):
    """A 30000 x 30000 PNG (a 2.6 MB file) grew one render to 19.5 GB until the OOM killer stopped
    it: the guard counted meshes and the film, not textures. Run under an address-space limit, so
    that a guard that misses it fails fast instead of filling the machine."""
    huge_png(tmp_path / "huge.png", 30000, 30000)
    assert (tmp_path / "huge.png").stat().st_size < 3_000_000
    scene = write(tmp_path, GOOD.replace('shape = "sphere"\nsubdivisions = 2\n',
                                         'shape = "plane"\n[objects.material]\ntexture = "huge.png"\n'))
    limit = lambda: resource.setrlimit(resource.RLIMIT_AS, (8 << 30, resource.RLIM_INFINITY))
    r = subprocess.run([sys.executable, "-m", "cli.main", "render", str(scene), "-o", "o.exr"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120, preexec_fn=limit,
                       env=dict(os.environ, PYTHONPATH=str(ROOT), RASTER_MEMORY_LIMIT="4G"))
    assert r.returncode == 2, r.stderr
    assert "textures" in r.stderr and "huge.png" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o.exr").exists()


def test_a_huge_png_is_a_valid_image(tmp_path):
    """The generator's own check: its small sizes decode to black, whole."""
    huge_png(tmp_path / "s.png", 300, 200)
    px, _ = image.read(tmp_path / "s.png")
    assert px.shape == (200, 300, 3) and px.max() == 0


_MEASURE = """
import sys
from raster import scene as S, pipeline, resources
def status(key):
    return next(int(l.split()[1]) * 1024 for l in open('/proc/self/status') if l.startswith(key))
n, filt = int(sys.argv[1]), sys.argv[2]
doc = lambda tex: {"film": {"width": 64, "height": 64}, "render": {"spp": 1},
       "lights": [{"type": "ambient", "intensity": [1, 1, 1]}],
       "objects": [{"shape": "plane", "size": 2.0, "rotate": [90.0, 0, 0],
                    "material": {"texture": "t.png", "filter": filt} if tex else {}}]}
pipeline.render(S.load_scene(doc(False), "."))     # warm: all but the texture
base = status("VmRSS")
open('/proc/self/clear_refs', 'w').write('5')      # VmHWM from here
pipeline.render(S.load_scene(doc(True), "."))
print(status("VmHWM") - base, resources.texture_bytes("t.png", filt))
"""


@pytest.mark.slow                   # 5 s bilinear, 20 s trilinear (the float64 pyramid) on 2 busy cores
@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux's /proc peak reset")
@pytest.mark.parametrize("filt", ["bilinear", "trilinear"])
def test_memory_estimate_covers_a_large_texture(filt, tmp_path):
    """The guard's texture estimate against the process's measured peak (VmHWM, reset after a warm
    render without the texture), a 2048^2 PNG of noise: within 25%."""
    rng = np.random.default_rng(0)
    image.write_channels(tmp_path / "t.png", (rng.random((2048, 2048, 3)) * 255).astype(np.uint8), ["R", "G", "B"])
    r = subprocess.run([sys.executable, "-c", _MEASURE, "2048", filt], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    peak, est = map(int, r.stdout.split())
    assert 0.75 <= est / peak <= 1.25, f"estimate {est / 2**20:.0f} MiB, peak {peak / 2**20:.0f} MiB"


def test_memory_estimate_covers_a_large_mesh():
    """The same bound for a large mesh (327,680 triangles at 256^2, 1 spp), against Dr.Jit's own
    watermark (as tests/test_hard_cases.py measures it): 1.22 here."""
    from conftest import render_peak, sphere_scene
    peak, m = render_peak(sphere_scene(256, 7, spp=1))
    est = resources.estimate(len(m.positions), len(m.faces), 256, 256, 1, False)["total"]
    assert 1.0 <= est / peak <= 1.25, f"estimate {est / 2**20:.1f} MiB, peak {peak / 2**20:.1f} MiB"


def test_the_guard_sees_the_address_space_limit():
    """2M triangles under `ulimit -v 1.5G`: a segfault in depth.py. The guard read MemAvailable only."""
    prog = ("import resource\nfrom raster import resources\n"
            "size = next(int(l.split()[1]) * 1024 for l in open('/proc/self/status') if l.startswith('VmSize'))\n"
            "resource.setrlimit(resource.RLIMIT_AS, (size + (300 << 20), resource.RLIM_INFINITY))\n"
            "print(resources.available())")
    r = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=60,
                       env={k: v for k, v in dict(os.environ, PYTHONPATH=str(ROOT)).items() if k != "RASTER_MEMORY_LIMIT"})
    assert r.returncode == 0, r.stderr
    assert int(r.stdout) <= 300 << 20


def test_the_guard_sees_a_cgroup_limit(monkeypatch):
    """A cgroup v2 memory.max of 1 GiB with 700 MiB in use leaves 324 MiB, whatever MemAvailable says."""
    import builtins
    import io
    files = {"/sys/fs/cgroup/memory.max": f"{1 << 30}\n", "/sys/fs/cgroup/memory.current": f"{700 << 20}\n"}
    real = builtins.open
    monkeypatch.setattr(resources, "open", lambda p, *a, **k: io.StringIO(files[p]) if p in files else real(p, *a, **k),
                        raising=False)
    assert resources.process_limit() <= 324 << 20
    files["/sys/fs/cgroup/memory.max"] = "max\n"
    limit = resources.process_limit()
    assert limit is None or limit > 324 << 20


# --------------------------------------------------------------------------- silent passes
def _exr(path, px):
    image.write_channels(path, np.asarray(px, np.float32), ["R", "G", "B"])
    return path


@pytest.mark.parametrize("nan", ["all", "few"])
def test_compare_refuses_a_reference_with_nan(nan, tmp_path, capsys):
    """An all-NaN REF: "mean error nan ... PASS", exit 0; a few NaN: a RuntimeWarning."""
    t = _exr(tmp_path / "t.exr", np.full((8, 8, 3), 0.5))
    ref = np.full((8, 8, 3), 0.5)
    ref[(slice(None) if nan == "all" else 0), 0] = np.nan
    r = _exr(tmp_path / "r.exr", ref)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code = main(["compare", str(t), str(r)])
    out, err = capsys.readouterr()
    assert code == compare.FILE_ERROR and "PASS" not in out and "NaN/Inf" in err, (out, err)


def test_compare_notes_png_against_exr(tmp_path, capsys):
    t = _exr(tmp_path / "t.exr", np.full((8, 8, 3), 0.5))
    image.write_channels(tmp_path / "r.png", np.full((8, 8, 3), 128, np.uint8), ["R", "G", "B"])
    main(["compare", str(t), str(tmp_path / "r.png")])
    out = capsys.readouterr().out
    assert "note:" in out and "8-bit sRGB" in out and "linear" in out
    main(["compare", str(t), str(t)])
    assert "note:" not in capsys.readouterr().out


def _damage(st: store.Store, h: str, how: str, other: str):
    e = st.load()
    f = st.folder / e[h]["file"]
    if how == "truncated":
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    elif how == "flipped":
        b = bytearray(f.read_bytes()); b[len(b) // 2] ^= 0xFF; f.write_bytes(bytes(b))
    elif how == "empty":
        f.write_bytes(b"")
    elif how == "swapped":
        o = st.folder / e[other]["file"]
        a, b = f.read_bytes(), o.read_bytes()
        f.write_bytes(b); o.write_bytes(a)
    elif how == "elsewhere":
        e[h]["file"] = e[other]["file"]; st._write(e)
    elif how == "deleted":
        f.unlink()
    elif how == "key edited":
        e["0" * 64] = e.pop(h); st._write(e)


def test_reference_check_opens_the_references(tiny, tmp_path, capsys):
    """`reference check` said "ok" for EXRs truncated, with flipped bytes, 0 B, swapped with another
    check's, or named elsewhere by the manifest: it never opened them. A deleted EXR or an edited
    manifest key read "the scene changed since its reference was built ()"."""
    twin = tiny.with_name("twin.toml")
    twin.write_text(tiny.read_text().replace("[1, 2, 3]", "[1, 2, 4]"))
    assert main(["reference", "build", str(tiny), str(twin)]) == 0
    st = store.Store()
    pristine = tmp_path / "pristine"
    shutil.copytree(st.folder, pristine)
    h = store.identity_hash(store.identity(scene_mod.load(tiny)))
    other = store.identity_hash(store.identity(scene_mod.load(twin)))
    for how, said in [("truncated", "damaged"), ("flipped", "damaged"), ("empty", "damaged"),
                      ("swapped", "damaged"), ("elsewhere", "damaged"), ("deleted", "missing from"),
                      ("key edited", "edited")]:
        shutil.rmtree(st.folder)
        shutil.copytree(pristine, st.folder)
        _damage(st, h, how, other)
        capsys.readouterr()
        assert main(["reference", "check", str(tiny)]) == 1, how
        out = capsys.readouterr().out
        assert said in out and "scene changed" not in out, (how, out)
    # entries of before the hash: the EXR is opened and its identity read
    shutil.rmtree(st.folder)
    shutil.copytree(pristine, st.folder)
    refs = st.load()
    for e in refs.values():
        e.pop("sha256")
    st._write(refs)
    assert st.lookup(tiny).state == "ok"
    _damage(st, h, "swapped", other)
    assert st.lookup(tiny).state == "damaged"
    # a deleted EXR is missing: built again without --overwrite (nothing is overwritten)
    _damage(st, h, "deleted", other)
    assert st.lookup(tiny).state == "missing"
    assert main(["reference", "build", str(tiny)]) == 0 and st.lookup(tiny).state == "ok"


# --------------------------------------------------------------------------- the user's own code
@pytest.mark.parametrize("key", ["shader", "vertex_shader"])
def test_a_user_shader_that_raises_is_the_users_error(key, tmp_path, capsys):
    """A shader reading a field that does not exist: exit 70, "this is a bug in raster"."""
    (tmp_path / "mine.py").write_text("import drjit as dr\n\n\ndef f(frag, *rest):\n"
                                      "    return frag.no_such_field\n")
    scene = write(tmp_path, GOOD.replace("spp = 1", f'spp = 1\n{key} = "mine:f"'))
    code, out, err = run(["render", scene], tmp_path, capsys)
    assert code == 2, err
    assert f"{tmp_path / 'mine.py'}:5" in err and "AttributeError" in err and "no_such_field" in err
    assert "bug in raster" not in err and len(err.strip().splitlines()) == 1


def test_a_bug_inside_raster_is_still_exit_70(tmp_path, monkeypatch, capsys):
    """The classification blames the user only for the user's code: a built-in shader that raises
    is raster's bug."""
    from raster import shade
    real = shade.SHADERS["blinn_phong"]

    def broken(frag, mat, lights):
        raise ValueError("ours")
    monkeypatch.setitem(shade.SHADERS, "blinn_phong", broken)
    code, out, err = run(["render", write(tmp_path, GOOD)], tmp_path, capsys)
    assert code == 70 and "bug in raster" in err, err
    assert real is not broken


def test_toml_nested_deep_is_exit_2(tmp_path, capsys):
    code, out, err = run(["render", write(tmp_path, "a = " + "[" * 600 + "]" * 600 + "\n")], tmp_path, capsys)
    assert code == 2 and "nested too deeply" in err and "s.toml" in err, err


def test_an_output_name_of_300_characters_is_exit_2(tmp_path, capsys):
    code, out, err = run(["render", write(tmp_path, GOOD), "-o", tmp_path / ("a" * 300 + ".png")], tmp_path, capsys)
    assert code == 2 and "too long" in err, err
    assert errors.classify(OSError(36, "File name too long", "x")).message.endswith("the file name is too long")


# --------------------------------------------------------------------------- meshes and scenes
def _mesh_scene(tmp_path, name, data: bytes):
    (tmp_path / name).write_bytes(data)
    return write(tmp_path, GOOD.replace('shape = "sphere"\nsubdivisions = 2\n', f'mesh = "{name}"\n'))


def _glb(short: int = 0) -> bytes:
    from raster import geometry
    data = geometry._trimesh().creation.box().export(file_type="glb")
    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n])
    doc["buffers"][0]["byteLength"] += short                 # more than the BIN chunk holds
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = data[20 + n:]
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + rest
    return b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body


@pytest.mark.parametrize("case,said", [
    ("stl", "truncated or damaged binary STL"),
    ("glb", "less than its byteLength"),
    ("obj0", "line 4: face index 0"),
    ("big", "beyond float32's range"),
])
def test_meshes_that_lie_are_named(case, said, tmp_path, capsys):
    """A truncated STL: "(ModuleNotFoundError: No module named 'charset_normalizer')"; a short glTF
    buffer: "(AssertionError: no detail)"; `f 0 1 2` rendered an empty image; a vertex of 1e39
    rendered with a RuntimeWarning."""
    from raster import geometry
    if case == "stl":
        data = geometry._trimesh().creation.box().export(file_type="stl")
        name, data = "m.stl", data[:-30]
    elif case == "glb":
        name, data = "m.glb", _glb(short=400)
    elif case == "obj0":
        name, data = "m.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"
    else:
        name, data = "m.obj", b"v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code, out, err = run(["render", _mesh_scene(tmp_path, name, data)], tmp_path, capsys)
    assert code == 2 and said in err and name in err and len(err.strip().splitlines()) == 1, err
    assert not list(tmp_path.glob("*.exr"))


def test_an_obj_with_valid_indices_still_renders(tmp_path, capsys):
    data = b"v -1 -1 0\nv 1 -1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\nf -3 -2 -1\n"
    code, out, err = run(["render", _mesh_scene(tmp_path, "m.obj", data)], tmp_path, capsys)
    assert code == 0, err


def test_an_empty_scene_is_said(tmp_path, capsys):
    """An empty scene file rendered a black image, exit 0, without a word."""
    code, out, err = run(["render", write(tmp_path, "")], tmp_path, capsys)
    assert code == 2 and "empty" in err, err
    code, out, err = run(["render", write(tmp_path, "[film]\nwidth = 8\nheight = 8\n")], tmp_path, capsys)
    assert code == 0 and err.strip().splitlines() == [f"raster: warning: {tmp_path / 's.toml'}: the scene has "
                                                      f"no [[objects]]: the image is empty"], err


# --------------------------------------------------------------------------- where units ran
def test_units_of_different_machine_kinds_are_not_combined(tiny):
    """References from a 16-lane AVX-512 machine and an 8-lane AVX2 one differ by float rounding:
    a build whose units ran on both is refused, naming the kinds; one kind is recorded."""
    from references import mitsuba_scene
    sc = scene_mod.load(tiny)
    from references import tables
    tables.ensure(sc)
    here = mitsuba_scene.machine_kind(sc.reference["variant"])
    assert here["lanes"] and here["features"]

    def mixed(scene, specs, progress=None):
        imgs = mitsuba_scene.serial(scene, specs, progress)
        return [(img, dict(here, lanes=16 if i % 2 else here["lanes"], features=here["features"] + ",+avx512f"
                           if i % 2 else here["features"])) for i, img in enumerate(imgs)]
    with pytest.raises(errors.RasterError, match="different kinds.*lanes"):
        mitsuba_scene.render_batches(sc, runner=mixed)
    r = mitsuba_scene.render_batches(sc)
    assert r["settings"]["machines"] == [dict(here, units=len(mitsuba_scene.units(sc, sc.reference["seed"])))]
