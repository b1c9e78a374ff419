"""The library's primitives (raster.rasterize, interpolate, texture, shade, resolve), each against
geometry or a closed form, and render() against their composition."""
from __future__ import annotations

import math

import numpy as np
import pytest

import raster
from raster import geometry, pipeline, vertex
from raster.errors import RasterError
from conftest import make_scene

H, W = 24, 32


def to_screen(ndc):
    """NDC (x, y) -> screen pixels (x right, y down), as vertex.viewport."""
    return np.stack([(ndc[..., 0] + 1) * W / 2, (1 - ndc[..., 1]) * H / 2], -1)


def centres():
    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    return np.stack([xs, ys], -1)


def inside(p, tri_screen):
    """Whether screen points p lie strictly inside the triangle, and their smallest |edge function|."""
    e = []
    for a, b in ((1, 2), (2, 0), (0, 1)):
        A, B = tri_screen[a], tri_screen[b]
        e.append((B[0] - A[0]) * (p[..., 1] - A[1]) - (B[1] - A[1]) * (p[..., 0] - A[0]))
    e = np.stack(e, -1)
    sign = np.sign(e.sum(-1, keepdims=True))
    return (e * sign > 0).all(-1), np.abs(e).min(-1)


TRI_NDC = np.array([[-0.71, -0.63], [0.83, -0.41], [-0.12, 0.77]])


def test_rasterize_covers_exactly_the_pixel_centres_inside_the_triangle():
    pos = np.c_[TRI_NDC, np.zeros(3), np.ones(3)]
    rast = raster.rasterize(pos, [[0, 1, 2]], (H, W))
    want, margin = inside(centres(), to_screen(TRI_NDC))
    assert margin.min() > 1e-3                          # no centre on an edge: the fill rule plays no part
    assert rast.triangle.shape == (H, W, 1)
    np.testing.assert_array_equal(rast.triangle[..., 0] > 0, want)
    assert set(np.unique(rast.triangle)) == {0, 1}


def test_barycentrics_reproduce_the_sample_position_without_perspective():
    """With w = 1 everywhere the barycentrics are affine: sum_k beta_k v_k is the sample point."""
    pos = np.c_[TRI_NDC, np.zeros(3), np.ones(3)]
    rast = raster.rasterize(pos, [[0, 1, 2]], (H, W), spp=4)
    from raster import coverage
    pattern = coverage.sample_pattern(4)
    ys, xs = np.mgrid[0:H, 0:W]
    pts = np.stack([xs[..., None] + pattern[:, 0], ys[..., None] + pattern[:, 1]], -1)   # (H, W, 4, 2)
    on = rast.triangle > 0
    recon = rast.barycentrics @ to_screen(TRI_NDC)
    assert on.sum() > 100
    np.testing.assert_allclose(recon[on], pts[on], atol=2e-4)
    np.testing.assert_allclose(rast.barycentrics[on].sum(-1), 1.0, atol=1e-6)
    assert (rast.barycentrics[~on] == 0).all() and np.isinf(rast.depth[~on]).all()


def perspective_plane():
    """A ground quad seen at a slant by a perspective camera: world positions, clip positions, matrices."""
    eye, target = np.array([0.3, 1.2, 2.5]), np.array([0.0, 0.0, -0.5])
    V = vertex.look_at(eye, target, (0, 1, 0))
    P = vertex.perspective(50.0, W / H, 0.1, 100.0)
    world = np.array([[-3.0, 0.0, -6.0], [3.0, 0.0, -6.0], [3.0, 0.0, 2.0], [-3.0, 0.0, 2.0]])
    clip = (P @ V @ np.c_[world, np.ones(4)].T).T
    return world, clip, np.array([[0, 2, 1], [0, 3, 2]]), eye, V, P


def test_interpolated_positions_lie_where_the_camera_ray_meets_the_plane():
    """Perspective-correct interpolation of world positions against the ray-plane intersection."""
    world, clip, tri, eye, V, P = perspective_plane()
    rast = raster.rasterize(clip, tri, (H, W))
    x = raster.interpolate(world, rast)[..., 0, :]
    on = rast.triangle[..., 0] > 0
    assert on.mean() > 0.3
    # the ray through each pixel centre, from the inverse view-projection
    c = centres()
    ndc = np.stack([c[..., 0] / W * 2 - 1, 1 - c[..., 1] / H * 2], -1)
    inv = np.linalg.inv(P @ V)
    far = (inv @ np.concatenate([ndc, np.ones(ndc.shape[:2] + (2,))], -1)[..., None])[..., 0]
    d = far[..., :3] / far[..., 3:] - eye
    t = -eye[1] / d[..., 1]                             # the plane y = 0
    hit = eye + t[..., None] * d
    dist = np.linalg.norm(hit - eye, axis=-1)
    err = np.linalg.norm(x - hit, axis=-1)[on] / dist[on]
    assert err.max() < 2e-5, err.max()
    # and the depth is the view-space depth of that point
    w = -(V @ np.concatenate([hit, np.ones(hit.shape[:2] + (1,))], -1)[..., None])[..., 2, 0]
    np.testing.assert_allclose(rast.depth[..., 0][on], w[on], rtol=2e-5)


