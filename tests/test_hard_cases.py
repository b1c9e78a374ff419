"""The cases that break rasterizers: each has an oracle (no NaN, no Inf, bounded, and the right answer)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import oracles
from raster import geometry, pipeline, resources
from raster.errors import RasterError
from conftest import CANON, canon_scene, flat_mesh, make_scene, plane_hits, render_peak, sphere_scene

N = 48


def finite(img):
    assert np.isfinite(img.rgb).all() and np.isfinite(img.alpha).all()
    assert not np.isnan(img.z).any()
    for a in img.aovs.values():
        assert np.isfinite(a).all()


# --------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("cull", [False, True])
def test_camera_inside_a_closed_mesh(cull):
    sc = canon_scene([{"shape": "sphere", "radius": 3.0, "subdivisions": 4}], N, 4, cull_backfaces=cull)
    img = pipeline.render(sc, aovs=("normal",))
    finite(img)
    if cull:      # from inside, every face is a back face
        assert img.alpha.sum() == 0
    else:         # the inside surface all round: everything covered, at the sphere's distance
        assert (img.alpha == 1).all()
        assert (img.z <= 3.0 + 1e-5).all() and (img.z > 3.0 * math.cos(math.radians(4))).all()


def test_sliver_and_degenerate_triangles_stay_finite_and_exact():
    tris = [[[2.0, 10.0], [46.0, 10.0 + 1e-7 * 44], [24.0, 10.0 + 2e-7 * 44]],   # one edge 1e-7 of the others
            [[5.0, 30.0], [40.0, 30.000001], [40.0, 30.000001]],                # two vertices equal
            [[5.0, 40.0], [20.0, 40.0], [35.0, 40.0]],                          # collinear
            [[3.3, 3.3], [44.1, 3.6], [20.2, 20.9]]]                            # a normal one, for contrast
    sc = canon_scene([{"data": flat_mesh(tris, N)}], N, 16)
    img = pipeline.render(sc, aovs=("position", "normal", "uv"))
    finite(img)
    counts = oracles.sample_counts(sc)
    assert counts.max() == 1
    area = 0.5 * abs((44.1 - 3.3) * (20.9 - 3.3) - (3.6 - 3.3) * (20.2 - 3.3))
    assert abs(img.alpha.sum() - area) < 0.05 * area


def test_huge_triangle_far_past_the_viewport_covers_every_sample_once():
    s = 1e7
    mesh = geometry.from_arrays([[-s, -s, -1.0], [s, -s, -1.0], [0.0, s, -1.0]], [[0, 1, 2]],
                                uv=[[0, 0], [1, 0], [0.5, 1]])
    sc = canon_scene([{"data": mesh}], N, 4)
    counts = oracles.sample_counts(sc)
    assert counts.min() == 1 and counts.max() == 1
    img = pipeline.render(sc, aovs=("position", "uv"))
    finite(img)
    hit = plane_hits(CANON, N, N, [0, 0, -1], [0, 0, 1])
    np.testing.assert_allclose(img.z, np.linalg.norm(hit, axis=-1), rtol=1e-5)
    np.testing.assert_allclose(img.aovs["position"][..., :2], hit[..., :2], atol=1e-4)


@pytest.mark.parametrize("seed", range(3))
def test_shared_edges_at_every_angle(seed):
    rng = np.random.default_rng(seed)
    c = rng.uniform(20, 28, 2)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 40))
    ring = c + 60 * np.stack([np.cos(ang), np.sin(ang)], 1)
    tris = [[c, ring[i], ring[(i + 1) % 40]] for i in range(40)]
    if np.diff(np.concatenate([ang, [ang[0] + 2 * np.pi]])).max() >= np.pi:
        pytest.skip("the fan would not close")
    counts = oracles.sample_counts(canon_scene([{"data": flat_mesh(tris, N)}], N, 4))
    assert counts.min() == 1 and counts.max() == 1


def test_coplanar_overlapping_triangles_have_one_winner_whatever_the_order():
    a = [[5.0, 5.0], [40.0, 8.0], [12.0, 42.0]]
    b = [[8.0, 40.0], [44.0, 40.0], [30.0, 3.0]]
    def obj(t, colour):
        return {"data": flat_mesh([t], N), "material": {"ka": colour}}
    one = pipeline.render(canon_scene([obj(a, [1, 0, 0]), obj(b, [0, 1, 0])], N, 4)).rgb
    two = pipeline.render(canon_scene([obj(b, [0, 1, 0]), obj(a, [1, 0, 0])], N, 4)).rgb
    np.testing.assert_array_equal(one, two)
    mixed = one[20, 24]
    assert mixed.sum() == 1 and (mixed == 1).any()          # one of them, not a blend
    # within one object ties go to the earlier face of the file, as in GL with a LESS depth test;
    # the triangle AOV is the file's face number (1-based)
    ab = pipeline.render(canon_scene([{"data": flat_mesh([a, b], N)}], N, 4), aovs=("triangle",))
    ba = pipeline.render(canon_scene([{"data": flat_mesh([b, a], N)}], N, 4), aovs=("triangle",))
    assert ab.aovs["triangle"][20, 24, 0] == 1 and ba.aovs["triangle"][20, 24, 0] == 1
    only_a, only_b = (8, 8), (38, 38)                      # (row, column) inside one triangle alone
    assert ab.aovs["triangle"][only_a][0] == 1 and ab.aovs["triangle"][only_b][0] == 2
    assert ba.aovs["triangle"][only_a][0] == 2 and ba.aovs["triangle"][only_b][0] == 1


# --------------------------------------------------------------------------- scale and precision
def lit_scene(offset=(0.0, 0.0, 0.0), s=1.0, precision="single", near=0.1, far=100.0):
    o = np.asarray(offset, float)
    v = lambda p: list(np.asarray(p, float) * s + o)
    return make_scene(
        [{"shape": "sphere", "subdivisions": 3, "scale": s, "translate": v([0, 0, 0]),
          "material": {"kd": [0.6, 0.4, 0.3], "ks": 0.4, "p": 40.0}},
         {"shape": "plane", "size": 6.0 * s, "translate": v([0, -1, 0]), "material": {"kd": 0.5}}],
        lights=[{"type": "point", "position": v([2, 3, 2]), "intensity": [10 * s * s] * 3},
                {"type": "ambient", "intensity": [0.05] * 3}],
        camera={"eye": v([0, 1, 3]), "target": v([0, 0, 0]), "fov": 45.0, "near": near * s, "far": far * s},
        film={"width": 64, "height": 64}, render={"spp": 4, "precision": precision})


SCALE_TOLERANCE = {  # max |difference| / peak; measured 0 for translations and ~1.5e-6 for single-precision
    # scaling (docs/hard-cases.md). World-space float32 (no camera-relative vertex stage) measured 0.14 at 1e4.
    ("translate", 1e4, "single"): 1e-6, ("translate", 1e6, "single"): 1e-6,
    ("translate", 1e4, "double"): 1e-9, ("translate", 1e6, "double"): 1e-9,
    ("scale", 1e-4, "single"): 1e-5, ("scale", 1e4, "single"): 1e-5,
    ("scale", 1e-4, "double"): 1e-9, ("scale", 1e4, "double"): 1e-9,
}


def scale_error(kind, amount, precision):
    """max |image - image at the origin| / peak, for the scene translated by ``amount`` or scaled by it."""
    base = pipeline.render(lit_scene(precision=precision)).rgb
    sc = (lit_scene(offset=(1.2345678 * amount, -0.9876543 * amount, 0.5555555 * amount), precision=precision)
          if kind == "translate"
          else lit_scene(s=amount, precision=precision))
    moved = pipeline.render(sc).rgb
    assert np.isfinite(moved).all()
    return float(np.abs(moved - base).max() / base.max())


@pytest.mark.parametrize("kind,amount,precision", list(SCALE_TOLERANCE))
def test_translated_and_scaled_scenes_render_the_same(kind, amount, precision):
    err = scale_error(kind, amount, precision)
    assert err <= SCALE_TOLERANCE[(kind, amount, precision)], err


@pytest.mark.parametrize("precision", ["single", "double"])
def test_extreme_near_far_keeps_depth_order(precision):
    """near = 1e-4, far = 1e6: planes 1e-5 of their distance apart still sort right, everywhere."""
    for d in (1.0, 1e3, 1e5):
        gap = 1e-5 * d
        objs = [{"data": geometry.from_arrays([[-2 * d, -2 * d, -z], [2 * d, -2 * d, -z], [0, 2 * d, -z]],
                                              [[0, 1, 2]]), "material": {"ka": c}}
                for z, c in ((d + gap, [0, 0, 1]), (d, [1, 0, 0]))]
        cam = dict(CANON, near=1e-4, far=1e6)
        img = pipeline.render(make_scene(objs, camera=cam, film={"width": 16, "height": 16},
                                         render={"spp": 1, "precision": precision}))
        covered = img.alpha > 0
        assert covered.sum() > 100
        assert (img.rgb[covered] == [1, 0, 0]).all(), f"the farther plane showed through at depth {d}"


# --------------------------------------------------------------------------- shading
def plane_lit(light, material, cam=None, n=16, aovs=()):
    cam = cam or {"eye": [0.2, 3.0, 0.1], "target": [0.0, 0.0, 0.0], "up": [0, 0, -1], "fov": 40.0}
    return pipeline.render(make_scene([{"shape": "plane", "size": 40.0, "material": material}], lights=[light],
                                      camera=cam, film={"width": n, "height": n}, render={"spp": 1}), aovs=aovs)


@pytest.mark.parametrize("direction", [[1.0, 0.0, 0.0], [1.0, 1e-3, 0.0], [1.0, 1e-7, 0.3]])
def test_grazing_and_back_lights_leak_no_specular(direction):
    """n.l = 0 exactly, or slightly negative: no diffuse, and no specular leak."""
    img = plane_lit({"type": "directional", "direction": direction, "irradiance": [5, 5, 5]},
                    {"kd": 0.5, "ks": 1.0, "p": 1.0})
    finite(img)
    assert (img.rgb == 0).all()


def test_view_opposite_the_light_has_no_half_vector_and_no_nan():
    """v = -l: the half vector of a zero vector."""
    cam = {"eye": [0.0, 3.0, 0.0], "target": [0.0, 0.0, 0.0], "up": [0, 0, -1], "fov": 10.0}
    img = plane_lit({"type": "point", "position": [0.0, -3.0, 0.0], "intensity": [1, 1, 1]},
                    {"kd": 0.5, "ks": 1.0, "p": 10.0}, cam, n=15)
    finite(img)
    assert (img.rgb == 0).all()   # the light is behind the plane


@pytest.mark.parametrize("p", [0.0, 1.0, 1e4, 1e6])
def test_specular_exponents_stay_defined(p):
    img = plane_lit({"type": "directional", "direction": [-0.3, -1.0, 0.2], "irradiance": [2, 2, 2]},
                    {"kd": 0.0, "ks": 0.5, "p": p}, n=24)
    finite(img)
    assert (img.rgb >= 0).all() and (img.rgb <= 0.5 * 2 + 1e-6).all()
    if p == 0:   # max(0, n.h)^0 = 1 wherever the light is in front
        np.testing.assert_allclose(img.rgb, 1.0, rtol=1e-6)


@pytest.mark.parametrize("precision", ["single", "double"])
def test_point_light_on_the_surface_is_exactly_dark(precision):
    """A point light in the plane itself: n.l = 0 at every surface point, so the exact answer is 0
    (no diffuse, and no specular by the n.l > 0 convention). The reconstructed surface points carry
    rounding that flipped the sign of n.l (24 of 225 pixels showed up to 0.10 of specular)."""
    cam = {"eye": [0.0, 3.0, 0.0], "target": [0.0, 0.0, 0.0], "up": [0, 0, -1], "fov": 30.0}
    for pos in ([0.0, 0.0, 0.0], [0.37, 0.0, -0.21]):      # pixel (7, 7) looks at the first
        img = pipeline.render(make_scene([{"shape": "plane", "size": 40.0,
                                           "material": {"kd": 0.5, "ks": 0.5, "p": 10.0}}],
                                         lights=[{"type": "point", "position": pos, "intensity": [1, 1, 1]}],
                                         camera=cam, film={"width": 15, "height": 15},
                                         render={"spp": 1, "precision": precision}))
        finite(img)
        assert (img.rgb == 0).all(), f"{int((img.rgb.max(-1) > 0).sum())} lit pixels, up to {img.rgb.max():.3g}"
    # just above the plane the light is on again: the tolerance is rounding, not a band of darkness
    img = plane_lit({"type": "point", "position": [0.37, 1e-3, -0.21], "intensity": [1, 1, 1]},
                    {"kd": 0.5, "ks": 0.5, "p": 10.0}, cam, n=15)
    assert (img.rgb > 0).all()


def test_zero_intensity_gives_black():
    img = plane_lit({"type": "point", "position": [0.0, 1.0, 0.0], "intensity": [0, 0, 0]},
                    {"kd": 0.5, "ks": 0.5, "p": 10.0})
    assert (img.rgb == 0).all()


def test_cancelling_zero_and_backfacing_normals():
    pos = [[-1, -1, -2], [1, -1, -2], [0, 1, -2], [-1, -1, -3], [1, -1, -3], [0, 1, -3]]
    cases = {"cancelling": [[0, 0, 1], [0, 0, -1], [0, 0, 1]],
             "back-facing": [[0, 0, -1], [0, 0, -1], [0, 0, -1]]}
    for name, n in cases.items():
        mesh = geometry.from_arrays(pos[:3], [[0, 1, 2]], normals=n)
        img = pipeline.render(make_scene([{"data": mesh, "material": {"ks": 0.5, "p": 8.0}}],
                                         lights=[{"type": "point", "position": [0.3, 0.5, 0.0]}],
                                         camera=dict(CANON), film={"width": 24, "height": 24}),
                              aovs=("normal",))
        finite(img)
        nrm = img.aovs["normal"][np.isfinite(img.z)]          # the AOV is the pixel centre's
        np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1, atol=1e-5, err_msg=name)
    # normals that cancel exactly at pixel centres (b_B = 16.5 / 33 = 1/2 on column 24), and zero normals
    tri = [[8.0, 8.0], [41.0, 8.0], [8.0, 41.0]]
    for n in ([[0, 0, 1], [0, 0, -1], [0, 0, 1]], [[0, 0, 0]] * 3):
        m = flat_mesh([tri], N)
        m.normals = np.array(n, float)
        img = pipeline.render(canon_scene([{"data": m, "material": {"ks": 0.5, "p": 8.0}}], N, 1,),
                              aovs=("normal",))
        finite(img)
        nrm = img.aovs["normal"][np.isfinite(img.z)]
        np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1, atol=1e-5)
    # a zero normal in a file falls back to the computed one
    n = geometry.vertex_normals(np.array(pos[:3], float), np.array([[0, 1, 2]]))
    assert np.isfinite(n).all()


# --------------------------------------------------------------------------- textures
def textured_square(tmp_path, uv, pixels, wrap="repeat", filt="nearest"):
    import OpenImageIO as oiio
    path = tmp_path / "t.exr"
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, oiio.FLOAT))
    out.write_image(pixels.astype(np.float32))
    out.close()
    mesh = geometry.from_arrays([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1]], [[0, 1, 2], [0, 2, 3]],
                                normals=[[0, 0, 1]] * 4, uv=uv)
    sc = make_scene([{"data": mesh, "material": {"texture": str(path), "filter": filt, "wrap": wrap, "ka": 0.0}}],
                    lights=[{"type": "directional", "direction": [0, 0, -1]}], camera=dict(CANON),
                    film={"width": 8, "height": 8}, render={"spp": 1})
    return pipeline.render(sc)


def test_uvs_far_outside_the_unit_square_wrap_exactly(tmp_path):
    tex = np.array([[[0.1, 0.2, 0.3], [0.7, 0.8, 0.9]]])                 # 2 x 1
    far = 1e6
    img = textured_square(tmp_path, [[far + 0.25, 0.5]] * 4, tex)       # every vertex at u = 1e6 + 1/4
    np.testing.assert_allclose(img.rgb, 0.1 * np.array([1, 2, 3]) * np.ones((8, 8, 1)), rtol=1e-6)


@pytest.mark.parametrize("wrap,expect", [("repeat", 0), ("clamp", 2), ("mirror", 2)])
def test_uv_exactly_one(tmp_path, wrap, expect):
    tex = np.array([[[0.1] * 3, [0.5] * 3, [0.9] * 3]])                  # 3 x 1
    img = textured_square(tmp_path, [[1.0, 0.5]] * 4, tex, wrap)
    np.testing.assert_allclose(img.rgb, tex[0, expect][0], rtol=1e-6)


def test_one_texel_texture(tmp_path):
    img = textured_square(tmp_path, [[0, 0], [1, 0], [1, 1], [0, 1]], np.array([[[0.25, 0.5, 0.75]]]),
                          filt="bilinear")
    np.testing.assert_allclose(img.rgb, np.broadcast_to([0.25, 0.5, 0.75], (8, 8, 3)), rtol=1e-6)


def test_nan_uvs_are_a_clear_error():
    mesh = geometry.from_arrays([[0, 0, -1], [1, 0, -1], [0, 1, -1]], [[0, 1, 2]], uv=[[0, 0], [np.nan, 0], [0, 1]])
    with pytest.raises(RasterError, match="texture coordinates are NaN"):
        pipeline.render(canon_scene([{"data": mesh}], 8))


# --------------------------------------------------------------------------- input and resources
def test_indices_out_of_range_and_nan_vertices_are_errors():
    with pytest.raises(RasterError, match="face indices out of range"):
        pipeline.render(canon_scene([{"data": geometry.from_arrays([[0, 0, -1], [1, 0, -1]], [[0, 1, 2]])}], 8))
    with pytest.raises(RasterError, match="NaN or Inf"):
        pipeline.render(canon_scene([{"data": geometry.from_arrays([[0, 0, -1], [1, np.inf, -1], [0, 1, -1]],
                                                                   [[0, 1, 2]])}], 8))


def test_resource_guard_refuses_before_allocating(monkeypatch):
    monkeypatch.setenv("RASTER_MEMORY_LIMIT", "64M")
    sc = make_scene([{"shape": "sphere", "subdivisions": 2}], film={"width": 2048, "height": 2048},
                    render={"spp": 16})
    with pytest.raises(RasterError, match=r"needs about .* more than the 64.0 MiB available: lower spp or the film"):
        pipeline.render(sc)
    est = resources.estimate(5_000_000, 10_000_000, 512, 512, 1, False)
    assert 3 << 30 < est["total"] < 8 << 30       # 10 M triangles: a few GiB, stated before allocating


ALL_AOVS = ("position", "normal", "uv", "triangle")


@pytest.mark.parametrize("width,spp,subdivisions,precision,aovs,rate", [
    (512, 16, 3, "single", (), "sample"), (1024, 4, 3, "single", (), "sample"), (1024, 1, 3, "single", (), "sample"),
    (256, 1, 7, "single", (), "sample"), (512, 16, 3, "double", (), "sample"), (128, 1024, 2, "single", (), "sample"),
    (1024, 1, 3, "single", ALL_AOVS, "sample"), (1024, 4, 3, "single", ALL_AOVS, "sample"),
    (512, 8, 3, "single", (), "pixel"), (512, 4, 3, "double", (), "pixel")])
def test_memory_estimate_matches_the_measured_peak(width, spp, subdivisions, precision, aovs, rate):
    """The guard's estimate against Dr.Jit's own watermark of a warm render (the malloc cache flushed
    first, or the watermark counts freed blocks): never under (it under-counted by 1.8x at 512^2, 16
    spp and 1024^2, 4 spp, and by 2.0x with every AOV at 1 spp), and not so far over that it refuses
    renders that fit."""
    sc = sphere_scene(width, subdivisions, spp=spp, precision=precision, shading_rate=rate)
    peak, m = render_peak(sc, precision, aovs)
    est = resources.estimate(len(m.positions), len(m.faces), width, width, spp + (spp > 1), precision == "double",
                             sum(pipeline.AOV_CHANNELS[a] for a in aovs), rate == "pixel")
    assert 1.0 <= est["total"] / peak <= 1.5, f"estimate {est['total'] / 2**20:.1f} MiB, peak {peak / 2**20:.1f} MiB"


@pytest.mark.slow
def test_ten_million_triangles_render():
    sc = make_scene([{"shape": "plane", "size": 2.0, "segments": 2237}], film={"width": 128, "height": 128},
                    render={"spp": 1}, camera={"eye": [0, 2, 0.01], "target": [0, 0, 0], "fov": 60.0},
                    lights=[{"type": "directional", "direction": [0, -1, 0]}])
    img = pipeline.render(sc)
    assert img.stats["triangles"] > 10_000_000
    finite(img)
    hit = plane_hits({"eye": [0, 2, 0.01], "target": [0, 0, 0], "fov": 60.0}, 128, 128, [0, 0, 0], [0, 1, 0])
    inside = (np.abs(hit[..., 0]) < 0.99) & (np.abs(hit[..., 2]) < 0.99)
    assert (img.alpha[inside] == 1).all()
    np.testing.assert_allclose(img.rgb[inside], 0.6, rtol=1e-5)       # k_d E cos 0, no crack anywhere


if __name__ == "__main__":      # docs/hard-cases.md's table: python tests/test_hard_cases.py [--json FILE]
    import json
    import sys
    rows = []
    for key in SCALE_TOLERANCE:
        rows.append({"change": key[0], "by": key[1], "precision": key[2], "error": scale_error(*key)})
        print(f"{key[0]:>9} by {key[1]:<8g} {key[2]:>6} precision: {rows[-1]['error']:.3g}")
    if "--json" in sys.argv:
        Path(sys.argv[sys.argv.index("--json") + 1]).write_text(json.dumps({"rows": rows}, indent=1))


def test_on_cuda_the_memory_guard_counts_the_gpus_free_memory(monkeypatch):
    """A GPU render must fit the device's free memory, not the host's (cuda_free is the driver's
    cuMemGetInfo; here replaced by a small GPU)."""
    import drjit as dr
    from raster.errors import RasterError
    monkeypatch.delenv("RASTER_MEMORY_LIMIT", raising=False)
    monkeypatch.setattr(resources, "cuda_free", lambda: 256 << 20)
    assert resources.available("cuda") == 256 << 20
    assert resources.available("llvm") == resources.host_available() > 256 << 20
    with pytest.raises(RasterError, match=r"more than the 0.25 GiB available on the GPU: lower spp"):
        resources.check(1000, 1000, 2048, 2048, 17, False, "cuda")
    resources.check(1000, 1000, 2048, 2048, 17, False, "llvm")          # fits the host
    monkeypatch.setattr(resources, "cuda_free", lambda: None)            # a driver that cannot say
    assert resources.available("cuda") == resources.host_available()
    monkeypatch.undo()
    free = resources.cuda_free()
    assert (free is None) if not dr.has_backend(dr.JitBackend.CUDA) else free > 0
