"""Coverage: exact sample counts, area, and watertightness (no sample covered twice, none missed)."""
from __future__ import annotations

import math

import drjit as dr
import numpy as np
import pytest

import oracles
from raster import backend, coverage, pipeline, setup
from conftest import canon_scene, flat_mesh

pytestmark = pytest.mark.usefixtures("each_backend")   # on llvm, and on cuda where there is a GPU

N = 64


def inside_exact(tri, pts):
    """Oracle: which points lie strictly inside the triangle (exact rational arithmetic via Python ints)."""
    from fractions import Fraction as Fr
    (ax, ay), (bx, by), (cx, cy) = [(Fr(x), Fr(y)) for x, y in tri]
    out = []
    for x, y in pts:
        x, y = Fr(x), Fr(y)
        e = [(bx - ax) * (y - ay) - (by - ay) * (x - ax), (cx - bx) * (y - by) - (cy - by) * (x - bx),
             (ax - cx) * (y - cy) - (ay - cy) * (x - cx)]
        assert all(v != 0 for v in e), "oracle triangle passes exactly through a sample"
        out.append(all(v > 0 for v in e) or all(v < 0 for v in e))
    return np.array(out)


def area2(t):
    return abs((t[1][0] - t[0][0]) * (t[2][1] - t[0][1]) - (t[1][1] - t[0][1]) * (t[2][0] - t[0][0]))


def snapped(tri):
    """Vertices on the fixed-point grid, so that the oracle sees the rasterizer's exact triangle."""
    return np.round(np.asarray(tri) * coverage.ONE) / coverage.ONE


@pytest.mark.parametrize("seed,spp", [pytest.param(s, n, marks=pytest.mark.slow if (n == 16 and s) else [])
                                      for s in range(4) for n in (1, 4, 16)])      # 16 spp: seed 0 quick
def test_single_triangle_covers_exactly_the_samples_inside_it(spp, seed):
    rng = np.random.default_rng(seed)
    tri = snapped(rng.uniform(-8, N + 8, size=(3, 2)) + rng.uniform(0, 1e-3, size=(3, 2)))
    counts = oracles.sample_counts(canon_scene([{"data": flat_mesh([tri], N)}], N, spp))
    pat = coverage.sample_pattern(spp)
    py, px, s = np.meshgrid(np.arange(N), np.arange(N), np.arange(spp), indexing="ij")
    pts = np.stack([px + pat[s, 0], py + pat[s, 1]], -1).reshape(-1, 2)
    expected = inside_exact(tri, pts).reshape(N, N, spp)
    assert counts.max() <= 1
    np.testing.assert_array_equal(counts, expected.astype(counts.dtype))


@pytest.mark.parametrize("spp", [1, 4, 16])
@pytest.mark.parametrize("angle", [0.0, 17.0, 45.0, 90.0, 133.0])
@pytest.mark.parametrize("size", [6.0, 20.0, 40.0])
def test_alpha_sums_to_the_triangles_area(spp, angle, size):
    """sum(A) is the area in pixels, within the boundary's sampling error (perimeter x sample spacing)."""
    a = np.radians(angle)
    local = np.array([[0.0, 0.0], [size, 0.0], [0.3 * size, 0.8 * size]])
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    tri = local @ rot.T
    tri += N / 2 + 0.123 - tri.mean(0)                   # centroid near the film's centre: wholly inside
    area = area2(tri) / 2
    perimeter = sum(np.linalg.norm(tri[i] - tri[(i + 1) % 3]) for i in range(3))
    img = pipeline.render(canon_scene([{"data": flat_mesh([tri], N)}], N, spp))
    bound = perimeter / np.sqrt(spp)
    assert abs(img.alpha.sum() - area) <= bound
    # and all coverage lies in the triangle's bounding box
    ys, xs = np.nonzero(img.alpha)
    assert xs.min() >= np.floor(tri[:, 0].min()) and xs.max() <= np.floor(tri[:, 0].max())


def test_alpha_converges_to_area_with_more_samples():
    tri = np.array([[3.3, 5.1], [55.7, 12.2], [20.9, 60.4]])
    area = area2(tri) / 2
    err = [abs(pipeline.render(canon_scene([{"data": flat_mesh([tri], N)}], N, spp)).alpha.sum() - area)
           for spp in (1, 64)]
    assert err[1] < 0.5 * area * 1e-2 and err[1] <= err[0] + 1e-6