def test_derivatives_are_the_interpolant_s_own():
    """Without perspective, the screen x of the vertices as the attribute has d/dx = 1, d/dy = 0;
    with it, the derivatives match central differences of the interpolated world position."""
    pos = np.c_[TRI_NDC, np.zeros(3), np.ones(3)]
    rast = raster.rasterize(pos, [[0, 1, 2]], (H, W))
    value, grad = raster.interpolate(to_screen(TRI_NDC)[:, :1], rast, derivatives=True)
    on = rast.triangle[..., 0] > 0
    np.testing.assert_allclose(value[..., 0, 0][on], centres()[..., 0][on], atol=2e-4)
    np.testing.assert_allclose(grad[..., 0, 0, 0][on], 1.0, atol=1e-5)
    np.testing.assert_allclose(grad[..., 0, 0, 1][on], 0.0, atol=1e-5)

    world, clip, tri, *_ = perspective_plane()
    rast = raster.rasterize(clip, tri, (H, W))
    x, g = raster.interpolate(world, rast, derivatives=True)
    x, g, ids = x[..., 0, :], g[..., 0, :, :], rast.triangle[..., 0]
    # pixels whose neighbours two away show the same triangle (the interpolant is smooth there); the
    # differences at spacings 1 and 2, Richardson-extrapolated, are exact to O(h^4)
    k = 2
    core = ids[k:-k, k:-k]
    same = core > 0
    for dr_, dc in ((0, 1), (0, 2), (1, 0), (2, 0)):
        for sgn in (1, -1):
            same &= ids[k + sgn * dr_:ids.shape[0] - k + sgn * dr_, k + sgn * dc:ids.shape[1] - k + sgn * dc] == core

    def diff(h, axis):
        a = np.roll(x, -h, axis)[k:-k, k:-k]
        b = np.roll(x, h, axis)[k:-k, k:-k]
        return (a - b) / (2 * h)
    dx = (4 * diff(1, 1) - diff(2, 1)) / 3
    dy = (4 * diff(1, 0) - diff(2, 0)) / 3
    assert same.sum() > 100
    scale = max(np.abs(dx[same]).max(), np.abs(dy[same]).max())
    np.testing.assert_allclose(g[k:-k, k:-k, :, 0][same], dx[same], atol=5e-3 * scale)
    np.testing.assert_allclose(g[k:-k, k:-k, :, 1][same], dy[same], atol=5e-3 * scale)


def test_the_nearer_triangle_wins_and_gives_its_depth():
    """The same screen triangle at w = 2 and at w = 3 (x, y scaled by w): the nearer is seen."""
    far = np.c_[TRI_NDC * 3, np.zeros(3), np.full(3, 3.0)]
    near = np.c_[TRI_NDC * 2, np.zeros(3), np.full(3, 2.0)]
    rast = raster.rasterize(np.r_[far, near], [[0, 1, 2], [3, 4, 5]], (H, W))
    on = rast.triangle[..., 0] > 0
    assert on.sum() > 100 and (rast.triangle[..., 0][on] == 2).all()
    np.testing.assert_allclose(rast.depth[..., 0][on], 2.0, rtol=1e-6)


def test_texture_lookups_are_the_hand_computed_texels():
    img = np.array([[[1.0], [2.0]], [[3.0], [4.0]]])     # row 0 at the top
    # OBJ UVs: v = 0 is the bottom row; texel centres at 1/4 and 3/4
    uv = np.array([[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25], [0.5, 0.5], [1.25, 0.75]])
    near = raster.texture(img, uv, filter="nearest")[..., 0]
    np.testing.assert_allclose(near, [1, 2, 3, 4, near[4], 1])
    lin = raster.texture(img, uv[4:5], filter="bilinear", wrap="clamp")[..., 0]
    np.testing.assert_allclose(lin, [2.5], rtol=1e-6)
    with pytest.raises(RasterError, match="unknown filter"):
        raster.texture(img, uv, filter="cubic")


