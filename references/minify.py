"""The closed form of a trilinear mip-map, in numpy, for the checks judged by bands of distance
(``[check] bands``: a minified texture), apart from the renderer judged.

The level of detail it defines (docs/suite.md's): at every sample of a renderer that takes m
samples per pixel, with (u, v) the texture coordinates of the surface point seen through the
sample's screen position (x, y) (pixels, x right, y down), the exact derivatives du/dx, dv/dx,
du/dy, dv/dy there (perspective-correct), W x H the texture's size in texels and f = 1 / sqrt(m)
the sample's footprint (a pixel's side over the samples' grid),

    rho_x = f |(W du/dx, H dv/dx)|,  rho_y = f |(W du/dy, H dv/dy)|,
    lambda = log2(max(rho_x, rho_y)) + lod_bias, clamped to [0, levels - 1],

and the sample reads level floor(lambda) and the next bilinearly (texel centres at (i + 0.5) /
w_k, the scene's wrap), blended by lambda's fraction; level k is (max(1, H >> k), max(1, W >> k))
texels, each the area average of the level-0 texels under it, in linear space. This module
evaluates it on an n x n grid of points in every pixel (the pixel's average of the filtered
signal, and its spread there) with the level of detail offset by ``shift``: the minified check's
window is the closed form at lambda - 1/2 and lambda + 1/2 (references/validate.py,
minification_rows).

The surface and its (u, v) are the scene's own triangles (raster.geometry.object_mesh, the
plane's two), hit by the rays of analytic.camera_rays; the shading is analytic.shade with the
filtered texel as k_d.
"""
from __future__ import annotations

import copy
import functools
import math

import numpy as np

from . import analytic


def unsupported(sc) -> str | None:
    """Why the scene has no closed-form mip-map here (None: it has one)."""
    if len(sc.objects) != 1:
        return "one object only"
    o = sc.objects[0]
    if o.material.texture is None or o.material.filter != "trilinear":
        return "the object's texture must be trilinear"
    if o.shape != "plane" or sc.shading_of(o) != "phong":
        return "a phong-shaded plane only"
    return None


def pyramid(texels: np.ndarray) -> list[np.ndarray]:
    """The mip levels of (H, W, c) linear texels, each texel the mean of the 2 x 2 below it (sizes
    powers of two; a level of 1 texel on one side keeps halving the other)."""
    levels = [np.asarray(texels, np.float64)]
    while levels[-1].shape[:2] != (1, 1):
        t = levels[-1]
        h, w = t.shape[:2]
        if (h > 1 and h % 2) or (w > 1 and w % 2):
            raise ValueError(f"the closed-form mip-map takes power-of-two textures, not {w} x {h}")
        if h > 1:
            t = 0.5 * (t[0::2] + t[1::2])
        if w > 1:
            t = 0.5 * (t[:, 0::2] + t[:, 1::2])
        levels.append(t)
    return levels


def _wrap(i, n, mode):
    if mode == "clamp":
        return np.clip(i, 0, n - 1)
    if mode == "repeat":
        return np.mod(i, n)
    m = np.mod(i, 2 * n)
    return np.where(m < n, m, 2 * n - 1 - m)


def bilinear(level: np.ndarray, u, v, wrap: str) -> np.ndarray:
    """The four texel centres around (u, v) blended (v = 1 at row 0), (..., c)."""
    h, w = level.shape[:2]
    if wrap == "repeat":
        u, v = u - np.floor(u), v - np.floor(v)
    elif wrap == "mirror":
        u, v = u - 2 * np.floor(u / 2), v - 2 * np.floor(v / 2)
    x, y = u * w - 0.5, (1 - v) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    xs = [_wrap(x0.astype(np.int64), w, wrap), _wrap(x0.astype(np.int64) + 1, w, wrap)]
    ys = [_wrap(y0.astype(np.int64), h, wrap), _wrap(y0.astype(np.int64) + 1, h, wrap)]
    t = lambda a, b: level[ys[b], xs[a]]
    return (t(0, 0) * (1 - fx) + t(1, 0) * fx) * (1 - fy) + (t(0, 1) * (1 - fx) + t(1, 1) * fx) * fy


