"""The catalogue of implementation mistakes: what a student or an engineer gets wrong, rendered by raster.

Each entry is one mistake of one stage of the lecture's pipeline: its id, the sentence a student
reads when a check's image matches it, the lecture topics it belongs to (references/topics.py's
ids), and how raster renders it. Raster renders every mistake itself, in one of three ways, all
from here (nothing of this is in raster's hot path):

- ``shader``: a shader program, the lecture's Blinn-Phong (:func:`lecture`) with one term wrong,
  put in place of the built-in ``blinn_phong`` while the mistake is active (it runs at every
  shading frequency, as the built-in does);
- ``scene``: an edit of the check's scene (the camera's field of view, a texture's filter, wrap
  or level-of-detail bias, the vertex-normal mode), the scene the student's code behaves as;
- ``patch``: one of raster's functions replaced for the duration (monkeypatched from here: the
  projection, the viewport, the fill rule, the depth key, the perspective weights, the texture's
  decoding, the resolve).

``active(mistake, scene)`` is a context manager that yields the scene to render with the mistake
in force and undoes every patch on exit. ``score.py``-like scoring is :mod:`references.score`;
the diagnosis of a failing check (which mistakes its image is consistent with) is
:func:`references.diagnosis.diagnose`.

A mistake that no check of this project can see is marked ``equivalent`` with the reason (an
identical image for every scene the format can describe), never silently dropped.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import math
from typing import Callable

import numpy as np

from .topics import TOPICS

# Each check's lecture topics until every check scene says them itself ([check] topics)

def check_topics(sc) -> list[str]:
    """The check's lecture topics: its [check] topics."""
    return list((sc.check or {}).get("topics") or ())


STAGES = ("transforms", "clipping", "coverage", "depth", "interpolation", "normals", "shading", "lights",
          "addressing", "srgb", "filtering", "lod", "resolve")


@dataclasses.dataclass
class Mistake:
    id: str
    stage: str                   # one of STAGES
    says: str                    # the sentence a student reads: what the image matches, and the fix
    topics: tuple                # lecture topic ids
    how: str                     # "shader", "scene" or "patch"
    make: Callable               # make(stack, scene) -> scene to render (enters its patches on ``stack``)
    needs: Callable = lambda sc: None   # needs(sc) -> why it cannot show in this scene (None: it may)
    equivalent: str | None = None       # why no scene of the format can show it (then not counted)


# --------------------------------------------------------------------------- the lecture's shader, with knobs
def lecture(frag, mat, lights, *, half="unit", view=1.0, guard=True, p_offset=0.0, reflect=False, abs_nl=False,
            ks_gain=1.0, falloff="r2", centre=(0.0, 0.0, 0.0), dir_sign=1.0, ambient="once"):
    """The lecture's Blinn-Phong (raster.shade.blinn_phong's maths), each knob one way of getting it wrong.

    L = k_a I_a + sum [ k_d E max(0, n.l) + k_s E max(0, n.h)^p ], h = (v + l) / |v + l|, E = I / r^2.
    With every knob at its default it is the built-in's image (tests/test_mistakes.py).
    """
    import drjit as dr
    from raster import lights as L, shade
    V = type(frag.position)
    out = dr.zeros(V, dr.width(frag.depth))
    if lights.ambient is not None:
        amb = V(*lights.ambient)
        out += {"once": 1.0, "twice": 2.0}.get(ambient, 1.0) * mat.ka * amb
        if ambient == "texture":
            out = mat.ka * mat.kd * amb
    n, v = frag.normal, frag.view * view
    for light in lights.direct:
        if isinstance(light, L.PointLight):
            d = V(*[float(p - o) for p, o in zip(light.position, lights.origin)]) - frag.position
            r2 = dr.maximum(dr.squared_norm(d), L.MIN_R2)
            inv = dr.rsqrt(r2)
            l, reach = d * inv, dr.norm(frag.position) * inv
            I = V(*[float(x) for x in light.intensity])
            if falloff == "r":
                E = I * inv
            elif falloff == "none":
                E = I
            elif falloff == "eye":
                E = I / dr.maximum(dr.squared_norm(frag.position), L.MIN_R2)
            elif falloff == "centre":
                c = [float(p - q) for p, q in zip(light.position, centre)]
                E = I / max(c[0] ** 2 + c[1] ** 2 + c[2] ** 2, L.MIN_R2)
            else:
                E = I / r2
        else:
            l, E, reach = light.incident(frag, lights.origin)
            l = l * dir_sign
        n_l = shade.cosine(frag, l, reach)
        if mat.diffuse:
            out += mat.kd * E * (dr.abs(n_l) if abs_nl else dr.maximum(n_l, 0.0))
        if mat.specular:
            p = (mat.p if mat.exponent is None else mat.exponent) + p_offset
            if reflect:
                r = 2.0 * dr.dot(n, l) * n - l
                c = dr.clip(dr.dot(r, v), 0.0, 1.0)
            else:
                s = v + l
                h = s if half == "raw" else s * dr.rsqrt(dr.maximum(dr.squared_norm(s), 1e-30))
                c = dr.maximum(dr.dot(n, h), 0.0) if half == "raw" else dr.clip(dr.dot(n, h), 0.0, 1.0)
            lobe = dr.power(c, p)
            term = ks_gain * mat.ks * E * lobe
            out += term if not guard else dr.select(n_l > 0, term, 0.0)
    return out


