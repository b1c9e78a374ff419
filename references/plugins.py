"""Mitsuba plugins for the reference: the lecture's Blinn-Phong BSDF and a local-shading integrator.

Registered once per process by :func:`register` (after ``mi.set_variant``).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

_REGISTERED: set = set()


class BlinnPhong(mi.BSDF):
    """The lecture's Blinn-Phong, exactly as raster.shade defines it, as a BSDF times the cosine:

        f(wi, wo) cos(theta_o) = k_d cos(theta_o) + k_s max(0, n . h)^p    where cos(theta_o) > 0, else 0,

    with h = (wi + wo) / |wi + wo| in the shading frame (n = +z), so that a delta light of
    irradiance E gives E (k_d max(0, n . l) + k_s (n . h)^p), the rasterizer's sum term.
    Sampling is cosine-weighted (only used when the scene asks for bounces).
    """

    def __init__(self, props):
        super().__init__(props)
        kd = props.get("kd", mi.ScalarColor3f(0.5))
        # an {"type": "rgb"} child arrives as a colour, a bitmap as a texture
        self.kd = kd if isinstance(kd, mi.Texture) else mi.load_dict({"type": "rgb", "value": [kd[0], kd[1], kd[2]]})
        ks = props.get("ks", mi.ScalarColor3f(0.0))
        self.ks = mi.Color3f(ks)
        self.p = mi.Float(props.get("p", 64.0))
        # a Smooth component, or Mitsuba's own integrators skip light sampling (see FACTS)
        flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
        self.m_components = [flags]
        self.m_flags = flags

    def _value(self, si, wo, active):
        cos_o = mi.Frame3f.cos_theta(wo)
        s = si.wi + wo
        h = s * dr.rsqrt(dr.maximum(dr.squared_norm(s), 1e-30))
        c = dr.clip(mi.Frame3f.cos_theta(h), 0.0, 1.0)
        lobe = dr.select(self.p == 0, 1.0, dr.power(c, self.p))
        value = self.kd.eval(si, active) * cos_o + self.ks * lobe
        return dr.select(active & (cos_o > 0), value, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return self._value(si, wo, active)

    def pdf(self, ctx, si, wo, active=True):
        return dr.select(mi.Frame3f.cos_theta(wo) > 0, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

    def eval_pdf(self, ctx, si, wo, active=True):
        return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

    def sample(self, ctx, si, sample1, sample2, active=True):
        wo = mi.warp.square_to_cosine_hemisphere(sample2)
        bs = mi.BSDFSample3f()
        bs.wo = wo
        bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(wo)
        bs.eta = 1.0
        bs.sampled_type = mi.UInt32(+mi.BSDFFlags.DiffuseReflection)
        bs.sampled_component = mi.UInt32(0)
        weight = self._value(si, wo, active) / dr.maximum(bs.pdf, 1e-30)
        return bs, dr.select(active & (bs.pdf > 0), weight, 0.0)

    def traverse(self, callback):
        callback.put("ks", self.ks, mi.ParamFlags.NonDifferentiable)

    def to_string(self):
        return "BlinnPhong[]"


class LocalShading(mi.SamplingIntegrator):
    """The rasterizer's local shading in Mitsuba: every light at every sample, no random light choice.

        L(x, wi) = L_e(x)  +  sum over delta lights  E_j(x) f(wi, l_j) cos(theta_j)  [ V(x, l_j) ]
                   + bounces of indirect light (only when asked)

    L_e carries the ambient term k_a I_a (an area emitter on each shape, evaluated on both
    sides: a convention this project chose, the rasterizer adds k_a I_a to every fragment
    whichever way its normal faces); the visibility V is 1 unless ``shadows`` is true. The
    alpha channel is the fraction of rays that hit. With ``moments`` the film also gets
    L2.R, L2.G, L2.B, the pixel averages of L^2 per channel, from which the store takes the
    radiance's spread inside each pixel: var = E[L^2] - E[L]^2.

    Two more kinds of AOV find the pixels where the radiance *jumps* inside the pixel other
    than at a silhouette (the store marks them, for the comparison to judge them as edges):
    ``cuts = N`` adds cut.0 .. cut.N-1, the fraction of the pixel where n . l_j > 0 for the
    j-th delta light (the specular term stops there); ``texel = [W, H]`` adds texel.u and
    texel.v, the parity of floor(u W) and floor(v H) (a nearest-filtered texture jumps at
    every texel boundary; a pixel whose parity is neither all 0 nor all 1 straddles one).
    """

    def __init__(self, props):
        super().__init__(props)
        self.shadows = props.get("shadows", False)
        self.bounces = props.get("bounces", 0)
        self.moments = props.get("moments", False)
        self.cuts = props.get("cuts", 0)
        self.texel = (props.get("texel_w", 0), props.get("texel_h", 0))

    def aov_names(self):
        names = ["L2.R", "L2.G", "L2.B"] if self.moments else []
        names += [f"cut.{j}" for j in range(self.cuts)]
        return names + (["texel.u", "texel.v"] if self.texel[0] else [])

    def _direct(self, scene, sampler, si, bsdf, active, lit=None):
        ctx = mi.BSDFContext()
        L = mi.Color3f(0.0)
        for em in scene.emitters():
            if mi.has_flag(em.flags(), mi.EmitterFlags.Surface):
                continue                                  # ambient emitters: added as L_e
            ds, E = em.sample_direction(si, sampler.next_2d(active), active)
            ok = active & (ds.pdf > 0)
            if self.shadows:
                ok &= ~scene.ray_test(si.spawn_ray_to(ds.p), ok)
            if lit is not None:
                lit.append(dr.select(ok & (mi.Frame3f.cos_theta(si.to_local(ds.d)) > 0), 1.0, 0.0))
            L += dr.select(ok, E * bsdf.eval(ctx, si, si.to_local(ds.d), ok), 0.0)
        return L

    def sample(self, scene, sampler, ray, medium=None, active=True):
        ray = mi.Ray3f(ray)
        si = scene.ray_intersect(ray, active)
        hit = active & si.is_valid()
        L = mi.Color3f(0.0)
        throughput = mi.Color3f(1.0)
        alive = mi.Bool(hit)
        lit = [] if self.cuts else None
        texel = []
        if self.texel[0]:
            for k in range(2):
                i = dr.floor(si.uv[k] * self.texel[k])
                texel.append(dr.select(hit, i - 2.0 * dr.floor(0.5 * i), 0.0))
        first = True
        for _ in range(self.bounces + 1):          # a fixed, small number of bounces: unrolled
            bsdf = si.bsdf(ray)
            # The ambient term, two-sided: Mitsuba's area emitter only emits where the *shading*
            # normal faces the viewer, which at silhouettes (interpolated normals turning away)
            # dropped k_a I_a where the rasterizer keeps it.
            si_amb = mi.SurfaceInteraction3f(si)
            si_amb.wi = mi.Vector3f(si.wi.x, si.wi.y, dr.abs(si.wi.z))
            L += throughput * dr.select(alive, si.emitter(scene).eval(si_amb, alive), 0.0)
            L += throughput * self._direct(scene, sampler, si, bsdf, alive, lit if first else None)
            first = False                           # the cuts are the first hit's only
            if self.bounces == 0:
                break
            bs, w = bsdf.sample(mi.BSDFContext(), si, sampler.next_1d(alive), sampler.next_2d(alive), alive)
            throughput *= w
            ray = si.spawn_ray(si.to_world(bs.wo))
            si = scene.ray_intersect(ray, alive)
            alive &= si.is_valid()
        aovs = [L.x * L.x, L.y * L.y, L.z * L.z] if self.moments else []
        cuts = (lit or [])[:self.cuts]
        cuts += [mi.Float(0.0)] * (self.cuts - len(cuts))
        return L, hit, aovs + [mi.Float(c) for c in cuts] + texel


class ShapeDepth(mi.SamplingIntegrator):
    """The AOVs that find silhouettes: per sample, which shape it hits, as its 1-based position in the
    scene's list of shapes (0: none), and the distance to the hit (0: none); their pixel averages.

    Mitsuba's own ``aov`` integrator writes the shape's registry index, which counts every object
    the process created before: a worker that rendered other scenes first gave other values than a
    fresh process, so a reference built on a cluster differed in that channel. The position in
    the scene's list is the scene's own.
    """

    def aov_names(self):
        return ["shape", "depth"]

    def sample(self, scene, sampler, ray, medium=None, active=True):
        si = scene.ray_intersect(mi.Ray3f(ray), active)
        hit = active & si.is_valid()
        order = mi.Float(0.0)
        for i, shape in enumerate(scene.shapes()):
            order = dr.select(hit & (si.shape == mi.ShapePtr(shape)), float(i + 1), order)
        return mi.Color3f(0.0), hit, [order, dr.select(hit, si.t, 0.0)]


def register() -> None:
    """Register the plugins with the current variant (once)."""
    variant = mi.variant()
    if variant in _REGISTERED:
        return
    mi.register_bsdf("blinn_phong", lambda props: BlinnPhong(props))
    mi.register_integrator("local_shading", lambda props: LocalShading(props))
    mi.register_integrator("shape_depth", lambda props: ShapeDepth(props))
    _REGISTERED.add(variant)
