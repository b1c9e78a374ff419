"""Clipping against the near plane, the z-buffer, and perspective-correct interpolation."""
from __future__ import annotations

import math

import numpy as np
import pytest

from raster import geometry, pipeline
from conftest import BACKEND, canon_scene, flat_mesh, make_scene

pytestmark = pytest.mark.usefixtures("each_backend")   # on llvm, and on cuda where there is a GPU

N = 64


def pixel_rays(n: int, fov=90.0):
    """Directions (n, n, 3) through the pixel centres of the canonical camera, scaled to unit view depth."""
    t = math.tan(math.radians(fov) / 2)
    c = (np.arange(n) + 0.5) * 2 / n - 1
    x, y = np.meshgrid(c * t, -c * t)
    return np.stack([x, y, -np.ones_like(x)], -1)


def in_triangle_xz(p, tri, margin):
    """p (.., 3) inside the xz-projection of tri (3, 3) by at least ``margin`` (negative: outside)."""
    a, b, c = tri[:, [0, 2]]
    q = p[..., [0, 2]]
    def e(u, v):
        d = v - u
        return (d[0] * (q[..., 1] - u[1]) - d[1] * (q[..., 0] - u[0])) / np.hypot(*d)
    es = np.stack([e(a, b), e(b, c), e(c, a)])
    s = np.sign(np.sum(es, axis=0))
    return (es * s).min(axis=0)


FLOOR_CASES = {
    "all in front": [(-50, -1, -50), (50, -1, -40), (0, -1, -2)],
    "one behind": [(-50, -1, -50), (50, -1, -50), (0, -1, 50)],
    "two behind": [(0, -1, -50), (-50, -1, 50), (50, -1, 50)],
    "vertex on the camera plane (w = 0)": [(-50, -1, -50), (50, -1, -50), (0, -1, 0)],
}


@pytest.mark.parametrize("case", list(FLOOR_CASES))
def test_floor_triangle_crossing_the_near_plane_shows_its_visible_part_only(case):
    tri = np.array(FLOOR_CASES[case], float)
    mesh = geometry.from_arrays(tri, [[0, 1, 2]])
    img = pipeline.render(canon_scene([{"data": mesh}], N, 1))
    d = pixel_rays(N)
    t = np.where(d[..., 1] < 0, -1.0 / np.minimum(d[..., 1], -1e-30), np.inf)     # ray-plane y = -1, view depth
    hit = np.where(np.isfinite(t)[..., None], np.nan_to_num(t, posinf=0)[..., None] * d, 0)
    margin = np.where(np.isfinite(t), in_triangle_xz(hit, tri, 0), -np.inf)
    # pixels whose centre ray hits the triangle (clearly inside), in front of the near plane
    expect = (t >= 0.1) & (t <= 100)
    tol = 0.02 * np.maximum(t, 1.0)                   # keep away from the triangle's edges
    sure_in = expect & (margin > tol)
    sure_out = ~expect | (margin < -tol)
    assert sure_in.sum() > 50
    assert np.isfinite(img.z[sure_in]).all()
    assert np.isinf(img.z[sure_out]).all(), "something of the part behind the camera (or outside) was drawn"
    np.testing.assert_allclose(img.z[sure_in], (t * np.linalg.norm(d, axis=-1))[sure_in], rtol=2e-5)
    assert np.isfinite(img.rgb).all() and np.isfinite(img.alpha).all()


def test_triangle_wholly_behind_the_camera_renders_nothing():
    tri = [(-5, -1, 1), (5, -1, 2), (0, 3, 4)]
    img = pipeline.render(canon_scene([{"data": geometry.from_arrays(tri, [[0, 1, 2]])}], N, 4))
    assert img.alpha.sum() == 0 and np.isinf(img.z).all() and img.rgb.sum() == 0


