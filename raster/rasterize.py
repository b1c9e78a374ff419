"""Rasterization: triangles in clip space in, per-sample visibility out (nvdiffrast's rasterize).

    assemble -> cull -> clip -> setup (setup.py) -> z-buffer (depth.py)

``raster.rasterize(pos, tri, resolution, spp)`` runs it on any clip-space triangles and returns a
Raster: per sample the visible triangle (index + 1, 0 where none), its perspective-correct
barycentrics over that triangle's vertices and its view depth w, as numpy arrays of shape
(H, W, spp[, k]) with row 0 at the top. ``raster.interpolate`` then turns per-vertex attributes
into per-sample values. The renderer runs the same stages (run() below) on a scene's vertices.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import drjit as dr
import numpy as np

from . import clip, coverage, depth, interpolate, resources, setup
from .backend import Types, get as backend_types
from .errors import RasterError
from .primitive import callable_module
from .profile import mark


def triangles(T: Types, clip_pos, faces, width: int, height: int, cull_backfaces=False, clip_rows=None):
    """assemble -> cull -> clip -> setup: (the screen triangles ready for coverage, whether any was clipped).
    ``cull_backfaces``: clip.cull's (True, False, or a Bool per triangle).
    ``clip_rows``: clip.vertex_rows of clip_pos, where the vertex stage made them."""
    tris, crossed = clip.assembled(T, clip_pos, faces, cull_backfaces, width, height, clip_rows)
    tris, clipped = clip.clip(T, tris, width, height, crossed)
    mark("clip", *tris.fields())
    st = setup.setup(T, tris, width, height)
    mark("setup", *st.fields())
    return st, clipped


@dataclasses.dataclass
class Raster:
    """The z-buffer's result: for every sample (index (py W + px) S + s) the nearest triangle's key.

    ``triangle``, ``barycentrics`` and ``depth`` are numpy views of it (computed on first use);
    ``samples()`` gives the covered samples as Dr.Jit arrays, for interpolate.
    """
    T: Types
    width: int
    height: int
    pattern: np.ndarray     # (S, 2) the sample offsets inside the pixel
    st: setup.ScreenTriangles
    vis: object             # UInt64 per sample: depth.EMPTY, or (w bits << 32) | screen triangle
    clipped: bool           # whether clipping cut any triangle
    faces: tuple            # 3 x UInt32: the vertex indices of the triangles the ids refer to

    @property
    def S(self) -> int:
        return len(self.pattern)

    @functools.cached_property
    def _samples(self):
        covered, _ = depth.decode(self.T, self.vis)
        idx = dr.compress(covered)
        if dr.width(idx) == 0:
            return idx, None
        return idx, interpolate.sample_barycentrics(self.T, self.st, self.pattern, self.S, self.width, self.vis, idx,
                                                    self.clipped)

    def samples(self):
        """(idx, prim, beta, w, sx, sy, sti) of the covered samples; prim None when none is covered."""
        idx, rest = self._samples
        return (idx, *(rest or (None,) * 6))

    def _full(self, values, fill, k=None):
        """Values of the covered samples scattered into a (H, W, S[, k]) numpy array."""
        idx = self.samples()[0]
        n = self.width * self.height * self.S
        channels = [values] if k is None else [values[c] for c in range(k)]
        out = []
        for v in channels:
            buf = dr.full(type(v), fill, n)
            if dr.width(idx):
                dr.scatter(buf, v, idx)
            out.append(np.array(buf).reshape(self.height, self.width, self.S))
        return out[0] if k is None else np.stack(out, -1)

    @functools.cached_property
    def triangle(self) -> np.ndarray:
        """(H, W, S) int64: the visible triangle's index + 1 (the input's order), 0 where none."""
        idx, prim = self.samples()[:2]
        return self._full(self.T.UInt32(prim + 1) if prim is not None else self.T.UInt32(), 0).astype(np.int64)

    @functools.cached_property
    def barycentrics(self) -> np.ndarray:
        """(H, W, S, 3) float32: perspective-correct barycentrics over the triangle's vertices, 0 where none."""
        beta = self.samples()[2]
        return self._full(beta if beta is not None else self.T.Array3f(), 0.0, 3).astype(np.float32)

    @functools.cached_property
    def depth(self) -> np.ndarray:
        """(H, W, S) float32: the view depth w (clip space's w) of the visible surface, inf where none."""
        w = self.samples()[3]
        return self._full(w if w is not None else self.T.Float(), math.inf).astype(np.float32)


