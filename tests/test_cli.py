"""The command line: renders, and bad input as one line, exit code 2, no output file."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from raster import image

ROOT = Path(__file__).resolve().parents[1]

GOOD = """
[camera]
eye = [0.0, 1.0, 3.0]
fov = 45.0
[film]
width = 32
height = 24
[render]
spp = 1
[[lights]]
type = "point"
position = [2.0, 3.0, 2.0]
intensity = [10.0, 10.0, 10.0]
[[objects]]
shape = "sphere"
subdivisions = 2
"""


def run(args, cwd, capsys):
    old = os.getcwd()
    os.chdir(cwd)
    try:
        code = main([str(a) for a in args])
    finally:
        os.chdir(old)
    out = capsys.readouterr()
    return code, out.out, out.err


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_render_writes_the_exr_named_after_the_scene(tmp_path, capsys):
    p = write(tmp_path, GOOD, "ball.toml")
    code, out, err = run(["render", p], tmp_path, capsys)
    assert code == 0, err
    pixels, names = image.read(tmp_path / "ball.exr")
    assert pixels.shape == (24, 32, 5) and names == ["R", "G", "B", "A", "Z"]
    assert pixels[..., 3].max() == 1 and pixels[..., 0].max() > 0
    last = out.strip().splitlines()[-1]
    assert last.startswith("wrote ball.exr (32x24, 1 spp") and "compile" in last and " run " in last


def test_options_override_the_file_and_png_is_a_preview(tmp_path, capsys):
    p = write(tmp_path, GOOD)
    code, out, err = run(["render", p, "-o", "a.png", "--width", "20", "--height", "10", "--spp", "4"],
                         tmp_path, capsys)
    assert code == 0, err
    pixels, names = image.read(tmp_path / "a.png")
    assert pixels.shape == (10, 20, 3)
    code, _, _ = run(["render", p, "-o", "b.exr", "--aov", "normal,uv"], tmp_path, capsys)
    _, names = image.read(tmp_path / "b.exr")
    assert {"N.X", "N.Y", "N.Z", "uv.U", "uv.V"} <= set(names)


OBJ_NAN = "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n"
OBJ_EMPTY = "v 0 0 0\nv 1 0 0\n"

BAD = {
    "missing scene": (None, [], "scene file not found"),
    "toml syntax": ("[camera]\nfov = = 3\n", [], "TOML syntax error"),
    "toml syntax line": ("[camera]\nfov = 40\n\nnear = [1,\n", [], "line"),
    "unknown key": ("[camera]\nfvo = 40\n", [], "unknown key 'fvo' (did you mean 'fov'?)"),
    "unknown table": ("[camra]\n", [], "unknown key 'camra' (did you mean 'camera'?)"),
    "wrong type": ("[camera]\nfov = \"wide\"\n", [], "[camera] fov: expected a number"),
    "spp zero": ("[render]\nspp = 0\n", [], "spp: must be between 1 and 4096"),
    "spp option": (GOOD, ["--spp", "0"], "--spp: must be between 1 and 4096"),
    "spp no pattern": ("[render]\nspp = 3\n", [], "no sample pattern for 3"),
    "fov high": ("[camera]\nfov = 180\n", [], "fov: must be < 180"),
    "fov zero": ("[camera]\nfov = 0\n", [], "fov: must be > 0"),
    "near zero": ("[camera]\nnear = 0.0\n", [], "near: must be > 0"),
    "near past far": ("[camera]\nnear = 5.0\nfar = 1.0\n", [], "near (5) must be less than far (1)"),
    "up parallel": ("[camera]\neye = [0, 3, 0]\nup = [0, 1, 0]\n", [], "parallel to the viewing direction"),
    "zero size": ("[[objects]]\nshape = \"plane\"\nsize = 0.0\n", [], "objects[0].size: must be > 0"),
    "negative radius": ("[[objects]]\nshape = \"sphere\"\nradius = -1\n", [], "objects[0].radius: must be > 0"),
    "unknown shape": ("[[objects]]\nshape = \"teapot\"\n", [], "unknown value 'teapot'"),
    "shape and mesh": ("[[objects]]\nshape = \"sphere\"\nmesh = \"a.obj\"\n", [], "exactly one of 'shape'"),
    "unknown light": ("[[lights]]\ntype = \"spot\"\n", [], "unknown light type 'spot'"),
    "light missing key": ("[[lights]]\ntype = \"point\"\n", [], "a point light needs 'position'"),
    "nan in toml": ("[camera]\nfov = nan\n", [], "must be finite"),
    "missing mesh": ("[[objects]]\nmesh = \"nope.obj\"\n", [], "mesh file not found"),
    "nan vertices": ("[[objects]]\nmesh = \"bad.obj\"\n", [], "vertices are NaN or Inf"),
    "empty mesh": ("[[objects]]\nmesh = \"empty.obj\"\n", [], "the mesh is empty"),
    "unknown backend": ("[render]\nbackend = \"metal\"\n", [], "unknown value 'metal'"),
    "unknown backend option": (GOOD, ["--backend", "vulkan"], "Invalid value for '--backend': 'vulkan' is not one of"),
    "unknown shading option": (GOOD, ["--shading", "glossy"], "Invalid value for '--shading'"),
    "missing output folder": (GOOD, ["-o", "nope/x.exr"], "nope: the output folder does not exist"),
    "bad output type": (GOOD, ["-o", "x.jpg"], "use .exr or .png"),
    "unknown aov": (GOOD, ["--aov", "albedo"], "unknown AOV 'albedo'"),
    "unknown option": (GOOD, ["--bogus"], "No such option"),
    "nul in texture": ('[[objects]]\nshape = "plane"\n[objects.material]\ntexture = "a\\u0000b.png"\n', [],
                       "objects[0].material.texture: holds a NUL character"),
    "nul in mesh": ('[[objects]]\nmesh = "a\\u0000b.obj"\n', [], "objects[0].mesh: holds a NUL character"),
    "nul in shader": ('[render]\nshader = "m\\u0000:f"\n', [], "shader: holds a NUL character"),
    "texture is a folder": ('[[objects]]\nshape = "plane"\n[objects.material]\ntexture = "."\n', [],
                            "objects[0].material.texture: is a folder, not a file"),
    "mesh is a device": ('[[objects]]\nmesh = "/dev/zero"\n', [], "objects[0].mesh: is not a regular file"),
    "mesh is a folder": ('[[objects]]\nmesh = ".."\n', [], "objects[0].mesh: is a folder, not a file"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_exit_2_and_no_file(case, tmp_path, capsys):
    text, extra, message = BAD[case]
    (tmp_path / "bad.obj").write_text(OBJ_NAN)
    (tmp_path / "empty.obj").write_text(OBJ_EMPTY)
    scene = write(tmp_path, text) if text is not None else tmp_path / "missing.toml"
    before = set(os.listdir(tmp_path))
    code, out, err = run(["render", scene, *extra], tmp_path, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert message in lines[0]
    assert "Traceback" not in err
    if case not in ("unknown option", "unknown aov", "bad output type", "unknown backend option",
                    "unknown shading option", "missing output folder"):     # those are the command line's
        assert str(scene) in lines[0], "the message must name the file"
    assert set(os.listdir(tmp_path)) == before, "a file was left behind"


def test_the_output_is_checked_before_the_render_starts(tmp_path, capsys, monkeypatch):
    """A missing output folder, or an output that is a folder, is said before any time is spent."""
    from raster import pipeline
    def render(*a, **k):
        raise AssertionError("the render started before the output was checked")
    monkeypatch.setattr(pipeline, "render", render)
    p = write(tmp_path, GOOD)
    (tmp_path / "folder.exr").mkdir()
    for out, message in (("nope/x.exr", "the output folder does not exist"),
                         ("folder.exr", "is a directory"), ("s.toml/x.exr", "is not a folder")):
        code, _, err = run(["render", p, "-o", out, "--spp", "16"], tmp_path, capsys)
        assert code == 2 and message in err and "internal error" not in err, err


def test_cuda_without_a_gpu_is_a_clear_error(tmp_path, capsys):
    import drjit as dr
    if dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("this machine has a GPU: the cuda backend runs")
    p = write(tmp_path, GOOD)
    code, _, err = run(["render", p, "--backend", "cuda"], tmp_path, capsys)
    assert code == 2 and "needs an NVIDIA GPU" in err and not (tmp_path / "s.exr").exists()


def test_every_command_has_help(capsys):
    from cli.main import app
    listed = [["--help"], ["render", "--help"], ["info", "--help"], ["compare", "--help"], ["validate", "--help"],
              ["reference", "--help"], ["reference", "build", "--help"], ["reference", "check", "--help"],
              ["reference", "samplers", "--help"],
              ["sweep", "--help"], ["bench", "--help"], ["power", "--help"], ["false-failures", "--help"],
              ["suite", "--help"], ["suite", "export", "--help"], ["suite", "run", "--help"],
              ["mistakes", "--help"]]
    assert {a[0] for a in listed[1:]} == set(app.commands)       # a new command is added here too
    for args in listed:
        assert main(args) == 0
        out = capsys.readouterr().out
        assert "Usage:" in out and len(out.splitlines()) > 4, args
    assert main(["render", "--help"]) == 0
    out = capsys.readouterr().out
    for opt in ("--output", "--width", "--height", "--spp", "--shading", "--backend", "--aov"):
        assert opt in out


def test_console_script_exits_2_without_traceback(tmp_path):
    exe = Path(sys.executable).parent / "raster"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "cli.main"]
    r = subprocess.run(cmd + ["render", str(tmp_path / "none.toml")], capture_output=True, text=True,
                       cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "scene file not found" in r.stderr


QUICK = ("import atexit, sys; atexit.register(lambda: print('teardown', flush=True)); "
         "sys.argv[0] = 'raster'; import cli.main; cli.main.run()")


def test_a_render_process_ends_without_the_teardown_its_output_whole(tmp_path):
    """After a render the process ends at once (no Python teardown: an atexit handler does not run),
    with its last line printed through a pipe, its image whole, and Dr.Jit's kernel cache written;
    a failed command still exits the usual way (the handler runs)."""
    import OpenImageIO as oiio
    scene = write(tmp_path, GOOD)
    env = dict(os.environ, PYTHONPATH=str(ROOT), HOME=str(tmp_path / "home"))
    for k in ("DRJIT_CACHE_DIR", "PYTHONUNBUFFERED"):     # a piped stdout is then block-buffered
        env.pop(k, None)
    r = subprocess.run([sys.executable, "-c", QUICK, "render", str(scene), "-o", "o.exr"], cwd=tmp_path,
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("wrote o.exr (32x24") and "teardown" not in r.stdout
    buf = oiio.ImageBuf(str(tmp_path / "o.exr"))
    assert buf.spec().channelnames == ("R", "G", "B", "A", "Z") and buf.get_pixels().shape == (24, 32, 5)
    assert any(p.is_file() for p in (tmp_path / "home" / ".drjit").rglob("*"))
    r = subprocess.run([sys.executable, "-c", QUICK, "render", str(tmp_path / "none.toml")], cwd=tmp_path,
                       capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "teardown" in r.stdout and "scene file not found" in r.stderr


def test_a_bug_is_one_line_and_exit_70(tmp_path, capsys, monkeypatch):
    """The last line of defence: an unexpected exception is a bug, reported in one line with exit code
    70 (EX_SOFTWARE), and its traceback only with RASTER_DEBUG=1; nothing is written."""
    from raster import pipeline
    def broken(*a, **k):
        raise ZeroDivisionError("float division\nby zero")
    monkeypatch.setattr(pipeline, "render", broken)
    monkeypatch.delenv("RASTER_DEBUG", raising=False)
    scene = write(tmp_path, GOOD)
    code, out, err = run(["render", scene], tmp_path, capsys)
    assert code == 70
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("raster: internal error: ZeroDivisionError: float division by zero")
    assert "this is a bug" in lines[0] and "report" in lines[0] and "RASTER_DEBUG=1" in lines[0]
    assert sorted(os.listdir(tmp_path)) == ["s.toml"]
    monkeypatch.setenv("RASTER_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        run(["render", scene], tmp_path, capsys)


SLOW_SHADER = '''
import time
def shade(frag, mat, lights):
    time.sleep(60)              # runs while the kernel is traced: the render is "in progress" for a minute
    return frag.normal
'''


def _raster(args, cwd, **kw):
    return subprocess.Popen([sys.executable, "-m", "cli.main", *map(str, args)], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), **kw)


def _run_patched(setup: str, args, cwd, timeout: float = 120, console_script: bool = False):
    """`raster ARGS` through cli.main.run (or, with ``console_script``, the console script's cli.run)
    in a fresh interpreter, after the Python lines ``setup`` (which patch what the test needs)."""
    entry = "import cli\ncli.run()" if console_script else "from cli.main import run\nrun()"
    prog = f"{setup}\nimport sys\nsys.argv = ['raster', *{[str(a) for a in args]!r}]\n{entry}\n"
    return subprocess.run([sys.executable, "-c", prog], cwd=cwd, capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=timeout)


def _stop_line(sig: str) -> str:
    """The one line a command stopped by ``sig`` prints (cli.main._stopped)."""
    return "raster: terminated (SIGTERM)" if sig == "SIGTERM" else "raster: interrupted"


def _mapped(pid: int, name: str) -> bool:
    try:
        return name in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc to see the imports under way")
@pytest.mark.parametrize("launch", ["console script", "python -m"])
@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_during_the_imports_is_one_line(launch, sig, code, tmp_path):
    """Ctrl-C (or SIGTERM) while the command line is still importing (numpy's extension is loaded
    then, before Dr.Jit's): one line and 130 (143), not a traceback from inside an import or a death
    by the signal, and no output. Sent once numpy's extension appears in the process's memory map."""
    import signal
    import time
    exe = Path(sys.executable).parent / "raster"
    if launch == "console script" and not exe.exists():
        pytest.skip("the console script is not installed")
    cmd = [str(exe)] if launch == "console script" else [sys.executable, "-m", "cli.main"]
    scene = write(tmp_path, GOOD)
    p = subprocess.Popen(cmd + ["render", str(scene), "-o", str(tmp_path / "o.exr")], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    t0 = time.monotonic()
    while not _mapped(p.pid, "_multiarray_umath") and p.poll() is None and time.monotonic() - t0 < 60:
        time.sleep(0.0005)
    assert not _mapped(p.pid, "drjit"), "too late: the imports were over"
    p.send_signal(getattr(signal, sig))
    out, err = p.communicate(timeout=120)
    assert p.returncode == code, err
    assert "Traceback" not in err and err.strip().splitlines() == [_stop_line(sig)], err
    assert not (tmp_path / "o.exr").exists()


@pytest.mark.slow
@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_during_render_leaves_nothing_behind(sig, code, tmp_path):
    """A real signal to a rendering process: it stops with 130 (Ctrl-C) or 143 (SIGTERM), one line,
    and the previous output, the only file there, is untouched; no temporary is left."""
    import signal
    import time
    (tmp_path / "slow.py").write_text(SLOW_SHADER)
    scene = write(tmp_path, GOOD.replace("spp = 1", 'spp = 1\nshader = "slow:shade"'))
    (tmp_path / "o.exr").write_bytes(b"the previous render")
    before = sorted(os.listdir(tmp_path))
    p = _raster(["render", scene, "-o", tmp_path / "o.exr"], tmp_path)
    time.sleep(3.0)                                          # past the imports, inside the render
    assert p.poll() is None, p.communicate()
    p.send_signal(getattr(signal, sig))
    out, err = p.communicate(timeout=60)
    assert p.returncode == code, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert sorted(os.listdir(tmp_path)) == before
    assert (tmp_path / "o.exr").read_bytes() == b"the previous render"


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_keeps_the_previous_output(tmp_path):
    """RLIMIT_FSIZE stands for a full disk: the write fails with a message (exit 2), the previous
    output stays as it was and no temporary is left."""
    import resource
    scene = write(tmp_path, GOOD.replace("width = 32", "width = 256").replace("height = 24", "height = 256"))
    (tmp_path / "o.exr").write_bytes(b"the previous render")
    limit = lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
    p = _raster(["render", scene, "-o", tmp_path / "o.exr"], tmp_path, preexec_fn=limit)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 2, err
    assert len(err.strip().splitlines()) == 1 and "cannot write the image" in err, err
    assert (tmp_path / "o.exr").read_bytes() == b"the previous render"
    assert sorted(os.listdir(tmp_path)) == ["o.exr", "s.toml"]


@pytest.mark.slow
def test_two_renders_to_one_output_leave_one_complete_image(tmp_path):
    scene = write(tmp_path, GOOD.replace("width = 32", "width = 128").replace("height = 24", "height = 96"))
    ps = [_raster(["render", scene, "-o", tmp_path / "o.exr"], tmp_path) for _ in range(2)]
    for p in ps:
        p.communicate(timeout=120)
        assert p.returncode == 0
    px, names = image.read(tmp_path / "o.exr")
    assert px.shape == (96, 128, 5) and names[:5] == ["R", "G", "B", "A", "Z"]
    assert sorted(os.listdir(tmp_path)) == ["o.exr", "s.toml"]


@pytest.mark.slow
@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_during_reference_build_leaves_the_store_as_it_was(sig, code, tmp_path):
    """The store holds a reference once its EXR and then its manifest are written, each atomically:
    a signal while Mitsuba renders leaves the store as it was (here: empty), one line."""
    import signal
    import time
    text = (ROOT / "scenes" / "checks" / "checkerboard.toml").read_text()
    text = text.replace('texture = "../assets/checker.png"', f'texture = "{ROOT / "scenes" / "assets" / "checker.png"}"')
    text = text.replace("width = 96", "width = 384").replace("height = 72", "height = 288")
    text = text.replace("spp = 64\nbatches = 64", "spp = 1024\nbatches = 64")     # a minute or more of Mitsuba
    scene = write(tmp_path, text, "check.toml")
    store = tmp_path / "store"
    p = _raster(["reference", "build", "--store", store, scene], tmp_path)
    time.sleep(6.0)
    assert p.poll() is None, p.communicate()
    p.send_signal(getattr(signal, sig))
    out, err = p.communicate(timeout=120)
    assert p.returncode == code, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("raster: "), err
    assert not store.exists() or sorted(os.listdir(store)) == []


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_during_validate_writes_no_report(sig, tmp_path):
    """validate writes its report when every check is judged: stopped before, it leaves no report
    folder and no temporary, with one line and 130 or 143."""
    import signal
    import time
    p = _raster(["validate", "--report", tmp_path / "report"], tmp_path)
    time.sleep(5.0)
    assert p.poll() is None, p.communicate()
    p.send_signal(getattr(signal, sig))
    out, err = p.communicate(timeout=120)
    assert p.returncode == {"SIGINT": 130, "SIGTERM": 143}[sig], err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("raster: "), err
    assert os.listdir(tmp_path) == []


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_signal_during_sweep_keeps_complete_files_only(sig, tmp_path):
    """sweep keeps the rows finished before a signal: its CSV, JSON and plot are then whole (each
    written to a temporary and renamed), or not there at all; nothing half-written is left."""
    import json
    import signal
    import time
    scene = write(tmp_path, GOOD.replace("width = 32", "width = 128").replace("height = 24", "height = 96")
                  + "[reference]\nspp = 64\nbatches = 4\n")
    p = _raster(["sweep", scene, "--out", tmp_path / "sweep", "--axis", "spp=1,4,16,64", "--axis", "tessellation",
                 "--axis", "shading", "--repeats", "20", "--mitsuba-spp", "1,4,16,64,256,1024"], tmp_path)
    time.sleep(8.0)                                          # past the reference, some rows done
    if p.poll() is not None:
        pytest.skip(f"the sweep finished before the signal ({p.returncode})")
    p.send_signal(getattr(signal, sig))
    out, err = p.communicate(timeout=180)
    assert p.returncode in (2, 130, 143), err                  # 2: stopped before any row was finished
    assert "Traceback" not in err, err
    folder = tmp_path / "sweep"
    files = sorted(os.listdir(folder)) if folder.exists() else []
    assert not [f for f in files if f.startswith(".")], files
    for cached in [f for f in files if f.startswith("reference-")]:
        np.load(folder / cached)                             # the converged reference it caches, whole
    files = [f for f in files if not f.startswith("reference-")]
    if files:
        assert files == ["sweep.csv", "sweep.json", "sweep.png"]
        json.loads((folder / "sweep.json").read_text())
        assert (folder / "sweep.csv").read_text().count("\n") >= 2


@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_a_library_swallows_is_still_reported_as_the_signal(sig, code, tmp_path):
    """A library may catch the signal's exception and fail its own way (trimesh keeps a
    KeyboardInterrupt raised during its import, then fails with a TypeError; a SIGINT during
    validate once ended in "internal error" and 70): the signal, not a bug, stopped the command."""
    scene = write(tmp_path, GOOD)
    setup = f"""
import os, signal, sys
import raster.pipeline
def render(*args, **kwargs):
    try:
        signal.raise_signal(signal.{sig})
    except BaseException as e:                 # as trimesh's optional imports do
        kept = e
    raise TypeError("unsupported operand type(s) for |: 'ExceptionWrapper' and 'NoneType'")
raster.pipeline.render = render
"""
    p = _run_patched(setup, ["render", scene, "-o", tmp_path / "out.exr"], tmp_path)
    assert p.returncode == code, p.stderr
    assert p.stderr.strip().splitlines()[-1] == _stop_line(sig), p.stderr
    assert not (tmp_path / "out.exr").exists()


@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_stopped_command_ends_without_the_teardown(sig, code, tmp_path):
    """Once a signal has stopped a command and its line is printed, the process ends with 130 (143)
    at once: nothing in Python's teardown (here an atexit hook that dies by SIGINT, as a stopped
    validate once did in CI after its line) can turn the exit status into a death by a signal."""
    scene = write(tmp_path, GOOD)
    setup = f"""