def test_triangle_beyond_the_far_plane_renders_nothing():
    tri = [(-5, -1, -200), (5, -1, -200), (0, 3, -200)]
    img = pipeline.render(canon_scene([{"data": geometry.from_arrays(tri, [[0, 1, 2]])}], N, 1))
    assert img.alpha.sum() == 0


def quad(z, size=1.0, shift=0.0):
    s = size * -z
    return [(-s + shift, -s, z), (s + shift, -s, z), (s + shift, s, z), (-s + shift, s, z)]


@pytest.mark.parametrize("spp", [1, 4])
def test_zbuffer_keeps_the_nearer_surface_whatever_the_order(spp):
    near_q = {"data": geometry.from_arrays(quad(-2.0, 0.5), [[0, 1, 2], [0, 2, 3]]),
              "material": {"ka": [1.0, 0.0, 0.0]}}
    far_q = {"data": geometry.from_arrays(quad(-3.0, 0.8, 0.4), [[0, 1, 2], [0, 2, 3]]),
             "material": {"ka": [0.0, 0.0, 1.0]}}
    a = pipeline.render(canon_scene([near_q, far_q], N, spp))
    b = pipeline.render(canon_scene([far_q, near_q], N, spp))
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.z, b.z)
    # the nearer quad covers the central pixels [16, 48): only its red shows there
    centre = a.rgb[20:44, 20:44]
    assert (centre[..., 0] == 1).all() and (centre[..., 2] == 0).all()
    # where only the far quad is, it shows
    assert (a.rgb[30, 52] == [0, 0, 1]).all()
    np.testing.assert_allclose(a.z[32, 32], 2.0 * np.sqrt(1 + 2 * (0.5 / 32) ** 2), rtol=1e-6)


def test_interpenetrating_triangles_cross_where_their_depths_do():
    """Two triangles crossing along x = 0: each is in front on its own side."""
    t1 = [(-1, -1, -1.5), (1, -1, -2.5), (0, 1, -2)]
    t2 = [(-1, -1, -2.5), (1, -1, -1.5), (0, 1, -2)]
    objs = [{"data": geometry.from_arrays(t1, [[0, 1, 2]]), "material": {"ka": [1, 0, 0]}},
            {"data": geometry.from_arrays(t2, [[0, 1, 2]]), "material": {"ka": [0, 1, 0]}}]
    img = pipeline.render(canon_scene(objs, N, 1))
    row = img.rgb[40]
    assert (row[20:30, 0] == 1).all() and (row[34:44, 1] == 1).all()


@pytest.mark.parametrize("rotate", [[0, 0, 0], [25, 10, 0], [-35, 0, 15]])
@pytest.mark.parametrize("precision", ["single", "double"])
def test_interpolated_position_is_the_ray_plane_hit_at_every_pixel_centre(rotate, precision):
    """Perspective-correct interpolation: P at the pixel centre equals eye + t d on the plane; Z = t |d|."""
    n = 48
    cam = {"eye": [0.3, 1.5, 3.0], "target": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0], "fov": 50.0,
           "near": 0.1, "far": 100.0}
    obj = {"shape": "plane", "size": 20.0, "rotate": rotate, "translate": [0.0, -0.5, 0.0]}
    sc = make_scene([obj], camera=cam, film={"width": n, "height": n},
                    render={"spp": 1, "precision": precision})
    img = pipeline.render(sc, aovs=("position",))
    # the camera's rays, built independently of raster.vertex
    eye, target = np.array(cam["eye"]), np.array(cam["target"])
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, [0, 1, 0]); r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = math.tan(math.radians(cam["fov"]) / 2)
    c = (np.arange(n) + 0.5) * 2 / n - 1
    X, Y = np.meshgrid(c * t, -c * t)
    d = f + X[..., None] * r + Y[..., None] * u
    from raster.geometry import model_matrix
    M = model_matrix(sc.objects[0])
    normal = M[:3, :3] @ [0, 1, 0]
    p0 = M[:3, 3]
    s = ((p0 - eye) @ normal) / (d @ normal)
    hit = eye + s[..., None] * d
    seen = (s > 0) & np.isfinite(img.z)
    assert seen.sum() > n * n / 4
    tol = {"single": 3e-6, "double": 1e-7}[precision]
    scale = np.linalg.norm(hit[seen] - eye, axis=-1, keepdims=True)
    err = np.abs(img.aovs["position"][seen] - hit[seen]) / scale
    assert err.max() < 5 * tol
    np.testing.assert_allclose(img.z[seen], (s * np.linalg.norm(d, axis=-1))[seen], rtol=5 * tol)


