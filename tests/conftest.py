"""Shared helpers: scenes built in Python, and the screen <-> world map of a canonical camera; the
suite's two tiers and its platform skips (tests/README.md).

Tiers: ``pytest`` runs the quick tier, every test not marked ``slow``; ``pytest -m slow`` runs the
rest of the full tier, ``pytest --full`` both (CI: the quick tier, then ``-m slow``). A slow test is
the full-size or full-count complement of a quick one (the fuzz's seeds 200..9,999 beside the quick
tier's 0..199), never a copy of it, so the two runs together test each case once.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from raster import geometry, pipeline, scene


# A platform skip, whatever test or fixture raised it, is reported once per cause, naming what
# enables it: (a word of the skip's reason, the one line said for all of them).
PLATFORM = [("no cuda", "needs the cuda backend: an NVIDIA GPU and its driver (drjit.cuda)"),
            ("moderngl", "needs moderngl and Mesa's EGL: bash setup.sh --bench"),
            ("no opengl", "needs moderngl and Mesa's EGL: bash setup.sh --bench"),
            ("no egl", "needs moderngl and Mesa's EGL: bash setup.sh --bench"),
            ("playwright", "needs playwright and chromium: bash setup.sh --browser"),
            ("no chromium", "needs playwright and chromium: bash setup.sh --browser")]


def pytest_addoption(parser):
    parser.addoption("--full", action="store_true",
                     help="the full tier: the quick tier and every test marked slow (tests/README.md)")


def pytest_collection_modifyitems(config, items):
    """The quick tier by default: tests marked slow are deselected unless -m, --full or a test's
    node id (path::name) asks for them."""
    if config.getoption("--full") or config.option.markexpr or any("::" in str(a) for a in config.args):
        return
    slow = [i for i in items if i.get_closest_marker("slow")]
    if slow:
        config.hook.pytest_deselected(items=slow)
        items[:] = [i for i in items if not i.get_closest_marker("slow")]
        config._raster_slow = len(slow)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    rep = (yield).get_result()
    if rep.skipped and isinstance(rep.longrepr, tuple) and len(rep.longrepr) == 3:
        reason = str(rep.longrepr[2]).lower()
        for word, line in PLATFORM:
            if word in reason:
                rep.longrepr = ("platform", None, line)      # -ra then counts them on one line
                break


def pytest_terminal_summary(terminalreporter, config):
    n = getattr(config, "_raster_slow", 0)
    if n:
        terminalreporter.write_line(f"quick tier: {n} slow tests of the full tier not run "
                                    f"(.venv/bin/python -m pytest -q -m slow runs them)")


# The backend scenes are built for: each_backend (below) sets it per test.
BACKEND = {"name": "llvm"}


def _has(name: str) -> bool:
    import drjit as dr
    return dr.has_backend(dr.JitBackend.CUDA if name == "cuda" else dr.JitBackend.LLVM)


@pytest.fixture(params=["llvm", "cuda"])
def each_backend(request):
    """Run a test on every backend (cuda where this machine has a GPU and driver): modules opt in
    with ``pytestmark = pytest.mark.usefixtures("each_backend")``; their scenes get the backend."""
    if not _has(request.param):
        pytest.skip(f"no {request.param} backend on this machine")   # one summary line (PLATFORM)
    BACKEND["name"] = request.param
    yield request.param
    BACKEND["name"] = "llvm"


def make_scene(objects=(), lights=None, **tables) -> scene.Scene:
    """A Scene from TOML-like dicts. ``objects`` items may carry 'data': a geometry.Mesh."""
    objs, datas = [], []
    for o in objects:
        o = dict(o)
        datas.append(o.pop("data", None))
        if datas[-1] is not None:
            o.setdefault("shape", "plane")       # placeholder, replaced by the arrays
        objs.append(o)
    doc = {k: v for k, v in tables.items()}
    if BACKEND["name"] != "llvm":
        doc["render"] = {"backend": BACKEND["name"], **doc.get("render", {})}
    doc["objects"] = objs
    doc["lights"] = list(lights) if lights is not None else [{"type": "ambient", "intensity": [1, 1, 1]}]
    sc = scene.parse(doc, "test")
    for o, d in zip(sc.objects, datas):
        o.data = d
    return sc


# The canonical camera: at the origin looking down -z with a 90 degree field of view, so that
# on the plane z = -1 the world point (x, y) sits at NDC (x, y) of a square film.
CANON = {"eye": [0.0, 0.0, 0.0], "target": [0.0, 0.0, -1.0], "up": [0.0, 1.0, 0.0], "fov": 90.0,
         "near": 0.1, "far": 100.0}


def sphere_scene(width: int, subdivisions: int, **render) -> scene.Scene:
    """The memory tests' scene: a Blinn-Phong sphere under a point and an ambient light, width^2 pixels."""
    return make_scene([{"shape": "sphere", "subdivisions": subdivisions, "material": {"ks": 0.5}}],
                      lights=[{"type": "point", "position": [2, 2, 2]}, {"type": "ambient"}],
                      film={"width": width, "height": width}, render=render)


