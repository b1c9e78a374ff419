"""Property tests (hypothesis): random triangles, cameras and lights."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import oracles
from raster import geometry, pipeline
from conftest import CANON, canon_scene, flat_mesh, make_scene

N = 32
SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
coord = st.floats(-1.5, 1.5, allow_nan=False)
depth = st.floats(0.3, 20.0, allow_nan=False)


@st.composite
def triangles_3d(draw, n=1):
    """Triangles in front of the canonical camera, at random depths (so that perspective matters)."""
    out = []
    for _ in range(n):
        vs = []
        for _ in range(3):
            z = draw(depth)
            vs.append([draw(coord) * z, draw(coord) * z, -z])
        out.append(vs)
    return np.array(out)


@SETTINGS
@given(triangles_3d())
def test_barycentrics_lie_in_the_unit_simplex_on_covered_samples(tri):
    mesh = geometry.from_arrays(tri[0], [[0, 1, 2]], uv=[[0, 0], [1, 0], [0, 1]])
    img = pipeline.render(canon_scene([{"data": mesh}], N, 1), aovs=("uv",))
    seen = np.isfinite(img.z)
    b1, b2 = img.aovs["uv"][seen][:, 0], img.aovs["uv"][seen][:, 1]
    assert (b1 >= -1e-6).all() and (b2 >= -1e-6).all() and (b1 + b2 <= 1 + 1e-5).all()
    assert np.isfinite(img.rgb).all()


@SETTINGS
@given(st.floats(8, 24), st.floats(8, 24), st.lists(st.floats(0, 2 * np.pi), min_size=5, max_size=30, unique=True),
       st.sampled_from([1, 4, 16]))
def test_random_fans_are_watertight(cx, cy, angles, spp):
    a = np.sort(np.array(angles))
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))
    if gaps.max() >= 0.9 * np.pi or gaps.min() < 1e-6:
        return                                     # not a closed, non-degenerate fan
    c = np.array([cx, cy])
    ring = c + 80 * np.stack([np.cos(a), np.sin(a)], 1)
    tris = [[c, ring[i], ring[(i + 1) % len(a)]] for i in range(len(a))]
    counts = oracles.sample_counts(canon_scene([{"data": flat_mesh(tris, N)}], N, spp))
    assert counts.max() == 1                                # never twice
    inscribed = 80 * np.cos(gaps.max() / 2)                 # inside the fan's inscribed circle: never missed
    yy, xx = np.mgrid[0:N, 0:N] + 0.5
    inner = np.hypot(xx - cx, yy - cy) < inscribed - 1
    assert (counts[inner] == 1).all()


light = st.fixed_dictionaries({"type": st.just("point"),
                               "position": st.lists(st.floats(-3, 3), min_size=3, max_size=3),
                               "intensity": st.lists(st.floats(0, 20), min_size=3, max_size=3)})


def superposition(l1, l2, ks, p):
    objs = [{"shape": "sphere", "subdivisions": 2, "translate": [0, 0, -3.0], "material": {"kd": 0.5, "ks": ks, "p": p}}]
    cam = dict(CANON)
    r = lambda ls: pipeline.render(make_scene(objs, lights=ls, camera=cam, film={"width": N, "height": N})).rgb
    np.testing.assert_allclose(r([l1, l2]), r([l1]) + r([l2]), rtol=1e-5, atol=1e-6)


# the two slowest properties: a few examples in the quick tier, the rest of the 25 in the full tier
LIGHTS = (light, light, st.floats(0, 1), st.floats(1, 200))
test_superposition_of_random_lights = settings(SETTINGS, max_examples=8)(given(*LIGHTS)(superposition))
test_superposition_of_random_lights_more_examples = pytest.mark.slow(
    settings(SETTINGS, max_examples=17)(given(*LIGHTS)(superposition)))


@SETTINGS
@given(st.lists(st.floats(-1e5, 1e5), min_size=3, max_size=3), st.sampled_from([1e-3, 0.1, 10.0, 1e3]))
def test_translation_and_scale_invariance(offset, s):
    o = np.array(offset)
    def scene(o, s):
        v = lambda p: list(np.asarray(p, float) * s + o)
        return make_scene([{"shape": "sphere", "subdivisions": 2, "scale": s, "translate": v([0, 0, -3]),
                            "material": {"kd": 0.6, "ks": 0.3, "p": 20.0}}],
                          lights=[{"type": "point", "position": v([1, 2, 0]), "intensity": [5 * s * s] * 3}],
                          camera={"eye": v([0, 0, 0]), "target": v([0, 0, -1]), "fov": 60.0,
                                  "near": 0.1 * s, "far": 100 * s}, film={"width": N, "height": N})
    base = pipeline.render(scene(np.zeros(3), 1.0)).rgb
    moved = pipeline.render(scene(o, s)).rgb
    assert np.abs(moved - base).max() <= 1e-5 * base.max()


def submission_order(tris, rnd):
    """The scene's objects (here one triangle each) in any order: the same image, bit for bit."""
    order = list(range(len(tris)))
    rnd.shuffle(order)
    def render(ts):
        objs = [{"data": geometry.from_arrays(t, [[0, 1, 2]]), "material": {"kd": 0.5}} for t in ts]
        sc = make_scene(objs, camera=dict(CANON),
                        lights=[{"type": "directional", "direction": [0.3, -0.5, -1.0]}],
                        film={"width": N, "height": N}, render={"spp": 4})
        return pipeline.render(sc, aovs=("normal",))          # each triangle its own normal and shade
    a, b = render(tris), render(tris[order])
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.z, b.z)
    np.testing.assert_array_equal(a.aovs["normal"], b.aovs["normal"])


ORDERS = (triangles_3d(6), st.randoms(use_true_random=False))
test_submission_order_does_not_change_the_image = settings(SETTINGS, max_examples=4)(given(*ORDERS)(submission_order))
test_submission_order_does_not_change_the_image_more_examples = pytest.mark.slow(
    settings(SETTINGS, max_examples=21)(given(*ORDERS)(submission_order)))
