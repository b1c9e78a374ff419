"""Texture mapping (UVs, filters, wraps, sRGB) and vertex normals (average, area, angle, file, analytic)."""
from __future__ import annotations

import math

import numpy as np
import OpenImageIO as oiio
import pytest

from raster import backend, geometry, pipeline, texture
from raster.errors import RasterError
from conftest import make_scene, plane_hits


def write_image(path, pixels, fmt):
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], fmt))
    out.write_image(pixels)
    out.close()
    return path


def test_perspective_uvs_are_the_analytic_uvs_of_the_ray_plane_hit():
    size = 40.0
    cam = {"eye": [0.0, 1.0, 4.0], "target": [0.0, 0.0, -4.0], "fov": 50.0, "far": 1000.0}
    sc = make_scene([{"shape": "plane", "size": size}], camera=cam, film={"width": 64, "height": 48},
                    render={"spp": 1})
    img = pipeline.render(sc, aovs=("uv",))
    hit = plane_hits(cam, 64, 48, [0, 0, 0], [0, 1, 0])
    u, v = hit[..., 0] / size + 0.5, 0.5 - hit[..., 2] / size        # the plane's UV layout (geometry.py)
    seen = np.isfinite(u) & (np.abs(hit[..., 0]) < size / 2 - 0.5) & (np.abs(hit[..., 2]) < size / 2 - 0.5)
    assert seen.sum() > 500
    np.testing.assert_allclose(img.aovs["uv"][..., 0][seen], u[seen], atol=2e-6)
    np.testing.assert_allclose(img.aovs["uv"][..., 1][seen], v[seen], atol=2e-6)


def hand_filter(tex, u, v, filt, wrap):
    """The texture's value at (u, v) by hand: texel centres at (i + .5)/W, image row 0 at v = 1."""
    H, W, _ = tex.shape
    x, y = u * W, (1 - v) * H

    def index(i, n):
        if wrap == "repeat":
            return np.mod(i, n)
        if wrap == "clamp":
            return np.clip(i, 0, n - 1)
        m = np.mod(i, 2 * n)                                   # mirror
        return np.where(m < n, m, 2 * n - 1 - m)
    if filt == "nearest":
        return tex[index(np.floor(y).astype(int), H), index(np.floor(x).astype(int), W)]
    x, y = x - 0.5, y - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    t = lambda j, i: tex[index(j, H), index(i, W)]
    return ((1 - fx) * (1 - fy) * t(y0, x0) + fx * (1 - fy) * t(y0, x0 + 1)
            + (1 - fx) * fy * t(y0 + 1, x0) + fx * fy * t(y0 + 1, x0 + 1))


@pytest.mark.parametrize("filt", ["nearest", "bilinear"])
@pytest.mark.parametrize("wrap", ["repeat", "clamp", "mirror"])
def test_filter_and_wrap_equal_the_hand_computed_texels(tmp_path, filt, wrap):
    rng = np.random.default_rng(3)
    tex = rng.uniform(0.05, 1.0, size=(3, 5, 3)).astype(np.float32)     # float: no sRGB decoding
    path = write_image(tmp_path / "t.exr", tex, oiio.FLOAT)
    # a square facing the camera at z = -1 with UVs from -1 to 2 (past the texture on every side)
    pos = [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1]]
    uv = [[-1, -1], [2, -1], [2, 2], [-1, 2]]
    mesh = geometry.from_arrays(pos, [[0, 1, 2], [0, 2, 3]], normals=[[0, 0, 1]] * 4, uv=uv)
    n = 60
    sc = make_scene([{"data": mesh, "material": {"texture": str(path), "filter": filt, "wrap": wrap, "ka": 0.0}}],
                    lights=[{"type": "directional", "direction": [0, 0, -1], "irradiance": [1, 1, 1]}],
                    camera={"eye": [0, 0, 0], "target": [0, 0, -1], "fov": 90.0}, film={"width": n, "height": n},
                    render={"spp": 1})
    img = pipeline.render(sc, aovs=("uv",))
    c = (np.arange(n) + 0.5) / n
    U, V = np.meshgrid(-1 + 3 * c, 2 - 3 * c)                   # analytic UVs at the pixel centres
    np.testing.assert_allclose(img.aovs["uv"][..., 0], U, atol=1e-5)
    expect = hand_filter(tex, U, V, filt, wrap)
    if filt == "nearest":   # away from texel borders, where rounding may pick either texel
        fx, fy = np.mod(U * 5, 1), np.mod((1 - V) * 3, 1)
        ok = (np.minimum(fx, 1 - fx) > 1e-3) & (np.minimum(fy, 1 - fy) > 1e-3)
        np.testing.assert_allclose(img.rgb[ok], expect[ok], rtol=1e-6)
    else:
        np.testing.assert_allclose(img.rgb, expect, rtol=2e-5, atol=2e-6)


