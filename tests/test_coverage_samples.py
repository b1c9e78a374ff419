"""[render] coverage_samples = N: coverage and depth at N samples a pixel, the shader once per pixel and
visible triangle, the pixel resolved with the covered fractions (raster/masks.py).

Oracles: exact counting (the pattern's points inside a triangle by integer edge functions with the
top-left rule, computed here in numpy apart from the rasterizer), watertightness (two triangles
sharing an edge split its samples, none lost, none twice), MSAA's pixel rate at spp = N (the same
fragments and sums: the same bits) and convergence (a silhouette's error against a 1024-sample
render falls as N grows)."""
from __future__ import annotations

import numpy as np
import pytest

from raster import coverage, pipeline, scene
from raster.errors import RasterError
from conftest import canon_scene, flat_mesh, make_scene

pytestmark = pytest.mark.usefixtures("each_backend")   # on llvm, and on cuda where there is a GPU
N = 24


def kd_colour(frag, mat, lights):
    """The material's k_d: a constant per object, so a pixel's colour is its objects' covered shares."""
    return mat.kd


def exact_counts(tri, n: int, samples: int) -> np.ndarray:
    """(n, n): how many of each pixel's ``samples`` pattern points lie in the triangle ``tri`` (screen
    coordinates), in integers: vertices and points on the 2^-16 grid, E_ab(p) = (b - a) x (p - a)
    exact in int64, a point on an edge kept where the edge is top (dy = 0, dx > 0) or left (dy < 0)
    for the clockwise-on-screen winding."""
    v = np.round(np.asarray(tri, float) * 65536).astype(np.int64)
    cross = lambda a, b, p: (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
    if cross(v[0], v[1], v[2]) < 0:
        v = v[[0, 2, 1]]
    pat = np.round(coverage.sample_pattern(samples) * 65536).astype(np.int64)
    py, px, s = np.meshgrid(np.arange(n), np.arange(n), np.arange(samples), indexing="ij")
    p = (px * 65536 + pat[s, 0], py * 65536 + pat[s, 1])
    inside = np.ones(px.shape, bool)
    for a, b in ((v[1], v[2]), (v[2], v[0]), (v[0], v[1])):
        e, dx, dy = cross(a, b, p), b[0] - a[0], b[1] - a[1]
        inside &= (e > 0) | ((e == 0) & ((dy < 0) | ((dy == 0) & (dx > 0))))
    return inside.sum(-1)


def render_n(tris_objects, samples, n=N, **render):
    objs = [{"data": flat_mesh([t], n), "material": {"kd": kd}} for t, kd in tris_objects]
    extra = {"coverage_samples": samples} if samples else {}
    return pipeline.render(canon_scene(objs, n, 1, **extra, **render), shader=kd_colour)


@pytest.mark.parametrize("samples", [16, 64])
def test_covered_counts_are_the_exact_counts_of_the_pattern_inside(samples):
    rng = np.random.default_rng(samples)
    for _ in range(3):
        tri = rng.uniform(1, N - 1, (3, 2))
        img = render_n([(tri, [1.0, 1.0, 1.0])], samples)
        expected = exact_counts(tri, N, samples)
        edge = (expected > 0) & (expected < samples)
        assert edge.sum() > 10
        np.testing.assert_array_equal(img.alpha * samples, expected)
        np.testing.assert_array_equal(img.rgb[..., 0] * samples, expected)      # colour x covered share


@pytest.mark.parametrize("samples", [16, 64])
def test_two_triangles_sharing_an_edge_count_every_sample_once(samples):
    """A shared diagonal through the 8 x 8 grid's sample points (and the quad's edges on sample
    columns and rows): each sample goes to one triangle, by the fill rule."""
    o = coverage.sample_pattern(samples).min(0)
    a, b, c, d = [(3 + o[0], 2 + o[1]), (20 + o[0], 2 + o[1]), (20 + o[0], 19 + o[1]), (3 + o[0], 19 + o[1])]
    left, right = [a, c, d], [a, b, c]
    red, green = render_n([(left, [1.0, 0, 0])], samples), render_n([(right, [0, 1.0, 0])], samples)
    both = render_n([(left, [1.0, 0, 0]), (right, [0, 1.0, 0])], samples)
    np.testing.assert_array_equal(red.alpha * samples, exact_counts(left, N, samples))
    np.testing.assert_array_equal(green.alpha * samples, exact_counts(right, N, samples))
    np.testing.assert_array_equal(both.alpha, red.alpha + green.alpha)       # none twice, none lost
    np.testing.assert_array_equal(both.rgb[..., 0], red.alpha)             # each keeps its own samples
    np.testing.assert_array_equal(both.rgb[..., 1], green.alpha)
    diagonal = (red.alpha > 0) & (green.alpha > 0)
    assert diagonal.sum() >= 17 and (both.alpha[diagonal] == 1).all()


def sphere_scene(**render):
    sphere = [{"shape": "sphere", "subdivisions": 2, "translate": [0, 0, -3], "material": {"ks": 0.6, "p": 40.0}},
              {"shape": "sphere", "subdivisions": 2, "radius": 0.5, "translate": [0.6, 0.3, -2.2]}]
    lights = [{"type": "point", "position": [1, 1, 0], "intensity": [4, 4, 4]}]
    return make_scene(sphere, lights=lights, camera={"eye": [0, 0, 0], "target": [0, 0, -1]},
                      film={"width": 64, "height": 64}, render=render)


@pytest.mark.parametrize("samples", [16, 64])
def test_the_image_is_msaa_pixel_rate_at_n_samples_bit_for_bit(samples):
    """The same fragments (one per pixel and visible triangle, shaded at the centroid of its samples)
    and the same sums: in particular a pixel wholly covered by one triangle shades once, at its
    centre, with the bits of pixel-rate shading. spp is not what decides coverage here (4 or 1)."""
    msaa = pipeline.render(sphere_scene(spp=samples, shading_rate="pixel"), aovs=("triangle",))
    for spp in (1, 4):
        img = pipeline.render(sphere_scene(spp=spp, coverage_samples=samples), aovs=("triangle",))
        full = img.alpha == 1
        assert full.sum() > 500 and ((img.alpha > 0) & ~full).sum() > 100      # interior and edges tested
        np.testing.assert_array_equal(img.rgb, msaa.rgb)
        np.testing.assert_array_equal(img.alpha, msaa.alpha)
        np.testing.assert_array_equal(img.z, msaa.z)
        np.testing.assert_array_equal(img.aovs["triangle"], msaa.aovs["triangle"])
    # without Z a pixel's slots are its samples, read as packets (masks.PACKETS)
    rgba = pipeline.render(sphere_scene(spp=1, coverage_samples=samples), z=False)
    np.testing.assert_array_equal(rgba.rgb, msaa.rgb)
    np.testing.assert_array_equal(rgba.alpha, msaa.alpha)


def crossing_scene(flips=(False, False), **render):
    """Tilted triangles whose depths cross inside pixels (the nearer one changes along a line through
    them), over a third; ``flips``: the first and the third wound the other way (so that, of the four
    windings, some overlap a front face with a front face, some with a back face): no such pixel has
    a plain nearest layer, so its keys decide."""
    tris = [([[2.2, 3.1], [21.7, 6.3], [7.9, 22.4]], [1.0, 2.0, 1.5], [1.0, 0.2, 0.0]),
            ([[4.4, 20.3], [22.6, 17.2], [13.1, 1.6]], [2.0, 1.6, 1.0], [0.0, 0.5, 1.0]),
            ([[0.5, 0.5], [23.5, 0.5], [12.0, 23.5]], [2.5, 2.5, 2.5], [0.3, 0.3, 0.3])]
    for i, flip in zip((0, 2), flips):
        if flip:
            t, d, kd = tris[i]
            tris[i] = ([t[0], t[2], t[1]], [d[0], d[2], d[1]], kd)
    objs = [{"data": flat_mesh([t], N, depth=np.array([d])), "material": {"kd": kd}} for t, d, kd in tris]
    return canon_scene(objs, N, **render)


@pytest.mark.parametrize("samples", [16, 64])
def test_pixels_with_and_without_keys_are_msaa_bit_for_bit(samples, monkeypatch):
    """masks.visibility takes a pixel's fragments from its front faces' masks where they are disjoint
    and wholly in front, else from a key a sample: both against MSAA at spp = N (depth.visibility,
    a key a sample everywhere) where the depths cross inside pixels, where front faces overlap, where a
    back face shows, and where the near plane cuts a sphere; and the same bits with every pixel through the keys (LAYERS off)."""
    from raster import masks
    crossing = [lambda f=f, **r: crossing_scene(f, **r) for f in ((0, 0), (0, 1), (1, 0), (1, 1))]
    cases = [(c, {}) for c in crossing] + [(sphere_scene, {}), (sphere_scene, {"camera": "near"})]
    for make, extra in cases:
        def scene_of(**render):
            sc = make(**render)
            if extra.get("camera") == "near":
                sc.camera.near = 2.45                # through the small sphere (its depths 1.7 .. 2.7)
            return sc
        msaa = pipeline.render(scene_of(spp=samples, shading_rate="pixel"), shader=kd_colour)
        for layers in (True, False):
            monkeypatch.setattr(masks, "LAYERS", layers)
            img = pipeline.render(scene_of(spp=1, coverage_samples=samples), shader=kd_colour)
            np.testing.assert_array_equal(img.rgb, msaa.rgb)
            np.testing.assert_array_equal(img.alpha, msaa.alpha)
            np.testing.assert_array_equal(img.z, msaa.z)
        assert ((img.alpha > 0) & (img.alpha < 1)).sum() > 10


def test_a_plane_cut_by_the_depth_range_is_msaa_bit_for_bit(monkeypatch):
    """A quad tilted in depth and cut by the near and the far plane, against MSAA at spp = 16: wound
    to face away (every pixel through the keys) and to face front, where masks.visibility has no
    triangle facing away and takes no depth reductions (no Max reduction at all), the candidates that
    may leave the depth range failing their pixels' test instead. Counting only the front faces' masks
    there (those candidates dropped) changes 44 of the 154 covered pixels, by up to 0.875."""
    import drjit as dr
    from raster import masks
    quad = [[[1.5, 1.5], [22.5, 1.5], [22.5, 22.5]], [[1.5, 1.5], [22.5, 22.5], [1.5, 22.5]]]
    ops = []
    reduce = dr.scatter_reduce
    monkeypatch.setattr(dr, "scatter_reduce", lambda op, *a, **k: (ops.append(op), reduce(op, *a, **k))[1])
    for away in (True, False):
        tris = [[t[0], t[2], t[1]] if not away else t for t in quad]
        depth = 1.0 + 2.0 * (np.array([[p[1] for p in t] for t in tris]) - 1.5) / 21.0     # 1 .. 3 down the film

        def scene_of(**render):
            sc = canon_scene([{"data": flat_mesh(tris, N, depth=depth), "material": {"kd": [0.2, 0.7, 1.0]}}],
                             N, **render)
            sc.camera.near, sc.camera.far = 1.7, 2.6
            return sc
        msaa = pipeline.render(scene_of(spp=16, shading_rate="pixel"), shader=kd_colour)
        ops.clear()
        img = pipeline.render(scene_of(spp=1, coverage_samples=16), shader=kd_colour)
        assert (dr.ReduceOp.Max in ops) == away
        np.testing.assert_array_equal(img.rgb, msaa.rgb)
        np.testing.assert_array_equal(img.alpha, msaa.alpha)
        np.testing.assert_array_equal(img.z, msaa.z)
        assert ((msaa.alpha > 0) & (msaa.alpha < 1)).sum() > 40 and (msaa.alpha == 1).sum() > 60


def test_a_silhouettes_error_falls_with_the_coverage_samples():
    """Two overlapping constant-colour triangles (one silhouette over another, one over the background)
    against 1024 samples a pixel: the mean error of the edge pixels falls as N grows."""
    tris = [([[2.2, 3.1], [21.7, 6.3], [7.9, 22.4]], [1.0, 0.2, 0.0]),
            ([[4.4, 20.3], [13.1, 1.6], [22.6, 17.2]], [0.0, 0.5, 1.0])]
    ref = pipeline.render(canon_scene([{"data": flat_mesh([t], N), "material": {"kd": kd}} for t, kd in tris],
                                      N, 1024), shader=kd_colour)
    counts = [exact_counts(t, N, 1024) for t, _ in tris]
    edge = np.any([(c > 0) & (c < 1024) for c in counts], axis=0)          # a silhouette crosses the pixel
    assert edge.sum() > 60
    err = {n: np.abs(render_n(tris, n).rgb - ref.rgb)[edge].mean() for n in (4, 16, 64)}
    one = np.abs(render_n(tris, None).rgb - ref.rgb)[edge].mean()
    assert one > err[4] > err[16] > err[64]
    assert err[64] < 0.25 * err[4]


def test_the_key_is_checked():
    base = {"objects": [{"shape": "sphere"}]}
    assert scene.parse(base, "s.toml").render.coverage_samples is None               # off unless given
    assert scene.parse({**base, "render": {"coverage_samples": 64}}, "s.toml").render.coverage_samples == 64
    for bad, why in ((3, "no sample pattern"), (256, "2 to 64"), (1, "2 to 64"), ("16", "integer")):
        with pytest.raises(RasterError, match=f"coverage_samples.*{why}"):
            scene.parse({**base, "render": {"coverage_samples": bad}}, "s.toml")


def test_the_harness_measures_a_coverage_renders_error_with_fewer_coverage_samples():
    """references.validate.converged's integration error of a coverage render: the render at the
    coarser pattern of its coverage samples (64 -> 16), not of its spp (which it does not use)."""
    from references import validate
    tris = [([[2.2, 3.1], [21.7, 6.3], [7.9, 22.4]], [1.0, 0.2, 0.0])]
    sc = canon_scene([{"data": flat_mesh([t], N), "material": {"kd": kd}} for t, kd in tris], N, 1024,
                     coverage_samples=64, shader="normal")
    img, errors = validate.converged(sc)
    assert [label for label, _ in errors] == ["spp 16"]
    coarse = pipeline.render(canon_scene([{"data": flat_mesh([t], N), "material": {"kd": kd}} for t, kd in tris],
                                         N, 1, coverage_samples=16, shader="normal")).rgb
    np.testing.assert_array_equal(errors[0][1], coarse - img)
    partial = (exact_counts(tris[0][0], N, 64) % 64) != 0
    assert (np.abs(errors[0][1]).max(-1)[partial] > 0).sum() > 10 and (errors[0][1][~partial] == 0).all()


def test_raster_info_names_the_coverage_samples():
    from raster import effects
    fx = effects.analyse(canon_scene([{"shape": "sphere"}], 8, 4, coverage_samples=16))["antialiasing"]
    assert fx.on and "16 coverage samples" in fx.name and fx.why == "[render] coverage_samples = 16"


@pytest.mark.parametrize("width, samples", [(512, 16), (256, 64)])
def test_the_memory_estimate_covers_the_measured_peak(width, samples, monkeypatch):
    """The guard's estimate of a coverage render against Dr.Jit's watermark (as
    tests/test_hard_cases.py measures it): never under, and not so far over that it refuses renders
    that fit (MSAA's per-slot bytes were 3x over). The estimate is the worst case's, every pixel
    taking a key a sample (masks.LAYERS off, as a pixel where surfaces cross does): within 1.5x of
    that peak, and above the peak of the render as it is (most pixels without keys)."""
    from conftest import render_peak, sphere_scene
    from raster import geometry, masks, resources
    sc = sphere_scene(width, 3, spp=1, coverage_samples=samples)
    if sc.render.backend != "llvm":
        pytest.skip("Dr.Jit's watermark is measured on llvm")
    m = geometry.object_mesh(sc.objects[0])
    est = resources.estimate(len(m.positions), len(m.faces), width, width, samples + 1, False, 0, coverage=True)

    def peak(layers):
        monkeypatch.setattr(masks, "LAYERS", layers)
        return render_peak(sc)[0]
    worst, usual = peak(False), peak(True)
    assert 1.0 <= est["total"] / worst <= 1.5, f"estimate {est['total'] / 2**20:.1f} MiB, peak {worst / 2**20:.1f} MiB"
    assert usual < worst, f"{usual / 2**20:.1f} MiB with the layers, {worst / 2**20:.1f} without"


@pytest.mark.parametrize("samples", [16, 64])
def test_the_far_plane_through_front_faces_is_msaa_bit_for_bit(samples):
    """A pixel whose front faces cross the far plane has samples out of the depth range: masks.visibility
    sends it to the keys (its depth bounds' guard), where MSAA drops those samples. Without the guard the
    plain path kept them: whole pixels differed by 1.0 (injected, measured)."""
    for flips in ((False, False), (True, True)):
        def scene_of(**render):
            sc = crossing_scene(flips, **render)
            sc.camera.far = 1.8                     # through the tilted triangles (their depths 1.0 .. 2.0)
            return sc
        msaa = pipeline.render(scene_of(spp=samples, shading_rate="pixel"), shader=kd_colour)
        img = pipeline.render(scene_of(spp=1, coverage_samples=samples), shader=kd_colour)
        np.testing.assert_array_equal(img.rgb, msaa.rgb)
        np.testing.assert_array_equal(img.alpha, msaa.alpha)
        np.testing.assert_array_equal(img.z, msaa.z)