def test_exr_round_trips_through_openimageio(tmp_path):
    from raster import image
    sc = make_scene([{"shape": "sphere", "subdivisions": 2}], film={"width": 40, "height": 30},
                    lights=[{"type": "point", "position": [1, 2, 3], "intensity": [5, 4, 3]}])
    img = pipeline.render(sc, aovs=("normal", "uv", "triangle"))
    path = image.write(tmp_path / "x.exr", img)
    pixels, names = image.read(path)
    # OpenEXR keeps channels in its own order: look them up by name
    assert names[:5] == ["R", "G", "B", "A", "Z"]
    assert sorted(names[5:]) == sorted(["N.X", "N.Y", "N.Z", "uv.U", "uv.V", "triangle"])
    ch = lambda *n: pixels[..., [names.index(c) for c in n]]
    assert pixels.shape == (30, 40, 11)
    np.testing.assert_array_equal(ch("R", "G", "B"), img.rgb)
    np.testing.assert_array_equal(ch("A")[..., 0], img.alpha)
    np.testing.assert_array_equal(ch("Z")[..., 0], img.z)
    np.testing.assert_array_equal(ch("N.X", "N.Y", "N.Z"), img.aovs["normal"])
    np.testing.assert_array_equal(ch("uv.U", "uv.V"), img.aovs["uv"])
    np.testing.assert_array_equal(ch("triangle"), img.aovs["triangle"])
    assert np.isinf(ch("Z")[0, 0, 0]) and ch("triangle")[0, 0, 0] == 0   # corner: empty
    assert img.aovs["triangle"].max() >= 1
    assert [p.name for p in tmp_path.iterdir()] == ["x.exr"]           # no temporary left behind


@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
def test_the_three_1spp_paths_give_the_same_image(shading, monkeypatch):
    """At 1 spp every pixel shades in a branch on coverage (fragment.MASKED), a mixed scene's
    frequencies each in a nested branch. Without it, a mostly covered film shades every pixel and
    masks the empty ones, and otherwise the covered pixels are compressed first. All three must
    give the same image, bit for bit, AOVs too (the plane is flat: a mixed scene unless shading is)."""
    sc = make_scene([{"shape": "sphere", "subdivisions": 2, "material": {"ks": 0.5, "p": 30.0}},
                     {"shape": "plane", "size": 3.0, "translate": [0, -1, 0], "shading": "flat"}],
                    lights=[{"type": "point", "position": [1, 2, 3], "intensity": [5, 5, 5]}, {"type": "ambient"}],
                    film={"width": 40, "height": 30}, render={"spp": 1, "shading": shading})
    from raster import fragment, pipeline as pl
    def render(masked, dense):
        monkeypatch.setattr(fragment, "MASKED", masked)
        monkeypatch.setattr(fragment, "DENSE", dense)
        return pl.render(sc, aovs=("normal", "triangle"))
    a, b, c = render(True, 2.0), render(False, 0.0), render(False, 2.0)
    assert 0 < (a.alpha > 0).mean() < 1
    for x, y, z in ((a.rgb, b.rgb, c.rgb), (a.alpha, b.alpha, c.alpha), (a.z, b.z, c.z),
                    (a.aovs["normal"], b.aovs["normal"], c.aovs["normal"]),
                    (a.aovs["triangle"], b.aovs["triangle"], c.aovs["triangle"])):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)


