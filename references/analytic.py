"""Closed-form images of the scenes with an analytic answer, in numpy, apart from both renderers.

The lecture's model on exact shapes: a pinhole camera built from its look-at definition,
rays through points of each pixel, their nearest hit with the true shapes (a plane is the
square of side ``size`` in its object's xz-plane, facing +y; a sphere, of either kind, is
the true sphere of its radius), the analytic normal there, and

    L = k_a I_a + sum over lights [ k_d E max(0, n.l) + k_s E max(0, n.h)^p  (where n.l > 0) ],

E = I / r^2 for a point light, E = irradiance for a directional one, h = (v + l) / |v + l|.
Nothing here calls raster or Mitsuba: it is the oracle for both. Three things are a
convention rather than physics, and are the same in both renderers and here: the
specular term is zero where n.l <= 0, the ambient term k_a I_a counts on both sides of a
surface, and Mitsuba's diffuse BSDF (k_d / pi with the lights scaled by pi) is k_d E cos.

``render(sc, n)`` gives pixel averages over an n x n grid of points per pixel (n = 1:
the pixel centre) and where the pixel's points hit nothing; the grid's own error shows
in the difference between n and n / 2. With ``surface = "mesh"`` a sphere is instead the
very triangles both renderers are given (its tessellation and vertex normals), hit by the
same rays (Moller-Trumbore, in float64) and shaded at the object's shading frequency:
phong interpolates the vertex normals with the hit's barycentrics (in 3D, so perspective-
correct) and re-normalizes them; gouraud runs the model at the three vertices (with their
own normals and view vectors) and interpolates the colours; flat runs it once, at the
centroid with the face normal. That is the closed form of what a rasterizer of those
triangles computes, at pixel centres: an oracle for the shading formula and the shading
frequencies, independent of any renderer.
"""
from __future__ import annotations

import math

import numpy as np


def unsupported(sc) -> str | None:
    """Why a scene has no closed form here, or None when it has one."""
    for o in sc.objects:
        if o.mesh is not None or o.data is not None:
            return f"{o.where.split(': ')[-1]} is a mesh file: no closed form"
        if o.shape not in ("plane", "sphere", "uv_sphere"):
            return f"{o.where.split(': ')[-1]} is a {o.shape}: only planes and spheres have a closed form here"
        if o.material.texture is not None:
            return f"{o.where.split(': ')[-1]} is textured"
    if sc.render.shader != "blinn_phong":
        return f"the shader is {sc.render.shader}"
    return None


def camera_rays(cam, width: int, height: int, n: int = 1):
    """(eye, d): rays through an n x n grid of points of every pixel, d (H, W, n*n, 3) scaled to
    unit view depth. Built from the look-at definition (forward f, right = f x up, up' = right x f),
    pixel (i, j) covering [i, i + 1] x [j, j + 1] with row 0 at the top."""
    eye, target = np.asarray(cam.eye, float), np.asarray(cam.target, float)
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, np.asarray(cam.up, float)); r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = math.tan(math.radians(cam.fov) / 2)
    g = (np.arange(n) + 0.5) / n
    sx = (np.arange(width)[:, None] + g[None, :]).ravel()            # (W n)
    sy = (np.arange(height)[:, None] + g[None, :]).ravel()           # (H n)
    x = (sx * 2 / width - 1) * t * width / height
    y = (1 - sy * 2 / height) * t
    X = x.reshape(width, n)[None, :, None, :]                        # (1, W, 1, n)
    Y = y.reshape(height, n)[:, None, :, None]                       # (H, 1, n, 1)
    X, Y = np.broadcast_arrays(X, Y)
    d = f + X.reshape(height, width, n * n)[..., None] * r + Y.reshape(height, width, n * n)[..., None] * u
    return eye, d


def _model(o):
    from raster.geometry import model_matrix
    return model_matrix(o)