import atexit, os, signal, sys
def die():
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.raise_signal(signal.SIGINT)
atexit.register(die)
import raster.pipeline
def render(*args, **kwargs):
    signal.raise_signal(signal.{sig})
raster.pipeline.render = render
"""
    p = _run_patched(setup, ["render", scene, "-o", tmp_path / "out.exr"], tmp_path)
    assert p.returncode == code, p.stderr
    assert p.stderr.strip().splitlines() == [_stop_line(sig)], p.stderr
    assert not (tmp_path / "out.exr").exists()


@pytest.mark.parametrize("where", ["load", "creation.icosphere"])
@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_inside_trimesh_is_not_swallowed(where, sig, code, tmp_path):
    """trimesh catches BaseException in many places (its import, its loaders): a signal that arrives
    while it runs is held until it returns, then stops the command (130, 143), one line and no
    image, and before the render goes on to rasterize. Here trimesh's function gets the signal inside
    a try/except BaseException, as trimesh's own code would, and carries on; a validate in CI once
    ran on after such a Ctrl-C and exited 0."""
    text = GOOD
    if where == "load":
        (tmp_path / "t.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
        text = GOOD.replace('shape = "sphere"\nsubdivisions = 2\n', 'mesh = "t.obj"\n')
    scene = write(tmp_path, text)
    module, name = ("trimesh", where) if "." not in where else ("trimesh." + where.split(".")[0], where.split(".")[1])
    setup = f"""