def test_a_callers_mesh_is_read_again_at_every_render():
    """Meshes from files and built-ins keep their vertex arrays on the backend from render to render
    (geometry.device_arrays); a mesh given as arrays does not: moved in place between two renders,
    the second render covers exactly the pixels whose centres the moved rectangle holds."""
    n = 32
    mesh = flat_mesh([[(0, 0), (16, 0), (16, n)], [(0, 0), (16, n), (0, n)]], n)
    sc = canon_scene([{"data": mesh}], n)
    cols = np.arange(n) + 0.5
    before = pipeline.render(sc).alpha
    np.testing.assert_array_equal(before, np.tile((cols < 16).astype(np.float32), (n, 1)))
    mesh.positions[:, 0] += 2.0 * 8 / n                 # 8 pixels to the right at view depth 1
    after = pipeline.render(sc).alpha
    np.testing.assert_array_equal(after, np.tile(((cols > 8) & (cols < 24)).astype(np.float32), (n, 1)))


def test_a_shared_mesh_is_read_only():
    """A cached mesh is shared by every render that uses it (and its backend arrays with it), so
    changing its arrays in place is refused rather than ignored."""
    m = geometry.object_mesh(canon_scene([{"shape": "sphere"}]).objects[0])
    for a in (m.positions, m.faces, m.normals):
        with pytest.raises(ValueError, match="read-only"):
            a[0] = 0


def _triangles(T, c, prim=None):
    """clip.Triangles of the clip-space vertices c (n, 3, 4), each its own original (q the unit
    vectors), prim 0 .. n - 1 unless given."""
    from raster import clip
    n = len(c)
    vec = lambda k: T.Array4f(*[T.Float(c[:, k, j].tolist()) for j in range(4)])
    one, zero = [1.0] * n, [0.0] * n
    return clip.Triangles(vec(0), vec(1), vec(2), T.Array3f(one, zero, zero), T.Array3f(zero, one, zero),
                          T.Array3f(zero, zero, one), T.UInt32(list(range(n)) if prim is None else prim))


def _fields(t) -> list:
    """Every field of a batch of triangles as numpy arrays, a vector's components one by one."""
    return [np.array(a) for f in t.fields() for a in (f if len(f.shape) > 1 else [f])]


def _clip_numpy(poly, plane):
    """One Sutherland-Hodgman pass in float64: the oracle for clip.clip_polygons."""
    out, d = [], [float(np.dot(plane, v)) for v in poly]
    for i in range(len(poly)):
        j = (i + 1) % len(poly)
        if d[i] >= 0:
            out.append(poly[i])
        if (d[i] >= 0) != (d[j] >= 0):
            a, b, da, db = (poly[i], poly[j], d[i], d[j]) if d[i] >= 0 else (poly[j], poly[i], d[j], d[i])
            out.append(a + (b - a) * (da / (da - db)))
    return out