@pytest.mark.parametrize("S", [2, 3, 4, 8, 16])     # 2, 4, 8, 16: a pixel's samples read as one packet
def test_resolve_is_the_mean_of_the_covered_samples(S):
    rng = np.random.default_rng(3)
    s = rng.random((5, 7, S, 3)).astype(np.float32)
    covered = rng.random((5, 7, S)) > 0.3
    s[~covered] = np.nan                    # what an uncovered slot holds must not matter
    want = np.where(covered[..., None], s, 0).mean(2)
    np.testing.assert_allclose(raster.resolve(s, covered), want, rtol=1e-6)
    np.testing.assert_allclose(raster.resolve(np.nan_to_num(s)), np.nan_to_num(s).mean(2), rtol=1e-6)


def test_shade_is_the_lecture_s_blinn_phong():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(200, 3))
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    light, I, eye = np.array([2.0, 3.0, 1.5]), 7.0, np.array([0.5, -1.0, 4.0])
    ka, kd, ks, p, Ia = 0.2, 0.6, 0.3, 20.0, 0.05
    got = raster.shade(x, n, material={"ka": ka, "kd": kd, "ks": ks, "p": p},
                       lights=[{"type": "point", "position": light.tolist(), "intensity": [I] * 3},
                               {"type": "ambient", "intensity": [Ia] * 3}], eye=eye)
    d = light - x
    r2 = (d ** 2).sum(-1)
    l = d / np.sqrt(r2)[:, None]
    v = (eye - x) / np.linalg.norm(eye - x, axis=-1, keepdims=True)
    h = (l + v) / np.linalg.norm(l + v, axis=-1, keepdims=True)
    nl = (n * l).sum(-1)
    want = ka * Ia + kd * I / r2 * np.maximum(nl, 0) + np.where(nl > 0, ks * I / r2 * np.maximum((n * h).sum(-1), 0) ** p, 0)
    np.testing.assert_allclose(got[:, 0], want, rtol=2e-5, atol=1e-7)
    assert (nl < 0).any() and (nl > 0).any()


def test_render_is_the_composition_of_the_primitives():
    """A lit, textured-free sphere at 1 spp: rasterize the scene's clip-space vertices, interpolate
    world positions and normals, shade, and compare with render(): the same coverage, the same
    colours to float32 rounding (render rebuilds positions from the camera ray, not by interpolation)."""
    doc = {"camera": {"eye": [0.4, 0.8, 3.0], "fov": 40.0}, "film": {"width": W, "height": H},
           "render": {"spp": 1},
           "lights": [{"type": "point", "position": [2.0, 3.0, 2.0], "intensity": [9.0, 9.0, 9.0]}],
           "objects": [{"shape": "sphere", "subdivisions": 2, "material": {"kd": 0.6, "ks": 0.3, "p": 30.0}}]}
    sc = raster.load_scene(doc)
    img = raster.render(sc)
    mesh = geometry.object_mesh(sc.objects[0])
    cam = sc.camera
    VP = vertex.perspective(cam.fov, W / H, cam.near, cam.far) @ vertex.look_at(cam.eye, cam.target, cam.up)
    clip = (VP @ np.c_[mesh.positions, np.ones(len(mesh.positions))].T).T
    rast = raster.rasterize(clip, mesh.faces, (H, W))
    x = raster.interpolate(mesh.positions, rast)[..., 0, :]
    n = raster.interpolate(mesh.normals, rast)[..., 0, :]
    on = rast.triangle[..., 0] > 0
    colour = raster.shade(x[on], n[on], material=doc["objects"][0]["material"], lights=doc["lights"],
                          eye=cam.eye)
    np.testing.assert_array_equal(on, img.alpha > 0)
    np.testing.assert_allclose(colour, img.rgb[on], rtol=1e-4, atol=1e-6)
    assert img.rgb[on].max() > 0.2


def test_a_notebook_renders_in_three_lines():
    img = raster.render(raster.load_scene("scenes/default.toml"))
    assert img.preview().dtype == np.uint8 and img.preview().shape == img.rgb.shape
    assert img.rgb.shape[:2] == img.alpha.shape == img.z.shape and img.alpha.max() == 1


@pytest.mark.parametrize("bad, message", [
    (dict(pos=[[0, 0, 0, math.nan]] * 3), "NaN or Inf"),
    (dict(pos=[[0, 0, 0]] * 3), r"\(N, 4\)"),
    (dict(tri=[[0, 1, 5]]), "out of range"),
    (dict(resolution=(0, 4)), "resolution"),
])
def test_bad_arrays_are_one_clear_error(bad, message):
    args = dict(pos=np.c_[TRI_NDC, np.zeros(3), np.ones(3)], tri=[[0, 1, 2]], resolution=(H, W)) | bad
    with pytest.raises(RasterError, match=message):
        raster.rasterize(**args)


