"""The fragment stage: which objects shade at which frequency, with what material.

Deferred shading: the z-buffer kept the nearest triangle of every sample; only the visible
samples are interpolated (interpolate.fragments) and shaded, once each. The shading frequency
decides where the shader runs: per sample (phong, with interpolated, re-normalized normals),
per vertex with the colours interpolated (gouraud), or once per triangle with its face normal
(flat). Shading holds what every invocation shares: the shader program, the materials (a value
every object shares compiled in as a constant), the textures and the lights. pixel_rate picks,
for MSAA's shading rate, the one sample per pixel and triangle that shades.
"""
from __future__ import annotations

import inspect

import drjit as dr
import numpy as np

from . import backend, depth, effects, interpolate, masks, resolve, setup, shade, texture
from .errors import RasterError
from .scene import call_user
from .interpolate import fragments
from .profile import mark
from .scene import Scene


class Shading:
    """The fragment stage's fixed inputs: shader, per-object materials and textures, lights, effects."""

    # the material values every object shares as kernel parameters, not gathered by object (off in
    # tests that gather every value)
    constants = True

    def __init__(self, T, scene: Scene, shader=None, prune: bool = True):
        self.T, self.scene = T, scene
        self.shader = shader or shade.resolve_shader(scene)
        self.lights = shade.Lights.of(scene, origin=scene.camera.eye)
        fx = effects.analyse(scene)
        # prune=False traces every term whatever the scene holds (to measure what pruning saves)
        # a term is traced unless the analysis rules it out (on is None: a user shader may use it)
        self.specular = fx["specular term"].on is not False or not prune
        self.diffuse = fx["diffuse term"].on is not False or not prune
        if not prune and self.lights.ambient is None:
            self.lights.ambient = (0.0, 0.0, 0.0)
        mats = [o.material for o in scene.objects]
        # from Python lists, not numpy views: Dr.Jit then owns aligned memory and the traced kernel is
        # the same every frame (numpy-mapped inputs changed its alignment, and recompiled it, per frame)
        col = lambda key: T.Array3f(*[[float(getattr(m, key)[c]) for m in mats] for c in range(3)])
        self.table = shade.Material(col("ka"), col("kd"), col("ks"),
                                    T.Float([float(m.p) for m in mats]))
        # a value every object shares is one kernel parameter: no gather per fragment (one object, the
        # common case, gathers nothing); a shared exponent is compiled in, as the power's few
        # multiplications (a new p compiles the shading anew; a new colour does not)
        # (plain tuples of floats: numpy's array_equal took 0.1 ms of every frame here)
        values = lambda m, key: tuple(float(x) for x in np.atleast_1d(getattr(m, key)))
        first = {key: values(mats[0], key) for key in ("ka", "kd", "ks", "p")}
        self.uniform = {key: v for key, v in first.items() if all(values(m, key) == v for m in mats[1:])} \
            if prune and self.constants else {}
        # a sample's footprint for the mip level: 1/sqrt(spp) of the pixel when each sample shades (the
        # samples' average then filters the rest, as supersampling does); the pixel's at MSAA's rate; a
        # cell's under coverage samples' shading samples (1/sqrt(shading_samples) of the pixel)
        r = scene.render
        self.footprint = 1.0 / r.spp ** 0.5 if r.spp > 1 and r.shading_rate == "sample" and \
            not r.coverage_samples else 1.0 / r.shading_samples ** 0.5 if r.coverage_samples else 1.0
        self.textures = {i: texture.load(T, m.texture, m.filter, m.wrap, f"{o.where}.material.texture")
                         for i, (o, m) in enumerate(zip(scene.objects, mats)) if m.texture is not None}

    def value(self, key: str, frag: shade.Fragment):
        """The material value ``key`` at the fragments: a kernel parameter if every object shares it, else
        gathered by object."""
        column = getattr(self.table, key)
        if key in self.uniform:
            # (plus a zero of the fragments' width: a shader may return the value itself)
            zero = dr.zeros(self.T.Float, dr.width(frag.depth))
            return backend.parameter(type(column), *self.uniform[key]) + zero
        return dr.gather(type(column), column, frag.obj)

    def material(self, frag: shade.Fragment) -> shade.Material:
        """Material values at the fragments: by object, k_d from the texture where there is one."""
        only = len(self.scene.objects) == 1
        kd = None if only and self.textures else self.value("kd", frag)
        for i, tex in self.textures.items():
            # the mip filters' level of detail from the fragment's UV derivatives (per-sample shading)
            d = frag.uv_derivatives() if tex.mip is not None and frag.derivative is not None else None
            if d is not None and self.footprint != 1.0:
                d = (d[0] * self.footprint, d[1] * self.footprint)
            # a periodic wrap reads uv less whole periods: UVs at 1e6 keep their fraction
            period = {"repeat": 1.0, "mirror": 2.0}.get(tex.wrap)
            uv = frag.uv_local(period) if period and frag.uv_local is not None else frag.uv
            value = tex.fetch(uv, d, self.scene.objects[i].material.lod_bias)
            kd = value if only else dr.select(frag.obj == i, value, kd)
        return shade.Material(self.value("ka", frag), kd, self.value("ks", frag), self.value("p", frag),
                              diffuse=self.diffuse, specular=self.specular,
                              exponent=self.uniform["p"][0] if "p" in self.uniform else None)

    def run(self, frag: shade.Fragment):
        if shade.is_builtin(self.shader):
            return self.shader(frag, self.material(frag), self.lights)
        what = f"the shader {getattr(self.shader, '__name__', 'program')}"
        out = call_user(self.shader, what, frag, self.material(frag), self.lights)
        if not (dr.is_array_v(out) and dr.size_v(out) == 3 and dr.depth_v(out) == 2):
            code = getattr(inspect.unwrap(self.shader), "__code__", None)   # (the user's own, not its wrapper's)
            raise RasterError(f"{what} returned {type(out).__name__}, not a colour (an Array3f of the fragments)",
                              f"{code.co_filename}:{code.co_firstlineno}" if code is not None else None)
        return out