# --------------------------------------------------------------------------- how a mistake is put in force
def _patch(stack: contextlib.ExitStack, owner, name: str, value) -> None:
    """owner.name = value until the stack closes."""
    old = getattr(owner, name)
    setattr(owner, name, value)
    stack.callback(setattr, owner, name, old)


def _fresh_textures(stack) -> None:
    """Textures are cached by file: clear the cache now and when the mistake ends."""
    from raster import texture
    texture._load.cache_clear()
    stack.callback(texture._load.cache_clear)


def _no_freeze(stack) -> None:
    """The z-buffer's tiled pass, the clipping, the cull and the packed tables are replayed by
    dr.freeze: a patched stage must be traced again."""
    from raster import clip, depth, setup
    _patch(stack, depth, "FROZEN_PASS", False)
    _patch(stack, clip, "FROZEN_CLIP", False)
    _patch(stack, clip, "FROZEN_CULL", False)
    _patch(stack, setup, "FROZEN_TABLES", False)


def shader(**knobs) -> Callable:
    def make(stack, sc):
        from raster import shade
        centre = tuple(float(x) for x in np.mean([o.translate for o in sc.objects], axis=0))
        fn = functools.partial(lecture, centre=centre, **knobs)
        _patch(stack, shade, "SHADERS", dict(shade.SHADERS, blinn_phong=fn))
        return sc
    return make


def scene_edit(edit: Callable) -> Callable:
    def make(stack, sc):
        v = copy.deepcopy(sc)
        edit(v)
        return v
    return make


def patch(apply: Callable, textures: bool = False) -> Callable:
    def make(stack, sc):
        _no_freeze(stack)
        if textures:
            _fresh_textures(stack)
        apply(stack, sc)
        return sc
    return make


@contextlib.contextmanager
def active(m: Mistake, sc):
    """The scene to render with mistake ``m`` in force (every patch undone on exit)."""
    with contextlib.ExitStack() as stack:
        yield m.make(stack, sc)


# --------------------------------------------------------------------------- the patches
def _fov(factor=None, horizontal=False):
    def edit(v):
        c = v.camera
        if horizontal:
            a = v.film.width / v.film.height
            c.fov = math.degrees(2 * math.atan(math.tan(math.radians(c.fov) / 2) / a))
        else:
            c.fov = min(c.fov * factor, 179.0)
    return edit


def _aspect_inverted(stack, sc):
    from raster import vertex
    orig = vertex.perspective
    _patch(stack, vertex, "perspective", lambda fov, aspect, near, far: orig(fov, 1.0 / aspect, near, far))


def _view_not_inverted(stack, sc):
    from raster import vertex
    orig = vertex.look_at
    _patch(stack, vertex, "look_at", lambda eye, target, up: np.linalg.inv(orig(eye, target, up)))


def _viewport(dx=0.0, flip_y=False):
    def apply(stack, sc):
        from raster import setup
        def viewport(ndc_x, ndc_y, width, height):
            y = (1.0 + ndc_y) if flip_y else (1.0 - ndc_y)
            return (ndc_x + 1.0) * (0.5 * width) + dx, y * (0.5 * height) + dx
        _patch(stack, setup, "viewport", viewport)
    return apply


def _near_d3d(stack, sc):
    from raster import clip
    orig = clip.clip_planes
    # z >= 0 in OpenGL's clip space: depth >= 2 far near / (far + near), about twice the near distance
    _patch(stack, clip, "clip_planes", lambda w, h: [(0.0, 0.0, 1.0, 0.0)] + orig(w, h)[1:])