def test_shade_passes_custom_attributes_to_the_shader():
    def tint(frag, mat, lights):
        t = frag.attributes["t"]
        return type(frag.position)(t, 2.0 * t, frag.attributes["v"].y)
    x = np.zeros((4, 3))
    n = np.tile([0.0, 0.0, 1.0], (4, 1))
    out = raster.shade(x, n, shader=tint, attributes={"t": [0.1, 0.2, 0.3, 0.4], "v": np.arange(8.0).reshape(4, 2)})
    np.testing.assert_allclose(out, [[0.1, 0.2, 1], [0.2, 0.4, 3], [0.3, 0.6, 5], [0.4, 0.8, 7]], rtol=1e-6)


def test_a_shader_reads_perspective_correct_uv_derivatives(tmp_path):
    """frag.uv_derivatives() on a receding textured plane equals the Richardson-extrapolated
    differences of the uv AOV between neighbouring pixels (the LOD of a mip-map needs them)."""
    (tmp_path / "d.py").write_text(
        "def duv(frag, mat, lights):\n"
        "    dx, dy = frag.uv_derivatives()\n"
        "    return type(frag.position)(dx.x, dy.y, dy.x)\n")
    sc = raster.load_scene({"camera": {"eye": [0.0, 1.0, 3.0], "target": [0.0, 0.0, -2.0], "fov": 50.0},
                            "film": {"width": W, "height": H}, "render": {"spp": 1, "shader": "d:duv"},
                            "objects": [{"shape": "plane", "size": 8.0}]}, base=tmp_path)
    img = raster.render(sc, aovs=("uv", "triangle"))
    uv, ids = img.aovs["uv"], img.aovs["triangle"][..., 0]
    k = 2
    core = ids[k:-k, k:-k]
    same = core > 0
    for d in (1, 2):
        for a, b in (((d, 0), (-d, 0)), ((0, d), (0, -d))):
            for (r, c) in (a, b):
                same &= ids[k + r:ids.shape[0] - k + r, k + c:ids.shape[1] - k + c] == core
    def diff(h, axis):
        return (np.roll(uv, -h, axis) - np.roll(uv, h, axis))[k:-k, k:-k] / (2 * h)
    ddx = (4 * diff(1, 1) - diff(2, 1)) / 3
    ddy = (4 * diff(1, 0) - diff(2, 0)) / 3
    got = img.rgb[k:-k, k:-k]
    assert same.sum() > 100
    scale = np.abs(ddy[same]).max()
    np.testing.assert_allclose(got[..., 0][same], ddx[..., 0][same], atol=5e-3 * scale)
    np.testing.assert_allclose(got[..., 1][same], ddy[..., 1][same], atol=5e-3 * scale)
    np.testing.assert_allclose(got[..., 2][same], ddy[..., 0][same], atol=5e-3 * scale)
    assert np.abs(ddy[..., 1][same]).max() > 3 * np.abs(ddy[..., 1][same]).min()   # it recedes: the LOD varies


@pytest.mark.parametrize("spp, rate", [(1, "sample"), (4, "sample"), (16, "sample"), (4, "pixel"), (8, "pixel")])
def test_a_frame_without_z_is_the_same_rgba_and_spares_the_centre_slot(spp, rate):
    """render(z=False) gives the same RGB and A bit for bit, no Z (an EXR without the Z channel),
    and at spp > 1 a z-buffer of spp slots a pixel instead of spp + 1 (the centre slot is for Z and
    the AOVs only). Without it a pixel's spp slots are one packet for the resolve and the pixel rate's
    leader search (resolve.PACKETS, fragment.PIXEL_RATE_PACKETS);
    with it, spp + 1 slots, they are gathered one by one."""
    from raster import image
    sc = make_scene([{"shape": "sphere", "subdivisions": 2, "material": {"ks": 0.5}}],
                    lights=[{"type": "point", "position": [2, 2, 2]}, {"type": "ambient"}],
                    film={"width": 48, "height": 40}, render={"spp": spp, "shading_rate": rate})
    full, rgba = pipeline.render(sc), pipeline.render(sc, z=False)
    np.testing.assert_array_equal(full.rgb, rgba.rgb)
    np.testing.assert_array_equal(full.alpha, rgba.alpha)
    assert rgba.z is None and np.isfinite(full.z).any()
    assert (full.stats["slots"], rgba.stats["slots"]) == ((1, 1) if spp == 1 else (spp + 1, spp))
    assert image.exr_channels(rgba)[1] == ["R", "G", "B", "A"]
    assert pipeline.render(sc, aovs=("normal",), z=False).stats["slots"] == (1 if spp == 1 else spp + 1)