def _hit(o, eye, d):
    """Ray parameter s (inf where missed) and unit normal at the hit, for one object."""
    M = _model(o)
    if o.shape == "plane":
        n = M[:3, :3] @ np.array([0.0, 1.0, 0.0])
        n /= np.linalg.norm(n)
        c = M[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((c - eye) @ n) / (d @ n)
        p = eye + s[..., None] * d
        local = (p - c) @ M[:3, :3] / (o.scale ** 2)              # back to object space (uniform scale)
        inside = (np.abs(local[..., 0]) <= o.size / 2) & (np.abs(local[..., 2]) <= o.size / 2)
        s = np.where((s > 0) & inside, s, np.inf)
        return s, np.broadcast_to(n, d.shape)
    c, R = M[:3, 3], o.radius * o.scale
    oc = eye - c
    a = np.einsum("...k,...k", d, d)
    b = np.einsum("...k,k", d, oc)
    disc = b * b - a * (oc @ oc - R * R)
    root = np.sqrt(np.maximum(disc, 0.0))
    s0, s1 = (-b - root) / a, (-b + root) / a
    s = np.where(s0 > 0, s0, s1)
    s = np.where((disc >= 0) & (s > 0), s, np.inf)
    p = eye + np.where(np.isfinite(s), s, 0.0)[..., None] * d
    return s, (p - c) / R


def shade(o, lights, p, n, v):
    """The lecture's Blinn-Phong at points p (..., 3) with unit normals n, unit view vectors v."""
    m = o.material
    out = np.zeros(p.shape)
    amb = [l.intensity for l in lights if l.type == "ambient"]
    if amb:
        out += np.asarray(m.ka) * np.sum(amb, axis=0)
    for l in lights:
        if l.type == "point":
            to = np.asarray(l.position, float) - p
            r2 = np.einsum("...k,...k", to, to)
            L = to / np.sqrt(r2)[..., None]
            E = np.asarray(l.intensity, float) / r2[..., None]
        elif l.type == "directional":
            dl = np.asarray(l.direction, float)
            L = np.broadcast_to(-dl / np.linalg.norm(dl), p.shape)
            E = np.asarray(l.irradiance, float)
        else:
            continue
        nl = np.einsum("...k,...k", n, L)
        out += np.asarray(m.kd) * E * np.maximum(nl, 0.0)[..., None]
        if max(m.ks) > 0:
            h = v + L
            h = h / np.linalg.norm(h, axis=-1, keepdims=True)
            nh = np.clip(np.einsum("...k,...k", n, h), 0.0, 1.0)
            lobe = np.ones_like(nh) if m.p == 0 else nh ** m.p
            out += np.asarray(m.ks) * E * np.where(nl > 0, lobe, 0.0)[..., None]
    return out


def _triangles(P, F, eye, d, cand):
    """Nearest hit of rays d (R, 3) with candidate faces cand (R, k): (s, face, b1, b2), s = inf on a miss."""
    a, b, c = P[F[cand, 0]], P[F[cand, 1]], P[F[cand, 2]]            # (R, k, 3)
    e1, e2 = b - a, c - a
    dd = d[:, None, :]
    pv = np.cross(dd, e2)
    det = np.einsum("rkc,rkc->rk", e1, pv)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tv = eye - a
        u = np.einsum("rkc,rkc->rk", tv, pv) * inv
        qv = np.cross(tv, e1)
        v = np.einsum("rkc,rkc->rk", dd, qv) * inv
        s = np.einsum("rkc,rkc->rk", e2, qv) * inv
    ok = (np.abs(det) > 1e-300) & (u >= 0) & (v >= 0) & (u + v <= 1) & (s > 0)
    s = np.where(ok, s, np.inf)
    j = np.argmin(s, axis=1)
    pick = lambda x: np.take_along_axis(x, j[:, None], 1)[:, 0]
    return pick(s), np.take_along_axis(cand, j[:, None], 1)[:, 0], pick(u), pick(v)


class _Mesh:
    """An object's triangles as both renderers get them (world positions P, faces F, unit vertex
    normals N), set up once per render: for more than 64 faces (a sphere), a tree of the faces'
    centroid directions, whose nearest entries to a ray's hits on the inscribed and circumscribed
    spheres are the candidate faces."""

    def __init__(self, o):
        from raster import geometry, vertex
        from scipy.spatial import cKDTree
        m = geometry.object_mesh(o)
        M = _model(o)
        self.P, self.N = vertex.to_world(M, m.positions, m.normals)
        self.F = F = np.asarray(m.faces)
        self.tree = None
        if len(F) > 64:          # the 80-face icosphere: the same hits as every face tested, 2.6x faster
            P = self.P
            self.c = c = M[:3, 3]
            cen = P[F].mean(axis=1)
            fn = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
            fn /= np.linalg.norm(fn, axis=1, keepdims=True)
            self.radii = (np.linalg.norm(P - c, axis=1).max() * (1 + 1e-9),
                          np.abs(np.einsum("fc,fc->f", P[F[:, 0]] - c, fn)).min() * (1 - 1e-9))
            self.tree = cKDTree((cen - c) / np.linalg.norm(cen - c, axis=1, keepdims=True))

    def hit(self, eye, d):
        """Rays (..., 3) against the triangles: s (inf on a miss), face index and barycentrics (b0, b1, b2)."""
        P, F = self.P, self.F
        shape = d.shape[:-1]
        d = d.reshape(-1, 3)
        if self.tree is None:                                           # small: every face, 4096 rays at a time
            out = [_triangles(P, F, eye, d[i:i + 4096],
                              np.broadcast_to(np.arange(len(F)), (len(d[i:i + 4096]), len(F))))
                   for i in range(0, len(d), 4096)]
            s_best, face, b1, b2 = (np.concatenate([x[k] for x in out]) for k in range(4))
        else:
            k = min(12, len(F))
            s_best = np.full(len(d), np.inf)
            face, b1, b2 = np.zeros(len(d), np.int64), np.zeros(len(d)), np.zeros(len(d))
            oc = eye - self.c
            aa = np.einsum("rc,rc->r", d, d)
            bb = d @ oc
            for radius in self.radii:
                disc = bb * bb - aa * (oc @ oc - radius * radius)
                hit = disc >= 0
                s0 = (-bb - np.sqrt(np.maximum(disc, 0))) / aa
                q = (eye + s0[:, None] * d - self.c) / radius
                _, cand = self.tree.query(q[hit], k=k)
                s, f, u, v = _triangles(P, F, eye, d[hit], cand.reshape(-1, k))
                idx = np.nonzero(hit)[0]
                better = s < s_best[idx]
                i = idx[better]
                s_best[i], face[i], b1[i], b2[i] = s[better], f[better], u[better], v[better]
        b0 = 1 - b1 - b2
        return s_best.reshape(shape), face.reshape(shape), np.stack([b0, b1, b2], -1).reshape(shape + (3,))

    def shade(self, o, lights, eye, d, s, face, bary, frequency):
        """The model on the triangles at the hits, at the given shading frequency."""
        P, N = self.P, self.N
        tri = self.F[face]                                                # (R, 3)
        if frequency == "flat":
            cen = P[tri].mean(axis=1)
            fn = np.cross(P[tri[:, 1]] - P[tri[:, 0]], P[tri[:, 2]] - P[tri[:, 0]])
            fn /= np.linalg.norm(fn, axis=1, keepdims=True)
            v = eye - cen
            return shade(o, lights, cen, fn, v / np.linalg.norm(v, axis=1, keepdims=True))
        if frequency == "gouraud":
            out = 0.0
            for k in range(3):
                pk = P[tri[:, k]]
                v = eye - pk
                out = out + bary[:, k:k + 1] * shade(o, lights, pk, N[tri[:, k]],
                                                     v / np.linalg.norm(v, axis=1, keepdims=True))
            return out
        p = eye + s[:, None] * d
        n = np.einsum("rk,rkc->rc", bary, N[tri])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        v = -d / np.linalg.norm(d, axis=1, keepdims=True)
        return shade(o, lights, p, n, v)


def _meshes(sc, surface: str) -> dict:
    """The objects shaded on their triangles (a phong plane's are the plane itself), set up once."""
    return {i: _Mesh(o) for i, o in enumerate(sc.objects)
            if surface == "mesh" and (o.shape != "plane" or sc.shading_of(o) != "phong")}


def trace(sc, meshes: dict, eye, d) -> dict:
    """The closed form along rays d (..., 3) from ``eye``: per ray its colour (..., 3), the object it
    hits (owner, -1: none), the distance to the hit from the near plane along the ray (0: none;
    Mitsuba's si.t, whose rays start there) and a key that changes where the
    radiance jumps on the surface (cut): the face of a flat-shaded object, and for an object with a
    specular term shaded per point (phong, exact) which lights have n.l > 0."""
    best, normal, owner = np.full(d.shape[:-1], np.inf), np.zeros(d.shape), np.full(d.shape[:-1], -1)
    face, bary = np.zeros(d.shape[:-1], np.int64), np.zeros(d.shape)
    for i, o in enumerate(sc.objects):
        if i in meshes:
            s, f, b = meshes[i].hit(eye, d)
            nrm = np.zeros(d.shape)
            face = np.where(s < best, f, face)
            bary = np.where((s < best)[..., None], b, bary)
        else:
            s, nrm = _hit(o, eye, d)
        closer = s < best
        best = np.where(closer, s, best)
        normal = np.where(closer[..., None], nrm, normal)
        owner = np.where(closer, i, owner)
    hit = np.isfinite(best)
    p = eye + np.where(hit, best, 0.0)[..., None] * d
    v = -d / np.linalg.norm(d, axis=-1, keepdims=True)
    colour, key = np.zeros(d.shape), np.zeros(d.shape[:-1], np.int64)
    direct = [l for l in sc.lights if l.type in ("point", "directional")]
    for i, o in enumerate(sc.objects):
        m = owner == i
        if not m.any():
            continue
        freq = sc.shading_of(o)
        if i in meshes:
            colour[m] = meshes[i].shade(o, sc.lights, eye, d[m], best[m], face[m], bary[m], freq)
            if freq == "flat":
                key[m] = face[m] + 1
                continue
            if freq == "gouraud" or max(o.material.ks) == 0:
                continue
            tri = meshes[i].F[face[m]]
            n = np.einsum("rk,rkc->rc", bary[m], meshes[i].N[tri])
        else:
            colour[m] = shade(o, sc.lights, p[m], normal[m], v[m])
            if max(o.material.ks) == 0:
                continue
            n = normal[m]
        bits = np.zeros(int(m.sum()), np.int64)
        for j, l in enumerate(direct):
            if l.type == "point":
                L = np.asarray(l.position, float) - p[m]
            else:
                L = np.broadcast_to(-np.asarray(l.direction, float), n.shape)
            bits |= (np.einsum("rc,rc->r", n, L) > 0).astype(np.int64) << j
        key[m] = bits
    # as Mitsuba's depth AOV measures it: along the ray from where it crosses the near plane
    dist = np.where(hit, best - sc.camera.near, 0.0) * np.linalg.norm(d, axis=-1)
    return {"colour": colour, "owner": owner, "depth": dist, "key": key}


def render(sc, n: int = 16, rows: int = 16, surface: str = "exact") -> tuple[np.ndarray, np.ndarray]:
    """(L, A): the pixel averages (H, W, 3) of the closed form over an n x n grid per pixel, and
    the fraction of those points that hit a surface (H, W). Computed ``rows`` image rows at a time.
    ``surface``: "exact" (true spheres, phong shading), or "mesh" (spheres as their triangles, at
    each object's shading frequency; see the module's docstring)."""
    why = unsupported(sc)
    if why:
        raise ValueError(f"no closed form: {why}")
    if surface == "exact" and any(sc.shading_of(o) != "phong" for o in sc.objects):
        raise ValueError("no closed form: flat and Gouraud shading approximate a true surface; use surface='mesh'")
    W, H = sc.film.width, sc.film.height
    L, A = np.zeros((H, W, 3)), np.zeros((H, W))
    eye, d_all = camera_rays(sc.camera, W, H, n)
    meshes = _meshes(sc, surface)
    for y0 in range(0, H, rows):
        r = trace(sc, meshes, eye, d_all[y0:y0 + rows])
        L[y0:y0 + rows] = r["colour"].mean(axis=2)
        A[y0:y0 + rows] = (r["owner"] >= 0).mean(axis=2)
    return L, A


def jittered_rays(cam, width: int, height: int, n: int, rng):
    """(eye, d) as camera_rays, through one jittered stratified n x n pattern per pixel: the point
    of stratum (a, b) uniform in [(i + a) / n, (i + a + 1) / n] x [(j + b) / n, (j + b + 1) / n],
    independently in every pixel (Mitsuba's stratified sampler, with its jitter)."""
    eye, target = np.asarray(cam.eye, float), np.asarray(cam.target, float)
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, np.asarray(cam.up, float)); r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = math.tan(math.radians(cam.fov) / 2)
    g = np.arange(n)
    sx = np.arange(width)[None, :, None, None] + (g[None, None, None, :] + rng.random((height, width, n, n))) / n
    sy = np.arange(height)[:, None, None, None] + (g[None, None, :, None] + rng.random((height, width, n, n))) / n
    x = ((sx * 2 / width - 1) * t * width / height).reshape(height, width, n * n)
    y = ((1 - sy * 2 / height) * t).reshape(height, width, n * n)
    return eye, f + x[..., None] * r + y[..., None] * u


