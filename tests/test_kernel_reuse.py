"""A new camera, pose, light or colour runs the kernels already compiled (backend.parameter).

Dr.Jit compiles a Python number into a kernel as a literal, and a kernel is told apart from
another by its literals: with the scene's values as literals, every moved camera or light and
every new k_d compiled the vertex and shading kernels anew (some 85 ms at 256^2 against a 3 ms
frame), and under coverage samples every new fragment count compiled two more. The oracle here is
Dr.Jit's own kernel history: the render's ``new_kernels`` counts the kernels it did not find
among the process's. The image must also change (the new value reached the kernel) and the first
scene, rendered again, must come back bit for bit (no value left behind in a reused kernel).

What does change the kernels, by design: a material value that every object comes to share, or
stops sharing (a parameter, or a gather by object), and a new shared exponent p (the power's
multiplications are compiled in); and a path no frame took before (the tiled pass, clipping, a new
order of the objects, which their content orders) compiles once.
"""
from __future__ import annotations

import copy

import drjit as dr
import numpy as np
import pytest

from raster import backend, pipeline
from conftest import BACKEND, make_scene

pytestmark = pytest.mark.usefixtures("each_backend")   # on llvm, and on cuda where there is a GPU

BASE = {
    "objects": [{"shape": "sphere", "subdivisions": 2, "translate": [0.0, 0.0, -0.3],
                 "material": {"kd": [0.6, 0.5, 0.4], "ks": [0.3, 0.3, 0.3], "ka": [0.2, 0.2, 0.2], "p": 40.0}},
                {"shape": "plane", "size": 6.0, "translate": [0.0, -1.0, 0.0],
                 "material": {"kd": [0.3, 0.6, 0.3], "ks": [0.3, 0.3, 0.3], "ka": [0.2, 0.2, 0.2], "p": 40.0}}],
    "lights": [{"type": "point", "position": [2.0, 3.0, 2.0], "intensity": [15.0, 15.0, 15.0]},
               {"type": "directional", "direction": [-1.0, -1.0, -0.5], "irradiance": [0.5, 0.4, 0.3]},
               {"type": "ambient", "intensity": [0.1, 0.1, 0.1]}],
    "camera": {"eye": [0.0, 0.6, 3.5], "target": [0.0, 0.0, 0.0], "fov": 45.0},
}


def _set(path, value):
    def change(d):
        *head, last = path
        for k in head:
            d = d[k]
        d[last] = value
    return change


def _every_ks(d):
    for o in d["objects"]:
        o["material"]["ks"] = [0.6, 0.5, 0.1]      # still one value for all: a kernel parameter


CHANGES = {
    "camera eye": _set(("camera", "eye"), [0.1, 0.7, 3.4]),
    "camera target": _set(("camera", "target"), [0.1, -0.1, 0.0]),
    "camera fov": _set(("camera", "fov"), 50.0),
    "object translation": _set(("objects", 0, "translate"), [0.2, 0.1, -0.3]),
    "object rotation": _set(("objects", 0, "rotate"), [5.0, 10.0, 0.0]),
    "object scale": _set(("objects", 0, "scale"), 0.8),
    "point light position": _set(("lights", 0, "position"), [-2.0, 3.0, 1.0]),
    "point light intensity": _set(("lights", 0, "intensity"), [9.0, 12.0, 15.0]),
    "directional light direction": _set(("lights", 1, "direction"), [1.0, -1.0, 0.0]),
    "directional light irradiance": _set(("lights", 1, "irradiance"), [0.2, 0.2, 0.6]),
    "ambient intensity": _set(("lights", 2, "intensity"), [0.3, 0.2, 0.1]),
    "one object's k_d": _set(("objects", 0, "material", "kd"), [0.9, 0.1, 0.1]),   # (gathered by object)
    "every object's k_s": _every_ks,
}

MODES = {"1 spp": {"spp": 1}, "4 spp": {"spp": 4}, "4x MSAA": {"spp": 4, "shading_rate": "pixel"},
         "coverage 16": {"spp": 1, "coverage_samples": 16}}


def _render(doc, render, width=48):
    # (a film of its own per mode: the film's size is compiled in, so no mode reuses another's kernels)
    sc = make_scene(doc["objects"], lights=doc["lights"], camera=doc["camera"], film={"width": width, "height": 40},
                    render=render)
    return pipeline.render(sc, kernel_stats=True)


@pytest.mark.parametrize("mode", list(MODES))
def test_a_changed_value_compiles_no_kernel(mode):
    render, width = dict(MODES[mode], shading="phong"), 48 + 2 * list(MODES).index(mode)
    first = _render(BASE, render, width)
    again = _render(BASE, render, width)
    assert again.stats["new_kernels"] == 0
    np.testing.assert_array_equal(again.rgb, first.rgb)
    compiled = {}
    for name, change in CHANGES.items():
        doc = copy.deepcopy(BASE)
        change(doc)
        img = _render(doc, render, width)
        assert np.abs(img.rgb - first.rgb).max() > 1e-3, f"{name}: the image did not change"
        compiled[name] = img.stats["new_kernels"]
    assert compiled == dict.fromkeys(CHANGES, 0)
    back = _render(BASE, render, width)
    np.testing.assert_array_equal(back.rgb, first.rgb)
    np.testing.assert_array_equal(back.z, first.z)



def _kernel_hash(x):
    """The hash of the kernel that reads ``x`` once (x * 2)."""
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    dr.eval(x * 2)
    return [h["hash"] for h in dr.kernel_history() if h["type"] == dr.KernelType.JIT][-1]


def test_numpy_memory_reads_the_same_kernel_wherever_numpy_put_it():
    """Dr.Jit reads a numpy array's memory where it lies and compiles the loads' alignment into the
    kernel; numpy allocates on a 16-byte grid, so the vertex kernel hashed differently from one
    process to the next and missed the kernel cache on disk about half the time. Every upload goes
    through a 64-byte aligned copy (backend.from_numpy): the same kernel at every offset."""
    F = backend.get(BACKEND["name"], "single").Float
    buf = np.zeros(4096 * 4 + 128, np.uint8)
    base = -buf.ctypes.data % 64
    views = [buf[base + off:base + off + 4096 * 4].view(np.float32) for off in (0, 16, 32, 48)]
    for v in views:
        v[...] = np.arange(4096, dtype=np.float32)
    raw = {_kernel_hash(F(v)) for v in views}
    if len(raw) == 1:
        pytest.skip("this Dr.Jit compiles no alignment of numpy memory in")
    assert len({_kernel_hash(backend.from_numpy(F, v)) for v in views}) == 1
    np.testing.assert_array_equal(backend.from_numpy(F, views[1]).numpy(), views[1])