@pytest.mark.parametrize("backend", ["llvm", "cuda"])
def test_the_texels_lookup_is_dr_jits_texture_bit_for_bit(backend):
    """texture.Texels (the size compiled in) against Dr.Jit's own Texture2f, Mitsuba's bitmap lookup:
    every filter, wrap, 1-4 channels, sizes of powers of two and not, UVs far outside [0, 1]."""
    import drjit as dr
    from conftest import _has
    if not _has(backend):
        pytest.skip(f"no {backend} backend on this machine")
    m = dr.llvm if backend == "llvm" else dr.cuda
    rng = np.random.default_rng(7)
    for (h, w, c), double in [((4, 5, 3), False), ((8, 8, 3), False), ((3, 7, 1), False), ((16, 4, 4), False),
                              ((6, 6, 2), False), ((1, 1, 3), False), ((5, 8, 3), True)]:
        img = rng.random((h, w, c)).astype(np.float32)
        F = m.Float64 if double else m.Float
        u = np.concatenate([rng.uniform(-3, 4, 20000), np.arange(-40, 41) / (2 * w), rng.uniform(-1e4, 1e4, 500)])
        v = np.concatenate([rng.uniform(-3, 4, 20000), np.arange(-40, 41) / (2 * h), rng.uniform(-1e4, 1e4, 500)])
        x, y = F(u), F(1 - v)
        for filt in ("nearest", "bilinear"):
            for wrap in ("repeat", "clamp", "mirror"):
                ours = texture.Texels(F, img, filt, wrap).eval(x, y)
                theirs = (m.Texture2f64 if double else m.Texture2f)(
                    (m.TensorXf64 if double else m.TensorXf)(img.astype(F().numpy().dtype)), use_accel=False,
                    migrate=False, filter_mode=texture._FILTER[filt], wrap_mode=texture._WRAP[wrap]).eval(
                    (m.Array2f64 if double else m.Array2f)(x, y))
                bits = np.uint64 if double else np.uint32
                for k in range(c):
                    assert np.array_equal(np.asarray(ours[k].numpy()).view(bits), np.asarray(theirs[k].numpy()).view(bits)), \
                        ((h, w, c), double, filt, wrap, k)


