"""The one-off measurements behind docs/performance.md, as commands anyone can rerun.

    python -m bench.experiments frame "full-screen quad|sphere 81,920" [--size 512|1024|1080p|WxH] [--repeats 25]
    python -m bench.experiments coverage base|noedge|noatomic "full-screen quad|sphere 81,920"
    python -m bench.experiments shading f64|f32
    python -m bench.experiments ladder "full-screen quad|spot" [--size 1024] [--repeats 11] [--cached-rows]
    python -m bench.experiments half-rows "WORKLOAD|..." [--size 1024]
    python -m bench.experiments gathers
    python -m bench.experiments width 16|8
    python -m bench.experiments tiling "WORKLOAD|..." 1024,256,64,16
    python -m bench.experiments without-z "WORKLOAD|..." [--size 1024]
    python -m bench.experiments toggle raster.setup.PACKED|raster.depth.PACKED|raster.depth.TRIVIAL_ACCEPT|raster.fragment.MASKED|raster.depth.MATRIX_BINS|raster.setup.SCREEN_ROWS|raster.resolve.PACKETS|... "WORKLOAD|..." [--size 1024] [--z] [--kernel] [--coverage N]
    python -m bench.experiments cold-stages [--runs 8] [--scene scenes/spot.toml]
    python -m bench.experiments host-stages SCENE [--spp N] [--repeats 21] [--toggle raster.clip.FROZEN_CLIP]
    python -m bench.experiments trace-count SCENE [--spp N]
    python -m bench.experiments fly SCENE [--frames 24] [--step 2] [--spp N] [--coverage N] [--against TREE] [--runs 3]
    python -m bench.experiments rerender SCENE [--against TREE] [--runs 5]
    python -m bench.experiments coverage-samples "WORKLOAD|..." [--size 1024] [--repeats 5] [--error-size 256]
    python -m bench.experiments coverage-vs-gl "WORKLOAD|..." [--size 1024] [--repeats 5] [--error-size 256]

Each prints medians; compare variants run one after the other, in one sitting (these machines are
noisy). A variant that changes the pipeline (noedge, noatomic, f32, width 8) does so by patching it
in this process only: it measures what a step could save, it is not a way to render.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import drjit as dr

from raster import coverage, pipeline, profile, setup, shade
from bench import workloads as b


def frame(names: str, size: str = "1024", repeats: int = 25) -> None:
    """Median whole-frame time of pipeline.render with Z (what `raster bench` reports as "with Z"; its
    "ours ms" is the RGBA frame, render(z=False))."""
    for n in names.split("|"):
        doc, spp = b.workloads()[n]
        dims = b.SIZES.get(size) or tuple(int(v) for v in size.split("x"))     # or WxH, e.g. 16x16
        sc = b.make(doc, dims, spp, b.RATES.get(n))
        pipeline.render(sc)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            pipeline.render(sc, kernel_stats=False)
            ts.append(time.perf_counter() - t0)
        img = pipeline.render(sc)                   # the kernel count (its history costs time: not timed)
        print(f"{n:<22} {size}: median {1e3 * statistics.median(ts):.1f} ms, min {1e3 * min(ts):.1f} ms, "
              f"{img.stats['kernels']} kernels")


def _stage(sc, stage: str, shader=None, repeats: int = 7) -> float:
    """Median seconds of kernel execution of one profiled stage."""
    ts = []
    for _ in range(repeats):
        profile.PROFILE = []
        pipeline.render(sc, shader=shader)
        ts.append(dict(profile.PROFILE).get(stage, 0.0))
    profile.PROFILE = None
    return statistics.median(ts)


def coverage_variant(variant: str, names: str) -> None:
    """The coverage + z-buffer stage as it is, without edge tests (every candidate covered: an upper
    bound on what skipping them in full blocks saves) or with plain scatters instead of the atomic
    minimum (what the atomics cost). The images of the last two are wrong by design."""
    if variant == "noedge":
        real = coverage.edge_functions
        def edge_functions(st, px, py):
            e, inside = real(st, px, py)
            return e, dr.full(type(inside), True, dr.width(px))
        coverage.edge_functions = edge_functions
    elif variant == "noatomic":
        dr.scatter_reduce = lambda op, target, value, index, active=True, mode=None: \
            dr.scatter(target, value, index, active)
    for n in names.split("|"):
        doc, spp = b.workloads()[n]
        sc = b.make(doc, (1024, 1024), spp)
        pipeline.render(sc)
        print(f"{variant} {n}: coverage + z-buffer {1e3 * _stage(sc, 'coverage + z-buffer'):.2f} ms")


def shading_variant(variant: str) -> None:
    """The quad's shading kernel with Blinn-Phong, with the normal shader (interpolation, almost no
    shading) and with a constant (no interpolation): with single precision's Float32 screen
    barycentrics (f32, setup.FLOAT32_PLANES, the pipeline's own since round 18) or with the Float64
    planes (f64). (Until round 18, f32 patched in Float32 edge functions, which failed the
    falloff_angle check.)"""
    setup.FLOAT32_PLANES = variant == "f32"
    doc, _ = b.workloads()["full-screen quad"]
    sc = b.make(doc, (1024, 1024), 1)
    for name, fn in {"blinn_phong": None, "normal": shade.normal,
                     "zero": lambda f, m, l: type(f.position)(0, 0, 0)}.items():
        pipeline.render(sc, shader=fn)
        print(f"{variant} {name}: shading kernel {1e3 * _stage(sc, 'shading', fn, 5):.2f} ms")


# The ladder's shaders, each reading one more of the fragment's inputs than the one before it:
# nothing (the key's read and the RGBA's write), the view depth w (the core row and the screen
# planes: barycentrics and their one division), the surface point (w times the camera ray), the view
# vector (normalised), the normal (the normal rows, interpolated and normalised), and Blinn-Phong.
LADDER = {"nothing": lambda f, m, l: type(f.position)(0, 0, 0), "depth": shade.depth,
          "position": lambda f, m, l: f.position, "view": lambda f, m, l: f.view,
          "normal": shade.normal, "blinn-phong": None}


def _pixel_kernel(sc, dims, **kw) -> float:
    """Milliseconds of the 1-spp shading kernel of one render (the frame's last kernel of one lane per
    pixel, which writes the RGBA), from Dr.Jit's kernel history."""
    history = []
    real = dr.kernel_history
    dr.kernel_history = lambda: history.append(real()) or history[-1]   # the render's own read
    try:
        pipeline.render(sc, z=False, kernel_stats=True, **kw)
    finally:
        dr.kernel_history = real
    pixels = [h for h in history[-1] if h.get("type") == dr.KernelType.JIT and h.get("size") == dims[0] * dims[1]]
    return pixels[-1]["execution_time"] if pixels else float("nan")


def ladder(names: str, size: str = "1024", repeats: int = 11, cached: bool = False) -> None:
    """The 1-spp shading kernel (the frame's last kernel of one lane per pixel, which writes the RGBA)
    under LADDER's shaders, in turns within one process (kernel history): what each input of the
    fragment adds to it.

    ``cached``: each step twice instead, with the fragments' rows (core, screen, vertex:
    setup.packed_rows) as they are and read from triangles 0 and 1 only, always in L1 (that image is
    wrong by design): what the rows' memory traffic costs, apart from the gathers' instructions.
    Both turns take no triangle's Float64 planes (the core row's flag read as 0: triangles 0 and 1
    may need them where the fragment's own triangle does not). Medians and means: on a loaded
    machine the kernels' times come in steps of the scheduler's 4 ms tick."""
    import sys
    known = b.workloads()
    for n in names.split("|"):
        if n not in known or known[n][1] != 1:
            why = "is not a workload" if n not in known else f"has {known[n][1]} spp"
            print(f"ladder: {n!r} {why}; the ladder times the 1-spp shading kernel of one of: "
                  + ", ".join(k for k, (_, spp) in known.items() if spp == 1), file=sys.stderr)
            sys.exit(2)
    real_rows = setup.packed_rows

    def probe_rows(near_only):
        def rows(T, st, key, columns, tri):
            fragments = key in ("core", "screen") or isinstance(key, tuple) and key[0] == "vertex"
            r = real_rows(T, st, key, columns, tri & 1 if near_only and fragments and tri is not None else tri)
            if key == "core" and tri is not None and setup.float32_planes(T):
                r = [*[r[j] for j in range(5)], dr.zeros(T.Float32, dr.width(tri))]
            return r
        return rows
    variants = {"as they are": probe_rows(False), "in L1": probe_rows(True)} if cached else {"": real_rows}
    for n in names.split("|"):
        doc, spp = known[n]
        dims = b.SIZES.get(size) or tuple(int(v) for v in size.split("x"))
        sc = b.make(doc, dims, spp, b.RATES.get(n))
        times = {(k, v): [] for k in LADDER for v in variants}

        def run(k, v):
            setup.packed_rows = variants[v]
            try:
                return _pixel_kernel(sc, dims, shader=LADDER[k])
            finally:
                setup.packed_rows = real_rows
        for key in times:                                           # compile each first
            run(*key)
        for _ in range(repeats):
            for key in times:
                times[key].append(run(*key))
        prev = 0.0
        for k in LADDER:
            if cached:
                cells = [f"rows {v}: median {statistics.median(times[k, v]):6.2f}, mean "
                         f"{statistics.mean(times[k, v]):6.2f} ms" for v in variants]
                print(f"{n:<18} {size} {k:<12} shading kernel, " + "; ".join(cells))
                continue
            m = statistics.median(times[k, ""])
            print(f"{n:<18} {size} {k:<12} shading kernel {m:6.2f} ms  (+{m - prev:5.2f})")
            prev = m


def half_rows(names: str, size: str = "1024") -> None:
    """What half-precision vertex rows would do to the image: the fragments' normal and UV rows
    (interpolate.vertex_columns) rounded to Float16 and back, against the Float32 rows, RGBA frame:
    the largest, the 99.9th percentile and the mean pixel difference."""
    import numpy as np
    from raster import interpolate
    real = interpolate.vertex_columns

    def half(T, st, values, faces):
        H = dr.float16_array_t(T.Float)
        return [T.Float32(H(c)) for c in real(T, st, values, faces)]
    for n in names.split("|"):
        doc, spp = b.workloads()[n]
        sc = b.make(doc, b.SIZES.get(size) or tuple(int(v) for v in size.split("x")), spp, b.RATES.get(n))
        full = np.asarray(pipeline.render(sc, z=False).rgb, np.float64)
        interpolate.vertex_columns = half
        try:
            d = np.abs(np.asarray(pipeline.render(sc, z=False).rgb, np.float64) - full)
        finally:
            interpolate.vertex_columns = real
        print(f"{n:<22} {size}: Float16 vertex rows: max |difference| {d.max():.1e} (peak {full.max():.2f}), "
              f"99.9th percentile {np.quantile(d, 0.999):.1e}, mean {d.mean():.1e}")


def gathers() -> None:
    """16 scalar gathers against 4 packet gathers of Array4f, 2^20 lanes from 50,000 entries."""
    from drjit.llvm import Array4f, Float, UInt32
    n, v = 1 << 20, 50000
    flat = dr.arange(Float, 4 * v) * 0.5
    soa = [dr.gather(Float, flat, dr.arange(UInt32, v) * 4 + k) for k in range(4)]
    idx = dr.arange(UInt32, n) % v
    dr.eval(flat, soa, idx)

    def scalar():
        r = Float(0)
        for rep in range(4):
            for s_ in soa:
                r += dr.gather(Float, s_, idx + rep)
        dr.eval(r); dr.sync_thread()

    def packet():
        r = Float(0)
        for rep in range(4):
            a = dr.gather(Array4f, flat, idx + rep)
            r += a.x + a.y + a.z + a.w
        dr.eval(r); dr.sync_thread()

    for name, fn in (("16 scalar gathers", scalar), ("4 packet gathers (Array4f)", packet)):
        fn()
        ts = []
        for _ in range(15):
            t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
        print(f"{name}: {1e3 * statistics.median(ts):.2f} ms")


def width(lanes: int) -> None:
    """Frames with Dr.Jit's LLVM vector width forced (libdrjit-core's jit_llvm_set_target)."""
    import ctypes
    import os
    core = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
    if lanes != 16:
        f = core._Z19jit_llvm_set_targetPKcS0_j
        f.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
        f(b"skylake-avx512", b"+avx2,+fma,+avx512f,+avx512dq,+avx512vl,+avx512bw,+prefer-256-bit", lanes)
    get = core._Z21jit_llvm_vector_widthv
    get.restype = ctypes.c_uint32
    print(f"vector width {get()}")
    frame("full-screen quad|sphere 81,920|spot")


def stores(counts: str = "1,4,8,10,12,16,24") -> None:
    """One kernel writing k arrays of 2^18 floats (x * i + 0.5), compiled at Dr.Jit's packet width and
    at twice it (backend.wide), alternating, medians of 25 evaluations: Dr.Jit's stores are
    non-temporal, and at 8 lanes each is half a 64-byte line."""
    from raster import backend
    T = backend.get("llvm", "single")
    x = dr.arange(T.Float, 1 << 18)
    dr.eval(x)

    def run(k, wide):
        ts = []
        for _ in range(30):
            outs = [x * float(i + 1) + 0.5 for i in range(k)]
            t = time.perf_counter()
            if wide:
                with backend.wide(T):
                    dr.eval(*outs)
            else:
                dr.eval(*outs)
            dr.sync_thread()
            ts.append(time.perf_counter() - t)
        return statistics.median(ts[5:]) * 1e3

    backend.llvm_target()
    w = backend._target.get("width", 0)
    for k in (int(v) for v in counts.split(",")):
        a, b_, c, d = run(k, False), run(k, True), run(k, False), run(k, True)
        print(f"{k:3d} arrays: {w} lanes {min(a, c):6.3f} ms, {2 * w} lanes {min(b_, d):6.3f} ms")


def tiling(names: str, thresholds: str) -> None:
    """The coverage + z-buffer stage with depth.BIG_TRIANGLE (the bounding-box area from which a
    triangle takes the tiled pass) at each of ``thresholds``, alternating, 1024^2."""
    from raster import depth
    values = [int(v) for v in thresholds.split(",")]
    for n in names.split("|"):
        doc, spp = b.workloads()[n]
        sc = b.make(doc, (1024, 1024), spp, b.RATES.get(n))
        ts = {v: [] for v in values}
        for v in values:
            depth.BIG_TRIANGLE = v
            pipeline.render(sc)
        for _ in range(5):
            for v in values:
                depth.BIG_TRIANGLE = v
                ts[v].append(_stage(sc, "coverage + z-buffer", repeats=1))
        print(f"{n}: coverage + z-buffer " + ", ".join(f"{v}: {1e3 * statistics.median(t):.1f} ms"
                                                       for v, t in ts.items()))


def _alternate(frames: dict, repeats: int):
    """Median seconds of each frame (key -> a callable that renders it), frame by frame in turn in one
    process (the machine's drift hits all alike), and each one's first image."""
    imgs = {k: f() for k, f in frames.items()}
    ts = {k: [] for k in frames}
    for _ in range(repeats):
        for k, f in frames.items():
            t0 = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t0)
    return {k: statistics.median(t) for k, t in ts.items()}, imgs


