"""Resolve: the box filter from samples to pixels.

A pixel's value is the mean of its spp colour samples (each sample an equal share
of the pixel's area); uncovered samples count as black, so the pixel is its area
average over the film, and A is the covered fraction of its samples.
Samples are stored pixel-major (index = pixel * S + s), so the mean is a block sum.
Z and the AOVs are not averaged: they are point samples at the pixel centre (centre_samples).
``raster.resolve(samples)`` is the primitive: the box filter over (H, W, S, C) numpy samples.
"""
from __future__ import annotations

import math

import drjit as dr
import numpy as np

from . import backend, depth
from .backend import fills_packets, get, packets
from .errors import RasterError
from .interpolate import fragments, ray_length
from .primitive import callable_module
from .resources import FLOAT64_PAST     # samples per pixel past which the box filter sums in float64

# Where a pixel's samples fill its stride (no pixel-centre slot: the RGBA frame) and the stride is a
# packet's size (2, 4, 8 or 16), each pixel reads its samples of a channel, and their covered flags,
# as one packet: a contiguous load, where S scalar gathers were S masked gathers that LLVM expands
# into a branch and a load per lane on CPUs without fast gathers (backend.FAST_GATHER). Off: the
# scalar gathers (for bench.experiments toggle). The same sums in the same order: the same bits.
PACKETS = True


def _by_packets(samples_per_pixel: int, stride: int) -> bool:
    return PACKETS and fills_packets(samples_per_pixel, stride)