def object_mask(T, obj_ids, objects: list[int]):
    """Whether each entry of ``obj_ids`` (object index per vertex, triangle or sample) is in ``objects``."""
    mask = T.Bool(False)
    for i in objects:
        mask |= obj_ids == i
    return mask


def of_objects(T, obj_ids, objects: list[int]):
    """Indices of the entries of ``obj_ids`` in ``objects``."""
    return dr.compress(object_mask(T, obj_ids, objects))


def shade_vertices(T, scene: Scene, g, sh: Shading, objects: list[int]):
    """Gouraud: the shader at every vertex of ``objects``; returns one colour per vertex (all vertices)."""
    idx = of_objects(T, g.vobj, objects)
    colours = dr.zeros(T.Array3f, dr.width(g.vobj))
    if dr.width(idx):
        pos = dr.gather(T.Array3f, g.world, idx)
        c = dr.gather(T.Array4f, g.clip, idx)
        frag = shade.Fragment(pos, dr.gather(T.Array3f, g.normal, idx), dr.gather(T.Array2f, g.uv, idx),
                              shade.safe_normalize(-pos, T.Array3f(0, 0, 1)), c.w, dr.gather(T.UInt32, g.vobj, idx),
                              {name: dr.gather(type(a), a, idx) for name, a in g.attributes.items()})
        dr.scatter(colours, sh.run(frag), idx)
    return colours


def shade_faces(T, scene: Scene, g, sh: Shading, objects: list[int]):
    """Flat: the shader once per triangle of ``objects``, at its centroid with its face normal."""
    idx = of_objects(T, g.obj, objects)
    colours = dr.zeros(T.Array3f, dr.width(g.obj))
    if dr.width(idx):
        f = [dr.gather(T.UInt32, fk, idx) for fk in g.faces]
        p = [dr.gather(T.Array3f, g.world, fk) for fk in f]
        uv = [dr.gather(T.Array2f, g.uv, fk) for fk in f]
        w = [dr.gather(T.Array4f, g.clip, fk).w for fk in f]
        centre = (p[0] + p[1] + p[2]) * (1.0 / 3.0)
        cross = dr.cross(p[1] - p[0], p[2] - p[0])
        # a degenerate face has no normal: fall back to the interpolated vertex normals
        vn = dr.gather(T.Array3f, g.normal, f[0]) + dr.gather(T.Array3f, g.normal, f[1]) + dr.gather(T.Array3f, g.normal, f[2])
        view = shade.safe_normalize(-centre, T.Array3f(0, 0, 1))
        nrm = shade.safe_normalize(dr.select(dr.squared_norm(cross) > 0, cross, vn), view)
        attrs = {name: sum((dr.gather(type(a), a, fk) for fk in f), dr.zeros(type(a), dr.width(idx))) * (1.0 / 3.0)
                 for name, a in g.attributes.items()}
        frag = shade.Fragment(centre, nrm, (uv[0] + uv[1] + uv[2]) * (1.0 / 3.0),
                              view, (w[0] + w[1] + w[2]) * (1.0 / 3.0),
                              dr.gather(T.UInt32, g.obj, idx), attrs)
        dr.scatter(colours, sh.run(frag), idx)
    return colours