def test_clipped_polygons_are_the_half_spaces_intersection():
    """2,000 random triangles (w of either sign, shared edges among them) clipped against the near
    plane and four guard-band planes tight enough to cut most: per original triangle, the pieces
    cover the polygon that float64 Sutherland-Hodgman gives (the same area, each piece inside every
    half-space), every vertex's weights q rebuild its position from the original vertices, and the
    two triangles on either side of an edge cut it at the identical point (no crack)."""
    from raster import backend, clip
    T = backend.get(BACKEND["name"], "single")
    rng = np.random.default_rng(7)
    n = 2000
    c = rng.uniform(-3, 3, (n, 3, 4))
    c[..., 3] = rng.uniform(-0.5, 2, (n, 3))
    c[1::2, 0], c[1::2, 1] = c[0::2, 1], c[0::2, 0]          # odd triangles share edge (v1, v0), reversed
    c = c.astype(np.float32).astype(np.float64)
    planes = [(0.0, 0.0, 1.0, 1.0), (1.0, 0.0, 0.0, 1.5), (-1.0, 0.0, 0.0, 1.5), (0.0, 1.0, 0.0, 1.5),
              (0.0, -1.0, 0.0, 1.5)]
    t = _triangles(T, c)
    out = clip.clip_polygons(T, t, planes)
    prim = np.array(out.prim)
    P = [np.stack([np.array(v.x), np.array(v.y), np.array(v.z), np.array(v.w)], 1) for v in (out.c0, out.c1, out.c2)]
    Q = [np.stack([np.array(q.x), np.array(q.y), np.array(q.z)], 1) for q in (out.q0, out.q1, out.q2)]

    def area(a, b, d):            # in the triangle's own plane: |(b - a) x (d - a)| over x, y, w
        u, v = (b - a)[..., [0, 1, 3]], (d - a)[..., [0, 1, 3]]
        return 0.5 * np.linalg.norm(np.cross(u, v), axis=-1)
    got = np.zeros(n)
    np.add.at(got, prim, area(*P))
    want = np.zeros(n)
    for i in range(n):
        poly = list(c[i])
        for p in planes:
            poly = _clip_numpy(poly, np.array(p))
        want[i] = sum(area(poly[0], poly[k], poly[k + 1]) for k in range(1, len(poly) - 1))
    assert (want > 0).sum() > n // 4 and (want == 0).sum() > n // 10     # both kinds present
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    for p in planes:
        for v in P:
            assert (v @ np.array(p)).min() > -1e-5
    for v, q in zip(P, Q):
        np.testing.assert_allclose(np.einsum("nk,nkj->nj", q, c[prim]), v, atol=2e-5)
    # the near plane alone: each shared edge that crosses it is cut at one point, the same bits in both
    # triangles (each runs along the edge the other way)
    near = clip.clip_polygons(T, t, planes[:1])
    prim = np.array(near.prim)
    V = np.concatenate([np.stack([np.array(v.x), np.array(v.y), np.array(v.z), np.array(v.w)], 1)
                        for v in (near.c0, near.c1, near.c2)])
    owner = np.concatenate([prim] * 3)
    checked = 0
    for i in range(0, n, 2):
        a, b = c[i, 0], c[i, 1]
        if (a @ np.array(planes[0]) >= 0) == (b @ np.array(planes[0]) >= 0):
            continue
        cuts = []
        for k in (i, i + 1):
            vs = V[owner == k]
            s_ = ((vs - a) @ (b - a)) / ((b - a) @ (b - a))
            on = (np.linalg.norm(a + s_[:, None] * (b - a) - vs, axis=1) < 1e-5) & (s_ > 1e-6) & (s_ < 1 - 1e-6)
            cuts.append({tuple(x) for x in vs[on]})
        assert len(cuts[0]) == 1 and cuts[0] == cuts[1]
        checked += 1
    assert checked > n // 8


def test_frozen_clipping_replays_what_the_trace_computes(monkeypatch):
    """clip.clip_polygons' two kernels are recorded once per planes and replayed (dr.freeze): batches
    of other sizes and contents through one recording give the bits of the clipping traced anew, and
    other planes record anew (the guard band of another film)."""
    from raster import backend, clip
    T = backend.get(BACKEND["name"], "single")
    rng = np.random.default_rng(11)

    def batch(n):
        c = rng.uniform(-3, 3, (n, 3, 4)).astype(np.float32)
        c[..., 3] = rng.uniform(-0.5, 2, (n, 3))
        return _triangles(T, c, rng.permutation(n).tolist())

    planes = [(0.0, 0.0, 1.0, 1.0), (1.0, 0.0, 0.0, 1.5), (0.0, -1.0, 0.0, 1.5)]
    tighter = [(0.0, 0.0, 1.0, 1.0), (1.0, 0.0, 0.0, 0.5), (0.0, -1.0, 0.0, 0.7)]      # as many, others
    for n, p in ((40, planes), (3, planes), (700, planes), (1, planes), (300, tighter), (40, clip.clip_planes(64, 48)),
                 (41, planes[:1])):
        t = batch(n)
        got = _fields(clip.clip_polygons(T, t, p))
        monkeypatch.setattr(clip, "FROZEN_CLIP", False)
        want = _fields(clip.clip_polygons(T, t, p))
        monkeypatch.setattr(clip, "FROZEN_CLIP", True)
        assert len(got[0]) == len(want[0]) > 0, (n, p)
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)