def _fill_rule(value: bool):
    def apply(stack, sc):
        from raster import coverage
        import drjit as dr
        _patch(stack, coverage, "top_left", lambda dx, dy: dr.full(dr.mask_t(dx), value, dr.width(dx)))
    return apply


def _depth_key(mode: str):
    def apply(stack, sc):
        import drjit as dr
        from raster import depth
        orig = depth.plane_key
        def plane_key(T, p, tri, X, Y, near, far):
            key, in_range = orig(T, p, tri, X, Y, near, far)
            bits = key >> 32
            if mode == "reversed":          # the farthest surface wins: bits of w inverted (w > 0)
                bits = T.UInt64(0x7FFFFFFF) - bits
            else:                           # no depth test: the first triangle drawn wins
                bits = bits * 0
            return (bits << 32) | (key & 0xFFFFFFFF), in_range
        _patch(stack, depth, "plane_key", plane_key)
    return apply


def _affine(stack, sc):
    import drjit as dr
    from raster import interpolate
    orig = interpolate.perspective_weights
    def weights(st, lam):
        _, inv = orig(st, lam)                    # (w stays right: only the attributes are affine)
        s = dr.rcp(lam[0] + lam[1] + lam[2])
        return [lam[0] * s, lam[1] * s, lam[2] * s], inv
    _patch(stack, interpolate, "perspective_weights", weights)


def _fragment_normal(kind: str):
    def apply(stack, sc):
        import drjit as dr
        from raster import fragment, interpolate, shade
        orig = fragment.fragments
        def fragments(T, scene, g, st, pattern, S, vis, idx, at=None):
            frag, prim, beta = orig(T, scene, g, st, pattern, S, vis, idx, at)
            if kind == "raw":                       # interpolated, not re-normalized
                frag.normal = interpolate.attribute(T, g.normal, g.faces, prim, beta)
            else:                                   # the face's normal at every fragment of it
                p = [dr.gather(T.Array3f, g.world, dr.gather(T.UInt32, fk, prim)) for fk in g.faces]
                frag.normal = shade.safe_normalize(dr.cross(p[1] - p[0], p[2] - p[0]), frag.normal)
            return frag, prim, beta
        _patch(stack, fragment, "fragments", fragments)
    return apply


def _normal_matrix_m(stack, sc):
    from raster import vertex
    _patch(stack, vertex, "normal_matrix", lambda model: np.array(model[:3, :3]))


def _texels(kind: str):
    def apply(stack, sc):
        from raster import texture
        orig = texture.read_linear
        def read(path, where):
            rgb = orig(path, where)
            if kind == "v":
                return np.ascontiguousarray(rgb[::-1])
            if kind == "undecoded":         # the codes / 255 used as linear values
                return np.ascontiguousarray(_encode(rgb).astype(np.float32))
            return np.ascontiguousarray(texture.srgb_to_linear(rgb))        # decoded twice
        _patch(stack, texture, "read_linear", read)
    return apply


def _encode(x):
    x = np.clip(np.asarray(x, np.float64), 0.0, None)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _half_texel(stack, sc):
    from raster import texture
    orig = texture.Texture.fetch
    def fetch(self, uv, derivatives=None, bias=0.0):
        W, H = self.size
        return orig(self, type(uv)(uv.x + 0.5 / W, uv.y - 0.5 / H), derivatives, bias)
    _patch(stack, texture.Texture, "fetch", fetch)


def _pixel_footprint(stack, sc):
    from raster import fragment
    orig = fragment.Shading.__init__
    def init(self, *a, **k):
        orig(self, *a, **k)
        self.footprint = 1.0
    _patch(stack, fragment.Shading, "__init__", init)


def _resolve_spp_plus_one(stack, sc):
    from raster import resolve
    orig = resolve.box
    _patch(stack, resolve, "box", lambda values, spp, stride, covered=None:
           orig(values, spp, stride, covered) * (spp / (spp + 1.0)))


def _gamma_output(stack, sc):
    from raster import pipeline
    orig = pipeline.render
    def render(*a, **k):
        img = orig(*a, **k)
        return dataclasses.replace(img, rgb=_encode(img.rgb).astype(np.float32))
    _patch(stack, pipeline, "render", render)


# --------------------------------------------------------------------------- what a scene needs to show one
def _textured(sc):
    return None if any(o.material.texture is not None for o in sc.objects) else "no texture"


