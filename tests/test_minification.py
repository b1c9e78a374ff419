"""Texture minification: the mip pyramid, trilinear and anisotropic filtering. Oracles: exact area
averages, the renderer's own bilinear lookups where the texture is magnified, the texture's mean
where a pixel covers many periods, and the converged pixel average (bilinear at 256 spp, which
no mip-map touches) on a receding plane."""
from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest

import raster
from raster import texture


def write_png(path, rgb8):
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(rgb8.shape[1], rgb8.shape[0], 3, oiio.UINT8))
    out.write_image(np.ascontiguousarray(rgb8))
    out.close()
    return path


def test_the_pyramid_s_levels_are_exact_area_averages():
    rng = np.random.default_rng(0)
    for h, w in ((5, 7), (64, 48), (1, 9), (1, 1)):
        rgb = rng.random((h, w, 3)).astype(np.float32)
        levels = texture.pyramid(rgb)
        assert levels[-1].shape[:2] == (1, 1)
        for k, lv in enumerate(levels):
            assert lv.shape[:2] == (max(1, h >> k), max(1, w >> k))
            np.testing.assert_allclose(lv.mean((0, 1)), rgb.mean((0, 1)), rtol=1e-5)    # area is kept
    rgb = rng.random((4, 4, 3)).astype(np.float32)
    np.testing.assert_allclose(texture.pyramid(rgb)[1], rgb.reshape(2, 2, 2, 2, 3).mean((1, 3)), rtol=1e-6)


def scene(tmp_path, tex, filter, plane=None, camera=None, render=None, shader_uv=None):
    """A textured plane lit so that the pixel is k_d (the texture) times a constant."""
    progs = "def kd(frag, mat, lights):\n    return mat.kd\n"
    if shader_uv:
        progs += f"def uv(v):\n    v.uv = {shader_uv}\n    return v\n"
    (tmp_path / "p.py").write_text(progs)
    doc = {"camera": camera or {"eye": [0.0, 2.0, 0.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 0.0, -1.0],
                                "fov": 40.0},
           "film": {"width": 64, "height": 64}, "render": {"spp": 1, "shader": "p:kd", **(render or {})},
           "objects": [{"shape": "plane", "size": 2.0, **(plane or {}),
                        "material": {"texture": str(tex), "filter": filter}}]}
    if shader_uv:
        doc["render"]["vertex_shader"] = "p:uv"
    return raster.load_scene(doc, base=tmp_path)