def without_z(names: str, size: str = "1024", repeats: int = 11) -> None:
    """The frame with Z and the RGBA frame (render(z=False): at spp > 1 no pixel-centre slot),
    alternating frame by frame in one process: what `raster bench` times as "with Z" and "ours ms"."""
    import numpy as np
    for n in names.split("|"):
        doc, spp = b.workloads()[n]
        sc = b.make(doc, b.SIZES[size], spp, b.RATES.get(n))
        med, imgs = _alternate({v: (lambda v=v: pipeline.render(sc, kernel_stats=False, z=v)) for v in (True, False)},
                               repeats)
        same = np.array_equal(imgs[True].rgb, imgs[False].rgb) and np.array_equal(imgs[True].alpha, imgs[False].alpha)
        print(f"{n:<22} {size}: with Z {1e3 * med[True]:.1f} ms, RGBA {1e3 * med[False]:.1f} ms, "
              f"the same RGBA: {same}")


TOGGLES = ["raster.setup.PACKED", "raster.depth.PACKED", "raster.depth.TRIVIAL_ACCEPT", "raster.fragment.MASKED", "raster.depth.MATRIX_BINS", "raster.setup.SCREEN_ROWS", "raster.backend.FAST_GATHER", "raster.backend.COUNT_WITH_FIELDS", "raster.resolve.PACKETS", "raster.fragment.COLOUR_STRIDE", "raster.fragment.PIXEL_RATE_PACKETS", "raster.backend.RGBA", "raster.coverage.ROW_PACKETS", "raster.depth.COUNTS_WITH_TABLES", "raster.coverage.EXPAND_GATHERS", "raster.setup.PLANE_BARYCENTRICS", "raster.setup.FLOAT32_PLANES", "raster.interpolate.ONE_DIVISION", "raster.depth.ALL_BIG_AS_IS", "raster.depth.DIRECT_BINS", "raster.depth.PAIR_CELLS", "raster.depth.ROW_PIXELS", "raster.depth.SPAN_PIXELS", "raster.depth.FROZEN_PASS", "raster.clip.FROZEN_CLIP", "raster.setup.FROZEN_TABLES", "raster.clip.FROZEN_CULL", "raster.backend.WIDE", "raster.depth.UNROLLED_SAMPLES", "raster.texture.LITERAL_SIZE", "raster.depth.DIRECT_LANES", "raster.depth.FROZEN_DIRECT", "raster.coverage.FLOAT32_SPANS", "raster.depth.FLOAT32_EDGES", "raster.coverage.BAND_ROWS", "raster.masks.PLACE_BRANCH", "raster.masks.ALL_FRONT", "raster.masks.EXPAND_ENTRIES",
           "raster.geometry.SKIP_HIDDEN_BACKS"]