def _filter_is(*filters):
    def need(sc):
        if not any(o.material.texture is not None and o.material.filter in filters for o in sc.objects):
            return f"no texture read with {' or '.join(filters)}"
        return None
    return need


def _mip(sc):
    return _filter_is("trilinear", "anisotropic")(sc)


def _specular(sc):
    direct = any(l.direct for l in sc.lights)
    return None if direct and any(max(o.material.ks) > 0 for o in sc.objects) else "no specular term"


def _light(kind):
    def need(sc):
        return None if any(l.type == kind for l in sc.lights) else f"no {kind} light"
    return need


def _point_and(need2=None):
    def need(sc):
        return _light("point")(sc) or (need2(sc) if need2 else None)
    return need


def _both(*needs):
    def need(sc):
        for n in needs:
            why = n(sc)
            if why:
                return why
        return None
    return need


def _direct(sc):
    return None if any(l.direct for l in sc.lights) else "no point or directional light"


def _not_square(sc):
    return "the film is square" if sc.film.width == sc.film.height else None


def _wrap_repeat(sc):
    return None if any(o.material.texture is not None and o.material.wrap == "repeat" for o in sc.objects) \
        else "no texture with wrap = repeat"


def _ambient_textured(sc):
    return _light("ambient")(sc) or _textured(sc)


def _spp_above_1(sc):
    return None if sc.render.spp > 1 else "one sample per pixel: no resolve"


def _set_material(key, value, only=None):
    def edit(v):
        for o in v.objects:
            m = o.material
            if m.texture is not None and (only is None or getattr(m, "filter") in only or
                                          (key == "wrap" and m.wrap in only)):
                setattr(m, key, value)
    return edit


def _normals_mode(v):
    for o in v.objects:
        o.normals = "area" if o.normals != "area" else "angle"