def trilinear(levels: list, lod, u, v, wrap: str) -> np.ndarray:
    """Bilinear at the two levels around ``lod`` (clamped to the pyramid), blended by its fraction."""
    lod = np.clip(np.nan_to_num(lod, nan=len(levels) - 1.0), 0.0, len(levels) - 1.0)
    l0 = np.floor(lod).astype(np.int64)
    t = (lod - l0)[..., None]
    out = np.zeros(lod.shape + (levels[0].shape[2],))
    for k in np.unique(l0):
        m = l0 == k
        lo = bilinear(levels[k], u[m], v[m], wrap)
        hi = bilinear(levels[min(k + 1, len(levels) - 1)], u[m], v[m], wrap)
        out[m] = lo * (1 - t[m]) + hi * t[m]
    return out


class Plane:
    """The scene's textured object (its triangles, their UVs, its pyramid), set up once."""

    def __init__(self, sc):
        from raster import geometry, texture, vertex
        o = sc.objects[0]
        m = geometry.object_mesh(o)
        self.P, _ = vertex.to_world(geometry.model_matrix(o), m.positions, m.normals)
        self.F, self.uv = np.asarray(m.faces), np.asarray(m.uv, np.float64)
        fn = np.cross(self.P[self.F[0, 1]] - self.P[self.F[0, 0]], self.P[self.F[0, 2]] - self.P[self.F[0, 0]])
        self.normal = fn / np.linalg.norm(fn)
        texels = texture.read_linear(o.material.texture, f"{o.where}.material.texture")
        self.levels = pyramid(texels[..., :3])
        self.size = (texels.shape[1], texels.shape[0])
        self.mean = self.levels[-1][0, 0]

        # (u, v) and the barycentrics are affine on the plane: one 3 x 3 map per face, from a point's
        # (x, y, z) relative to the face's first vertex to its barycentrics b1, b2 (and the normal's part)
        self.maps = []
        for tri in self.F:
            a, b, c = self.P[tri]
            self.maps.append(np.linalg.inv(np.stack([b - a, c - a, self.normal], 1)))
        o_uv = self._affine_uv(0)
        for k, tri in enumerate(self.F):                 # every face on one affine (u, v) map: a flat square
            if not np.allclose(o_uv(self.P[tri]), self.uv[tri], atol=1e-9):
                raise ValueError("the closed-form mip-map takes a plane whose (u, v) is one affine map")
        self.uv_of = o_uv

    def _affine_uv(self, k):
        tri, M = self.F[k], self.maps[k]
        def f(p):
            b = _apply(M, p - self.P[tri[0]])
            return self.uv[tri[0]] + b[..., :1] * (self.uv[tri[1]] - self.uv[tri[0]]) + \
                b[..., 1:2] * (self.uv[tri[2]] - self.uv[tri[0]])
        return f

    def uv_at(self, eye, d):
        """(s, uv) of rays d (R, 3): the hit's ray parameter (inf: none) and texture coordinates."""
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((self.P[0] - eye) @ self.normal) / (d @ self.normal)
        p = eye + np.where(np.isfinite(s), s, 0.0)[:, None] * d
        inside = np.zeros(len(d), bool)
        for tri, M in zip(self.F, self.maps):
            b = _apply(M, p - self.P[tri[0]])
            inside |= (b[:, 0] >= 0) & (b[:, 1] >= 0) & (b[:, 0] + b[:, 1] <= 1)
        s = np.where(inside & (s > 0), s, np.inf)
        return s, self.uv_of(p)


def _apply(M, x):
    """M @ x for every row x of (R, 3), as three fused sums (numpy's matmul of small matrices is slow)."""
    return np.stack([M[i, 0] * x[:, 0] + M[i, 1] * x[:, 1] + M[i, 2] * x[:, 2] for i in range(2)], -1)