def toggle(flag: str, names: str, size: str = "1024", repeats: int = 15, z: bool = False,
           kernel: bool = False, coverage_samples: int = 0) -> None:
    """A module flag off and on, frame by frame in one process (the machine's drift hits both alike):
    median frames, and the largest pixel difference between the two images (0: the same bits).
    The frame is the bench's, RGBA; ``z``: with Z, as rounds before 11 timed it. ``kernel``: also the
    mean of the 1-spp shading kernel (_pixel_kernel), timed in frames of their own in the same turns
    (a mean: on a loaded machine a kernel's time comes in steps of the scheduler's tick).
    ``coverage_samples``: the workload with [render] coverage_samples set (raster/masks.py's flags)."""
    import importlib
    import numpy as np
    mod, attr = flag.rsplit(".", 1)
    m = importlib.import_module(mod)
    value = getattr(m, attr)                  # on: the module's own value (a flag, or a threshold); off: 0

    def frame(on):
        setattr(m, attr, value if on else type(value)(0))
        return pipeline.render(sc, kernel_stats=False, z=z)
    for n in names.split("|"):
        doc, spp = b.workloads()[n]
        sc = b.make(doc, b.SIZES[size], spp, b.RATES.get(n))
        if coverage_samples:
            sc = dataclasses.replace(sc, render=dataclasses.replace(sc.render, coverage_samples=coverage_samples))
        dims = b.SIZES[size]
        shading = {False: [], True: []}

        def turn(v):
            img = frame(v)
            if kernel:
                setattr(m, attr, value if v else type(value)(0))
                shading[v].append(_pixel_kernel(sc, dims))
            return img
        med, imgs = _alternate({v: (lambda v=v: turn(v)) for v in (False, True)}, repeats)
        off, on = 1e3 * med[False], 1e3 * med[True]
        diff = float(np.abs(imgs[True].rgb - imgs[False].rgb).max())
        extra = ""
        if kernel:
            k0, k1 = (statistics.mean(shading[v]) for v in (False, True))
            extra = f"; shading kernel mean off {k0:.2f} ms, on {k1:.2f} ms, ratio {k1 / k0:.3f}"
        print(f"{n:<22} {size}: {flag} off {off:.1f} ms, on {on:.1f} ms, ratio {on / off:.3f}, "
              f"max |difference| {diff:.1e}{extra}")
    setattr(m, attr, value)


