"""References and sweeps on a Dask cluster (optional: ``pip install '.[distributed]'``).

A reference is K independent batches, and a sweep a product of settings: the work splits into
units that run anywhere and are combined in a fixed order, so that a build on a cluster is
bit-identical to a serial one.

- **Units.** A reference's are (scene, kind, seed): its K batches and its three one-batch
  partial renders (mitsuba_scene.units). A sweep's error side is (scene, setting): the setting's
  image, judged here against the converged reference; its timings are separate units (below).
- **What crosses the wire:** the scene's path, its [reference] settings, seeds and the setting as
  plain values one way; numpy arrays and numbers back. Each worker loads the scene from its own
  copy of the files and checks that it depicts what the client's does (the identity hash of
  references/store.py), so a worker whose checkout differs fails the unit with a clear message
  instead of rendering something else.
- **Processes.** Dask's nannies start workers with spawn, never fork. :class:`Setup` gives every
  worker process one Dr.Jit pool, sized to its share of the machine's cores
  (dr.set_thread_count(cores / workers on that host)), and its Mitsuba variant is set per process
  by the unit itself.
- **Faults.** A worker that dies mid-unit loses nothing: the scheduler reruns its units elsewhere
  (up to ``retries`` + Dask's allowed failures); a unit that keeps failing stops the build with a
  one-line error naming it. The store writes a reference only when every unit is back: the EXR,
  then the manifest, each atomically.
- **Timings** (sweeps; their units are references/sweep.py's, on_cluster): measured after every untimed unit is done, one at a time per machine (a
  cluster-wide lock per host name), each row saying where it ran.
"""
from __future__ import annotations

import collections
import contextlib
import os
import socket
from pathlib import Path

from raster.errors import RasterError

RETRIES = 2


def _import():
    try:
        import distributed
    except ImportError:
        raise RasterError("--scheduler and --workers need Dask: pip install '.[distributed]'") from None
    return distributed


class Setup:
    """A worker plugin: one Dr.Jit pool per worker process, sized to its share of its machine."""
    name = "raster-setup"

    def __init__(self, per_host: dict):
        self.per_host = per_host

    def setup(self, worker):
        import drjit as dr
        n = self.per_host.get(worker.address.split("://")[-1].rsplit(":", 1)[0], 1)
        dr.set_thread_count(max(1, (os.cpu_count() or 1) // max(n, 1)))


@contextlib.contextmanager
def cluster(scheduler: str | None = None, workers: int | None = None):
    """A Dask client: on the scheduler at ``scheduler`` (e.g. tcp://host:8786), or on a local cluster
    of ``workers`` processes; None when neither is given (everything runs here)."""
    if scheduler is None and workers is None:
        yield None
        return
    if scheduler is not None and workers is not None:
        raise RasterError("give --scheduler or --workers, not both")
    d = _import()
    with contextlib.ExitStack() as stack:
        if scheduler is not None:
            try:
                client = stack.enter_context(d.Client(scheduler, timeout="20s"))
            except (OSError, TimeoutError) as e:
                raise RasterError(f"cannot reach the Dask scheduler at {scheduler} ({e.__class__.__name__}: {e})") \
                    from None
        else:
            import dask
            # the client has likely run Dr.Jit already: a forked worker would keep its thread count
            # and lose its threads (../shared/FACTS.md)
            stack.enter_context(dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}))
            local = stack.enter_context(d.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                       dashboard_address=":0", silence_logs=40,
                                                       scheduler_kwargs={"dashboard": False}))
            client = stack.enter_context(d.Client(local))
        info = client.scheduler_info()["workers"]
        if not info:
            client.wait_for_workers(1, timeout=60)
            info = client.scheduler_info()["workers"]
        hosts = collections.Counter(w["host"] for w in info.values())
        client.register_plugin(_plugin(Setup(dict(hosts))))
        yield client


def _plugin(inner: Setup):
    """``inner`` as a distributed WorkerPlugin (the class is defined on first use: Dask is optional)."""
    d = _import()

    class Plugin(d.WorkerPlugin):
        name = inner.name

        def __init__(self):
            self.inner = inner

        def setup(self, worker):
            self.inner.setup(worker)
    return Plugin()


# --------------------------------------------------------------------------- references
def _load(path: str, reference: dict | None, identity: str):
    """The scene at ``path`` (with the client's [reference] settings, where given); refused if it
    depicts another scene than the client's."""
    from raster import scene as scene_mod
    from . import store, tables
    sc = tables.ensure(scene_mod.load(Path(path)))
    if reference is not None:
        sc.reference = dict(reference)
    mine = store.identity_hash(store.identity(sc))
    if mine != identity:
        raise RasterError(f"the scene on worker {socket.gethostname()} is not the client's (identity "
                          f"{mine[:12]} against {identity[:12]}): give every machine the same checkout", path)
    return sc


_CACHE: dict = {}


def reference_unit(path: str, reference: dict, identity: str, kind: str, seed: int):
    """One unit of a reference, on a worker: (kind, seed) of the scene at ``path``."""
    from . import mitsuba_scene
    sc = _load(path, reference, identity)
    cache = _CACHE.setdefault((path, identity), {})
    if len(_CACHE) > 8:                      # a worker serves many scenes: keep the last few
        _CACHE.pop(next(iter(_CACHE)))
    # with the kind of machine it ran on: a build refuses to combine units of different kinds
    return mitsuba_scene.render_unit(sc, kind, seed, cache), mitsuba_scene.machine_kind(reference.get("variant"))


def runner(client):
    """A mitsuba_scene.render_batches runner that renders the units on ``client``'s cluster."""
    def run(scene, specs, progress=None):
        from . import store
        if scene.path is None:
            raise RasterError("a scene built in Python cannot be sent to workers: render it from a file")
        ident = store.identity_hash(store.identity(scene))
        path = str(Path(scene.path).resolve())
        futures = [client.submit(reference_unit, path, dict(scene.reference), ident, kind, seed, pure=False,
                                 retries=RETRIES, key=f"raster-reference-{scene.name}-{ident[:12]}-{kind}-{seed}")
                   for kind, seed in specs]
        return gather(futures, specs, scene.name, progress)
    return run


def gather(futures, specs, name: str, progress=None) -> list:
    """The futures' results in their order, ``progress(k, K)`` as moments batches complete; one clear
    error (and every other unit cancelled) when one fails for good."""
    d = _import()
    index = {f.key: i for i, f in enumerate(futures)}
    out = [None] * len(futures)
    K = sum(kind == "moments" for kind, _ in specs)
    done = 0
    try:
        for f in d.as_completed(futures):
            i = index[f.key]
            try:
                out[i] = f.result()
            except RasterError:
                raise
            except Exception as e:
                kind, seed = specs[i]
                raise RasterError(f"unit {kind} (seed {seed}) failed on the cluster after its retries "
                                  f"({e.__class__.__name__}: {str(e).splitlines()[0] if str(e) else 'no detail'})",
                                  name) from None
            if specs[i][0] == "moments":
                done += 1
                if progress:
                    progress(done, K)
    except BaseException:
        for f in futures:
            f.cancel()
        raise
    return out