import importlib, os, signal, sys
from raster import geometry, rasterize
rasterize_run = rasterize.run
def rasterized(*args, **kwargs):
    print("rasterized", flush=True)
    return rasterize_run(*args, **kwargs)
rasterize.run = rasterized
m = importlib.import_module({module!r})
original = getattr(m, {name!r})
def patched(*args, **kwargs):
    try:
        signal.raise_signal(signal.{sig})
    except BaseException:                      # as trimesh's code does
        pass
    return original(*args, **kwargs)
setattr(m, {name!r}, patched)
"""
    p = _run_patched(setup, ["render", scene, "-o", tmp_path / "out.exr"], tmp_path)
    assert p.returncode == code, p.stderr
    assert p.stderr.strip().splitlines() == [_stop_line(sig)], p.stderr
    assert not (tmp_path / "out.exr").exists()
    # stopped as trimesh returned, not only by the check before the image is written
    assert "rasterized" not in p.stdout, p.stdout


@pytest.mark.parametrize("command", ["render", "validate"])
@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_a_library_swallowed_stops_the_command_before_its_output(command, sig, code, tmp_path):
    """A signal whose exception some library caught and dropped, the command running on to its end,
    still stops it before it writes its image (render) or its report (validate): 130 or 143, one
    line, nothing written."""
    scene = write(tmp_path, GOOD)
    target = ("raster.pipeline", "render") if command == "render" else ("references.validate", "run")
    argv = ["render", str(scene), "-o", str(tmp_path / "out.exr")] if command == "render" else \
        ["validate", str(ROOT / "scenes" / "checks" / "checkerboard.toml"), "--report", str(tmp_path / "report")]
    setup = f"""