# The driver of cold_stages, run in each fresh process: `raster render` as the console script runs
# it, with a time stamp where each stage ends (time.time, so that the interpreter's own start-up,
# from the parent's launch, counts too). Stamps go to the file named by RASTER_STAMPS.
_STAMP_DRIVER = """
import os, sys, time, json
stamps = [("launch", float(os.environ["RASTER_LAUNCH"])), ("interpreter", time.time())]
def stamp(name): stamps.append((name, time.time()))
import cli.main
stamp("click, cli, numpy, OIIO")
from raster import geometry, pipeline, texture
stamp("Dr.Jit, raster")
real_mesh, real_render, real_read = geometry.object_mesh, pipeline.render, texture.read_linear
def mesh(o):
    stamp("render"); r = real_mesh(o); stamp("trimesh, mesh"); return r
def render(*a, **k):
    stamp("scene file"); r = real_render(*a, **k); stamp("render"); stats.update(r.stats); return r
def read(*a, **k):
    stamp("render"); r = real_read(*a, **k); stamp("texture read"); return r
geometry.object_mesh, pipeline.render, texture.read_linear, stats = mesh, render, read, {}
def end(code):
    stamp("image, exit")
    out = [(n, b - a) for (_, a), (n, b) in zip(stamps, stamps[1:])]
    with open(os.environ["RASTER_STAMPS"], "w") as f:
        json.dump({"stages": out, "compile": stats.get("compile_s", 0.0)}, f)
    real_exit(code)
real_exit, os._exit = os._exit, end
sys.argv = ["raster", "render", sys.argv[1], "-o", os.path.join(os.environ["HOME"], "x.exr")]
cli.main.run()
end(0)
"""