def test_frozen_cull_replays_what_the_trace_computes(monkeypatch):
    """clip.assembled's kernel (assembly and cull's test: the kept flags and the planes crossed) is
    recorded once per culling and film and replayed (dr.freeze): vertex sets of other sizes and
    contents give the kept triangles and the crossed planes bit for bit as traced, every triangle
    kept or none, and no triangle at all."""
    import drjit as dr
    from raster import backend, clip
    T = backend.get(BACKEND["name"], "single")
    rng = np.random.default_rng(8)

    def mesh(v, f, none_kept=False, guard=False):
        c = rng.uniform(-2, 2, (v, 4)).astype(np.float32)
        c[:, 3] = rng.uniform(-0.5, 2, v)                    # some behind the eye, some crossing planes
        if guard:                                            # in front, some past a 200-pixel film's guard
            c[:, 3] = rng.uniform(0.5, 2, v)                 # band (x = 81.92 w) but within a 64-pixel one's
            c[:, 2] = 0
            c[: v // 3, 0] = rng.uniform(-150, 150, v // 3) * c[: v // 3, 3]
        if none_kept:
            c[:, 0] = 3 * np.abs(c[:, 3]) + 1                # every vertex right of x = w
        pos = T.Array4f(*[T.Float(c[:, j].tolist()) for j in range(4)])
        faces = tuple(T.UInt32(rng.integers(0, v, f).tolist()) for _ in range(3))
        return pos, faces, clip.vertex_rows(T, pos)

    cases = [(30, 50, True, 64, 48), (7, 3, True, 64, 48), (300, 900, True, 64, 48), (5, 1, True, 64, 48),
             (30, 50, False, 64, 48), (200, 40, False, 64, 48), (30, 50, False, 200, 100), (30, 50, False, 64, 48),
             (30, 20, True, 64, 48)]
    partial = 0                                              # cases that keep some triangles
    for k, (v, f, backs, W, H) in enumerate(cases + [(12, 8, False, 64, 48)]):
        pos, faces, rows = mesh(v, f, none_kept=k == len(cases), guard=k in (6, 7))
        dr.eval(rows)
        got, crossed = clip.assembled(T, pos, faces, backs, W, H, rows)
        monkeypatch.setattr(clip, "FROZEN_CULL", False)
        want, crossed_traced = clip.assembled(T, pos, faces, backs, W, H, rows)
        monkeypatch.setattr(clip, "FROZEN_CULL", True)
        assert crossed == crossed_traced and len(got) == len(want), k
        if k in (6, 7):                                      # the guard band: crossed by the 200-pixel film's only
            assert (crossed & 0b110 != 0) == (W == 200), (k, bin(crossed))
        assert len(want) <= f and (len(want) == 0 or k < len(cases)), k
        partial += 0 < len(want)
        for a, b in zip(_fields(got), _fields(want)):
            np.testing.assert_array_equal(a, b, err_msg=f"case {k}")
    assert partial >= 5
    empty = tuple(T.UInt32() for _ in range(3))
    assert len(clip.assembled(T, pos, empty, True, 64, 48, rows)[0]) == 0


def test_frozen_tables_replay_what_the_trace_computes(monkeypatch):
    """setup.prepare_rows' kernel (depth.visibility's tables, the fragments' normal rows and the
    counts beside them) is recorded once and replayed (dr.freeze): screen triangles of other counts
    and contents through one recording give the z-buffer and every table bit for bit as traced; a
    flag its columns read (setup.FLOAT32_PLANES) and a patched column function record anew."""
    import drjit as dr
    from raster import backend, coverage, depth, interpolate, setup
    T = backend.get(BACKEND["name"], "single")
    rng = np.random.default_rng(5)
    W, H = 48, 40
    pattern = coverage.sample_pattern(1)

    def frame():
        n = int(rng.integers(1, 6)) ** 3                     # 1 .. 125 triangles, some of a count again
        c = rng.uniform(-1.2, 1.2, (n, 3, 4)).astype(np.float32)
        c[..., 2], c[..., 3] = rng.uniform(0.1, 0.9, (n, 3)), rng.uniform(0.8, 2.0, (n, 3))
        c[:, :, :2] *= c[:, :, 3:]                           # inside the view, w of either size
        c[: n // 3, :, :2] *= 12.0                           # some big (the tiled pass) or off the film
        normals = T.Array3f(*[T.Float(rng.normal(size=n + 2).tolist()) for _ in range(3)])
        faces = tuple(T.UInt32(rng.integers(0, n + 2, n).tolist()) for _ in range(3))
        return setup.setup(T, _triangles(T, c), W, H), normals, faces

    def run(st, normals, faces):
        st = setup.ScreenTriangles(*st.fields())             # (tables of its own)
        rows = lambda st: interpolate.vertex_spec(T, st, normals, faces)
        vis = depth.visibility(T, st, W, H, pattern, 0.1, 100.0, rows=rows)
        return [np.array(vis)] + [np.array(table).view(np.uint32) for table, _ in setup._tables(st).values()]

    for step in range(12):
        if step == 8:                                        # a flag the columns read: a recording of its own
            monkeypatch.setattr(setup, "FLOAT32_PLANES", False)
        if step == 10:                                       # a patched column function: the same
            core = setup.core_columns
            monkeypatch.setattr(setup, "core_columns", lambda T, st: [v + 1.0 for v in core(T, st)])
        args = frame()
        if len(args[0]) == 0:
            continue
        got = run(*args)
        monkeypatch.setattr(setup, "FROZEN_TABLES", False)
        want = run(*args)
        monkeypatch.setattr(setup, "FROZEN_TABLES", True)
        assert len(got) == len(want) == 6, step
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b, err_msg=f"step {step}")
    # no triangle left (an AOV's rows of an empty frame): the tables are empty, traced (a frozen
    # function given empty arrays aborted the process)
    st, normals, faces = frame()
    empty = setup.setup(T, _triangles(T, np.zeros((2, 3, 4), np.float32) + [0, 0, 0.5, 1]), W, H)
    assert len(empty) == 0
    for _ in range(2):                                       # (the first gives the layout, as above)
        empty = setup.ScreenTriangles(*empty.fields())
        setup.prepare_rows(T, empty, interpolate.vertex_spec(T, empty, normals, faces))
        assert [dr.width(table) for table, _ in setup._tables(empty).values()] == [0]


@pytest.mark.parametrize("frozen", [True, False])
def test_clipping_that_leaves_no_piece_gives_no_triangle(frozen, monkeypatch):
    """Polygons clipped to nothing (every vertex behind the near plane, which the pipeline's cull drops
    before clipping, but clip_polygons is a function of its own) give an empty batch, not an error
    (Dr.Jit's scatter into the empty output raised, and its frozen replay aborted the process)."""
    from raster import backend, clip
    monkeypatch.setattr(clip, "FROZEN_CLIP", frozen)
    T = backend.get(BACKEND["name"], "single")
    for n in (4, 1):
        c = np.full((n, 3, 4), 0.5)
        c[..., 3], c[..., 2] = 1.0, -2.0                 # z + w = -1: behind
        c[:, 1, 0] += 0.3
        c[:, 2, 1] += 0.3
        assert len(clip.clip_polygons(T, _triangles(T, c), clip.clip_planes(64, 48)[:1])) == 0