def per_vertex_and_face(T, scene: Scene, g, sh: Shading) -> dict:
    """The shader's runs that do not depend on the samples: per vertex for the gouraud objects and
    per triangle for the flat ones (frequency -> colours), done before the per-sample pass."""
    freq = [scene.shading_of(o) for o in scene.objects]
    out = {}
    for f, run in (("gouraud", shade_vertices), ("flat", shade_faces)):
        objects = [i for i, fi in enumerate(freq) if fi == f]
        if objects:
            out[f] = run(T, scene, g, sh, objects)
    return out


def row_specs(T, scene: Scene, st, g) -> dict:
    """The packed tables a phong fragment reads (prepare_rows specs): the normals', and the UVs' where
    a texture reads them (a shader without one that reads frag.uv builds its table on first use);
    none without a phong object or packed rows."""
    if not setup.packed(T) or not any(scene.shading_of(o) == "phong" for o in scene.objects):
        return {}
    textured = any(o.material.texture is not None for o in scene.objects)       # (Shading.textures)
    return {**interpolate.vertex_spec(T, st, g.normal, g.faces),
            **(interpolate.vertex_spec(T, st, g.uv, g.faces) if textured else {})}


def phong_rows(T, scene: Scene, st, g) -> None:
    """The rows a phong fragment reads (row_specs), built in one kernel if the z-buffer's kernel did
    not build them (the pipeline asks it to: rasterize.run's rows)."""
    setup.prepare_rows(T, st, row_specs(T, scene, st, g))


def _black(T):
    """Black for a branch not taken. Not Dr.Jit's literal zero: a shader returning a literal 0 too
    (flat red's green) made both branches return one variable, defined inside the second branch and
    used after it, and Dr.Jit 1.5's LLVM backend emitted a module that fails verification (a
    dominance error, then abort). An opaque scalar is a kernel parameter, not a literal."""
    zero = dr.opaque(T.Float, 0.0)
    return T.Array3f(zero, zero, zero)


def shade_samples(T, scene: Scene, g, st, pattern, S: int, vis, idx, sh: Shading, at=None, pre=None):
    """The colour of every visible colour sample ``idx`` (one lane each), each by its object's
    shading frequency; ``at``: the screen points to shade at (see fragments); ``pre``:
    per_vertex_and_face's colours, if already computed.

    Inside a symbolic region (stage's branch at 1 spp) the objects of each frequency are a nested
    branch, which a SIMD packet with none of them skips; outside, each frequency's samples are
    compressed."""
    freq = [scene.shading_of(o) for o in scene.objects]
    symbolic = dr.flag(dr.JitFlag.SymbolicScope)
    pre = pre if pre is not None else per_vertex_and_face(T, scene, g, sh)

    def colour_of(f, sub, sub_at):
        if f == "phong" and not symbolic:
            phong_rows(T, scene, st, g)
        frag, prim, beta = fragments(T, scene, g, st, pattern, S, vis, sub, sub_at)
        if f == "phong":
            return sh.run(frag)
        if f == "gouraud":
            return interpolate.attribute(T, pre["gouraud"], g.faces, prim, beta)
        return dr.gather(T.Array3f, pre["flat"], prim)

    if len(set(freq)) == 1:
        return colour_of(freq[0], idx, at)
    sample_obj = dr.gather(T.UInt32, g.obj, dr.gather(T.UInt32, st.prim, depth.triangle_at(T, vis, idx)))
    out = dr.zeros(T.Array3f, dr.width(idx))
    for f in ("phong", "gouraud", "flat"):
        objects = [i for i, fi in enumerate(freq) if fi == f]
        if not objects:
            continue
        mask = object_mask(T, sample_obj, objects)
        if symbolic:
            colour = dr.if_stmt(args=(idx,), cond=mask, true_fn=lambda sub, f=f: colour_of(f, sub, at),
                                false_fn=lambda sub: _black(T))
            out = dr.select(mask, colour, out)
            continue
        lanes = dr.compress(mask)
        sub_at = at if at is None else tuple(dr.gather(type(a), a, lanes) for a in at)
        dr.scatter(out, colour_of(f, dr.gather(T.UInt32, idx, lanes), sub_at), lanes)
    return out