def _terms(sc, kind: str):
    """The scene with only the ambient light ("ambient") or no specular term ("no_specular")."""
    import copy
    v = copy.deepcopy(sc)
    if kind == "ambient":
        v.lights = [l for l in v.lights if l.type == "ambient"]
    else:
        for o in v.objects:
            o.material.ks = (0.0, 0.0, 0.0)
    return v


def render_batches(sc, progress=None, seed: int | None = None, rows: int = 8) -> dict:
    """The closed-form reference (``[reference] renderer = "closed_form"``) in the store's format,
    as mitsuba_scene.render_batches gives Mitsuba's: K = batches independent jittered stratified
    patterns of spp (a square) points per pixel, on the scene's own triangles at each object's
    shading frequency (surface = "mesh"). mean and se over the K batch means (K - 1 degrees of
    freedom), spread from E[L^2] - E[L]^2 over all K spp points, A, shape (the object's 1-based
    place, 0: none) and depth (distance to the hit) as pixel averages, cut where trace's key takes
    two values in a pixel's hits (a flat face's boundary, the specular term's n.l = 0), region from
    one batch each without the direct lights and without the specular term (mitsuba_scene.regions).
    Batch k draws its jitter from numpy's default_rng(seed + k)."""
    from . import mitsuba_scene
    why = unsupported(sc)
    if why:
        raise ValueError(f"no closed form: {why}")
    ref = sc.reference
    K, spp = ref["batches"], ref["spp"]
    n = math.isqrt(spp)
    if n * n != spp:
        raise ValueError(f"[reference] spp = {spp}: the closed form's stratified pattern needs a square")
    seed = ref["seed"] if seed is None else seed
    W, H = sc.film.width, sc.film.height
    meshes = _meshes(sc, "mesh")

    def one(scene, s, moments=False):
        eye, d = jittered_rays(scene.camera, W, H, n, np.random.default_rng(s))
        out = {k: np.zeros((H, W) + sh) for k, sh in (("mean", (3,)), ("L2", (3,)), ("A", ()), ("shape", ()),
                                                          ("depth", ()), ("kmin", ()), ("kmax", ()))}
        for y0 in range(0, H, rows):
            r = trace(scene, meshes, eye, d[y0:y0 + rows])
            sl = slice(y0, y0 + rows)
            c, hit = r["colour"], r["owner"] >= 0
            out["mean"][sl] = c.mean(axis=2)
            if moments:
                out["L2"][sl] = (c ** 2).mean(axis=2)
                out["A"][sl] = hit.mean(axis=2)
                out["shape"][sl] = (r["owner"] + 1).mean(axis=2)
                out["depth"][sl] = r["depth"].mean(axis=2)
                key = r["key"] + (r["owner"] + 1) * (1 << 40)
                big = np.iinfo(np.int64).max
                out["kmin"][sl] = np.where(hit, key, big).min(axis=2)
                out["kmax"][sl] = np.where(hit, key, -1).max(axis=2)
        return out

    batches = []
    for k in range(K):
        batches.append(one(sc, seed + k, moments=True))
        if progress:
            progress(k + 1, K)
    b = np.stack([x["mean"] for x in batches])
    mean = b.mean(axis=0)
    se = b.std(axis=0, ddof=1) / math.sqrt(K)
    L2 = np.mean([x["L2"] for x in batches], axis=0)
    spread = np.sqrt(np.maximum(L2 - mean ** 2, 0.0))
    kmin = np.min([x["kmin"] for x in batches], axis=0)
    kmax = np.max([x["kmax"] for x in batches], axis=0)
    cut = (kmax >= 0) & (kmin != kmax)       # two values of the key among one object's hits
    avg = lambda key: np.mean([x[key] for x in batches], axis=0)
    direct = any(l.type in ("point", "directional") for l in sc.lights)
    specular = any(max(o.material.ks) > 0 for o in sc.objects)
    ambient = one(_terms(sc, "ambient"), seed + K + 1)["mean"] if direct else mean
    no_spec = one(_terms(sc, "no_specular"), seed + K + 2)["mean"] if direct and specular else mean
    return {"mean": mean, "se": se, "spread": spread, "alpha": avg("A"), "shape": avg("shape"),
            "depth": avg("depth"), "region": mitsuba_scene.regions(mean, ambient, no_spec),
            "cut": cut.astype(np.float32),
            "settings": {"variant": "numpy", "sampler": "stratified", "spp": spp, "batches": K,
                         "seeds": [seed + k for k in range(K)]}}