def run(T: Types, clip_pos, faces, width: int, height: int, pattern: np.ndarray, cull_backfaces=False,
        near: float = 0.0, far: float = math.inf, allocated: int = 0, rows=None, clip_rows=None) -> Raster:
    """The stages on Dr.Jit arrays: clip_pos Array4f per vertex, faces 3 x UInt32 per triangle;
    ``rows``: st -> packed tables for later stages, built with the z-buffer's (depth.visibility);
    ``clip_rows``: clip.vertex_rows of clip_pos, where the vertex stage made them."""
    st, clipped = triangles(T, clip_pos, faces, width, height, cull_backfaces, clip_rows)
    vis = depth.visibility(T, st, width, height, pattern, near, far, allocated, rows)
    mark("coverage + z-buffer", vis)
    return Raster(T, width, height, pattern, st, vis, clipped, faces)


def rasterize(pos, tri, resolution, spp: int = 1, cull_backfaces: bool = False, backend: str = "llvm",
              precision: str = "single") -> Raster:
    """Rasterize triangles given in clip space.

    pos: (N, 4) clip-space vertex positions (x, y, z, w), as OpenGL's projection gives them;
    tri: (M, 3) vertex indices, counter-clockwise in NDC for a front face; resolution: (height,
    width); spp: 1, 2, 4, 8, 16 or a square (the samples' pattern: coverage.sample_pattern).
    Everything in front of the near clip plane (z >= -w) is drawn; there is no far plane.
    Ties go to the lower triangle index. Returns a Raster.
    """
    H, W = (int(v) for v in resolution)
    if not (1 <= W <= 16384 and 1 <= H <= 16384):
        raise RasterError(f"resolution {H} x {W} out of range (1 .. 16384 each)")
    pos = np.asarray(pos, dtype=np.float64)
    tri = np.asarray(tri)
    if pos.ndim != 2 or pos.shape[1] != 4:
        raise RasterError(f"pos must be (N, 4) clip-space positions, got shape {pos.shape}")
    if tri.ndim != 2 or tri.shape[1] != 3 or (tri.size and not np.issubdtype(tri.dtype, np.integer)):
        raise RasterError(f"tri must be (M, 3) vertex indices, got shape {tri.shape} of {tri.dtype}")
    if not np.isfinite(pos).all():
        raise RasterError("pos holds NaN or Inf")
    if tri.size and (tri.min() < 0 or tri.max() >= len(pos)):
        raise RasterError(f"tri indexes a vertex out of range (there are {len(pos)})")
    T = backend_types(backend, precision)
    pattern = coverage.sample_pattern(spp)
    budget = resources.check(len(pos), len(tri), W, H, len(pattern), T.precision == "double", T.name)
    if len(tri) == 0:
        none = clip.Triangles(*[dr.zeros(T.Array4f, 0)] * 3, *[dr.zeros(T.Array3f, 0)] * 3, dr.zeros(T.UInt32, 0))
        return Raster(T, W, H, pattern, setup.setup(T, none, W, H),
                      dr.full(T.UInt64, depth.EMPTY, W * H * len(pattern)), False, (T.UInt32(),) * 3)
    c = T.Array4f(*[pos[:, k].tolist() for k in range(4)])
    faces = tuple(T.UInt32(tri[:, k].astype(np.uint32).tolist()) for k in range(3))
    return run(T, c, faces, W, H, pattern, cull_backfaces, allocated=budget["total"])


callable_module(__name__, rasterize)