def _rays(cam, W, H, sx, sy):
    """Camera rays through screen points (sx, sy) in pixels (analytic.camera_rays' camera)."""
    eye, target = np.asarray(cam.eye, float), np.asarray(cam.target, float)
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, np.asarray(cam.up, float)); r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = math.tan(math.radians(cam.fov) / 2)
    x = (sx * 2 / W - 1) * t * W / H
    y = (1 - sy * 2 / H) * t
    return eye, f + x[..., None] * r + y[..., None] * u


# the window's ends, the level of detail itself, level 0 alone (bilinear: the pixel's true average) and
# the texture's mean (the coarsest level)
SHIFTS = (-0.5, 0.0, 0.5, -math.inf, math.inf)


@functools.lru_cache(maxsize=8)
def _cached(key):
    return _render(key[0].scene, key[1], key[2], key[3])


class _Key:
    """A scene as a cache key, by its identity (references/store.identity)."""

    def __init__(self, sc):
        from . import store
        self.scene, self.h = sc, store.identity_hash(store.identity(sc))

    def __hash__(self):
        return hash(self.h)

    def __eq__(self, other):
        return self.h == other.h


def render(sc, m: int, n: int = 8, regular: bool = False) -> dict:
    """{shift: (mean, spread)} for each of SHIFTS, (H, W, 3) each: the pixel average over a jittered
    stratified n x n pattern (fixed seed: a regular grid aliases with a regular texture) of the closed form with the level of detail of a renderer of m samples per pixel, offset by
    ``shift`` levels (inf: every point reads the texture's mean, the coarsest level), and the
    standard deviation of the radiance over those points. ``regular``: the n x n points at the centres
    of the strata instead (a supersampling renderer's grid). Cached per scene identity, m, n, pattern."""
    return _cached((_Key(sc), int(m), int(n), bool(regular)))


def _render(sc, m: int, n: int, regular: bool = False, rows: int = 16) -> dict:
    why = unsupported(sc)
    if why:
        raise ValueError(f"no closed-form mip-map: {why}")
    o = sc.objects[0]
    plane = Plane(sc)
    W, H = sc.film.width, sc.film.height
    f = 1.0 / math.sqrt(m) if m > 1 and sc.render.shading_rate == "sample" else 1.0
    g = np.arange(n)
    rng = np.random.default_rng(0)
    out = {k: (np.zeros((H, W, 3)), np.zeros((H, W, 3))) for k in SHIFTS}
    eps = 1e-3                                      # pixels: the derivatives by differences (uv is smooth)
    for y0 in range(0, H, rows):
        h = min(rows, H - y0)
        jx, jy = (np.full((h, W, n, n), 0.5),) * 2 if regular else (rng.random((h, W, n, n)), rng.random((h, W, n, n)))
        sx = np.arange(W)[None, :, None, None] + (g[None, None, None, :] + jx) / n
        sy = np.arange(y0, y0 + h)[:, None, None, None] + (g[None, None, :, None] + jy) / n
        sx, sy = sx.reshape(-1), sy.reshape(-1)
        eye, d = _rays(sc.camera, W, H, sx, sy)
        s, uv = plane.uv_at(eye, d)
        hit = np.isfinite(s)
        d, s, uv = d[hit], s[hit], uv[hit]
        _, ux = plane.uv_at(*_rays(sc.camera, W, H, sx[hit] + eps, sy[hit]))
        _, uy = plane.uv_at(*_rays(sc.camera, W, H, sx[hit], sy[hit] + eps))
        size = np.array(plane.size, float)
        rho_x = np.linalg.norm((ux - uv) / eps * size, axis=-1) * f
        rho_y = np.linalg.norm((uy - uv) / eps * size, axis=-1) * f
        lod = np.log2(np.maximum(rho_x, rho_y)) + o.material.lod_bias
        p = eye + s[:, None] * d
        v = -d / np.linalg.norm(d, axis=-1, keepdims=True)
        normal = np.broadcast_to(plane.normal, d.shape)
        for shift in SHIFTS:
            kd = np.broadcast_to(plane.mean, d.shape) if shift == math.inf else \
                trilinear(plane.levels, lod + shift, uv[:, 0], uv[:, 1], o.material.wrap)
            ob = copy.copy(o)
            ob.material = copy.copy(o.material)
            ob.material.kd = kd
            colour = np.zeros((len(hit), 3))
            colour[hit] = analytic.shade(ob, sc.lights, p, normal, v)
            c = colour.reshape(h, W, n * n, 3)
            out[shift][0][y0:y0 + h] = c.mean(axis=2)
            out[shift][1][y0:y0 + h] = c.std(axis=2)
    return out


