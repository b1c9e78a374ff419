"""This machine's limit for a frame: a roofline lower bound on its time, from measured peaks.

    t_limit = max(fragment flops / peak FLOP/s,  bytes moved / memory bandwidth)

Peaks are measured here, on the machine the bench runs on:
- peak FLOP/s: numpy's float32 matrix product (OpenBLAS, every core, FMA units saturated), the best
  this CPU does on dense arithmetic;
- bandwidth: a Dr.Jit kernel y = 2x + 1 over 2^25 floats (128 MiB read, 128 MiB written, every core),
  the STREAM "scale" pattern in our own backend.

The work a frame must do, at the least (counted from the lecture's pipeline, not from our kernels):
- per sample: the coverage test and depth, three edge functions and w = 1 / sum(lambda_i / w_i),
  COVERAGE_FLOPS;
- per shaded fragment: perspective-correct interpolation of position, normal and uv and the
  Blinn-Phong model for each point light (normalize n and v, l, 1/r^2, n.l, h, (n.h)^p with
  pow = exp2(p log2 x)), FRAGMENT_FLOPS + LIGHT_FLOPS per light, counted from the GLSL of
  bench/llvmpipe.py;
- bytes: the z-buffer (8-byte key read and written per sample), the samples' colour (12 bytes per
  sample at spp > 1, resolved after), and the image written once: RGBA in float32, 16 bytes per
  pixel (the bench's frame; GL's has the same). Triangles' vertex data (~100 bytes each) are read once.
A frame can be no faster than this; what fraction of it a renderer reaches is limit / its time.
"""
from __future__ import annotations

import functools
import time

import numpy as np

COVERAGE_FLOPS = 20        # 3 edge functions (2 mul, 2 sub each), w (3 fma, rcp), the depth compare
FRAGMENT_FLOPS = 90        # barycentrics (6), 1/w (4), position/normal/uv interpolation (8 x 3 x 2),
                           # normalize n and v (2 x 9), the ambient term (6)
LIGHT_FLOPS = 70           # d, r2, l, E (15), n.l and the diffuse term (12), h (12), n.h, clamp, pow (25), sum (6)
PIXEL_BYTES = 16           # RGBA, float32 (the bench's frame, the same output as GL's)
SAMPLE_BYTES = 16          # the z-buffer's 8-byte key, read and written
SAMPLE_COLOUR_BYTES = 12   # a colour sample (spp > 1), written and read by the resolve: counted once each way
TRIANGLE_BYTES = 100       # three vertices' position, normal and uv, and the indices


@functools.cache
def measure() -> dict:
    """{'gflops': peak float32 GFLOP/s, 'gbytes': memory bandwidth in GB/s}, best of a few tries."""
    a = np.random.default_rng(0).standard_normal((2048, 2048), dtype=np.float32)
    a @ a
    best = min(_timed(lambda: a @ a) for _ in range(5))
    gflops = 2 * 2048 ** 3 / best / 1e9
    import drjit as dr
    from drjit.llvm import Float
    n = 1 << 25
    x = Float(dr.arange(dr.llvm.UInt32, n))
    dr.eval(x)
    def scale():
        y = x * 2.0 + 1.0
        dr.eval(y)
        dr.sync_thread()
    scale()
    best = min(_timed(scale) for _ in range(5))
    return {"gflops": gflops, "gbytes": 2 * 4 * n / best / 1e9}


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def frame_limit_ms(row: dict, point_lights: int = 1, peaks: dict | None = None) -> dict:
    """The roofline bound of a bench row (its pixels, samples, fragments and triangles)."""
    peaks = peaks or measure()
    pixels = row["width"] * row["height"]
    spp = row["spp"]
    samples = row["fragments"]                          # covered samples
    shaded = samples if row.get("shading_rate", "sample") == "sample" or spp == 1 else samples / spp
    flops = samples * COVERAGE_FLOPS + shaded * (FRAGMENT_FLOPS + point_lights * LIGHT_FLOPS)
    nbytes = (pixels * spp * SAMPLE_BYTES + pixels * PIXEL_BYTES + row["triangles"] * TRIANGLE_BYTES
              + (2 * samples * SAMPLE_COLOUR_BYTES if spp > 1 else 0))
    t_flops = flops / (peaks["gflops"] * 1e9)
    t_bytes = nbytes / (peaks["gbytes"] * 1e9)
    return {"limit_ms": 1e3 * max(t_flops, t_bytes), "bound": "compute" if t_flops >= t_bytes else "memory",
            "gflop": flops / 1e9, "mbytes": nbytes / 1e6}