import importlib, os, signal, sys
m = importlib.import_module({target[0]!r})
original = getattr(m, {target[1]!r})
def patched(*args, **kwargs):
    out = original(*args, **kwargs)
    try:
        signal.raise_signal(signal.{sig})
    except BaseException:                      # a library that drops it
        pass
    return out
setattr(m, {target[1]!r}, patched)
"""
    p = _run_patched(setup, argv, tmp_path, timeout=300)
    assert p.returncode == code, p.stderr
    assert "Traceback" not in p.stderr and p.stderr.strip().splitlines()[-1] == _stop_line(sig), p.stderr
    assert not (tmp_path / "out.exr").exists() and not (tmp_path / "report").exists()


@pytest.mark.parametrize("command", ["render", "info"])
def test_the_console_script_collects_no_cycles_while_it_imports(command, tmp_path):
    """The console script (cli.run) pauses the cyclic collector for its imports, then freezes what
    they made and resumes it; `raster render`, one frame and then the end of the process, keeps it
    paused: no collection at all (there were 114, 25-45 ms of a cold start). Any other command (a
    sweep, the fuzzer: long runs that make garbage) runs with the collector on. (An exit through
    Python's teardown unfreezes and resumes it first: test_a_full_disk_is_one_line_... fails
    with nanobind's leak report otherwise.)"""
    scene = write(tmp_path, GOOD)
    args = ["render", scene, "-o", tmp_path / "out.exr"] if command == "render" else ["info", scene]
    setup = """
import gc, os, sys
n = [0]
gc.callbacks.append(lambda phase, info: n.__setitem__(0, n[0] + (phase == "start")))
state = lambda: f"collections={n[0]} enabled={gc.isenabled()} frozen={gc.get_freeze_count() > 0}"
import raster.scene
load = raster.scene.load
def loading(*args):
    print("loading:", state(), flush=True)
    return load(*args)
raster.scene.load = loading
quick = os._exit
os._exit = lambda code: (print("exit:", state(), flush=True), quick(code))
n[0] = 0                    # (the patch's own imports ran before)
"""
    p = _run_patched(setup, args, tmp_path, console_script=True)
    assert p.returncode == 0, p.stderr
    lines = [line for line in p.stdout.splitlines() if line.startswith(("loading:", "exit:"))]
    if command == "render":
        assert (tmp_path / "out.exr").exists()
        assert lines == ["loading: collections=0 enabled=False frozen=True",
                         "exit: collections=0 enabled=False frozen=True"], p.stdout
    else:
        assert len(lines) == 1 and lines[0].startswith("loading:") and lines[0].endswith("enabled=True frozen=True"), p.stdout


def test_only_a_one_command_process_renders_with_fast_gathers_everywhere(tmp_path, capsys):
    """raster render as its process's one command (run) compiles every kernel of a small render with
    fast gathers (backend.ONE_RENDER_SAMPLES); main called in a process that goes on rendering (a
    test, a script) keeps the usual targets, whose pixels' kernels run faster frame after frame."""
    from raster import backend, pipeline
    scene = write(tmp_path, GOOD)
    setup = """
from raster import backend, pipeline
original = pipeline.render
def render(*args, **kwargs):
    print("everywhere:", bool(backend._EVERYWHERE), flush=True)
    return original(*args, **kwargs)
pipeline.render = render
"""
    p = _run_patched(setup, ["render", scene, "-o", tmp_path / "out.exr"], tmp_path)
    assert p.returncode == 0 and "everywhere: True" in p.stdout, p.stdout + p.stderr
    seen = []
    original = pipeline.render
    pipeline.render = lambda *a, **k: (seen.append(bool(backend._EVERYWHERE)), original(*a, **k))[1]
    try:
        assert run(["render", scene, "-o", tmp_path / "again.exr"], tmp_path, capsys)[0] == 0
    finally:
        pipeline.render = original
    assert seen == [False] and not backend._EVERYWHERE


OLD_SHADER = '''
import drjit as dr

def shade(frag, mat, lights):
    out = dr.zeros(type(frag.position), dr.width(frag.depth))
    for position, intensity in lights.%s:          # the shader interface before 0.2.0
        out += mat.kd
    return out
'''


@pytest.mark.parametrize("name, message", [
    ("point", "lights.point was removed in 0.2.0: `for l, E in incident(frag, lights)`"),
    ("directional", "lights.directional was removed in 0.2.0"),
    ("sources", "Lights has no 'sources'")])
def test_a_shader_written_to_a_name_the_interface_lacks_is_one_line_and_exit_2(tmp_path, capsys, name, message):
    """A user shader reading a removed name (lights.point, gone in 0.2.0) or one that never existed:
    exit 2 and one line naming it and docs/api.md, not an internal error (exit 70); no output file."""
    (tmp_path / "old.py").write_text(OLD_SHADER % name)
    scene = write(tmp_path, GOOD.replace("spp = 1", 'spp = 1\nshader = "old:shade"'))
    code, out, err = run(["render", scene, "-o", tmp_path / "o.exr"], tmp_path, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert message in err and "docs/api.md" in err and "old:shade" in err, err
    assert not (tmp_path / "o.exr").exists()


def test_an_attribute_error_inside_a_shader_of_its_own_making_is_named_at_its_line(tmp_path, capsys):
    """A name the interface lacks gets its replacement's hint; the shader's own AttributeError (here on
    a list) is the user's error too (issue 36): exit 2 at the shader's file and line, without the
    interface's hint."""
    (tmp_path / "bad.py").write_text("def shade(frag, mat, lights):\n    return [].nothing\n")
    scene = write(tmp_path, GOOD.replace("spp = 1", 'spp = 1\nshader = "bad:shade"'))
    code, _, err = run(["render", scene, "-o", tmp_path / "o.exr"], tmp_path, capsys)
    assert code == 2 and "bad.py:2:" in err and "AttributeError" in err and "docs/api.md" not in err, err
    assert len(err.strip().splitlines()) == 1, err