def pixel_rate(T, scene: Scene, pattern, S: int, spp: int, vis, idx):
    """MSAA's shading rate: of the visible colour samples ``idx``, the first of each (pixel,
    triangle) shades for all of that triangle's samples in the pixel, at their centroid.

    Returns (lanes, sx, sy, count): the lanes of ``idx`` that shade, the centroid (Float64 screen
    position; a convex combination of covered samples, so inside the triangle) and how many samples
    each stands for.
    """
    W = scene.film.width
    F64 = dr.float64_array_t(T.Float)
    pixel = idx // S
    s = idx - pixel * S
    tri = dr.gather(T.UInt64, vis, idx) & 0xFFFFFFFF
    n = dr.width(idx)
    # where a pixel's slots are its samples and a packet's size (the RGBA frame), each lane reads its
    # pixel's keys as one packet and the loops over the samples are unrolled (PIXEL_RATE_PACKETS)
    by_packets = PIXEL_RATE_PACKETS and backend.fills_packets(spp, S)

    # a sample leads when no earlier sample of its pixel shows its triangle (s / 2 gathers on average)
    if by_packets:
        keys = backend.packets(vis, pixel, S)
        lead = dr.full(T.Bool, True, n)
        for k in range(S - 1):
            lead &= (s <= k) | ((keys[k] & 0xFFFFFFFF) != tri)
    else:
        def earlier(k, lead):
            lead &= (dr.gather(T.UInt64, vis, pixel * S + k) & 0xFFFFFFFF) != tri
            return k + 1, lead

        _, lead = dr.while_loop(state=(dr.zeros(T.UInt32, n), dr.full(T.Bool, True, n)),
                                cond=lambda k, lead: k < s, body=earlier)
    lanes = dr.compress(lead)
    lpixel, ltri = dr.gather(T.UInt32, pixel, lanes), dr.gather(T.UInt64, tri, lanes)
    m = dr.width(lanes)

    # the leaders only: how many of the pixel's samples show the triangle, and their centroid
    if by_packets:
        lkeys = backend.packets(vis, lpixel, S)
        count, cx, cy = dr.zeros(T.UInt32, m), dr.zeros(F64, m), dr.zeros(F64, m)
        for k in range(spp):
            same = (lkeys[k] & 0xFFFFFFFF) == ltri                  # covered: EMPTY never matches
            count += dr.select(same, 1, 0)
            cx += dr.select(same, F64(float(pattern[k, 0])), 0.0)
            cy += dr.select(same, F64(float(pattern[k, 1])), 0.0)
    else:
        OX, OY = F64(pattern[:, 0].tolist()), F64(pattern[:, 1].tolist())

        def gather_same(k, count, cx, cy):
            same = (dr.gather(T.UInt64, vis, lpixel * S + k) & 0xFFFFFFFF) == ltri   # covered: EMPTY never matches
            count += dr.select(same, 1, 0)
            cx += dr.select(same, dr.gather(F64, OX, k), 0.0)
            cy += dr.select(same, dr.gather(F64, OY, k), 0.0)
            return k + 1, count, cx, cy

        _, count, cx, cy = dr.while_loop(state=(dr.zeros(T.UInt32, m), dr.zeros(T.UInt32, m), dr.zeros(F64, m),
                                                dr.zeros(F64, m)),
                                         cond=lambda k, *_: k < spp, body=gather_same)
    c = F64(count)
    py = lpixel // W
    return lanes, F64(lpixel - py * W) + cx / c, F64(py) + cy / c, count