def test_a_texel_is_one_packet_gather():
    """Dr.Jit takes a numpy array's memory as it is and turns a packet gather from memory not aligned
    to its packet into one gather per channel; Texels and the mip-map pad and align their texels
    (LLVM, several sizes: numpy's alignment varies with the size)."""
    import re
    import drjit as dr

    def ir_of(values):
        """The LLVM IR of the kernels that evaluate ``values``."""
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.kernel_history()
            dr.eval(values)
            return "".join(k["ir"].getvalue() for k in dr.kernel_history() if k.get("ir") is not None)

    packet = r"call fastcc \[4 x <\d+ x float>\] @gather_4xf32"
    uv = dr.llvm.Float(np.linspace(0, 1, 40))
    for h, w in [(3, 5), (64, 64), (300, 257)]:
        t = texture.Texels(dr.llvm.Float, np.ones((h, w, 3), np.float32), "bilinear", "repeat")
        ir = ir_of(t.eval(uv, uv))
        assert len(re.findall(packet, ir)) == 4, (h, w)
        assert "llvm.masked.gather" not in ir, (h, w)
        # and the mip-map's texels, where a bilinear lookup at a level gathers each of its four so
        mip = texture.MipMap(backend.get("llvm", "single"), np.ones((h, w, 3), np.float32), "repeat")
        assert len(re.findall(packet, ir_of(mip.bilinear(mip.level(dr.zeros(dr.llvm.UInt32, 40)), uv, uv)))) == 4, (h, w)


def test_8bit_textures_are_srgb_decoded_and_float_ones_are_not(tmp_path):
    vals = np.array([[[0, 64, 128], [200, 255, 10]]], dtype=np.uint8)
    lin = texture.read_linear(write_image(tmp_path / "a.png", vals, oiio.UINT8), "t")
    c = vals / 255.0
    srgb = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(lin, srgb, atol=2e-6)
    f = np.array([[[0.25, 0.5, 2.0]]], dtype=np.float32)
    np.testing.assert_array_equal(texture.read_linear(write_image(tmp_path / "b.exr", f, oiio.FLOAT), "t"), f)
    g = np.array([[[0.5]]], dtype=np.float32)                        # grey replicates to RGB
    np.testing.assert_array_equal(texture.read_linear(write_image(tmp_path / "g.exr", g, oiio.FLOAT), "t"),
                                  [[[0.5, 0.5, 0.5]]])


def test_missing_and_broken_textures_are_user_errors(tmp_path):
    with pytest.raises(RasterError, match="texture file not found"):
        texture.read_linear(tmp_path / "none.png", "objects[0].material.texture")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(RasterError, match="cannot read the texture"):
        texture.read_linear(tmp_path / "broken.png", "objects[0].material.texture")