def cold_stages(runs: int = 8, scene: str = "scenes/spot.toml") -> None:
    """Where a cold start's time goes: ``runs`` fresh processes of `raster render SCENE` (an empty
    HOME each, so an empty kernel cache), each stage's median seconds, and the whole process's.

    The stages follow each other (a stage is the time since the one before): the interpreter's
    start-up; the command line's imports (click, cli, and raster.compare's numpy and OpenImageIO);
    Dr.Jit and raster's pipeline modules; the scene file; trimesh and the mesh; the render (LLVM's
    compile is most of it, reported apart), less the mesh and the texture's read (listed on its own,
    where the scene has a texture); the image's write and the process's end. The stamps' wrappers
    cost microseconds."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    stages, compiles, walls = {}, [], []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as home:
            env = dict(os.environ, HOME=home, RASTER_STAMPS=os.path.join(home, "stamps.json"))
            env["RASTER_LAUNCH"] = repr(time.time())
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", _STAMP_DRIVER, scene], cwd=root, env=env, check=True,
                           stdout=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
            got = json.loads(Path(env["RASTER_STAMPS"]).read_text())
        merged = {}
        for name, secs in got["stages"]:
            merged[name] = merged.get(name, 0.0) + secs
        for name, secs in merged.items():
            stages.setdefault(name, []).append(secs)
        compiles.append(got["compile"])
    med = lambda v: 1e3 * statistics.median(v)
    print(f"cold raster render {scene}, {runs} fresh processes, medians: whole process {med(walls):.0f} ms "
          f"({1e3 * min(walls):.0f}-{1e3 * max(walls):.0f})")
    order = ["interpreter", "click, cli, numpy, OIIO", "Dr.Jit, raster", "scene file", "trimesh, mesh",
             "texture read", "render", "image, exit"]
    for name, v in sorted(stages.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)):
        extra = f" (LLVM's compile {med(compiles):.0f})" if name == "render" else ""
        print(f"  {name:<24} {med(v):6.0f} ms{extra}")


COVERAGE_VARIANTS = {"1 spp": {"spp": 1}, "16 spp": {"spp": 16}, "16x MSAA": {"spp": 16, "shading_rate": "pixel"},
                     "coverage 16": {"spp": 1, "coverage_samples": 16},
                     "coverage 64": {"spp": 1, "coverage_samples": 64},
                     "64x MSAA": {"spp": 64, "shading_rate": "pixel"}, "64 spp": {"spp": 64}}


def coverage_samples(names: str, size: str = "1024", repeats: int = 5, error_size: str = "256") -> None:
    """[render] coverage_samples against spp: the RGBA frame of each variant, interleaved frame by frame
    (warm medians, and each as a multiple of 1 spp's); then, at ``error_size``, each variant's mean
    |error| against a 1024-spp render shaded per sample, at the silhouettes (0 < A < 1 there) and
    inside (A = 1). 0 repeats: the errors only."""
    import numpy as np

    def film(text):                         # 1024, 1080p, WxH, or N for N x N
        return b.SIZES.get(text) or tuple(int(v) for v in (text.split("x") if "x" in text else (text, text)))

    def scene(n, dims, settings):
        sc = b.make(b.workloads()[n][0], dims, 1)
        for key, value in settings.items():
            setattr(sc.render, key, value)
        return sc

    for n in names.split("|"):
        if repeats:
            dims = film(size)
            scenes = {v: scene(n, dims, r) for v, r in COVERAGE_VARIANTS.items() if v != "64 spp"}
            frames = {v: (lambda sc=sc: pipeline.render(sc, kernel_stats=False, z=False)) for v, sc in scenes.items()}
            for f in frames.values():
                f()                                                      # compiled (and warm) first
            ts = {v: [] for v in frames}
            for _ in range(repeats):
                for v, f in frames.items():
                    dr.sync_thread()
                    t0 = time.perf_counter()
                    f()
                    ts[v].append(time.perf_counter() - t0)
            one = statistics.median(ts["1 spp"])
            print(f"{n} at {size}, RGBA frame, median of {repeats} warm frames interleaved:")
            for v, t in ts.items():
                m = statistics.median(t)
                print(f"  {v:<12} {1e3 * m:9.1f} ms (min {1e3 * min(t):8.1f})  {m / one:6.2f}x 1 spp")
        dims = film(error_size)
        ref = pipeline.render(scene(n, dims, {"spp": 1024}), z=False)
        edge, inside = (ref.alpha > 0) & (ref.alpha < 1), ref.alpha == 1
        print(f"{n} at {error_size}: mean |error| against 1024 spp shaded per sample "
              f"({int(edge.sum())} silhouette pixels):")
        for v, r in COVERAGE_VARIANTS.items():
            d = np.abs(pipeline.render(scene(n, dims, r), z=False).rgb - ref.rgb)
            sil = f"{d[edge].mean():.2e}" if edge.any() else "(none)"
            print(f"  {v:<12} silhouettes {sil}  inside {d[inside].mean():.2e}")


GL_VARIANTS = {"GL 4x MSAA": {"spp": 4, "shading_rate": "pixel"}, "4x MSAA": {"spp": 4, "shading_rate": "pixel"},
               "coverage 16": {"spp": 1, "coverage_samples": 16}, "coverage 64": {"spp": 1, "coverage_samples": 64}}


def coverage_vs_gl(names: str, size: str = "1024", repeats: int = 5, error_size: str = "256") -> None:
    """Our coverage samples against GL's best antialiasing on llvmpipe, 4x MSAA (its most samples): the
    frame of each, interleaved frame by frame (warm medians; GL's program as bench.llvmpipe writes it,
    RGBA32F read back, as ours), each as a multiple of GL's; then, at ``error_size``, each one's mean
    |error| against a 1024-spp render shaded per sample, at the silhouettes (0 < A < 1) and inside."""
    import numpy as np
    from bench.llvmpipe import LLVMpipe
    gl = LLVMpipe()

    def scene(n, dims, settings):
        sc = b.make(b.workloads()[n][0], dims, 1)
        for key, value in settings.items():
            setattr(sc.render, key, value)
        return sc

    def frames(n, dims):
        out = {}
        for v, r in GL_VARIANTS.items():
            sc = scene(n, dims, r)
            if v.startswith("GL"):
                prep = gl.prepare(sc)
                out[v] = lambda prep=prep: gl.render(prep)
            else:
                out[v] = lambda sc=sc: pipeline.render(sc, kernel_stats=False, z=False).rgb
        return out

    for n in names.split("|"):
        if repeats:
            med, _ = _alternate(frames(n, b.SIZES.get(size) or (int(size), int(size))), repeats)
            print(f"{n} at {size}, RGBA frame, median of {repeats} warm frames interleaved ({gl.renderer}):")
            for v, m in med.items():
                print(f"  {v:<12} {1e3 * m:9.1f} ms  {m / med['GL 4x MSAA']:6.2f}x GL 4x MSAA")
        dims = b.SIZES.get(error_size) or (int(error_size), int(error_size))
        ref = pipeline.render(scene(n, dims, {"spp": 1024}), z=False)
        edge, inside = (ref.alpha > 0) & (ref.alpha < 1), ref.alpha == 1
        print(f"{n} at {error_size}: mean |error| against 1024 spp shaded per sample "
              f"({int(edge.sum())} silhouette pixels):")
        for v, g in frames(n, dims).items():
            d = np.abs(np.asarray(g())[..., :3] - ref.rgb)
            sil = f"{d[edge].mean():.2e}" if edge.any() else "(none)"
            print(f"  {v:<12} silhouettes {sil}  inside {d[inside].mean():.2e}")


# the stage functions host-stages times and trace-count counts, (module, function)
HOST_STAGES = (("raster.pipeline", "vertex_stage"), ("raster.rasterize", "triangles"), ("raster.depth", "visibility"),
               ("raster.masks", "visibility"), ("raster.fragment", "stage"))


def host_stages(scene: str, repeats: int = 21, spp: int | None = None, flag: str | None = None) -> None:
    """The host's time in each stage of a warm frame of a scene file (its spp and size; the image alone,
    as raster sweep times it): each stage function timed on the wall clock around its call, which holds
    its tracing, its kernel launches and any wait for the kernels before a read-back; medians of
    ``repeats`` frames; ``spp``: in place of the scene's. The rest of the frame is the last kernels' run
    after the final eval. ``flag`` (a module flag of TOGGLES, e.g. raster.clip.FROZEN_CLIP): off and on
    in turns of 3 frames, in one process, each side's medians."""
    import importlib
    from raster import scene as scene_mod
    sc = scene_mod.load(scene)
    if spp:
        sc.render.spp = spp
    sides = [None] if flag is None else [False, True]
    if flag is not None:
        mod_name, attr = flag.rsplit(".", 1)
        where = importlib.import_module(mod_name)
        original = getattr(where, attr)
    spent: dict = {}
    wrapped = []
    for module, name in HOST_STAGES:
        mod = importlib.import_module(module)
        fn = getattr(mod, name)

        def timed(*a, _fn=fn, _label=f"{mod.__name__.split('.')[-1]}.{name}", **k):
            t0 = time.perf_counter()
            out = _fn(*a, **k)
            spent.setdefault(_label, []).append(time.perf_counter() - t0)
            return out
        setattr(mod, name, timed)
        wrapped.append((mod, name, fn))
    stages = {side: {} for side in sides}
    frames = {side: [] for side in sides}
    try:
        for side in sides:
            if side is not None:
                setattr(where, attr, side)
            for _ in range(3):
                pipeline.render(sc, z=False, kernel_stats=False)
        for turn in range(-(-repeats // 3) if flag else 1):
            for side in sides:
                if side is not None:
                    setattr(where, attr, side)
                    pipeline.render(sc, z=False, kernel_stats=False)     # (untimed: the side's first)
                for _ in range(3 if flag else repeats):
                    spent.clear()
                    t0 = time.perf_counter()
                    pipeline.render(sc, z=False, kernel_stats=False)
                    frames[side].append(time.perf_counter() - t0)
                    for label, v in spent.items():
                        stages[side].setdefault(label, []).append(sum(v))
    finally:
        for mod, name, fn in wrapped:
            setattr(mod, name, fn)
        if flag is not None:
            setattr(where, attr, original)
    for side in sides:
        head = "" if side is None else f" with {flag} = {side}"
        print(f"{scene}{head}: frame {1e3 * statistics.median(frames[side]):.2f} ms (median of {len(frames[side])})")
        for label, v in stages[side].items():
            print(f"  {label:<24} {1e3 * statistics.median(v):6.2f} ms")


# trace-count's child: a warm frame of the scene traced at Dr.Jit's Debug log level (a line per variable
# made, on this process's output), each stage's call between two marks
_TRACE_CHILD = r"""
import importlib, sys, drjit as dr
from raster import pipeline, scene as scene_mod
sc = scene_mod.load(sys.argv[1])
if int(sys.argv[2]): sc.render.spp = int(sys.argv[2])
for module, name in %r:
    mod = importlib.import_module(module)
    def marked(*a, _fn=getattr(mod, name), _label=mod.__name__.split(".")[-1] + "." + name, **k):
        print("@@enter", _label, flush=True); out = _fn(*a, **k); print("@@exit", _label, flush=True)
        return out
    setattr(mod, name, marked)
for _ in range(3):
    pipeline.render(sc, z=False, kernel_stats=False)
print("@@frame", flush=True)
dr.set_log_level(dr.LogLevel.Debug)
pipeline.render(sc, z=False, kernel_stats=False)
dr.set_log_level(dr.LogLevel.Warn)
""" % (HOST_STAGES,)


def trace_count(scene: str, spp: int | None = None) -> None:
    """The Dr.Jit variables a warm frame of a scene file traces (the image alone, as raster sweep times
    it), in all and by stage: the host's cost that no kernel overlaps, about a microsecond each. Each
    is a line of Dr.Jit's Debug log, read from a child process's output."""
    import subprocess
    import sys
    # (line-buffered: Dr.Jit's log and the marks in the order they were written)
    r = subprocess.run(["stdbuf", "-oL", sys.executable, "-c", _TRACE_CHILD, scene, str(spp or 0)],
                       capture_output=True, text=True, check=True)
    stack, counts, total, seen = [], {}, 0, False
    for line in r.stdout.splitlines():
        if line.startswith("@@frame"):
            seen = True
        elif line.startswith("@@enter"):
            stack.append(line.split()[1])
        elif line.startswith("@@exit"):
            stack.pop()
        elif seen and "jit_var_new" in line:
            total += 1
            key = stack[-1] if stack else "(the rest)"
            counts[key] = counts.get(key, 0) + 1
    print(f"{scene}: {total} Dr.Jit variables traced in a warm frame")
    for label, n in sorted(counts.items(), key=lambda kv: -kv[1]):
        print(f"  {label:<24} {n:6d}")


# fly's child: renders the frames of the camera path with the raster of whichever tree is first on
# sys.path (only load_scene and render: the API every checkout has), in a process of its own
_FLY_CHILD = r"""
import json, math, sys, time, drjit as dr, raster
from raster import scene as scene_mod
path, frames, step, spp, cov = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
sc = scene_mod.load(path)
if spp: sc.render.spp = spp
if cov: sc.render.coverage_samples = cov
history = []
real = dr.kernel_history
dr.kernel_history = lambda: history.append(real()) or history[-1]
eye, target = [float(x) for x in sc.camera.eye], [float(x) for x in sc.camera.target]
dx, dz = eye[0] - target[0], eye[2] - target[2]
out = {"first": [], "again": [], "new": []}
for run in ("first", "again"):
    for k in range(frames):
        a = math.radians(step * k)
        sc.camera.eye = (target[0] + dx * math.cos(a) + dz * math.sin(a), eye[1],
                         target[2] - dx * math.sin(a) + dz * math.cos(a))
        history.clear()
        t0 = time.perf_counter()
        raster.render(sc)
        out[run].append(time.perf_counter() - t0)
        if run == "first":
            jit = [h for h in history[-1] if h.get("type") == dr.KernelType.JIT] if history else []
            out["new"].append(sum(not h.get("cache_hit", True) for h in jit))
print(json.dumps(out))
"""


def fly(scene: str, frames: int = 24, step: float = 2.0, spp: int = 0, coverage: int = 0,
        against: str | None = None, runs: int = 3) -> None:
    """A camera path: the eye turned ``step`` degrees about the target's vertical axis a frame, the
    scene's own render settings (``spp``, ``coverage``: in place of its). Each run is a fresh process
    with an empty Dr.Jit kernel cache (its own HOME): the first pass over the path pays every kernel it
    compiles, the second pass (the same frames again) none. ``against``: another checkout (a git
    worktree of an older commit) run alternately with this one, for a side-by-side figure."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path
    trees = [("this tree", str(Path(__file__).resolve().parent.parent))]
    if against:
        trees.append((against, str(Path(against).resolve())))
    results = {name: [] for name, _ in trees}
    for _ in range(runs):
        for name, tree in trees:
            with tempfile.TemporaryDirectory() as home:
                env = dict(os.environ, HOME=home, PYTHONPATH=tree)
                r = subprocess.run([sys.executable, "-c", _FLY_CHILD, str(Path(scene).resolve()), str(frames),
                                    str(step), str(spp), str(coverage)], env=env, cwd=tree,
                                   capture_output=True, text=True, check=True)
                results[name].append(json.loads(r.stdout.strip().splitlines()[-1]))
    med = statistics.median
    print(f"{scene}: {frames} frames, the eye {step:g} degrees further each; {runs} runs, a fresh kernel cache each")
    for name, rs in results.items():
        later = [1e3 * t for r in rs for t in r["first"][1:]]
        again = [1e3 * t for r in rs for t in r["again"]]
        news = [sum(r["new"][1:]) for r in rs]
        print(f"  {name}: frame 0 {med(1e3 * r['first'][0] for r in rs):.0f} ms; frames 1-{frames - 1} median "
              f"{med(later):.1f} ms, max {max(later):.1f} ms, sum {med(sum(r['first'][1:]) * 1e3 for r in rs):.0f} ms; "
              f"the path again: median {med(again):.1f} ms; kernels compiled after frame 0: {news}")


def rerender(scene: str, against: str | None = None, runs: int = 5) -> None:
    """`raster render` of a scene, then of the same scene with its camera and first light moved, in a
    fresh HOME (an empty kernel cache) a run: the second process's render line (render = compile +
    run) is what editing a scene and rendering it again costs. ``against``: another checkout, run
    alternately with this one."""
    import os
    import re
    import subprocess
    import sys
    import tempfile
    import tomllib
    from pathlib import Path
    trees = [("this tree", Path(__file__).resolve().parent.parent)]
    if against:
        trees.append((against, Path(against).resolve()))
    src = Path(scene).resolve()
    doc = tomllib.loads(src.read_text())
    line = re.compile(r"render ([0-9.]+) s = compile ([0-9.]+) s")
    got = {name: [] for name, _ in trees}
    for _ in range(runs):
        for name, tree in trees:
            with tempfile.TemporaryDirectory() as home:
                text = src.read_text()
                eye = doc["camera"]["eye"]
                moved = text.replace(f"eye = {eye}".replace("'", ""), "eye = [%r, %r, %r]" % (
                    eye[0] + 0.05, eye[1] + 0.05, eye[2]), 1)
                light = doc["lights"][0].get("position")
                if light is not None:
                    moved = moved.replace(f"position = {light}".replace("'", ""), "position = [%r, %r, %r]" % (
                        light[0] + 0.5, light[1], light[2]), 1)
                if moved == text:
                    raise SystemExit(f"{scene}: could not find its camera's eye to move")
                edited = src.with_name(f".rerender-{os.getpid()}-{src.name}")
                edited.write_text(moved)
                env = dict(os.environ, HOME=home, PYTHONPATH=str(tree))
                try:
                    for k, path in enumerate((src, edited)):
                        r = subprocess.run([sys.executable, "-m", "cli.main", "render", str(path), "-o",
                                            os.path.join(home, f"{k}.exr")], cwd=tree, env=env, capture_output=True,
                                           text=True, check=True)
                finally:
                    edited.unlink()
                m = line.search(r.stdout)
                got[name].append((float(m.group(1)), float(m.group(2))))
    print(f"raster render {scene}, then its camera and first light moved: the second render, {runs} runs, "
          f"a fresh kernel cache each")
    for name, v in got.items():
        print(f"  {name}: render median {1e3 * statistics.median(r for r, _ in v):.0f} ms "
              f"({1e3 * min(r for r, _ in v):.0f}-{1e3 * max(r for r, _ in v):.0f}), of which compile "
              f"{1e3 * statistics.median(c for _, c in v):.0f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    f = sub.add_parser("frame"); f.add_argument("names"); f.add_argument("--size", default="1024")
    f.add_argument("--repeats", type=int, default=25)
    c = sub.add_parser("coverage"); c.add_argument("variant", choices=["base", "noedge", "noatomic"])
    c.add_argument("names")
    s = sub.add_parser("shading"); s.add_argument("variant", choices=["f64", "f32"])
    sub.add_parser("gathers")
    d = sub.add_parser("ladder"); d.add_argument("names"); d.add_argument("--size", default="1024")
    d.add_argument("--cached-rows", action="store_true")
    d.add_argument("--repeats", type=int, default=11)
    o = sub.add_parser("stores"); o.add_argument("--counts", default="1,4,8,10,12,16,24")
    w = sub.add_parser("width"); w.add_argument("lanes", type=int, choices=[8, 16])
    g = sub.add_parser("tiling"); g.add_argument("names"); g.add_argument("thresholds")
    z = sub.add_parser("without-z"); z.add_argument("names"); z.add_argument("--size", default="1024")
    z.add_argument("--repeats", type=int, default=11)
    h = sub.add_parser("half-rows"); h.add_argument("names"); h.add_argument("--size", default="1024")
    t = sub.add_parser("toggle"); t.add_argument("flag", choices=TOGGLES); t.add_argument("--z", action="store_true")
    t.add_argument("--kernel", action="store_true"); t.add_argument("--coverage", type=int, default=0)
    t.add_argument("names"); t.add_argument("--size", default="1024"); t.add_argument("--repeats", type=int, default=15)
    v = sub.add_parser("coverage-samples"); v.add_argument("names"); v.add_argument("--size", default="1024")
    v.add_argument("--repeats", type=int, default=5); v.add_argument("--error-size", default="256")
    q = sub.add_parser("coverage-vs-gl"); q.add_argument("names"); q.add_argument("--size", default="1024")
    q.add_argument("--repeats", type=int, default=5); q.add_argument("--error-size", default="256")
    k = sub.add_parser("cold-stages"); k.add_argument("--runs", type=int, default=8)
    k.add_argument("--scene", default="scenes/spot.toml")
    e = sub.add_parser("host-stages"); e.add_argument("scene"); e.add_argument("--repeats", type=int, default=21)
    e.add_argument("--spp", type=int, default=None); e.add_argument("--toggle", default=None)
    y = sub.add_parser("fly"); y.add_argument("scene"); y.add_argument("--frames", type=int, default=24)
    y.add_argument("--step", type=float, default=2.0); y.add_argument("--spp", type=int, default=0)
    y.add_argument("--coverage", type=int, default=0); y.add_argument("--against", default=None)
    y.add_argument("--runs", type=int, default=3)
    x = sub.add_parser("trace-count"); x.add_argument("scene"); x.add_argument("--spp", type=int, default=None)
    r = sub.add_parser("rerender"); r.add_argument("scene"); r.add_argument("--against", default=None)
    r.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    if a.what == "trace-count":
        trace_count(a.scene, a.spp)
    elif a.what == "rerender":
        rerender(a.scene, a.against, a.runs)
    elif a.what == "fly":
        fly(a.scene, a.frames, a.step, a.spp, a.coverage, a.against, a.runs)
    elif a.what == "host-stages":
        host_stages(a.scene, a.repeats, a.spp, a.toggle)
    elif a.what == "cold-stages":
        cold_stages(a.runs, a.scene)
    elif a.what == "frame":
        frame(a.names, a.size, a.repeats)
    elif a.what == "coverage":
        coverage_variant(a.variant, a.names)
    elif a.what == "shading":
        shading_variant(a.variant)
    elif a.what == "tiling":
        tiling(a.names, a.thresholds)
    elif a.what == "without-z":
        without_z(a.names, a.size, a.repeats)
    elif a.what == "toggle":
        toggle(a.flag, a.names, a.size, a.repeats, a.z, a.kernel, a.coverage)
    elif a.what == "half-rows":
        half_rows(a.names, a.size)
    elif a.what == "ladder":
        ladder(a.names, a.size, a.repeats, a.cached_rows)
    elif a.what == "gathers":
        gathers()
    elif a.what == "coverage-samples":
        coverage_samples(a.names, a.size, a.repeats, a.error_size)
    elif a.what == "coverage-vs-gl":
        coverage_vs_gl(a.names, a.size, a.repeats, a.error_size)
    elif a.what == "stores":
        stores(a.counts)
    else:
        width(a.lanes)


if __name__ == "__main__":
    main()