@pytest.mark.parametrize("wrap", ["repeat", "clamp", "mirror"])
def test_trilinear_is_bilinear_where_the_texture_is_magnified(tmp_path, wrap):
    """An 8 x 8 texture over 64 x 64 pixels: the pyramid's level 0 looked up as Dr.Jit's Texture2f
    does, wraps too (UVs from -1 to 2 by a vertex shader)."""
    rng = np.random.default_rng(1)
    tex = write_png(tmp_path / "t.png", rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    imgs = {}
    for f in ("bilinear", "trilinear", "anisotropic"):
        sc = scene(tmp_path, tex, f, shader_uv="v.uv * 3.0 - 1.0")
        sc.objects[0].material.wrap = wrap
        imgs[f] = raster.render(sc).rgb
    assert imgs["bilinear"].std() > 0.05
    np.testing.assert_allclose(imgs["trilinear"], imgs["bilinear"], atol=2e-5)
    np.testing.assert_allclose(imgs["anisotropic"], imgs["bilinear"], atol=2e-5)


def test_a_minified_checker_is_its_average(tmp_path):
    """A 256 x 256 checker of single texels seen from afar (about 4 texels a pixel): trilinear gives
    the checker's mean at every pixel, where bilinear at 1 spp aliases."""
    ij = np.add.outer(np.arange(256), np.arange(256)) % 2
    tex = write_png(tmp_path / "c.png", np.repeat((ij * 255).astype(np.uint8)[..., None], 3, 2))
    mean = float(texture.read_linear(tex, "t").mean())
    out = {}
    for f in ("bilinear", "trilinear"):
        img = raster.render(scene(tmp_path, tex, f, camera={"eye": [0.0, 8.0, 0.0], "target": [0, 0, 0],
                                                           "up": [0.0, 0.0, -1.0], "fov": 30.0}))
        out[f] = img.rgb[img.alpha > 0][:, 0]
    assert out["trilinear"].size > 300
    np.testing.assert_allclose(out["trilinear"], mean, rtol=2e-3)
    assert out["bilinear"].std() > 20 * out["trilinear"].std() + 0.05          # aliasing


def test_anisotropic_keeps_what_trilinear_blurs_on_a_receding_plane(tmp_path):
    """Stripes across a plane running to the horizon: the converged pixel average (bilinear at 256
    spp) keeps them; trilinear, taking its level from the long axis of the footprint, blurs them;
    anisotropic, from the short axis, keeps them. Judged in the far band."""
    stripes = ((np.arange(256) // 2) % 2 * 255).astype(np.uint8)
    tex = write_png(tmp_path / "s.png", np.repeat(np.tile(stripes, (256, 1))[..., None], 3, 2))
    cam = {"eye": [0.0, 0.3, 2.0], "target": [0.0, 0.0, -4.0], "fov": 40.0}
    plane = {"size": 12.0}
    imgs = {f: raster.render(scene(tmp_path, tex, f, plane, cam)).rgb[..., 0]
            for f in ("bilinear", "trilinear", "anisotropic")}
    truth = raster.render(scene(tmp_path, tex, "bilinear", plane, cam, {"spp": 256})).rgb[..., 0]
    rows = slice(32, 44)                                   # the far field, just below the horizon
    assert truth[rows].std() > 0.2                         # the stripes are there to keep
    err = {f: float(np.abs(v[rows] - truth[rows]).mean()) for f, v in imgs.items()}
    # measured: anisotropic 0.012, trilinear 0.20 (it blurs), bilinear at 1 spp 0.08 (it aliases)
    assert err["anisotropic"] < 0.25 * err["trilinear"] and err["anisotropic"] < 0.5 * err["bilinear"], err
    for v in imgs.values():
        assert np.isfinite(v).all()


def test_hard_cases_stay_finite_and_exact(tmp_path):
    """A 1 x 1 and a 1 x N texture; UVs at 1e6 + 1/4 read as at 1/4; a triangle almost edge-on."""
    one = write_png(tmp_path / "one.png", np.array([[[200, 100, 50]]], np.uint8))
    want = texture.read_linear(one, "t")[0, 0]
    img = raster.render(scene(tmp_path, one, "anisotropic"))
    np.testing.assert_allclose(img.rgb[img.alpha > 0], np.broadcast_to(want, img.rgb[img.alpha > 0].shape),
                               rtol=1e-6)
    row = write_png(tmp_path / "row.png", np.repeat(np.arange(0, 256, 32, dtype=np.uint8)[None, :, None], 3, 2))
    img = raster.render(scene(tmp_path, row, "trilinear"))
    assert np.isfinite(img.rgb).all() and img.rgb[img.alpha > 0].std() > 0.05
    rng = np.random.default_rng(2)
    tex = write_png(tmp_path / "r.png", rng.integers(0, 256, (16, 16, 3), dtype=np.uint8))
    far = raster.render(scene(tmp_path, tex, "trilinear", shader_uv="type(v.uv)(1e6 + 0.25, 1e6 + 0.25)"))
    near = raster.render(scene(tmp_path, tex, "trilinear", shader_uv="type(v.uv)(0.25, 0.25)"))
    np.testing.assert_array_equal(far.rgb, near.rgb)
    grazing = {"eye": [0.0, 1e-4, 3.0], "target": [0.0, 0.0, 0.0], "fov": 40.0}
    for f in ("trilinear", "anisotropic"):
        img = raster.render(scene(tmp_path, tex, f, camera=grazing))
        assert np.isfinite(img.rgb).all()


def test_trilinear_takes_its_level_from_the_longer_axis_of_the_footprint(tmp_path):
    """GL's lambda = log2(max(rho_x, rho_y)): a checker of 4-texel squares stretched 4x in u (a vertex
    shader scales u) covers about 12 texels a pixel along x and 3 along y, so lambda is about 3.5, where
    the pyramid has averaged the squares away: a flat grey. The shorter axis would give level 1.5, which
    still holds the squares."""
    ij = (np.add.outer(np.arange(256) // 4, np.arange(256) // 4) % 2 * 255).astype(np.uint8)
    tex = write_png(tmp_path / "c4.png", np.repeat(ij[..., None], 3, 2))
    mean = float(texture.read_linear(tex, "t").mean())
    img = raster.render(scene(tmp_path, tex, "trilinear", shader_uv="type(v.uv)(v.uv.x * 4.0, v.uv.y)"))
    v = img.rgb[img.alpha > 0][:, 0]
    assert v.size > 1000
    np.testing.assert_allclose(v, mean, rtol=0.03)
    plain = raster.render(scene(tmp_path, tex, "trilinear")).rgb[..., 0]   # unstretched: lambda 1.5, squares kept
    assert plain.std() > 0.1


def test_the_texture_primitive_takes_the_mip_filters():
    ij = (np.add.outer(np.arange(64), np.arange(64)) % 2).astype(np.float32)
    uv = np.random.default_rng(3).random((50, 2))
    far = raster.texture(ij, uv, "trilinear", uv_dx=[4 / 64, 0.0], uv_dy=[0.0, 4 / 64])
    np.testing.assert_allclose(far, 0.5, rtol=1e-5)                     # 4 texels a pixel: level 2, the mean
    # the same lookup as Dr.Jit's Texture2f, to the rounding of u w - 1/2 near 32 (ulp 4e-6)
    np.testing.assert_allclose(raster.texture(ij, uv, "trilinear"), raster.texture(ij, uv, "bilinear"), atol=1e-5)


def test_at_silhouettes_the_level_of_detail_stays_finite_and_in_the_pyramid(tmp_path):
    """A textured sphere: at its silhouette the UV derivatives grow without bound (the surface turns
    edge-on); the level is clamped to the pyramid, so every pixel is a convex combination of texels,
    finite, and the silhouette ring is blurred towards the texture's mean (by trilinear more than by
    anisotropic)."""
    rng = np.random.default_rng(4)
    # texels away from 0: a lookup outside the pyramid (Dr.Jit's gather gives 0 there) leaves the range
    tex = write_png(tmp_path / "n.png", rng.integers(64, 192, (64, 64, 3), dtype=np.uint8))
    lin = texture.read_linear(tex, "t")
    (tmp_path / "p.py").write_text("def kd(frag, mat, lights):\n    return mat.kd\n")
    ratios = {}
    for f in ("trilinear", "anisotropic"):
        doc = {"camera": {"eye": [0.0, 0.0, 3.0], "target": [0.0, 0.0, 0.0], "fov": 40.0},
               "film": {"width": 96, "height": 96}, "render": {"spp": 1, "shader": "p:kd"},
               "objects": [{"shape": "uv_sphere", "segments": 48, "material": {"texture": str(tex), "filter": f}}]}
        img = raster.render(raster.load_scene(doc, base=tmp_path))
        inside = img.alpha > 0
        v = img.rgb[inside]
        assert np.isfinite(img.rgb).all()
        assert (v >= lin.min(axis=(0, 1)) - 1e-6).all() and (v <= lin.max(axis=(0, 1)) + 1e-6).all()
        # the ring at the silhouette: pixels whose 3 x 3 neighbourhood is partly empty
        pad = np.pad(inside, 1)
        ring = inside & ~np.all([pad[1 + dy:97 + dy, 1 + dx:97 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
        mean = lin.mean(axis=(0, 1))
        centre = inside & (np.hypot(*np.mgrid[-48:48, -48:48] + 0.5) < 15)
        ratios[f] = np.abs(img.rgb[ring] - mean).mean() / np.abs(img.rgb[centre] - mean).mean()
    # measured: trilinear 0.68, anisotropic 0.81 (its level from the footprint's short axis keeps more)
    assert ratios["trilinear"] < 0.8 and ratios["trilinear"] < ratios["anisotropic"] < 1.0, ratios


def test_the_horizon_check_catches_a_pyramid_averaged_in_srgb(monkeypatch):
    """The mip-map must average in linear space: the same pyramid built from the sRGB-encoded texels
    (a common mistake: averaging the PNG's bytes) darkens the far field, where a black and white
    checker averages to 0.21 instead of 0.5; the horizon check's far band fails it, its near bands
    (level 0 only) do not move."""
    from references import store, validate
    orig = texture.pyramid

    def srgb_pyramid(rgb):
        enc = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(np.maximum(rgb, 0), 1 / 2.4) - 0.055)
        dec = lambda x: np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
        return [rgb] + [dec(lv) for lv in orig(enc.astype(np.float32))[1:]]
    texture._load.cache_clear()
    monkeypatch.setattr(texture, "pyramid", srgb_pyramid)
    try:
        (o,) = validate.run([store.CHECKS / "horizon.toml"], analytic_oracle=False)
    finally:
        texture._load.cache_clear()
    failed = {r.metric for r in o.rows if r.passed is False}
    assert not o.passed and {"band 3 mean R", "band 3 mean G", "band 3 mean B"} <= failed
    assert not any(m.startswith(("band 0", "band 1")) for m in failed)