# --------------------------------------------------------------------------- normals
def two_faces():
    """Two faces meeting at vertex 0 at a right angle, of areas 1/2 and 2, angles 90 and 45 degrees at 0."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 2], [0, 2, 0]], float)
    faces = np.array([[0, 1, 2], [0, 4, 3]])
    return pos, faces


def test_average_normals_are_the_normalized_sum_of_unit_face_normals():
    pos, faces = two_faces()
    n = geometry.vertex_normals(pos, faces, "average")
    np.testing.assert_allclose(n[0], np.array([1, 0, 1]) / math.sqrt(2), atol=1e-12)   # (0,0,1) + (1,0,0)
    np.testing.assert_allclose(n[1], [0, 0, 1], atol=1e-12)


def test_area_and_angle_weights():
    pos, faces = two_faces()
    area = geometry.vertex_normals(pos, faces, "area")[0]
    np.testing.assert_allclose(area, np.array([4, 0, 1]) / math.sqrt(17), atol=1e-12)   # weights 2 and 1/2
    angle = geometry.vertex_normals(pos, faces, "angle")[0]
    np.testing.assert_allclose(angle, np.array([1, 0, 1]) / math.sqrt(2), atol=1e-12)  # both 90 degrees at v0
    pos2 = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 1], [0, 1, 1]], float)
    angle2 = geometry.vertex_normals(pos2, np.array([[0, 1, 2], [0, 3, 4]]), "angle")[0]
    # face 0 has 45 degrees at v0 (normal +z), face 1 has 45 degrees too (normal -x): equal weights
    np.testing.assert_allclose(angle2, np.array([-1, 0, 1]) / math.sqrt(2), atol=1e-12)


def test_cancelling_normals_fall_back_to_a_face_normal_not_nan():
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 1]])            # the same triangle both ways: the sum is zero
    for mode in ("average", "area", "angle"):
        n = geometry.vertex_normals(pos, faces, mode)
        assert np.isfinite(n).all()
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1)
        assert np.allclose(np.abs(n[:, 2]), 1)


def test_seams_are_welded_for_normals():
    obj = make_scene([{"shape": "uv_sphere", "segments": 16}]).objects[0]
    m = geometry.builtin(obj)
    exact = m.positions / np.linalg.norm(m.positions, axis=1, keepdims=True)
    assert (np.sum(m.normals * exact, axis=1) > 0.98).all()       # no seam or pole crease


def test_analytic_sphere_normals_and_file_normals(tmp_path):
    m = geometry.builtin(make_scene([{"shape": "sphere", "subdivisions": 1, "normals": "analytic",
                                      "radius": 2.0}]).objects[0])
    np.testing.assert_allclose(m.normals, m.positions / 2.0, atol=1e-12)
    obj = tmp_path / "n.obj"
    obj.write_text("v -1 -1 -2\nv 1 -1 -2\nv 0 1 -2\nvn 0 0.6 0.8\nvn 0.6 0 0.8\nvn 0 0 1\nf 1//1 2//2 3//3\n")
    sc = make_scene([{"mesh": str(obj), "normals": "file"}], camera={"eye": [0, 0, 0], "target": [0, 0, -1]},
                    film={"width": 16, "height": 16}, render={"spp": 1})
    img = pipeline.render(sc, aovs=("normal",))
    nz = img.aovs["normal"][img.alpha > 0]
    assert len(nz) > 10 and (nz[:, 0] > 1e-3).any() and (nz[:, 1] > 1e-3).any()
    np.testing.assert_allclose(np.linalg.norm(nz, axis=1), 1, atol=1e-6)
    bare = tmp_path / "bare.obj"
    bare.write_text("v -1 -1 -2\nv 1 -1 -2\nv 0 1 -2\nf 1 2 3\n")
    with pytest.raises(RasterError, match="has no vertex normals"):
        geometry.object_mesh(make_scene([{"mesh": str(bare), "normals": "file"}]).objects[0])


def test_meshes_load_the_same_with_trimesh_imported_without_scipy():
    """geometry imports trimesh without SciPy (0.37 s of a cold start) or importlib.metadata: the
    loaders and the icosphere give the same arrays as a trimesh that has both, and trimesh warns of
    no fallback."""
    import subprocess
    import sys
    from pathlib import Path
    assets = Path(__file__).resolve().parents[1] / "scenes" / "assets"
    code = """
import sys, hashlib, logging, numpy as np
if sys.argv[1] == "scipy":
    import scipy.spatial, scipy.sparse, trimesh
else:
    from raster import geometry
    trimesh = geometry._trimesh()
    assert "scipy" not in sys.modules and "importlib.metadata" not in sys.modules
records = []
logging.getLogger("trimesh").addHandler(type("H", (logging.Handler,), {"emit": lambda s, r: records.append(r)})())
h = hashlib.sha1()
for name in sys.argv[2:]:
    m = trimesh.load(name, process=False)
    for a in (m.vertices, m.faces, getattr(m.visual, "uv", None)):
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
ico = trimesh.creation.icosphere(subdivisions=5)
h.update(np.ascontiguousarray(ico.vertices).tobytes() + np.ascontiguousarray(ico.faces).tobytes())
h.update(np.ascontiguousarray(trimesh.triangles.angles(ico.vertices[ico.faces])).tobytes())
assert not records, [r.getMessage() for r in records]
print(h.hexdigest())
"""
    files = [str(assets / "spot_triangulated.obj"), str(assets / "stanford-bunny.obj")]
    run = lambda mode: subprocess.run([sys.executable, "-c", code, mode, *files], capture_output=True, text=True,
                                      cwd=Path(__file__).resolve().parents[1], check=True).stdout
    assert run("ours") == run("scipy")
