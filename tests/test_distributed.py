"""References and sweeps on Dask: the same results as in one process, with real schedulers and workers.

The oracle is the serial build: two serial builds are bit-identical (test_references), so a build
whose units ran on other processes, in any order, with a worker killed on the way, must be too.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from cli.main import main
from raster import compare
from raster.errors import RasterError
from references import distributed as dist, store

ROOT = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).parent / "dask"


def small_check(folder: Path, batches=6, spp=16, name="fa") -> Path:
    """falloff_above with fewer, smaller batches: a reference in about a second."""
    text = (ROOT / "scenes" / "checks" / "falloff_above.toml").read_text()
    text = text.replace("batches = 64", f"batches = {batches}").replace("spp = 64", f"spp = {spp}")
    p = folder / f"{name}.toml"
    p.write_text(text)
    return p


def pixels(folder: Path) -> np.ndarray:
    [exr] = list(folder.glob("*.exr"))
    return compare.read(exr)[0]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    folder = tmp_path_factory.mktemp("serial")
    scene = small_check(folder)
    assert main(["reference", "build", str(scene), "--store", str(folder / "store")]) == 0
    return scene, pixels(folder / "store")


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """`dask scheduler` and `dask worker` (two worker processes) as separate processes, over TCP."""
    folder = tmp_path_factory.mktemp("dask")
    info = folder / "scheduler.json"
    procs = [subprocess.Popen([str(DASK), "scheduler", "--scheduler-file", str(info), "--port", "0",
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    for _ in range(300):
        if info.exists() and info.stat().st_size:
            break
        time.sleep(0.1)
    address = json.loads(info.read_text())["address"]
    procs.append(subprocess.Popen([str(DASK), "worker", "--scheduler-file", str(info), "--nworkers", "2",
                                   "--nthreads", "1", "--no-dashboard"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, start_new_session=True))
    with distributed.Client(address, timeout="30s") as c:
        c.wait_for_workers(2, timeout=120)
    yield address, procs[1]
    for p in procs:
        os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        p.wait(timeout=30)


def test_a_build_on_a_local_cluster_is_bit_identical_to_the_serial_one(serial, tmp_path):
    scene, expected = serial
    assert main(["reference", "build", str(scene), "--store", str(tmp_path), "--workers", "2"]) == 0
    assert np.array_equal(pixels(tmp_path), expected)


def test_a_build_on_a_separate_scheduler_and_workers_is_bit_identical(serial, scheduler, tmp_path):
    scene, expected = serial
    address, _ = scheduler
    assert main(["reference", "build", str(scene), "--store", str(tmp_path), "--scheduler", address]) == 0
    assert np.array_equal(pixels(tmp_path), expected)
    with distributed.Client(address) as c:      # each worker: a spawned process, its own Dr.Jit pool
        threads = c.run(lambda: __import__("drjit").thread_count())
        assert set(threads.values()) == {max(1, os.cpu_count() // 2)}


def test_a_worker_killed_mid_build_loses_nothing(scheduler, tmp_path):
    """SIGKILL one worker process while the batches run: Dask reruns its units elsewhere, and the
    reference is the serial one, bit for bit."""
    import psutil
    address, workers = scheduler
    scene = small_check(tmp_path, batches=12, spp=256, name="killed")
    assert main(["reference", "build", str(scene), "--store", str(tmp_path / "serial")]) == 0
    children = psutil.Process(workers.pid).children()
    victim = children[0]
    killed = []

    def progress(k, n):
        if k == 2 and not killed:
            victim.send_signal(signal.SIGKILL)
            killed.append(victim.pid)
    st = store.Store(tmp_path / "dask")
    with dist.cluster(address) as client:
        out = st.build(scene, progress=progress, runner=dist.runner(client))
        assert killed and not psutil.pid_exists(killed[0]) or psutil.Process(killed[0]).status() == "zombie"
    got, names, _ = compare.read(out)
    want = pixels(tmp_path / "serial")
    assert np.array_equal(got, want), str([(n, float(np.abs(got - want)[..., i].max())) for i, n in enumerate(names) if np.abs(got - want)[..., i].max() > 0])
    assert json.loads((tmp_path / "dask" / "manifest.json").read_text())   # the manifest, written last


def test_a_sweep_on_workers_has_the_serial_errors_and_says_where_it_was_timed(tmp_path):
    scene = small_check(tmp_path, batches=4, spp=16, name="sw")
    args = ["sweep", str(scene), "--axis", "spp=1,4", "--mitsuba-spp", "1,4", "--mitsuba-samplers", "ldsampler",
            "--repeats", "2"]
    assert main(args + ["--out", str(tmp_path / "serial")]) == 0
    assert main(args + ["--out", str(tmp_path / "dask"), "--workers", "2"]) == 0
    a = json.loads((tmp_path / "serial" / "sweep.json").read_text())["rows"]
    b = json.loads((tmp_path / "dask" / "sweep.json").read_text())["rows"]
    # ldsampler takes 4 samples when asked for 1: one Mitsuba row, in both
    assert [(r["renderer"], r["spp"]) for r in a] == [(r["renderer"], r["spp"]) for r in b] == \
        [("raster", 1), ("raster", 4), ("mitsuba", 4)]
    for x, y in zip(a, b):
        assert x["rel_mse"] == y["rel_mse"] and x["mae_interior"] == y["mae_interior"]
        assert y["time_ms"] > 0 and y["host"] and y["machine"]


def test_a_worker_whose_scene_differs_is_refused(tmp_path):
    scene = small_check(tmp_path)
    from raster import scene as scene_mod
    sc = scene_mod.load(scene)
    with pytest.raises(RasterError, match="same checkout"):
        dist._load(str(scene), sc.reference, "0" * 64)


def test_a_scene_built_in_python_is_not_sent(tmp_path):
    from raster import scene as scene_mod
    sc = scene_mod.load(small_check(tmp_path))
    sc.path = None
    with pytest.raises(RasterError, match="from a file"):
        dist.runner(object())(sc, [("moments", 1)])


def test_an_unreachable_scheduler_is_one_line_and_exit_2(serial, tmp_path, capsys):
    scene, _ = serial
    code = main(["reference", "build", str(scene), "--store", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err
    assert code == 2 and "cannot reach the Dask scheduler" in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.glob("*"))


def test_a_unit_that_fails_on_a_worker_stops_the_build_with_one_clear_error(tmp_path):
    """The client's scene differs from the file the workers read (edited after loading): every unit
    is refused, and the build stops with the worker's message (the store writes nothing before
    every unit is back)."""
    from raster import scene as scene_mod
    from references import tables
    path = small_check(tmp_path)
    sc = tables.ensure(scene_mod.load(path))
    sc.lights[0].intensity = tuple(2 * x for x in sc.lights[0].intensity)
    from references import mitsuba_scene
    with dist.cluster(workers=1) as client:
        with pytest.raises(RasterError, match="same checkout"):
            mitsuba_scene.render_batches(sc, runner=dist.runner(client))