# pixel_rate reads a pixel's keys as packets where they fill a packet (off: the loops' scalar
# gathers, the same bits; for bench.experiments toggle)
PIXEL_RATE_PACKETS = True


def coverage_stage(T, scene: Scene, g, st, pattern, vis, sh: Shading):
    """[render] coverage_samples = N (masks.py): the shader once per pixel and visible triangle, at the
    centroid of the triangle's samples in the pixel; the pixel its fragments' colours weighted by their
    shares of the N samples. Returns (rgb, alpha)."""
    W, H, N = scene.film.width, scene.film.height, scene.render.coverage_samples
    S, cells = len(pattern), scene.render.shading_samples
    if dr.width(vis.keys) == 0:
        return dr.zeros(T.Array3f, W * H), dr.zeros(T.Float, W * H)
    n = dr.width(vis.keys)
    if cells == 1:
        colour = shade_samples(T, scene, g, st, pattern, S, vis.keys, dr.arange(T.UInt32, n), sh, at=(vis.sx, vis.sy))
        weighted = colour * T.Float(vis.count)
    else:
        # [render] shading_samples: the shader once per cell of the pixel that a fragment's mask touches
        frag, sx, sy, count, lane = masks.cells(T, vis, pattern, N, cells, W)
        colour = shade_samples(T, scene, g, st, pattern, S, vis.keys, frag, sh, at=(sx, sy))
        weighted = masks.cell_sums(T, colour, count, lane, n, cells)
    mark("shading", weighted)
    rgb, alpha = masks.resolve(T, weighted, vis.first, vis.K, vis.covered, N)
    mark("resolve", rgb, alpha)
    return rgb, alpha


# At 1 spp, shade every pixel in a branch on coverage (stage). Off (for bench.experiments toggle and
# the bit-for-bit test of the paths): count the covered pixels, then with at least DENSE of them
# covered shade every pixel and mask the uncovered ones, else compress the covered ones and clear
# the image.
MASKED = True
DENSE = 0.75

# At spp > 1 the colour samples are stored spp to a pixel even where the z-buffer has spp + 1 slots
# (stage). Off: in the z-buffer's layout, S to a pixel (for bench.experiments toggle).
COLOUR_STRIDE = True