def box(values, samples_per_pixel: int, stride: int, covered=None):
    """Mean of the first ``samples_per_pixel`` of every ``stride`` consecutive samples; with
    ``covered`` (a mask per sample) the other samples count as zero whatever they hold.

    Past FLOAT64_PAST samples the sum runs in float64: in float32 its rounding grows with the
    sample count (6e-7 of the value at 1024 spp, measured on the cosine checks), which the
    harness would see as error; up to 16 it stays under 2.5e-7, and float64 would cost 15-20%
    of a 4 or 16 spp frame of Spot at 512 x 512 (measured).
    """
    if samples_per_pixel <= FLOAT64_PAST:
        # each pixel gathers its samples, every channel in the same kernel as what reads the image;
        # dr.block_reduce ran one kernel per channel, 5 ms each for 1024^2 x 5 slots (measured)
        leaf = type(values) if dr.depth_v(values) == 1 else type(values[0])
        UInt32 = dr.uint32_array_t(leaf)
        if _by_packets(samples_per_pixel, stride):
            pixels = dr.arange(UInt32, dr.width(values) // stride)
            on = packets(covered, pixels, stride) if covered is not None else None
            def mean(channel):
                # uncovered slots were never written (dr.empty): select, never arithmetic, drops them
                rows = packets(channel, pixels, stride)
                total = rows[0] if on is None else dr.select(on[0], rows[0], 0.0)
                for k in range(1, stride):
                    total += rows[k] if on is None else dr.select(on[k], rows[k], 0.0)
                return total * (1.0 / samples_per_pixel)
            return mean(values) if dr.depth_v(values) == 1 else type(values)(*[mean(c) for c in values])
        first = dr.arange(UInt32, dr.width(values) // stride) * stride
        def sample(k):
            if covered is None:
                return dr.gather(type(values), values, first + k)
            on = dr.gather(type(covered), covered, first + k)
            return dr.select(on, dr.gather(type(values), values, first + k, on), 0.0)
        total = sample(0)
        for k in range(1, samples_per_pixel):
            total += sample(k)
        return total * (1.0 / samples_per_pixel)
    if dr.depth_v(values) > 1:              # a channel at a time: one float64 temporary alive, not three
        return type(values)(*[box(values[c], samples_per_pixel, stride, covered) for c in range(len(values))])
    if covered is not None:                 # and the slots past the colour samples (the centre's) as zero
        slot = dr.arange(dr.uint32_array_t(type(covered)), dr.width(covered)) % stride
        values = dr.select(covered & (slot < samples_per_pixel), values, 0.0)
    F64 = dr.float64_array_t(type(values))
    out = dr.block_reduce(dr.ReduceOp.Add, F64(values), stride)
    return type(values)(out * (1.0 / samples_per_pixel))

def fraction(covered, samples_per_pixel: int, stride: int):
    """A: the covered fraction of each pixel's first ``samples_per_pixel`` samples."""
    UInt32 = dr.uint32_array_t(type(covered))
    if samples_per_pixel > FLOAT64_PAST:          # an exact integer count, 4 bytes a sample
        slot = dr.arange(UInt32, dr.width(covered)) % stride
        count = dr.block_reduce(dr.ReduceOp.Add, dr.select(covered & (slot < samples_per_pixel), UInt32(1),
                                                           UInt32(0)), stride)
        return dr.float32_array_t(UInt32)(count) * (1.0 / samples_per_pixel)
    count = UInt32(0)
    if _by_packets(samples_per_pixel, stride):
        on = packets(covered, dr.arange(UInt32, dr.width(covered) // stride), stride)
        for k in range(samples_per_pixel):
            count += dr.select(on[k], 1, 0)
        return dr.float32_array_t(UInt32)(count) * (1.0 / samples_per_pixel)
    first = dr.arange(UInt32, dr.width(covered) // stride) * stride
    for k in range(samples_per_pixel):
        count += dr.select(dr.gather(type(covered), covered, first + k), 1, 0)
    return dr.float32_array_t(UInt32)(count) * (1.0 / samples_per_pixel)


AOV_TYPES = {"position": "Array3f", "normal": "Array3f", "uv": "Array2f", "triangle": "Float32"}


def centre_samples(T, scene, g, st, pattern, S: int, vis, covered, s, aovs, want_z: bool = True):
    """Z (None without ``want_z``) and the AOVs, point-sampled at each pixel centre (the last of the S
    slots).

    In single precision Z comes straight from the depth the z-buffer kept (float32 w from the
    exact edge functions, ~1e-7 relative: no second pass over the fragments); double precision
    interpolates it again from the unsnapped vertices.
    """
    W, H = scene.film.width, scene.film.height
    centre = S - 1
    z = dr.full(T.Float, math.inf, W * H) if want_z else None
    out = {name: dr.zeros(getattr(T, AOV_TYPES[name]), W * H) for name in aovs}
    exact_z = want_z and T.precision == "double"
    if want_z and not exact_z:
        pix = dr.arange(T.UInt32, W * H)
        key = dr.gather(T.UInt64, vis, pix * S + centre)
        w_key = T.Float(dr.reinterpret_array(T.Float32, T.UInt32(key >> 32)))
        z = dr.select(key != depth.EMPTY, w_key * ray_length(T, scene, pix % W, pix // W), math.inf)
    if not (aovs or exact_z):
        return z, out
    idx = dr.compress(covered & (s == centre))
    if dr.width(idx):
        frag, prim, _ = fragments(T, scene, g, st, pattern, S, vis, idx)
        pixel = idx // S
        if exact_z:
            dr.scatter(z, frag.depth * ray_length(T, scene, pixel % W, pixel // W), pixel)
        eye = backend.parameter(T.Array3f, *scene.camera.eye)
        values = {"position": frag.position + eye, "normal": frag.normal, "uv": frag.uv,
                  "triangle": T.Float32(prim + 1)}
        for name in aovs:
            dr.scatter(out[name], values[name], pixel)
    return z, out


def resolve(samples, covered=None, backend: str = "llvm"):
    """The box filter: (H, W, S, C) samples (numpy) to (H, W, C) pixels, each the mean of its S
    samples; with ``covered`` (H, W, S) booleans the uncovered samples count as 0 (black)."""
    a = np.asarray(samples, dtype=np.float32)
    if a.ndim != 4:
        raise RasterError(f"samples must be (H, W, S, C), got shape {a.shape}")
    H, W, S, C = a.shape
    T = get(backend, "single")
    flat = a.reshape(-1, C)
    values = [T.Float(flat[:, c].tolist()) for c in range(C)]
    mask = None
    if covered is not None:
        m = np.asarray(covered, dtype=bool)
        if m.shape != (H, W, S):
            raise RasterError(f"covered must be (H, W, S) = {(H, W, S)}, got shape {m.shape}")
        mask = T.Bool(m.reshape(-1).tolist())
    out = [np.array(box(v, S, S, mask)) for v in values]
    return np.stack(out, -1).reshape(H, W, C).astype(np.float32)


callable_module(__name__, resolve)