def render_peak(sc: scene.Scene, precision: str = "single", aovs=()) -> tuple[int, geometry.Mesh]:
    """(bytes, mesh): Dr.Jit's watermark of a warm render of ``sc`` on llvm, over what the process
    kept alive before it, and the scene's first mesh. The malloc cache is flushed first (else the
    watermark counts freed blocks), and the mesh is uploaded again, as a first render does. Every
    triangle is drawn, the back faces a closed mesh hides included (the render skips them:
    geometry.hidden_back_faces): the worst case, which the guard's estimate must bound."""
    import drjit as dr
    from raster import backend
    T = backend.get("llvm", precision)
    skip, geometry.SKIP_HIDDEN_BACKS = geometry.SKIP_HIDDEN_BACKS, False
    try:
        pipeline.render(sc, aovs=aovs)
        m = geometry.object_mesh(sc.objects[0])
        m.__dict__["_device"].clear()
        dr.sync_thread()
        dr.flush_malloc_cache()
        dr.detail.malloc_clear_statistics()
        baseline = dr.detail.malloc_watermark(T.backend)
        pipeline.render(sc, aovs=aovs)
        return dr.detail.malloc_watermark(T.backend) - baseline, m
    finally:
        geometry.SKIP_HIDDEN_BACKS = skip


@pytest.fixture
def tiny_store(tmp_path, monkeypatch):
    """A store in tmp_path (RASTER_STORE) and a tiny check scene beside it: 12 x 10, one point light,
    a sphere of one subdivision, its reference 4 spp x 8 batches."""
    monkeypatch.setenv("RASTER_STORE", str(tmp_path / "store"))
    src = tmp_path / "tiny.toml"
    src.write_text('[film]\nwidth = 12\nheight = 10\n[render]\nspp = 16\n[[lights]]\ntype = "point"\n'
                   'position = [1, 2, 3]\n[[objects]]\nshape = "sphere"\nsubdivisions = 1\n'
                   '[reference]\nspp = 4\nbatches = 8\n[check]\nkind = "image"\n')
    return src


def screen_to_world(sx, sy, n: int, depth: float = 1.0):
    """World point at view depth ``depth`` seen at screen position (sx, sy) of an n x n film."""
    x = (2.0 * np.asarray(sx, float) / n - 1.0) * depth
    y = (1.0 - 2.0 * np.asarray(sy, float) / n) * depth
    return np.stack([x, y, np.full_like(x, -depth)], -1)


def flat_mesh(screen_tris, n: int, depth=1.0) -> geometry.Mesh:
    """Triangles given in screen coordinates (T, 3, 2), placed at view depth ``depth`` (one, or one
    per vertex: (T, 3), tilting them)."""
    t = np.asarray(screen_tris, float).reshape(-1, 3, 2)
    pos = screen_to_world(t[..., 0], t[..., 1], n, np.broadcast_to(np.asarray(depth, float), t.shape[:2])).reshape(-1, 3)
    faces = np.arange(len(pos)).reshape(-1, 3)
    return geometry.from_arrays(pos, faces, normals=np.tile([0.0, 0.0, 1.0], (len(pos), 1)))


def canon_scene(objects, n=64, spp=1, **render):
    return make_scene(objects, camera=dict(CANON), film={"width": n, "height": n},
                      render={"spp": spp, **render})


@pytest.fixture
def render():
    return pipeline.render


def camera_rays(cam: dict, width: int, height: int):
    """(eye, d): the camera's rays through the pixel centres, d scaled so that d . forward = 1.

    Built from the lecture's look-at definition, independently of raster.vertex.
    """
    eye, target = np.asarray(cam["eye"], float), np.asarray(cam["target"], float)
    up = np.asarray(cam.get("up", [0.0, 1.0, 0.0]), float)
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, up); r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = math.tan(math.radians(cam["fov"]) / 2)
    x = ((np.arange(width) + 0.5) * 2 / width - 1) * t * width / height
    y = (1 - (np.arange(height) + 0.5) * 2 / height) * t
    X, Y = np.meshgrid(x, y)
    return eye, f + X[..., None] * r + Y[..., None] * u


def plane_hits(cam: dict, width: int, height: int, point, normal):
    """World points where the pixel-centre rays meet the plane (point, normal); NaN where they miss."""
    eye, d = camera_rays(cam, width, height)
    normal = np.asarray(normal, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((np.asarray(point, float) - eye) @ normal) / (d @ normal)
    s = np.where(s > 0, s, np.nan)
    return eye + s[..., None] * d