def stage(T, scene: Scene, g, st, pattern, vis, shader=None, prune: bool = True):
    """Interpolate, shade and resolve the visible samples of the visibility buffer ``vis``.

    Returns (rgb, alpha, covered, s): the pixels' colour (Array3f, or, off the masked path at 1 spp,
    already the interleaved Float32 image) and covered fraction, and per sample whether it is covered and its
    slot s within the pixel.
    """
    W, H, spp = scene.film.width, scene.film.height, scene.render.spp
    S = len(pattern)
    if scene.render.coverage_samples:
        # masks.visibility's fragments; the pixel centres' keys (the last slot's) for Z and the AOVs
        rgb, alpha = coverage_stage(T, scene, g, st, pattern, vis, Shading(T, scene, shader, prune))
        covered = depth.decode(T, vis.centre)[0] if vis.centre is not None else None
        return rgb, alpha, covered, dr.zeros(T.UInt32, W * H)
    rgb, alpha = dr.zeros(T.Array3f, W * H), dr.zeros(T.Float, W * H)
    covered, _ = depth.decode(T, vis)
    s = dr.arange(T.UInt32, W * H * S) % S if S > 1 else dr.zeros(T.UInt32, W * H)
    # (set up on the host while the z-buffer's kernels still run)
    sh = Shading(T, scene, shader, prune)
    if S == 1 and MASKED:
        # One lane per pixel, the shading in a branch on coverage: Dr.Jit's LLVM backend skips it for
        # a SIMD packet of 8 row neighbours with none covered. No count of the covered pixels, no
        # compress and no clearing of the image: nothing to read back to the host between the
        # z-buffer and the shading, which is traced while the z-buffer's kernels run.
        idx = dr.arange(T.UInt32, W * H)
        pre = per_vertex_and_face(T, scene, g, sh)
        phong_rows(T, scene, st, g)          # before the symbolic region (setup.has_rows)
        try:
            colour = dr.if_stmt(args=(idx,), cond=covered,
                                true_fn=lambda idx: shade_samples(T, scene, g, st, pattern, S, vis, idx, sh, pre=pre),
                                false_fn=lambda idx: _black(T))
        except RuntimeError as e:          # Dr.Jit wraps what the branch raised: a user shader's error is the user's
            if isinstance(e.__cause__, RasterError):
                raise e.__cause__ from None
            raise
        if dr.width(colour) != W * H:      # coverage a literal False (no triangle left): Dr.Jit took the branch
            colour = dr.zeros(T.Array3f, W * H)                           # not taken alone, width 1
        rgb = colour                  # (interleaved with alpha by the pipeline: backend.rgba)
        alpha = dr.select(covered, T.Float(1.0), T.Float(0.0))
        mark("shading", rgb, alpha)
        mark("resolve", rgb, alpha)
        return rgb, alpha, covered, s
    dense = S == 1 and int(dr.count(covered)[0]) >= DENSE * W * H
    if dense:
        idx = dr.arange(T.UInt32, W * H)
    else:
        idx = dr.compress(covered & (s < spp) if S > 1 else covered)     # the visible colour samples
    if dr.width(idx):
        if S == 1:
            # one sample per pixel: the shaded colour is the pixel's, written straight into the
            # interleaved image (no sample buffer, no resolve: 3-4 ms of a 1024^2 frame)
            if dense:
                # nearly every pixel covered: shade them all (an uncovered one as if it showed
                # triangle 0, depth.triangle_at's, then black); every pixel of the image is written,
                # so no clearing
                rgb = backend.interleave(T, dr.select(covered, shade_samples(T, scene, g, st, pattern, S, vis, idx,
                                                                     sh), 0.0))
            else:
                colour = shade_samples(T, scene, g, st, pattern, S, vis, idx, sh)
                rgb = dr.zeros(T.Float32, 3 * W * H)
                dr.scatter(rgb, dr.float32_array_t(type(colour))(colour), idx)   # a vector into a flat
                                                                                 # array: rgb[3 idx + c]
            alpha = dr.select(covered, T.Float(1.0), T.Float(0.0))
            mark("shading", rgb, alpha)
        else:
            # The colour samples are stored spp to a pixel, without the z-buffer's centre slot (S =
            # spp + 1 where Z or the AOVs are wanted), so that the resolve reads a pixel's samples as
            # packets (resolve.PACKETS); a sample p S + s of the z-buffer is colour slot p spp + s.
            C = spp if COLOUR_STRIDE else S
            slot = (lambda i: i - i // S) if C != S else (lambda i: i)
            if scene.render.shading_rate == "pixel":
                lanes, sx, sy, count = pixel_rate(T, scene, pattern, S, spp, vis, idx)
                lead = dr.gather(T.UInt32, idx, lanes)
                colour = shade_samples(T, scene, g, st, pattern, S, vis, lead, sh, at=(sx, sy))
                # each leader's colour, weighted by the samples it stands for, in its own slot; the
                # resolve sums the leaders' slots in order (deterministic, no atomics)
                samples_rgb = dr.empty(T.Array3f, W * H * C)
                dr.scatter(samples_rgb, colour * T.Float(count), slot(lead))
                leaders = dr.zeros(T.Bool, W * H * C)
                dr.scatter(leaders, True, slot(lead))
                mark("shading", samples_rgb, leaders)
                rgb = resolve.box(samples_rgb, spp, C, leaders)
                flags, stride = covered, S          # A counts every covered sample, not the leaders
            else:
                # no memset of the colours: the resolve reads only the covered samples' slots
                samples_rgb = dr.empty(T.Array3f, W * H * C)
                dr.scatter(samples_rgb, shade_samples(T, scene, g, st, pattern, S, vis, idx, sh), slot(idx))
                if C != S:                  # which colour slots are covered, in the colours' layout
                    on = dr.zeros(T.Bool, W * H * C)
                    dr.scatter(on, True, slot(idx))
                else:
                    on = covered
                mark("shading", samples_rgb)
                rgb = resolve.box(samples_rgb, spp, C, on)
                flags, stride = on, C
            alpha = T.Float(resolve.fraction(flags, spp, stride))
        mark("resolve", rgb, alpha)
    return rgb, alpha, covered, s