def grid_mesh(n_cells: int, jitter: float, seed: int, span: float = N):
    """A grid of triangles over [-1, span + 1]^2 (screen), interior vertices jittered, sharing edges."""
    rng = np.random.default_rng(seed)
    t = np.linspace(-1, span + 1, n_cells + 1)
    X, Y = np.meshgrid(t, t)
    step = t[1] - t[0]
    J = rng.uniform(-jitter, jitter, size=(2,) + X.shape) * step
    J[:, [0, -1], :] = 0
    J[:, :, [0, -1]] = 0
    X, Y = X + J[0], Y + J[1]
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    i = np.arange(n_cells)
    a = (i[None, :] + (n_cells + 1) * i[:, None]).ravel()
    b, c, d = a + 1, a + n_cells + 2, a + n_cells + 1
    # alternate the diagonal so that edges run at several angles
    flip = ((a // (n_cells + 1)) + a) % 2 == 0
    f1 = np.where(flip[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    f2 = np.where(flip[:, None], np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    faces = np.concatenate([f1, f2])
    return pts[faces]


@pytest.mark.parametrize("spp", [1, 4, 16])
@pytest.mark.parametrize("jitter,seed", [(0.0, 0), (0.2, 1), (0.25, 2)])
def test_grid_of_shared_edges_covers_every_sample_exactly_once(spp, jitter, seed):
    tris = grid_mesh(9, jitter, seed)
    signed = [(t[1][0] - t[0][0]) * (t[2][1] - t[0][1]) - (t[1][1] - t[0][1]) * (t[2][0] - t[0][0]) for t in tris]
    assert min(signed) > 0 or max(signed) < 0, "the jittered grid must not fold over itself"
    counts = oracles.sample_counts(canon_scene([{"data": flat_mesh(tris, N)}], N, spp))
    assert counts.min() == 1 and counts.max() == 1


def test_fan_around_a_sample_covers_it_once():
    """Eight triangles meeting exactly at a sample position (pixel centre) and edges through samples."""
    c = np.array([32.5, 32.5])
    ang = np.radians(np.arange(0, 360, 45) + 0.0)
    ring = c + 30 * np.stack([np.cos(ang), np.sin(ang)], 1)
    tris = [[c, ring[i], ring[(i + 1) % 8]] for i in range(8)]
    counts = oracles.sample_counts(canon_scene([{"data": flat_mesh(tris, N)}], N, 1))[..., 0]
    assert counts[32, 32] == 1
    # inside the octagon, every sample exactly once
    yy, xx = np.mgrid[0:N, 0:N] + 0.5
    inner = np.hypot(xx - c[0], yy - c[1]) < 30 * np.cos(np.pi / 8) - 1
    assert (counts[inner] == 1).all()
    assert counts.max() == 1


def sphere_scene(cull, spp, subdivisions=3):
    return canon_scene([{"shape": "sphere", "subdivisions": subdivisions, "translate": [0.1, -0.05, -3.0]}],
                       N, spp, cull_backfaces=cull)


@pytest.mark.parametrize("spp", [1, 4])
def test_closed_mesh_covers_each_sample_once_from_the_front_and_twice_in_all(spp):
    front = oracles.sample_counts(sphere_scene(True, spp))
    both = oracles.sample_counts(sphere_scene(False, spp))
    assert set(np.unique(front)) == {0, 1}
    assert set(np.unique(both)) == {0, 2}          # front and back surface, never a crack or overlap
    np.testing.assert_array_equal(both, 2 * front)


def test_degenerate_triangles_cover_nothing():
    tris = [[[10, 10], [20, 20], [30, 30]],          # collinear
            [[10, 40], [10, 40], [30, 50]],          # two vertices equal
            [[5, 5], [5, 5], [5, 5]]]
    counts = oracles.sample_counts(canon_scene([{"data": flat_mesh(tris, N)}], N, 4))
    assert counts.sum() == 0


def test_sample_patterns_lie_inside_the_pixel_and_are_distinct():
    for spp in (1, 2, 4, 8, 16, 64):
        p = coverage.sample_pattern(spp)
        assert p.shape == (spp, 2) and (p > 0).all() and (p < 1).all()
        assert len({tuple(r) for r in p}) == spp
        np.testing.assert_array_equal(p.mean(0), [0.5, 0.5])      # centred: no sub-pixel shift of the image


def inside_top_left(tri, pts):
    """Oracle with the fill rule: a point on an edge belongs to the triangle when the edge is a top
    edge (horizontal, the triangle below it on the y-down screen) or a left edge (exact rationals)."""
    from fractions import Fraction as Fr
    v = [(Fr(x), Fr(y)) for x, y in tri]
    E = lambda a, b, x, y: (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
    if E(v[0], v[1], *v[2]) < 0:                      # the rasterizer's winding: E_01(v2) > 0
        v = [v[0], v[2], v[1]]
    out = []
    for x, y in pts:
        x, y = Fr(x), Fr(y)
        ok = True
        for a, b in ((v[1], v[2]), (v[2], v[0]), (v[0], v[1])):
            e, dx, dy = E(a, b, x, y), b[0] - a[0], b[1] - a[1]
            ok &= e > 0 or (e == 0 and (dy < 0 or (dy == 0 and dx > 0)))
        out.append(ok)
    return np.array(out)


@pytest.mark.parametrize("spp", [1, 4])
def test_edges_and_vertices_exactly_on_samples_follow_the_fill_rule(spp):
    """Triangles whose edges run exactly along rows and columns of samples (at 1 spp the pixel centres):
    the candidate spans, cut to the pattern's band of sample heights, must keep every such sample."""
    pat = coverage.sample_pattern(spp)
    ox, oy = pat[:, 0].min(), pat[:, 1].min()
    n = 24
    tris = [[(2 + ox, 3 + oy), (20 + ox, 3 + oy), (8 + ox, 15 + oy)],        # a top edge on a sample row
            [(2 + ox, 20 + oy), (20 + ox, 20 + oy), (8 + ox, 9 + oy)],       # a bottom edge on one
            [(4 + ox, 2 + oy), (4 + ox, 21 + oy), (17 + ox, 11 + oy)],       # a vertical edge on a column
            [(11 + ox, 5 + oy), (11 + ox, 5 + oy + 1e-3), (11.001 + ox, 5 + oy)]]   # a tiny one at a sample
    py, px, s = np.meshgrid(np.arange(n), np.arange(n), np.arange(spp), indexing="ij")
    pts = np.stack([px + pat[s, 0], py + pat[s, 1]], -1).reshape(-1, 2)
    for i, tri in enumerate(tris):
        tri = snapped(tri)
        counts = oracles.sample_counts(canon_scene([{"data": flat_mesh([tri], n)}], n, spp))
        expected = inside_top_left(tri, pts).reshape(n, n, spp)
        assert expected.sum() > 0 or i == 3
        np.testing.assert_array_equal(counts, expected.astype(counts.dtype), err_msg=str(tri))


@pytest.mark.parametrize("seed,spp", [pytest.param(s, n, marks=[] if (s, n) in ((0, 1), (1, 4)) else pytest.mark.slow)
                                      for s in range(3) for n in (1, 4, 16)])   # two of the nine quick
def test_the_tiled_pass_and_the_candidate_pass_build_the_same_zbuffer(spp, seed, monkeypatch):
    """Big triangles take a tiled pass (bins of TILE x TILE pixels, trivial reject at the tiles'
    corners, a per-pixel minimum in registers), small ones candidates and an atomic minimum: both
    must give every sample the same key, bit for bit, on overlapping triangles at random depths,
    facing the camera and tilted (1/w then varies over them, up to 50x), with each way of building
    the bins: a counting sort, the (tile, triangle) matrix compressed, and the matrix's rows read in
    place (depth.DIRECT_BINS, there for up to two big triangles, whose two cells a pixel reads as one
    packet; forced here for all twelve, and run as it is on the first two alone), that matrix made
    with a lane per cell (depth.DIRECT_LANES) and from the (triangle, tile) pairs. On a 70 x 70 film
    every tile row of the last column and row is partial; on 72 x 70, whose width is a multiple of the
    tile, a lane at 1 spp covers a row of a tile (depth.ROW_PIXELS), the last row of tiles partial.
    With every triangle a candidate their spans are long enough at 1 spp for lanes of up to four
    pixels of a span (depth.SPAN_PIXELS): that pass is checked against the lanes of one pixel too,
    whose samples are unrolled (depth.UNROLLED_SAMPLES) and, checked as well, in Dr.Jit's loop."""
    from raster import backend, depth
    rng = np.random.default_rng(seed)
    n = 70                                                  # not a multiple of the tile: partial tiles
    tris = rng.uniform(-20, n + 20, size=(12, 3, 2))
    tris[6:] = tris[6:, :1] + rng.uniform(-4, 4, size=(6, 3, 2))        # and some small ones
    depths = np.repeat(rng.uniform(1.0, 5.0, (len(tris), 1)), 3, 1)
    depths[::2] = rng.uniform(1.0, 5.0, (len(tris[::2]), 3))               # tilted
    depths[1] = [1.0, 50.0, 3.0]                                          # steeply
    objs = [{"data": flat_mesh([t], n, depth=d[None])} for t, d in zip(tris, depths)]
    T = backend.get(canon_scene(objs[:1], n, spp).render.backend, "single")
    pattern = coverage.sample_pattern(spp)
    if spp > 1:
        pattern = np.concatenate([pattern, [[0.5, 0.5]]])

    two, four, unrolled = depth.DIRECT_BINS, depth.SPAN_PIXELS, depth.UNROLLED_SAMPLES    # (the module's own)

    def vis(st, W, big, matrix=0, direct=0, span=four):
        monkeypatch.setattr(depth, "BIG_TRIANGLE", big)
        monkeypatch.setattr(depth, "MATRIX_BINS", matrix)
        monkeypatch.setattr(depth, "DIRECT_BINS", direct)
        monkeypatch.setattr(depth, "SPAN_PIXELS", span)
        # the tiled pass writes every sample into an uncleared buffer: Dr.Jit's allocator hands the
        # block of a buffer just freed out again, so a buffer of the last result's size is filled with
        # a key no pass makes and freed first; a sample left unwritten then shows it
        poison = dr.arange(T.UInt64, W * n * len(pattern)) | 0x5A5A5A5A00000000
        dr.eval(poison)
        del poison
        return np.array(depth.visibility(T, st, W, n, pattern, 0.1, 100.0))
    for W, some in ((n, objs), (n, objs[:2]), (72, objs), (72, objs[:2])):
        sc = canon_scene(some, n, spp)
        sc.film.width = W
        _, st = pipeline.geometry_stages(T, sc, [pipeline.geometry.object_mesh(o) for o in sc.objects])
        candidates = vis(st, W, 1 << 40)
        np.testing.assert_array_equal(vis(st, W, 1 << 40, span=0), candidates)
        # a pixel's samples unrolled (depth.UNROLLED_SAMPLES), as above, and in Dr.Jit's loop
        monkeypatch.setattr(depth, "UNROLLED_SAMPLES", 0)
        np.testing.assert_array_equal(vis(st, W, 1 << 40, span=0), candidates)
        monkeypatch.setattr(depth, "UNROLLED_SAMPLES", unrolled)
        # the tiled pass's bins by counting sort (MATRIX_BINS 0), as a (tile, triangle) matrix
        # compressed, and as the matrix's rows in place (as it is for two triangles)
        # (the rows in place made with a lane per cell, depth.DIRECT_LANES, and from the pairs)
        for matrix, direct, lanes in ((0, 0, True), (1 << 30, 0, True), (0, 1 << 30 if len(some) > 2 else two, True),
                                      (0, 1 << 30 if len(some) > 2 else two, False)):
            monkeypatch.setattr(depth, "DIRECT_LANES", lanes)
            tiled, mixed = vis(st, W, 0, matrix, direct), vis(st, W, 40 * 40, matrix, direct)
            assert (tiled != depth.EMPTY).mean() > 0.1           # (not an empty comparison)
            np.testing.assert_array_equal(tiled, candidates)
            np.testing.assert_array_equal(mixed, candidates)


def test_the_frozen_direct_bins_and_pass_replay_what_the_traced_ones_compute(monkeypatch):
    """With at most DIRECT_BINS big triangles the binning is recorded with the pass (depth.FROZEN_DIRECT):
    five scenes of one or two big triangles at random depths (one over about half the film) and up to
    four small ones (so st's size varies), on one film: each scene's frozen pass, recorded or replaying
    another's, and its replay give the keys of the binning and pass traced anew, bit for bit; a flag
    the binning reads (TRIVIAL_ACCEPT) records it anew."""
    from raster import backend, depth
    n, W = 70, 72
    T = backend.get(canon_scene([], n, 1).render.backend, "single")
    pattern = coverage.sample_pattern(1)

    def scene_st(seed):
        rng = np.random.default_rng(200 + seed)
        tris = rng.uniform(-20, n + 20, size=(2 + seed, 3, 2))
        tris[0] = [[-10, -10], [n + 10, -10], [-10, n + 10]] + rng.uniform(-15, 15, size=(3, 2))   # half the film
        tris[2:] = tris[2:, :1] + rng.uniform(-4, 4, size=(seed, 3, 2))    # and small ones: st's size varies
        depths = rng.uniform(1.0, 5.0, (2 + seed, 3))
        sc = canon_scene([{"data": flat_mesh([t], n, depth=d[None])} for t, d in zip(tris, depths)], n, 1)
        sc.film.width = W
        return pipeline.geometry_stages(T, sc, [pipeline.geometry.object_mesh(o) for o in sc.objects])[1]

    def vis(st, frozen):
        monkeypatch.setattr(depth, "FROZEN_DIRECT", frozen)
        monkeypatch.setattr(depth, "FROZEN_PASS", frozen)
        monkeypatch.setattr(depth, "BIG_TRIANGLE", 30 * 30)
        return np.array(depth.visibility(T, st, W, n, pattern, 0.1, 100.0))

    before = depth._frozen_direct.n_recordings
    for seed in range(5):
        st = scene_st(seed)
        traced, frozen = vis(st, False), vis(st, True)
        recorded = depth._frozen_direct.n_recordings
        again = vis(st, True)
        assert depth._frozen_direct.n_recordings == recorded          # a replay
        assert (traced != depth.EMPTY).mean() > 0.1
        np.testing.assert_array_equal(frozen, traced)
        np.testing.assert_array_equal(again, traced)
    assert depth._frozen_direct.n_recordings < before + 5          # scenes replayed each other's recordings
    recorded = depth._frozen_direct.n_recordings
    monkeypatch.setattr(depth, "TRIVIAL_ACCEPT", False)
    np.testing.assert_array_equal(vis(st, True), vis(st, False))
    assert depth._frozen_direct.n_recordings == recorded + 1


def test_the_frozen_tiled_pass_replays_what_the_traced_one_computes(monkeypatch):
    """The tiled pass is recorded once (dr.freeze) and replayed on new bins and triangles: each replay
    gives the keys the pass traced anew gives, bit for bit (four big triangles at random depths, five
    scenes on one film: one recording, then replays). A flag the pass reads (depth.ROW_PIXELS), or the
    LLVM target its kernels compile for, records it anew: a replay of the other layout would compare
    that layout with itself."""
    from raster import backend, depth
    n, W = 70, 72
    T = backend.get(canon_scene([], n, 1).render.backend, "single")
    pattern = coverage.sample_pattern(1)

    def scene_st(seed):
        rng = np.random.default_rng(100 + seed)
        tris = rng.uniform(-20, n + 20, size=(4, 3, 2))
        depths = rng.uniform(1.0, 5.0, (4, 3))
        sc = canon_scene([{"data": flat_mesh([t], n, depth=d[None])} for t, d in zip(tris, depths)], n, 1)
        sc.film.width = W
        return pipeline.geometry_stages(T, sc, [pipeline.geometry.object_mesh(o) for o in sc.objects])[1]

    def vis(st, frozen):
        monkeypatch.setattr(depth, "FROZEN_PASS", frozen)
        monkeypatch.setattr(depth, "BIG_TRIANGLE", 0)
        return np.array(depth.visibility(T, st, W, n, pattern, 0.1, 100.0))

    before = depth._frozen_pass.n_recordings
    for seed in range(5):
        st = scene_st(seed)
        frozen, traced = vis(st, True), vis(st, False)
        assert (traced != depth.EMPTY).mean() > 0.1
        np.testing.assert_array_equal(frozen, traced)
    assert depth._frozen_pass.n_recordings <= before + 1           # replayed, not recorded five times
    recorded = depth._frozen_pass.n_recordings
    monkeypatch.setattr(depth, "ROW_PIXELS", 0)
    np.testing.assert_array_equal(vis(st, True), vis(st, False))
    assert depth._frozen_pass.n_recordings == recorded + 1
    with backend.fast_gathers_everywhere(T.name, 1):
        vis(st, True)
    assert depth._frozen_pass.n_recordings == recorded + 2 or T.name != "llvm" or not backend._target.get("core")


def test_cached_patterns_and_matrices_cannot_be_changed_by_a_caller():
    """sample_pattern, look_at and perspective are computed once and handed out as copies: a caller
    that edits what it got does not change the next render's pattern or camera."""
    from raster import vertex
    p = coverage.sample_pattern(4)
    p[:] = 0.0
    assert coverage.sample_pattern(4).min() > 0
    v = vertex.look_at((0, 1, 3), (0, 0, 0), (0, 1, 0))
    v[:] = 0.0
    assert vertex.look_at((0, 1, 3), (0, 0, 0), (0, 1, 0))[3, 3] == 1.0
    m = vertex.perspective(45.0, 1.0, 0.1, 100.0)
    m[:] = 0.0
    assert vertex.perspective(45.0, 1.0, 0.1, 100.0)[3, 2] == -1.0


def _edge_cases(rng, n, scale):
    """Random fixed-point triangles and sample points, a third of the points exactly on an edge's line
    and a third one unit off it: the cases where a rounded E would get the sign or the zero wrong."""
    v = rng.integers(-scale, scale, size=(n, 3, 2))
    p = rng.integers(-scale, scale, size=(n, 2))
    a, b = v[:, 1], v[:, 2]                                 # edge E_12, the one opposite vertex 0
    d = b - a
    g = np.maximum(np.gcd(d[:, 0], d[:, 1]), 1)
    step = d // g[:, None]
    k = rng.integers(-3, 4, size=n)
    on = a + k[:, None] * step                              # exactly on the line through v1, v2
    p[n // 3: 2 * n // 3] = on[n // 3: 2 * n // 3]
    p[2 * n // 3:] = on[2 * n // 3:] + rng.integers(-1, 2, size=(n - 2 * n // 3, 2))
    keep = (np.abs(p) < 2 ** 30).all(1)
    return v[keep], p[keep]


@pytest.mark.parametrize("scale", [2 ** 8, 2 ** 20, 2 ** 30 - 1])
def test_float64_edge_functions_are_exact(scale):
    """The z-buffer's Float64 edge functions (Kahan's determinant with an FMA) against exact Python
    integers: the same sign and the same zeros on every sample, vertices and samples anywhere in the
    guard band (|fixed point| < 2^30), with a third of the samples exactly on an edge and a third one
    unit beside it; the values within 2 ulp of float64."""
    from raster import backend
    T = backend.get(canon_scene([], 4, 1).render.backend, "single")
    v, p = _edge_cases(np.random.default_rng(scale), 3000, scale)
    I = lambda a: T.Int32(a.astype(np.int32))
    e, inside = coverage.edge_functions_f64(*[I(v[:, k // 2, k % 2]) for k in range(6)], I(p[:, 0]), I(p[:, 1]))
    vi = [[[int(c) for c in q] for q in t] for t in v]
    for i, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):
        exact = np.array([(t[b][0] - t[a][0]) * (int(q[1]) - t[a][1]) - (t[b][1] - t[a][1]) * (int(q[0]) - t[a][0])
                          for t, q in zip(vi, p)], dtype=object)
        got = np.array(e[i])
        np.testing.assert_array_equal(np.sign(got), np.sign(exact.astype(float)), err_msg=f"edge {i}")
        assert (got == 0).sum() == (exact == 0).sum() and (got[exact == 0] == 0).all()
        err = np.abs(got - exact.astype(float))
        assert (err <= 4 * np.spacing(np.abs(exact.astype(float)))).all()
    assert (np.array(e[0]) == 0).sum() > 300                # the on-edge cases are there
    X, Y = T.Int64(p[:, 0]), T.Int64(p[:, 1])
    st = type("S", (), {k: T.Int32(v[:, j // 2, j % 2].astype(np.int32))
                        for j, k in enumerate(("x0", "y0", "x1", "y1", "x2", "y2"))})
    _, inside64 = coverage.edge_functions(st, X, Y)          # the 64-bit integer definition
    np.testing.assert_array_equal(np.array(inside), np.array(inside64))


@pytest.mark.parametrize("seed", range(3))
def test_float32_edge_functions_are_exact_on_narrow_triangles(seed):
    """The candidate pass's Float32 edge functions (coverage.edge_setup(float32=True)) against exact
    Python integers, on triangles up to coverage.NARROW units wide and high anywhere in the guard
    band, and samples up to a unit less than a pixel beyond their vertices (as far as a sample of the
    pixel box can lie): the same sign and the same zeros, with a third of the samples exactly on an
    edge's line and a third one unit beside it, and the same inside test as the 64-bit integers.
    Triangles exactly NARROW wide are narrow; one unit wider, not."""
    from raster import backend
    T = backend.get(canon_scene([], 4, 1).render.backend, "single")
    rng = np.random.default_rng(seed)
    n, N, ONE = 6000, coverage.NARROW, coverage.ONE
    corner = rng.integers(-2 ** 29, 2 ** 29 - N, size=(n, 1, 2))
    v = corner + rng.integers(0, N + 1, size=(n, 3, 2))
    lo, hi = v.min(1), v.max(1)
    p = rng.integers(lo - ONE + 1, hi + ONE)
    # a sixth at the bound: edge v0 -> v1 of j steps (a, b), a < ONE, as long as N allows, and the
    # sample one step beyond v1 on its line, E_01 = 0 at almost N + ONE units from v0
    m = n // 6
    a = rng.integers(ONE // 2, ONE, m)
    b = rng.integers(1 - a, a)
    j = N // a
    c = corner[:m, 0]
    v[:m, 0], v[:m, 1] = c, c + j[:, None] * np.stack([a, b], 1)
    v[:m, 2] = c + np.stack([rng.integers(0, j * a + 1), np.zeros(m, int)], 1)
    p[:m] = c + (j + 1)[:, None] * np.stack([a, b], 1)
    lo, hi = v.min(1), v.max(1)
    a, b = v[:, 1], v[:, 2]                                     # edge E_12: samples on its line
    d = b - a
    step = d // np.maximum(np.gcd(d[:, 0], d[:, 1]), 1)[:, None]
    on = a + rng.integers(-3, 4, size=n)[:, None] * step
    p[n // 3: 2 * n // 3] = on[n // 3: 2 * n // 3]
    p[2 * n // 3:] = on[2 * n // 3:] + rng.integers(-1, 2, size=(n - 2 * n // 3, 2))
    keep = ((p > lo - ONE) & (p < hi + ONE)).all(1)
    v, p = v[keep], p[keep]
    I = lambda x: T.Int32(x.astype(np.int32))
    st = type("S", (), {k: I(v[:, j // 2, j % 2]) for j, k in enumerate(("x0", "y0", "x1", "y1", "x2", "y2"))})
    assert np.array(coverage.narrow(T, st)).all()
    e, inside = coverage.edges_at(coverage.edge_setup(st.x0, st.y0, st.x1, st.y1, st.x2, st.y2, float32=True),
                                  I(p[:, 0]), I(p[:, 1]))
    assert dr.type_v(e[0]) == dr.VarType.Float32
    vi = v.astype(object)
    for i, (ka, kb) in enumerate(((1, 2), (2, 0), (0, 1))):
        A, B, P = vi[:, ka], vi[:, kb], p.astype(object)
        exact = (B[:, 0] - A[:, 0]) * (P[:, 1] - A[:, 1]) - (B[:, 1] - A[:, 1]) * (P[:, 0] - A[:, 0])
        got = np.array(e[i])
        np.testing.assert_array_equal(np.sign(got), np.sign(exact.astype(float)), err_msg=f"edge {i}")
        assert ((got == 0) == (exact == 0)).all()
    assert (np.array(e[0]) == 0).sum() > 300 and (np.array(e[2])[:m] == 0).sum() > 0.9 * m   # the on-edge cases
    _, inside64 = coverage.edge_functions(st, T.Int64(p[:, 0]), T.Int64(p[:, 1]))
    np.testing.assert_array_equal(np.array(inside), np.array(inside64))
    for extent, expected in ((N, True), (N + 1, False)):
        w = np.array([[[0, 0], [extent, 1], [3, 2]], [[5, 0], [6, extent], [7, 1]]]) + corner[:2]
        st = type("S", (), {k: I(w[:, j // 2, j % 2]) for j, k in enumerate(("x0", "y0", "x1", "y1", "x2", "y2"))})
        assert (np.array(coverage.narrow(T, st)) == expected).all(), extent


@pytest.mark.parametrize("spp", [1, pytest.param(4, marks=pytest.mark.slow)])
def test_triangles_too_wide_for_float32_edges_take_the_tiled_pass(spp, monkeypatch):
    """A triangle whose box on the film is small but whose vertices reach far beyond it (a vertex
    thousands of pixels off the film, a sliver of 3 rows and 300 pixels) is too wide for the candidate
    pass's Float32 edge functions: it takes the tiled pass, and the z-buffer is the same, bit for bit,
    as with Float64 edge functions in the candidate pass (depth.FLOAT32_EDGES off)."""
    from raster import depth
    rng = np.random.default_rng(spp)
    n = 320
    far = [[(-3000.0 - 7 * k, 40.3 + k), (6.7 + k, 41.9 + k), (3.1 + k, 44.6 + k)] for k in range(6)]
    slivers = [[(10.2, 100.1 + 4 * k), (310.6 - k, 101.3 + 4 * k), (150.4, 102.2 + 4 * k)] for k in range(4)]
    small = list(rng.uniform(20, 300, (1, 1, 2)) + rng.uniform(-6, 6, (40, 3, 2)))
    objs = [{"data": flat_mesh([t], n, depth=rng.uniform(1.0, 5.0))} for t in far + slivers + small]
    sc = canon_scene(objs, n, spp)
    T = backend.get(sc.render.backend, "single")
    _, st = pipeline.geometry_stages(T, sc, [pipeline.geometry.object_mesh(o) for o in sc.objects])
    box = (np.array(st.bx1) - np.array(st.bx0) + 1) * (np.array(st.by1) - np.array(st.by0) + 1)
    wide = ~np.array(coverage.narrow(T, st))
    assert wide.sum() == len(far) + len(slivers) and (box[wide] < depth.BIG_TRIANGLE).all()
    pattern = coverage.sample_pattern(spp)
    seen = []
    candidates = coverage.candidates

    def spy(T, st, *a, subset=None, **k):
        seen.append(np.arange(len(st)) if subset is None else np.array(subset))
        return candidates(T, st, *a, subset=subset, **k)
    monkeypatch.setattr(coverage, "candidates", spy)
    vis = np.array(depth.visibility(T, st, n, n, pattern, 0.1, 100.0))
    assert len(seen) == 1 and len(seen[0]) == len(small) and not wide[seen[0]].any()
    monkeypatch.setattr(depth, "FLOAT32_EDGES", False)
    np.testing.assert_array_equal(np.array(depth.visibility(T, st, n, n, pattern, 0.1, 100.0)), vis)
    assert len(seen) == 2 and len(seen[1]) == len(st) - (box >= depth.BIG_TRIANGLE).sum()
    assert (vis != depth.EMPTY).sum() > 500


def _triangles_and_points(scale, n=400):
    """Random triangles of 1e-3 to 1e3 pixels near (scale, scale) (the first four of zero area) and a
    point in or around each (inside, or beyond one or two edges): (v (n, 3, 2), p (n, 2), w (n, 3))."""
    rng = np.random.default_rng(int(scale))
    size = 10.0 ** rng.uniform(-3, 3, (n, 1, 1))
    v = scale * rng.uniform(-1, 1, (n, 1, 2)) + size * rng.uniform(-1, 1, (n, 3, 2))
    v[:4] = np.round(v[:4, :1]) + np.array([[0, 0], [1, 1], [3, 3]]) * np.round(size[:4] + 1)   # zero area
    w = rng.dirichlet([1, 1, 1], n) + np.array([-0.6, 0.3, 0.3]) * (rng.random((n, 1)) < 0.5)
    return v, np.einsum("nk,nkd->nd", w, v), w


def _exact_barycentrics(v, px, py):
    """The exact lambda (Fractions) of Float64 vertices v (3, 2) at the exact point (px, py), None at
    zero area."""
    from fractions import Fraction as Fr
    (x0, y0), (x1, y1), (x2, y2) = [(Fr(float(a)), Fr(float(b))) for a, b in v]
    E = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    if E == 0:
        return None
    return [((x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)) / E,
            ((x0 - x2) * (py - y2) - (y0 - y2) * (px - x2)) / E,
            ((x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)) / E]


def _screen(v):
    from types import SimpleNamespace
    import drjit as dr
    T = backend.get(canon_scene([], 4, 1).render.backend, "single")
    F64 = dr.float64_array_t(T.Float)
    return T, F64, SimpleNamespace(**{k: F64(v[:, j // 2, j % 2])
                                      for j, k in enumerate(("fx0", "fy0", "fx1", "fy1", "fx2", "fy2"))})


def _span_triangles(rng, n: int, far: bool, film: int):
    """n triangles in fixed point (Python ints, (n, 3, 2)) for the row-span test: small ones (0.05 to
    60 pixels) anywhere on the film, a third of them with a vertex exactly on a sample's height or one
    unit beside it; or ``far`` ones with a vertex up to 8,000 pixels off the film (offsets past 2^23,
    where Float32 rounds them): a third with an edge through a sample exactly, a third slivers under
    3 pixels high along their far edge, a third across the film with both ends off it."""
    one = coverage.ONE
    tris = []
    for i in range(n):
        if far:
            near = rng.uniform(0, film, 2)
            away = near + rng.uniform(-1, 1, 2) * rng.uniform(1000, 8000)
            away = np.clip(away, -8000 + film / 2, 8000 + film / 2)
            h = 10.0 ** rng.uniform(-2, 0.5)
            v = np.array([away, near + [rng.uniform(-50, 50), h * rng.uniform(-1, 1)],
                          near + [rng.uniform(-50, 50), h * rng.uniform(-1, 1)]])
            if i % 3 == 1:
                v[0, 1] = near[1] + h * rng.uniform(-1, 1)          # a sliver along its far edge
            elif i % 3 == 2:                                        # one across the film, both ends off it
                x = rng.uniform(1000, 6000, 2)
                v = np.array([[-x[0], near[1]], [film + x[1], near[1] + h * rng.uniform(-1, 1)],
                              [rng.uniform(0, film), near[1] + h * rng.uniform(-1, 1)]])
        else:
            size = 10.0 ** rng.uniform(-1.3, 1.8)
            v = rng.uniform(0, film, (1, 2)) + size * rng.uniform(-1, 1, (3, 2))
        t = [[int(round(c * one)) for c in q] for q in v]
        if far and i % 3 == 0:
            # an edge from a vertex 2^29 units away through a pixel's sample exactly (its left end on
            # the row there): Float32's rounding of the far vertex moves the crossing by some 32 units
            px, py = (int(c) for c in rng.integers(64, film - 64, 2))
            P = (px * one + one // 2, py * one + one // 2)
            u, v = int(rng.integers(3 * one, 9 * one)) | 1, int(rng.integers(1, 4 * one)) | 1
            k = 2 ** 29 // u
            t = [[P[0] - k * u, P[1] - k * v], [P[0] + u, P[1] + v], [P[0] + u + 5 * one, P[1] + v]]
        if not far and i % 3 == 0:
            t[1][1] = (t[1][1] // one) * one + one // 2 + int(rng.integers(-1, 2))   # on the centre line, or 1 unit off
        tris.append(t)
    return tris


def _strip_extent(t, Y0, Y1):
    """The exact x-extent (Fractions) of the closed triangle t cut to the strip Y0 <= y <= Y1, or None."""
    from fractions import Fraction as Fr
    xs = []
    for k in range(3):
        (ax, ay), (bx, by) = t[k], t[(k + 1) % 3]
        if Y0 <= ay <= Y1:
            xs.append(Fr(ax))
        for yl in (Y0, Y1):
            if ay != by and min(ay, by) <= yl <= max(ay, by):
                xs.append(ax + Fr(yl - ay) * (bx - ax) / (by - ay))
    return (min(xs), max(xs)) if xs else None


@pytest.mark.parametrize("spp", [1, 4])
@pytest.mark.parametrize("far", [False, True])
@pytest.mark.parametrize("float32", [True, False])
def test_row_spans_hold_every_pixel_the_triangle_can_cover(spp, far, float32, monkeypatch):
    """The row spans (coverage.row_spans: single precision's Float32 offsets from the box's left edge
    and the row's top, FLOAT32_SPANS, or Float64) against the exact extent of each triangle on each
    row of its box: every pixel with a sample position inside the exact extent of the row's band of
    sample heights is in the span, so no covered sample is lost; and for triangles within 128 pixels
    of their box (offsets exact in Float32) the span is at most one pixel wider on either side, and
    rarely wider at all. The far triangles, with a vertex thousands of pixels off the film, hold it
    where Float32 rounds the offsets (Float32 with 4 units of slack alone, as Float64 has, fails
    them)."""
    from types import SimpleNamespace
    monkeypatch.setattr(coverage, "FLOAT32_SPANS", float32)
    film, one = 2048, coverage.ONE
    T = backend.get(canon_scene([], 4, 1).render.backend, "single")
    tris = _span_triangles(np.random.default_rng(7 + spp + 10 * far), 300, far, film)
    fixed = coverage.fixed_pattern(coverage.sample_pattern(spp))
    band = (int(fixed[:, 1].min()), int(fixed[:, 1].max()))
    reach = (int(fixed[:, 0].min()), int(fixed[:, 0].max()))
    box = [[max(min(q[0] for q in t) >> 16, 0), max(min(q[1] for q in t) >> 16, 0),
            min(max(q[0] for q in t) >> 16, film - 1), min(max(q[1] for q in t) >> 16, film - 1)] for t in tris]
    lanes = [(i, py) for i, b in enumerate(box) if b[0] <= b[2] for py in range(b[1], b[3] + 1)][:6000]
    I = lambda a: T.Int32(np.asarray(a, dtype=np.int32))
    st = SimpleNamespace(**{k: I([t[j // 2][j % 2] for t in tris]) for j, k in enumerate(("x0", "y0", "x1", "y1",
                                                                                            "x2", "y2"))},
                         bx0=I([b[0] for b in box]), bx1=I([b[2] for b in box]))
    x0, x1 = coverage.row_spans(T, st, T.UInt32([i for i, _ in lanes]), I([py for _, py in lanes]), band, reach)
    x0, x1 = np.array(x0), np.array(x1)
    checked = wider = rounded = 0
    for (i, py), a, b in zip(lanes, x0, x1):
        t, (bx0, _, bx1, _) = tris[i], box[i]
        ext = _strip_extent(t, py * one + band[0], py * one + band[1])
        lo = max(math.ceil((ext[0] - reach[1]) / one), bx0) if ext else None
        hi = min(math.floor((ext[1] - reach[0]) / one), bx1) if ext else None
        if ext is None or lo > hi:
            continue                                        # nothing to hold
        checked += 1
        assert a <= lo and b >= hi, (t, py, (a, b), (lo, hi))
        if max(max(abs(q[0] - (bx0 << 16)), abs(q[1] - py * one)) for q in t) < 2 ** 23:
            assert a >= lo - 1 and b <= hi + 1, (t, py, (a, b), (lo, hi))
            wider += (a < lo) + (b > hi)
        elif float32:
            rounded += 1
    assert checked > 400 and (rounded > 1000) == (far and float32)     # (the far offsets are rounded)
    assert wider <= checked // 50                           # and rarely wider at all


@pytest.mark.parametrize("spp,far", [(1, False), (4, False), (1, True), pytest.param(4, True, marks=pytest.mark.slow)])
def test_band_rows_are_exactly_the_rows_whose_samples_can_meet_the_triangle(spp, far):
    """The candidate pass's rows (coverage.band_rows) against each triangle's exact extent in y: the
    rows of its box whose band of sample heights meets the closed triangle, no row fewer (a covered
    sample would be lost) and none more; where no row's band meets it, one row of its box. Small
    triangles with a vertex exactly on a sample's height or a unit beside it, and far ones, with a
    vertex thousands of pixels off the film."""
    from types import SimpleNamespace
    film, one = 2048, coverage.ONE
    T = backend.get(canon_scene([], 4, 1).render.backend, "single")
    tris = _span_triangles(np.random.default_rng(3 + spp + 10 * far), 400, far, film)
    pattern = coverage.sample_pattern(spp)
    fixed = coverage.fixed_pattern(pattern)
    lo, hi = int(fixed[:, 1].min()), int(fixed[:, 1].max())
    box = [(max(min(q[1] for q in t) >> 16, 0), min(max(q[1] for q in t) >> 16, film - 1)) for t in tris]
    keep = [i for i, t in enumerate(tris) if box[i][0] <= box[i][1] and
            max(min(q[0] for q in t) >> 16, 0) <= min(max(q[0] for q in t) >> 16, film - 1)]
    tris, box = [tris[i] for i in keep], [box[i] for i in keep]
    I = lambda a: T.Int32(np.asarray(a, dtype=np.int32))
    st = SimpleNamespace(**{k: I([t[j // 2][j % 2] for t in tris]) for j, k in enumerate(("x0", "y0", "x1", "y1",
                                                                                            "x2", "y2"))},
                         by0=I([b[0] for b in box]), by1=I([b[1] for b in box]))
    first, count = (np.array(v) for v in coverage.band_rows(T, st, pattern))
    cut = empty = 0
    for t, (by0, by1), f, c in zip(tris, box, first, count):
        rows = [py for py in range(by0, by1 + 1) if _strip_extent(t, py * one + lo, py * one + hi) is not None]
        if rows:
            assert (f, c) == (rows[0], len(rows)) and rows == list(range(rows[0], rows[-1] + 1)), (t, rows, f, c)
        else:
            assert c == 1 and by0 <= f <= by1, (t, f, c)
            empty += 1
        cut += by1 - by0 + 1 - max(len(rows), 1)
    assert len(tris) > 250 and cut > len(tris) // 10 and empty > 0    # (rows were cut, some to none)


@pytest.mark.parametrize("scale", [1.0, 300.0, 2.0 ** 21])
def test_plane_barycentrics_are_the_exact_barycentrics(scale):
    """The fragments' screen barycentrics from each triangle's Float64 planes (barycentric_plane)
    against exact rational ones of the same Float64 vertices, at screen points in and around random
    triangles of 1e-3 to 1e3 pixels up to 2^21 pixels from the origin: inside, within 1e-6
    relative (or 1e-7 absolute) of the exact value; outside an edge, that lambda is 0 and the
    others the exact ones divided by their sum (the clamp that keeps lambda in [0, 1], summing to
    1), as closely; a triangle of zero area gives its centroid."""
    from fractions import Fraction as Fr
    v, p, w = _triangles_and_points(scale)
    T, F64, st = _screen(v)
    lam = np.array(coverage.plane_barycentrics(T, setup.barycentric_plane(st), F64(p[:, 0]), F64(p[:, 1])))
    for i in range(len(v)):
        exact = _exact_barycentrics(v[i], Fr(float(p[i, 0])), Fr(float(p[i, 1])))
        if exact is None:
            np.testing.assert_allclose(lam[:, i], 1 / 3, rtol=1e-6)
            continue
        kept = [max(e, Fr(0)) for e in exact]
        want = np.array([float(k / sum(kept)) for k in kept])
        np.testing.assert_allclose(lam[:, i], want, rtol=1e-6, atol=1e-7, err_msg=f"triangle {i}")
        assert (lam[:, i] >= 0).all() and (lam[:, i] <= 1).all() and abs(lam[:, i].sum() - 1) < 1e-6
    assert (w < 0).any(1).sum() > len(v) // 8 and (w > 0).all(1).sum() > len(v) // 4     # both cases are there


@pytest.mark.parametrize("scale", [1.0, 300.0, 2.0 ** 21])
def test_float32_plane_barycentrics_stay_within_their_bound(scale):
    """Single precision's Float32 screen barycentrics (barycentric_plane32, plane_barycentrics32: an
    integer pixel and an offset inside it, planes through an integer point by vertex 0) against
    exact rational ones of the same Float64 vertices at the same point, for the triangles and points
    of the Float64 test: each lambda before the clamp within its stated bound, 2^-22 (|a_i| + |b_i dx|
    + |c_i dy| + 1), which is a few 2^-24 wherever the triangle's planes stay about 1 over it, at 2^21
    pixels from the origin as at 1. The clamped lambda sums to 1 within 2^-21, and zero area
    gives the centroid."""
    from fractions import Fraction as Fr
    v, p, w = _triangles_and_points(scale)
    T, F64, st = _screen(v)
    F = T.Float32
    px, py = np.floor(p[:, 0]), np.floor(p[:, 1])
    ox, oy = (p[:, 0] - px).astype(np.float32), (p[:, 1] - py).astype(np.float32)     # what a sample's offset is
    plane64 = setup.barycentric_plane32(st)
    plane = [F(c) for c in plane64]
    lam = np.array(coverage.plane_barycentrics32(T, plane, F(px), F(py), F(ox), F(oy)))
    X0, Y0, a1, a2, b1, c1, b2, c2 = [np.array(c, dtype=np.float64) for c in plane]
    for i in range(len(v)):
        qx, qy = Fr(float(px[i])) + Fr(float(ox[i])), Fr(float(py[i])) + Fr(float(oy[i]))
        exact = _exact_barycentrics(v[i], qx, qy)
        if exact is None:
            np.testing.assert_allclose(lam[:, i], 1 / 3, rtol=2 ** -21)
            continue
        dx, dy = float(qx - Fr(X0[i])), float(qy - Fr(Y0[i]))
        bound = [2.0 ** -22 * (abs(a) + abs(b * dx) + abs(c * dy) + 1) for a, b, c in
                 ((a1[i], b1[i], c1[i]), (a2[i], b2[i], c2[i]))]
        bound = [bound[0] + bound[1]] + bound              # lambda_0 = 1 - lambda_1 - lambda_2
        kept = [max(e, Fr(0)) for e in exact]
        total = float(sum(kept))
        want = np.array([float(k) for k in kept]) / total
        # the clamp moves a value by at most its own error; the division by the sum by the sum's
        tol = (np.array(bound) + want * sum(bound)) / total
        assert (np.abs(lam[:, i] - want) <= tol).all(), (i, lam[:, i], want, tol)
        assert (lam[:, i] >= 0).all() and (lam[:, i] <= 1).all() and abs(lam[:, i].sum() - 1) < 2 ** -21
    tight = [2.0 ** -21 * (abs(a) + 3) for a in a1]
    assert np.median(tight) < 1e-5                                    # the bound is tight, not vacuous


@pytest.mark.parametrize("scale", [1.0, 300.0, 2.0 ** 21])
def test_float32_error_bounds_the_depth_and_routes_the_rest_to_float64(scale):
    """float32_error bounds the relative error of w = 1 / sum_i lambda_i iw_i from the Float32 planes
    (against exact rational lambdas and the same Float32 1/w of the vertices), with 2^-21 more for
    that sum's own Float32 rounding, at the points of the tests above, with 1/w at the vertices from
    equal (no perspective) to 10^4 apart (a plane towards the horizon). Triangles over FLOAT32_LIMIT
    are the ones needs_float64 names; both kinds are among them."""
    from fractions import Fraction as Fr
    import drjit as dr
    v, p, w = _triangles_and_points(scale)
    T, F64, st = _screen(v)
    rng = np.random.default_rng(7)
    iw = np.where(rng.random((len(v), 1)) < 0.7, 10.0 ** -rng.uniform(0, 4, (len(v), 3)),
                  1.0).astype(np.float32)                               # 30% of the triangles fronto-parallel
    for k in range(3):
        setattr(st, f"iw{k}", T.Float32(iw[:, k]))
    F = T.Float32
    px, py = np.floor(p[:, 0]), np.floor(p[:, 1])
    ox, oy = (p[:, 0] - px).astype(np.float32), (p[:, 1] - py).astype(np.float32)
    plane64 = setup.barycentric_plane32(st)
    bound = np.array(setup.float32_error(st, plane64))
    need = np.array(setup.needs_float64(st))
    np.testing.assert_array_equal(need, ~(bound <= setup.FLOAT32_LIMIT))
    lam = coverage.plane_barycentrics32(T, [F(c) for c in plane64], F(px), F(py), F(ox), F(oy))
    w32 = np.array(dr.rcp(dr.fma(lam[0], st.iw0, dr.fma(lam[1], st.iw1, lam[2] * st.iw2))), dtype=np.float64)
    checked = 0
    for i in range(len(v)):
        qx, qy = Fr(float(px[i])) + Fr(float(ox[i])), Fr(float(py[i])) + Fr(float(oy[i]))
        exact = _exact_barycentrics(v[i], qx, qy)
        if exact is None or not np.isfinite(bound[i]):
            continue
        kept = [max(e, Fr(0)) for e in exact]
        D = sum(k * Fr(float(iw[i, j])) for j, k in enumerate(kept)) / sum(kept)
        w_exact = float(1 / D)
        assert abs(w32[i] - w_exact) <= (bound[i] + 2.0 ** -21) * w_exact, (i, w32[i], w_exact, bound[i])
        checked += 1
    assert checked > len(v) * 0.9
    assert 0.1 * len(v) < need.sum() < 0.9 * len(v)                   # both routes are taken


def _mixed_scene(spp):
    """Overlapping, clipped and textured triangles of several objects (a plane, Spot, a sphere)."""
    from raster import scene as scene_mod
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    sc = scene_mod.load(root / "scenes" / "spot.toml")
    doc = {"camera": {"eye": [0.0, 0.3, 1.2], "target": [0.0, 0.0, 0.0], "fov": 70.0, "near": 0.05},
           "film": {"width": 96, "height": 80}, "render": {"spp": spp},
           "lights": [{"type": "point", "position": [1.0, 2.0, 2.0], "intensity": [5.0, 5.0, 5.0]}],
           "objects": [{"shape": "plane", "size": 20.0, "material": {"kd": [0.5, 0.5, 0.5]}},   # clipped
                       {"mesh": str(sc.objects[0].mesh), "material": dict(
                           texture=str(sc.objects[0].material.texture), ks=[0.3] * 3, p=40.0)},
                       {"shape": "sphere", "subdivisions": 2, "translate": [0.3, 0.1, 0.2], "scale": 0.3,
                        "material": {"kd": [0.2, 0.4, 0.6], "ks": [0.5] * 3, "p": 10.0}}]}
    return scene_mod.parse(doc, "packed", root)


@pytest.mark.parametrize("spp", [1, 4])
def test_packed_rows_change_no_bit(spp, monkeypatch):
    """The z-buffer and the fragments read each triangle's values as packed rows (one packet gather):
    the same visibility keys and the same image, bit for bit, as reading them field by field, on
    overlapping, clipped and textured triangles of several objects."""
    from raster import depth
    s = _mixed_scene(spp)
    images = []
    for on in (False, True):
        monkeypatch.setattr(depth, "PACKED", on)
        monkeypatch.setattr(setup, "PACKED", on)
        images.append(pipeline.render(s, aovs=("normal", "uv", "triangle")))
    a, b = images
    from raster import backend
    g, _ = pipeline.geometry_stages(backend.get(s.render.backend, "single"), s,
                                    [pipeline.geometry.object_mesh(o) for o in s.objects])
    assert g.clipped and a.alpha.mean() > 0.5 and np.ptp(a.aovs["triangle"]) > 100
    for x, y in ((a.rgb, b.rgb), (a.alpha, b.alpha), (a.z, b.z), *((a.aovs[k], b.aovs[k]) for k in a.aovs)):
        np.testing.assert_array_equal(x, y)


def _kernels_with_fast_gathers(monkeypatch, s):
    """Render s with the kernel history captured: (image, {kernel index: has "+fast-gather"}, kernels)."""
    import re
    import drjit as dr
    captured, history = [], dr.kernel_history
    def keep():
        h = history()
        captured.extend(h)
        return h
    # the kernels launched before, not this render's: render's own first call (which clears the
    # history) would hand them to keep (the README snippet's rasterize, run before this in test_docs.py)
    history()
    monkeypatch.setattr(dr, "kernel_history", keep)
    img = pipeline.render(s, aovs=("normal", "uv", "triangle"), kernel_stats=True)
    monkeypatch.setattr(dr, "kernel_history", history)
    fast = {i: b"+fast-gather" in re.search(r'"target-features"="([^"]*)"', k["ir"].getvalue()).group(1).encode()
            for i, k in enumerate(captured) if k.get("ir") is not None and k["ir"].getvalue()}
    return img, fast, captured


def _gathers_expand_here():
    from raster import backend
    backend.llvm_target()
    base = backend._target.get("base", b"").split(b",")
    if backend._target.get("core") is None or b"+avx2" not in base or b"+avx512f" in base:
        pytest.skip("no jit_llvm_set_target here, or LLVM gathers with the instruction on this CPU already")


def test_wide_kernels_compile_for_twice_the_packet_and_change_the_image_by_rounding_only(monkeypatch):
    """backend.WIDE: the kernels that write many arrays (the vertex stage's, Batch.compact's, the
    spans') compile for packets of twice Dr.Jit's width, the rest (the z-buffer's, the shading's) at
    its own, which is set again after each. The image is the one with every kernel at Dr.Jit's width
    but for rounding: a wide kernel's 1/sqrt is a division and a square root, where Dr.Jit's packet
    of 8 uses rsqrt and a Newton step (a few 1e-7 relative). So coverage and the triangle ids are the
    same bits, RGB within 1e-5 and Z within 1e-6 relative."""
    import re
    from raster import backend
    backend.llvm_target()
    if backend._target.get("core") is None:
        pytest.skip("no jit_llvm_set_target here")
    w = backend._target["width"]
    s = _mixed_scene(1)
    _, _, kernels = _kernels_with_fast_gathers(monkeypatch, s)
    widths = [{int(m) for m in re.findall(r"<(\d+) x (?:float|i32|i64|double)>", k["ir"].getvalue())}
              for k in kernels if k.get("ir") is not None and k["ir"].getvalue()]
    wide = [ws for ws in widths if 2 * w in ws]
    assert len(wide) >= 3 and max(widths[-1]) == w, widths          # (the last: the shading's)
    assert backend.llvm_target() == backend._target["base"].decode() and backend._target["set_width"] == w
    images = []
    for on in (False, True):
        monkeypatch.setattr(backend, "WIDE", on)
        images.append(pipeline.render(s, aovs=("triangle",)))
    a, b = images
    assert a.alpha.mean() > 0.5 and np.ptp(a.aovs["triangle"]) > 100
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_array_equal(a.aovs["triangle"], b.aovs["triangle"])
    np.testing.assert_allclose(a.rgb, b.rgb, rtol=0, atol=1e-5)
    np.testing.assert_allclose(a.z, b.z, rtol=1e-6)


@pytest.mark.parametrize("spp", [1, 4])
def test_llvm_gather_instructions_change_no_bit(spp, monkeypatch):
    """With backend.FAST_GATHER, LLVM compiles the packed tables' masked gathers to the AVX2 gather
    instruction where it would otherwise expand them lane by lane: "+fast-gather" is then in some
    kernel's target (none without), and the image, alpha, Z and AOVs are the same bits."""
    from raster import backend
    s = _mixed_scene(spp)
    if s.render.backend != "llvm":
        pytest.skip("an LLVM target")
    _gathers_expand_here()
    images, fast = [], []
    for on in (False, True):
        monkeypatch.setattr(backend, "FAST_GATHER", on)
        img, f, _ = _kernels_with_fast_gathers(monkeypatch, s)
        images.append(img)
        fast.append(any(f.values()))
    assert fast == [False, True]
    a, b = images
    assert a.alpha.mean() > 0.5 and np.ptp(a.aovs["triangle"]) > 100
    for x, y in ((a.rgb, b.rgb), (a.alpha, b.alpha), (a.z, b.z), *((a.aovs[k], b.aovs[k]) for k in a.aovs)):
        np.testing.assert_array_equal(x, y)


def test_gather_instructions_only_in_the_kernels_over_triangles(monkeypatch):
    """backend.FAST_GATHER compiles the packed tables (one row per triangle) with the gather
    instruction and every other kernel with LLVM's own gathers (faster at run time over pixels):
    in one frame, a kernel over the triangles with "+fast-gather" in its target, and none of the
    kernels over the film's pixels (the tiled z-buffer, the shading) with it."""
    from raster import backend
    s = _mixed_scene(1)
    _gathers_expand_here()
    monkeypatch.setattr(backend, "FAST_GATHER", True)
    _, fast, kernels = _kernels_with_fast_gathers(monkeypatch, s)
    triangles = {i for i in fast if fast[i]}
    pixels = [i for i in fast if kernels[i]["size"] == s.film.width * s.film.height]
    assert triangles and len(pixels) >= 2
    # the two tables' kernels (the z-buffer's and fragments' rows, the normals' and UVs'): one lane a
    # screen triangle, fewer than the pixels
    assert len(triangles) <= 2 and all(kernels[i]["size"] < s.film.width * s.film.height for i in triangles)
    assert not any(fast[i] for i in pixels)


def test_one_small_render_compiles_every_kernel_with_fast_gathers(monkeypatch):
    """raster render's one render of at most backend.ONE_RENDER_SAMPLES samples compiles every
    kernel with the gather instruction (its compile is the larger cost), the same bits as the frame
    compiled as usual; a render above the limit keeps the instruction to the triangles' kernels."""
    from raster import backend
    s = _mixed_scene(1)
    _gathers_expand_here()
    monkeypatch.setattr(backend, "FAST_GATHER", True)
    plain, usual, _ = _kernels_with_fast_gathers(monkeypatch, s)
    samples = s.film.width * s.film.height * s.render.spp
    with backend.fast_gathers_everywhere("llvm", samples):
        img, fast, kernels = _kernels_with_fast_gathers(monkeypatch, s)
    assert len(fast) >= 5 and all(fast.values()), fast
    assert not all(usual.values())
    monkeypatch.setattr(backend, "ONE_RENDER_SAMPLES", samples - 1)
    with backend.fast_gathers_everywhere("llvm", samples):
        _, above, _ = _kernels_with_fast_gathers(monkeypatch, s)
    assert any(above.values()) and not all(above.values())     # the tables' kernels only, as usual
    for x, y in ((img.rgb, plain.rgb), (img.alpha, plain.alpha), (img.z, plain.z),
                 *((img.aovs[k], plain.aovs[k]) for k in img.aovs)):
        np.testing.assert_array_equal(x, y)
    assert backend.llvm_target() == backend._target["base"].decode()      # Dr.Jit's own target again