def mip_bias(sc, m: int) -> np.ndarray:
    """(H, W, 3): what a correct trilinear renderer of m samples per pixel gives less the true pixel
    averages (the closed form at its level of detail less level 0's bilinear average): the mip-map's
    own error, from the closed form alone, so that a renderer's mistake cannot widen it."""
    out = render(sc, m)
    return out[0.0][0] - out[-math.inf][0]


def contrast(x, ref_rgb, grey, band) -> float:
    """The contrast a band of pixels keeps: the regression slope of x - grey on ref - grey over the
    band's pixels and channels (ref: the true pixel averages; grey: the image of the texture's mean).
    1: every square as sharp as the pixel average, 0: a flat grey (the coarsest level)."""
    w = (ref_rgb - grey)[band]
    return float(((x - grey)[band] * w).sum() / max(float((w * w).sum()), 1e-300))


def contrast_rows(name: str, sc, t: np.ndarray, ref, names, m: int, alpha: float) -> list:
    """Rows (check, metric, value, threshold, passed: validate.Row's fields), per band of distance
    (compare.distance_bands): the contrast of the image t (contrast()),
    judged inside the window of the closed form's for a renderer of m samples per pixel: from the
    least at lambda + 1/2 to the most at lambda - 1/2, each sampled by a jittered stratified 8 x 8
    pattern and (m a square) by a regular sqrt(m) x sqrt(m) grid (a supersampling renderer's,
    whose aliasing with a regular texture adds contrast of its own), widened by z sigma: sigma^2 the variance of the contrast of an image of
    m independent samples per pixel (the closed form's spread at lambda, squared, / m) plus the
    closed form's own (its spread over its n^2 points), z the normal's at alpha / 2 over the bands
    (Sidak). Over-blur (the coarsest level, lambda one too high) falls under it, under-filtering
    (no mip-map, nearest texels, lambda one too low) over it."""
    from raster import compare
    from scipy import stats
    out = render(sc, m)
    n2 = 8 * 8
    k = math.isqrt(m)
    patterns = [out] + ([render(sc, m, k, regular=True)] if k * k == m else [])
    r = ref[..., :3].astype(np.float64)
    grey = out[math.inf][0]
    bands = compare.distance_bands(ref, names, int(sc.check["bands"]))
    nb = int(bands.max()) + 1
    level = compare.sidak(alpha, nb)
    z = float(stats.norm.isf(level / 2))
    rows = []
    for b in range(nb):
        band = bands == b
        if not band.any():
            continue
        lo = min(contrast(o_[0.5][0], r, grey, band) for o_ in patterns)
        hi = max(contrast(o_[-0.5][0], r, grey, band) for o_ in patterns)
        w = (r - grey)[band]
        s2 = out[0.0][1][band] ** 2 * (1.0 / m + 1.0 / n2)
        sigma = math.sqrt(float((w * w * s2).sum())) / max(float((w * w).sum()), 1e-300)
        value = contrast(t, r, grey, band)
        rows.append((name, f"band {b} contrast kept (closed form: {hi:.3g} to {lo:.3g})", value,
                        f"in [{lo - z * sigma:.3g}, {hi + z * sigma:.3g}]",
                        bool(lo - z * sigma <= value <= hi + z * sigma)))   # validate.Row's fields
    return rows
