"""Test-only oracles that need the pipeline's own stages."""
from __future__ import annotations

import drjit as dr
import numpy as np

from raster import backend, coverage, geometry, pipeline
from raster.scene import Scene


def sample_counts(scene: Scene) -> np.ndarray:
    """How many triangles cover each sample, before the depth test: (H, W, spp) integers.

    The coverage stage's own account, for watertightness checks (no sample covered
    twice by a surface, none missed): of every triangle the scene draws, the back faces that a
    closed mesh's front faces hide (which the render skips: geometry.hidden_back_faces) included.
    """
    T = backend.get(scene.render.backend, scene.render.precision)
    W, H = scene.film.width, scene.film.height
    pattern = coverage.sample_pattern(scene.render.spp)
    S = len(pattern)
    counts = dr.zeros(T.UInt32, W * H * S)
    meshes = [geometry.object_mesh(o) for o in scene.objects]
    skip, geometry.SKIP_HIDDEN_BACKS = geometry.SKIP_HIDDEN_BACKS, False
    try:
        _, st = pipeline.geometry_stages(T, scene, meshes)
    finally:
        geometry.SKIP_HIDDEN_BACKS = skip
    if len(st):
        tri, px, py, s = coverage.candidates(T, st, S, pattern=pattern)   # the spans the render uses
        if dr.width(tri):
            X, Y = coverage.sample_position(T, pattern, px, py, s)
            _, inside = coverage.edge_functions(st.gather(tri), X, Y)
            index = (T.UInt32(py) * W + T.UInt32(px)) * S + s
            dr.scatter_add(counts, T.UInt32(1), index, inside)
    return np.array(counts).reshape(H, W, S)