# --------------------------------------------------------------------------- the catalogue
CATALOGUE: list[Mistake] = [
    # transforms and the camera
    Mistake("fov-half-angle", "transforms", "the view is twice as wide as the scene's: the field of view was taken "
            "as the half-angle (tan(fov) where tan(fov / 2) belongs)", ("transforms",), "scene",
            scene_edit(_fov(2.0))),
    Mistake("fov-horizontal", "transforms", "the view matches the field of view taken along x: the scene's fov is "
            "vertical (along y)", ("transforms",), "scene", scene_edit(_fov(horizontal=True)), _not_square),
    Mistake("aspect-inverted", "transforms", "the image is stretched as by an inverted aspect ratio: x is divided "
            "by (W / H) tan(fov / 2), not (H / W)", ("transforms",), "patch", patch(_aspect_inverted), _not_square),
    Mistake("view-not-inverted", "transforms", "the camera looks from the wrong place: the camera-to-world matrix "
            "was used as the view matrix (invert it)", ("transforms",), "patch", patch(_view_not_inverted)),
    Mistake("viewport-y-up", "transforms", "the image is upside down: the viewport must map NDC y = +1 to row 0 "
            "(the top)", ("transforms",), "patch", patch(_viewport(flip_y=True))),
    # clipping
    Mistake("near-plane-d3d", "clipping", "surfaces close to the camera are cut away: in OpenGL's clip space the "
            "near plane is z = -w (Direct3D's z = 0 clips at about twice the near distance)", ("transforms",),
            "patch", patch(_near_d3d)),
    # coverage and the fill rule
    Mistake("pixel-corners", "coverage", "the image is shifted by half a pixel: samples sit at the pixel corners; "
            "a pixel's centre is (i + 0.5, j + 0.5)", ("coverage",), "patch", patch(_viewport(dx=0.5))),
    Mistake("fill-rule-cracks", "coverage", "samples on shared edges are dropped (cracks): apply the top-left rule "
            "(a sample with E = 0 belongs to the triangle whose edge is top or left)", ("coverage",), "patch",
            patch(_fill_rule(False))),
    Mistake("fill-rule-double", "coverage", "samples on shared edges are covered twice: apply the top-left rule",
            ("coverage",), "patch", patch(_fill_rule(True)),
            equivalent="with a z-buffer and opaque surfaces a sample covered by two triangles of one surface shows "
                       "one of them, and both have the same value there: it shows only under blending"),
    # the depth test
    Mistake("depth-reversed", "depth", "hidden surfaces show through: the depth test keeps the farthest sample; "
            "keep the nearest (less-than)", ("zbuffer",), "patch", patch(_depth_key("reversed"))),
    Mistake("no-depth-test", "depth", "surfaces are drawn in the order of their triangles: no depth test",
            ("zbuffer",), "patch", patch(_depth_key("none"))),
    # interpolation
    Mistake("affine-interpolation", "interpolation", "the attributes are interpolated affinely on the screen: "
            "divide by w, interpolate, multiply back (perspective-correct barycentrics)", ("perspective",),
            "patch", patch(_affine)),
    # normals
    Mistake("normal-not-renormalized", "normals", "the interpolated normal was not re-normalized: normalize n at "
            "every fragment", ("normals", "frequencies"), "patch", patch(_fragment_normal("raw"))),
    Mistake("face-normals", "normals", "the shading shows the triangles' facets: the face normal was used where "
            "the scene has vertex normals", ("normals", "frequencies"), "patch", patch(_fragment_normal("face"))),
    Mistake("normals-weighting", "normals", "the vertex normals are weighted differently from the scene's "
            "[objects] normals mode (area against angle or average)", ("normals",), "scene",
            scene_edit(_normals_mode)),
    Mistake("normal-matrix-m", "normals", "normals transformed by M instead of (M^-1)^T", ("normals", "transforms"),
            "patch", patch(_normal_matrix_m),
            equivalent="the scene format has rotations and a uniform scale only, where (M^-1)^T = M / s^2 and the "
                       "normal is re-normalized: the same normal in every scene it can describe"),
    # shading terms
    Mistake("half-unnormalized", "shading", "the highlight is too bright and too wide: the half vector h = v + l "
            "was not normalized", ("specular",), "shader", shader(half="raw"), _specular),
    Mistake("view-from-eye", "shading", "the highlight is in the wrong place: v must point from the surface to the "
            "eye (v = (eye - x) / |eye - x|)", ("specular", "frequencies"), "shader", shader(view=-1.0), _specular),
    Mistake("no-specular-guard", "shading", "a highlight shows where the light is behind the surface: the specular "
            "term needs n.l > 0", ("specular",), "shader", shader(guard=False), _specular),
    Mistake("p-off-by-one", "shading", "the highlight's width matches the exponent p - 1: use p as the scene gives "
            "it", ("specular",), "shader", shader(p_offset=-1.0), _specular),
    Mistake("phong-reflect", "shading", "the highlight matches Phong's reflect vector (r.v)^p: use the half vector "
            "(n.h)^p", ("specular",), "shader", shader(reflect=True), _specular),
    Mistake("abs-cosine", "shading", "surfaces facing away from the light are lit: the diffuse term is "
            "max(0, n.l), not |n.l|", ("diffuse",), "shader", shader(abs_nl=True), _direct),
    Mistake("ks-gain", "shading", "the highlight is 5% too bright: k_s is scaled (k_s x 1.05)", ("specular",),
            "shader", shader(ks_gain=1.05), _specular),
    # lights
    Mistake("falloff-r", "lights", "the light falls off as 1/r: a point light's irradiance is I / r^2",
            ("diffuse",), "shader", shader(falloff="r"), _light("point")),
    Mistake("no-falloff", "lights", "the light does not fall off with distance: a point light's irradiance is "
            "I / r^2, not I", ("diffuse",), "shader", shader(falloff="none"), _light("point")),
    Mistake("falloff-from-eye", "lights", "the falloff is measured from the eye: r is the distance from the surface "
            "point to the light", ("diffuse",), "shader", shader(falloff="eye"), _light("point")),
    Mistake("falloff-from-centre", "lights", "the falloff is measured from the object's centre (one r for the "
            "whole object): r is the distance from each surface point to the light", ("diffuse",), "shader",
            shader(falloff="centre"), _light("point")),
    Mistake("directional-flipped", "lights", "the directional light lights the wrong side: direction is the way "
            "the light travels, so l = -direction", ("diffuse",), "shader", shader(dir_sign=-1.0),
            _light("directional")),
    Mistake("ambient-twice", "lights", "the ambient term is counted twice (the top-level ambient and the ambient "
            "light are one light)", ("ambient",), "shader", shader(ambient="twice"), _light("ambient")),
    Mistake("ambient-times-texture", "lights", "the ambient term is k_a I_a times the texture: k_a I_a alone",
            ("ambient", "texture"), "shader", shader(ambient="texture"), _ambient_textured),
    # texture addressing
    Mistake("v-not-flipped", "addressing", "the texture is upside down: v = 0 is the image's bottom row "
            "(read the texel at (u, 1 - v))", ("texture",), "patch", patch(_texels("v"), textures=True), _textured),
    Mistake("wrap-clamp", "addressing", "the texture is clamped at its border where the scene says wrap = repeat",
            ("texture",), "scene", scene_edit(_set_material("wrap", "clamp", only=("repeat",))), _wrap_repeat),
    # sRGB
    Mistake("srgb-not-decoded", "srgb", "the texture is too bright in its mid-tones: 8-bit texels are sRGB, "
            "decode them to linear before shading", ("texture",), "patch", patch(_texels("undecoded"), textures=True),
            _textured),
    Mistake("srgb-decoded-twice", "srgb", "the texture is too dark in its mid-tones: the sRGB curve was applied "
            "twice", ("texture",), "patch", patch(_texels("twice"), textures=True), _textured),
    # filtering
    Mistake("nearest-for-bilinear", "filtering", "the texels show as squares: the scene asks for bilinear "
            "filtering, not nearest", ("filtering",), "scene",
            scene_edit(_set_material("filter", "nearest", only=("bilinear", "trilinear", "anisotropic"))),
            _filter_is("bilinear", "trilinear", "anisotropic")),
    Mistake("bilinear-for-nearest", "filtering", "the texels are blurred: the scene asks for nearest filtering",
            ("filtering",), "scene", scene_edit(_set_material("filter", "bilinear", only=("nearest",))),
            _filter_is("nearest")),
    # (as lambda clamped to 0, not as filter = "bilinear": a scene edit of the filter would take the check's
    # minified-texture judging away with it, and the image is the same: trilinear at lambda 0 is level 0 bilinear)
    Mistake("no-mipmap", "filtering", "the far field aliases: the scene asks for a mip-mapped (trilinear) filter, "
            "not bilinear on level 0", ("filtering",), "scene", scene_edit(_set_material("lod_bias", -16.0)), _mip),
    Mistake("half-texel", "filtering", "the texture is shifted by half a texel: texel centres are at "
            "(i + 0.5) / W (bilinear weights from u W - 0.5)", ("filtering", "texture"), "patch",
            patch(_half_texel, textures=True), _textured),
    # the level of detail
    Mistake("lod-coarsest", "lod", "the texture is a flat average: the mip level is always the coarsest; take it "
            "from the footprint log2(rho)", ("filtering",), "scene", scene_edit(_set_material("lod_bias", 16.0)),
            _mip),
    Mistake("lod-one-coarse", "lod", "the far field is blurred by one mip level too many: lambda = log2(rho), not "
            "log2(rho) + 1", ("filtering",), "scene", scene_edit(_set_material("lod_bias", 1.0)), _mip),
    Mistake("lod-pixel-footprint", "lod", "the texture is blurred as by the whole pixel's footprint at every "
            "sample: with spp samples each one's footprint is 1 / sqrt(spp) of the pixel", ("filtering",),
            "patch", patch(_pixel_footprint), _both(_mip, _spp_above_1)),
    # the resolve
    Mistake("resolve-spp-plus-one", "resolve", "the image is spp / (spp + 1) too dark: the box filter divides the "
            "samples' sum by spp", ("coverage",), "patch", patch(_resolve_spp_plus_one), _spp_above_1),
    Mistake("gamma-output", "resolve", "the image is sRGB-encoded: a float (EXR) image holds linear radiance",
            ("coverage",), "patch", patch(_gamma_output)),
]

BY_ID = {m.id: m for m in CATALOGUE}
# The counted mistakes that no check of this project fails yet, and the check each calls for (measured by
# `raster mistakes`, docs/power.md; tests/test_mistakes.py expects these to fail its every-mistake test).
# None today: clip_wrap took near-plane-d3d, wrap-clamp and fill-rule-cracks, alias no-mipmap at 16 spp.
NO_CHECK_YET: dict[str, str] = {}

# no mistake: the correct renderer, the scoring's control (every check must pass it in every setting)
NONE = Mistake("none", "resolve", "no mistake", (), "scene", lambda stack, sc: sc)


def select(ids: list[str] | None) -> list[Mistake]:
    """The mistakes with these ids (all for none); an unknown id is a one-line error."""
    from raster.errors import RasterError
    if not ids:
        return list(CATALOGUE)
    bad = [i for i in ids if i not in BY_ID]
    if bad:
        raise RasterError(f"unknown mistake {bad[0]!r} (see `raster mistakes --list`)")
    return [BY_ID[i] for i in ids]
