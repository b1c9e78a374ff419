"""The reflection model against physics: falloff, cosine law, inverse square, superposition,
highlight position and width, view independence of diffuse, and the shading frequencies."""
from __future__ import annotations

import math

import numpy as np
import pytest

from raster import fragment, geometry, pipeline
from conftest import make_scene, plane_hits

pytestmark = pytest.mark.usefixtures("each_backend")   # on llvm, and on cuda where there is a GPU

PLANE = {"shape": "plane", "size": 200.0}


def point(pos, I=(10.0, 10.0, 10.0)):
    return {"type": "point", "position": list(pos), "intensity": list(I)}


@pytest.mark.parametrize("view", ["above", "at an angle"])
def test_diffuse_falloff_under_a_point_light(view):
    """L = k_d I h / (h^2 + d^2)^(3/2) at every interior pixel centre."""
    n, h, kd, I = 64, 2.0, 0.7, 10.0
    cam = ({"eye": [0.3, 6.0, 0.2], "target": [0.3, 0.0, 0.2], "up": [0, 0, -1], "fov": 60.0} if view == "above"
           else {"eye": [0.0, 3.0, 5.0], "target": [0.0, 0.0, 0.0], "fov": 60.0, "far": 1000.0})
    sc = make_scene([dict(PLANE, material={"kd": kd, "ka": 0.0})], lights=[point((0.0, h, 0.0), (I,) * 3)],
                    camera=cam, film={"width": n, "height": n}, render={"spp": 1})
    img = pipeline.render(sc)
    hit = plane_hits(cam, n, n, [0, 0, 0], [0, 1, 0])
    d2 = hit[..., 0] ** 2 + hit[..., 2] ** 2
    expect = kd * I * h / (h * h + d2) ** 1.5
    seen = np.isfinite(expect) & (np.abs(hit[..., 0]) < 99) & (np.abs(hit[..., 2]) < 99)
    assert seen.sum() > n * n // 2
    for c in range(3):
        np.testing.assert_allclose(img.rgb[..., c][seen], expect[seen], rtol=2e-5)
    assert (img.rgb[~np.isfinite(expect)] == 0).all()


@pytest.mark.parametrize("theta", [0.0, 30.0, 60.0, 75.0, 89.0])
def test_cosine_law_under_a_directional_light(theta):
    kd, E = 0.5, 2.0
    t = math.radians(theta)
    normal = [0.0, math.cos(t), math.sin(t)]            # the plane turned about x by theta (towards +z)
    cam = {"eye": list(4 * np.array(normal) + [0.1, 0.0, 0.0]), "target": [0.0, 0.0, 0.0], "fov": 40.0,
           "up": [0.0, 0.0, -1.0] if theta == 0 else [0.0, 1.0, 0.0]}
    sc = make_scene([dict(PLANE, rotate=[theta, 0.0, 0.0], material={"kd": kd, "ka": 0.0})],
                    lights=[{"type": "directional", "direction": [0, -1, 0], "irradiance": [E] * 3}],
                    camera=cam, film={"width": 16, "height": 16}, render={"spp": 1})
    img = pipeline.render(sc)
    assert (img.alpha == 1).all()
    np.testing.assert_allclose(img.rgb, kd * E * math.cos(t), rtol=1e-5 if theta < 89 else 2e-4)
    if theta == 60.0:
        np.testing.assert_allclose(img.rgb, kd * E / 2, rtol=1e-6)


def test_inverse_square_doubling_the_distance_quarters_the_radiance():
    cam = {"eye": [0.0, 10.0, 0.0], "target": [0.0, 0.0, 0.0], "up": [0, 0, -1], "fov": 20.0}
    vals = []
    for h in (1.5, 3.0):
        sc = make_scene([dict(PLANE, material={"kd": 0.8, "ka": 0.0})], lights=[point((0, h, 0), (9.0,) * 3)],
                        camera=cam, film={"width": 33, "height": 33}, render={"spp": 1})
        vals.append(pipeline.render(sc).rgb[16, 16, 0])     # the centre pixel looks at the light's foot
    np.testing.assert_allclose(vals[0], 0.8 * 9.0 / 1.5 ** 2, rtol=1e-6)
    np.testing.assert_allclose(vals[1], vals[0] / 4, rtol=1e-6)


def test_superposition_of_lights():
    lights = [point((1.0, 2.0, 1.5), (8, 5, 3)), point((-2.0, 1.0, 0.5), (2, 4, 6)),
              {"type": "directional", "direction": [0.3, -1.0, -0.2], "irradiance": [0.5, 0.6, 0.7]},
              {"type": "ambient", "intensity": [0.02, 0.03, 0.04]}]
    obj = [{"shape": "sphere", "subdivisions": 3, "material": {"kd": [0.6, 0.5, 0.4], "ks": 0.5, "p": 30.0}},
           dict(PLANE, translate=[0, -1, 0], material={"kd": 0.3})]
    cam = {"eye": [0.5, 1.5, 4.0], "target": [0.0, -0.2, 0.0], "fov": 45.0}
    common = dict(camera=cam, film={"width": 48, "height": 40}, render={"spp": 4})
    total = pipeline.render(make_scene(obj, lights=lights, **common)).rgb
    parts = sum(pipeline.render(make_scene(obj, lights=[l], **common)).rgb for l in lights)
    np.testing.assert_allclose(total, parts, rtol=1e-5, atol=1e-7)
    assert total.max() > 0.1


@pytest.mark.parametrize("p", [10.0, 100.0, 1000.0])
def test_highlight_peak_where_h_equals_n_and_half_width_arccos(p):
    """On a plane under a directional light the specular peak sits at the mirror point (h = n);
    the region above half the peak has angular radius arccos(0.5^(1/p)) in the angle between n and h."""
    n = 129
    half = math.acos(0.5 ** (1 / p))
    fov = min(120.0, max(20.0, 8 * math.degrees(half)))
    l = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)                   # towards the light
    cam = {"eye": [-3.0, 3.0, 0.0], "target": [0.0, 0.0, 0.0], "fov": fov}  # v = mirror of l about +y at the origin
    sc = make_scene([dict(PLANE, material={"kd": 0.0, "ka": 0.0, "ks": 1.0, "p": p})],
                    lights=[{"type": "directional", "direction": list(-l), "irradiance": [1, 1, 1]}],
                    camera=cam, film={"width": n, "height": n}, render={"spp": 1})
    img = pipeline.render(sc).rgb[..., 0]
    peak = np.unravel_index(np.argmax(img), img.shape)
    assert abs(peak[0] - n // 2) <= 1 and abs(peak[1] - n // 2) <= 1
    assert img.max() > 0.99
    hit = plane_hits(cam, n, n, [0, 0, 0], [0, 1, 0])
    v = np.asarray(cam["eye"]) - hit
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    hv = v + l
    hv /= np.linalg.norm(hv, axis=-1, keepdims=True)
    angle = np.arccos(np.clip(hv[..., 1], -1, 1))                  # between n = +y and h
    bright = img >= 0.5
    assert bright.sum() > 20
    gy, gx = np.gradient(angle)
    pixel_angle = np.nanmax(np.abs(gy)) + np.nanmax(np.abs(gx))
    assert abs(angle[bright].max() - half) <= pixel_angle
    assert (angle[~bright & np.isfinite(angle)] >= half - pixel_angle).all()


def test_diffuse_is_view_independent_and_specular_is_not():
    """A camera looking straight down sees a regular grid of points; moving it 16 grid steps
    sideways makes pixel (j, i) see the point pixel (j, i + 16) saw, from another direction."""
    def shot(x, ks):
        cam = {"eye": [x, 4.0, 0.0], "target": [x, 0.0, 0.0], "up": [0, 0, -1], "fov": 90.0}
        sc = make_scene([dict(PLANE, material={"kd": 0.6, "ka": 0.0, "ks": ks, "p": 20.0})],
                        lights=[point((0.7, 1.5, -0.4), (5.0,) * 3)], camera=cam,
                        film={"width": 64, "height": 64}, render={"spp": 1})
        return pipeline.render(sc).rgb
    a, b = shot(0.0, 0.0), shot(2.0, 0.0)          # grid step 2 h tan(45) / 64 = 0.125: 2.0 is 16 steps
    np.testing.assert_allclose(b[:, :48], a[:, 16:], rtol=1e-5)      # float32 rounding of two cameras
    a, b = shot(0.0, 0.5), shot(2.0, 0.5)
    assert np.abs(b[:, :48] - a[:, 16:]).max() > 1e-2   # the same comparison sees the highlight move


def test_shading_frequencies_on_a_coarse_sphere():
    """Flat: one value per face. Gouraud misses a highlight centred in a face; Phong catches it."""
    mesh = geometry.builtin(make_scene([{"shape": "sphere", "subdivisions": 1}]).objects[0])
    tri = mesh.positions[mesh.faces[0]]
    c = tri.mean(0) / np.linalg.norm(tri.mean(0))                 # direction of face 0's centre
    eye = 4 * c
    up = [0, 1, 0] if abs(c[1]) < 0.9 else [1, 0, 0]
    res = {}
    for f in ("flat", "gouraud", "phong"):
        sc = make_scene([{"shape": "sphere", "subdivisions": 1, "shading": f,
                          "material": {"kd": 0.0, "ka": 0.0, "ks": 1.0, "p": 100.0}}],
                        lights=[{"type": "directional", "direction": list(-c), "irradiance": [1, 1, 1]}],
                        camera={"eye": list(eye), "target": [0, 0, 0], "up": up, "fov": 30.0},
                        film={"width": 96, "height": 96}, render={"spp": 1})
        res[f] = pipeline.render(sc, aovs=("triangle",))
    phong, gouraud, flat = (res[k].rgb[..., 0] for k in ("phong", "gouraud", "flat"))
    assert phong.max() > 0.95
    assert gouraud.max() < 0.1 * phong.max()
    ids = res["flat"].aovs["triangle"][..., 0]
    for t in np.unique(ids[ids > 0]):
        vals = flat[ids == t]
        assert vals.max() == vals.min(), f"face {t} is not one value"
    assert len(np.unique(flat[ids > 0])) > 5
    # every frequency sees the same silhouette
    np.testing.assert_array_equal(res["flat"].alpha, res["phong"].alpha)


def test_simulating_only_the_diffuse_term_traces_fewer_operations_for_the_same_image(monkeypatch):
    """Materials as arrays, not constants Dr.Jit could fold away itself: what is saved is the
    pipeline's own doing."""
    monkeypatch.setattr(fragment.Shading, "constants", False)
    def scene(ks):
        return make_scene([{"shape": "sphere", "subdivisions": 3, "material": {"kd": 0.5, "ks": ks}},
                           {"shape": "sphere", "subdivisions": 2, "translate": [1.5, 0, -1],
                            "material": {"kd": 0.3, "ks": ks}}],
                          lights=[point((1, 2, 3))], film={"width": 32, "height": 32})
    diffuse, specular = scene(0.0), scene(0.5)
    for sc in (diffuse, specular):
        pipeline.render(sc)                              # warm the kernel cache
    pruned = pipeline.render(diffuse)
    full = pipeline.render(diffuse, prune=False)         # the same scene, every term traced
    with_ks = pipeline.render(specular)
    np.testing.assert_array_equal(pruned.rgb, full.rgb)
    assert pruned.stats["operations"] < full.stats["operations"] - 20
    assert pruned.stats["operations"] < with_ks.stats["operations"] - 20


def test_shared_material_values_skip_the_gather_and_give_the_table_s_image(monkeypatch):
    """Values every object shares are one kernel parameter each (no gather per fragment), and a shared
    p is compiled in (an integral one a power by repeated squaring): the same image as gathering them
    from the material table, to float32 rounding, in fewer operations. A value the objects do not share (k_d) is still gathered:
    taken as shared, the second object would show the first one's k_d."""
    def scene(p):
        return make_scene([{"shape": "sphere", "subdivisions": 3, "material": {"kd": 0.5, "ks": 0.5, "p": p}},
                           {"shape": "sphere", "subdivisions": 2, "translate": [1.5, 0, -1],
                            "material": {"kd": 0.3, "ks": 0.5, "p": p}}],
                          lights=[point((1, 2, 3))], film={"width": 48, "height": 48})
    for p in (64.0, 20.5):
        sc = scene(p)
        pipeline.render(sc)
        const = pipeline.render(sc)
        monkeypatch.setattr(fragment.Shading, "constants", False)
        pipeline.render(sc)
        table = pipeline.render(sc)
        monkeypatch.setattr(fragment.Shading, "constants", True)
        assert const.rgb.max() > 0.2
        np.testing.assert_allclose(const.rgb, table.rgb, rtol=2e-5, atol=1e-7)
        assert const.stats["operations"] < table.stats["operations"]


def test_kernel_stats_off_renders_the_same_image_and_keeps_no_history():
    """Timing loops turn Dr.Jit's kernel history off: the same image, no kernel counts, and no
    history left to grow frame after frame."""
    import drjit as dr
    sc = make_scene([{"shape": "sphere", "subdivisions": 2, "material": {"kd": 0.5, "ks": 0.5}}],
                    lights=[point((1, 2, 3))], film={"width": 24, "height": 24})
    on = pipeline.render(sc)
    off = pipeline.render(sc, kernel_stats=False)
    np.testing.assert_array_equal(on.rgb, off.rgb)
    assert on.stats["kernels"] > 0 and "kernels" not in off.stats
    pipeline.render(sc, kernel_stats=False)
    assert dr.kernel_history() == []


def test_a_new_light_type_is_one_class(monkeypatch):
    """A light type is its class in raster/lights.py: registered there, the scene file takes it,
    the shader lights with it, raster info lists it, and it reaches Mitsuba and the GL peer. Here a
    'sky' light, directional from straight above, must light a plane as that directional light does."""
    import dataclasses as dc
    from raster import effects, lights
    from raster.schema import color, string

    @dc.dataclass
    class SkyLight(lights.Light):
        irradiance: tuple = (1.0, 1.0, 1.0)
        type: str = "sky"
        KEYS = {"type": ("sky", string), "irradiance": ((1.0, 1.0, 1.0), color)}     # (not a field)

        def incident(self, frag, origin):
            V = type(frag.position)
            return V(0.0, 1.0, 0.0), V(*self.irradiance), 0.0

        def mitsuba(self, scale):
            return {"type": "directional", "direction": [0.0, -1.0, 0.0],
                    "irradiance": {"type": "rgb", "value": [scale * x for x in self.irradiance]}}

        def glsl(self):
            return "vec3 l = vec3(0.0, 1.0, 0.0); vec3 E = vec3(2.0);"

    monkeypatch.setitem(lights.TYPES, "sky", SkyLight)
    objects = [{"shape": "plane", "size": 4.0, "material": {"kd": 0.5, "ks": 0.2, "p": 8.0}}]
    sky = make_scene(objects, lights=[{"type": "sky", "irradiance": [2.0, 2.0, 2.0]}], film={"width": 24, "height": 24})
    sun = make_scene(objects, lights=[{"type": "directional", "direction": [0.0, -1.0, 0.0],
                                       "irradiance": [2.0, 2.0, 2.0]}], film={"width": 24, "height": 24})
    a, b = pipeline.render(sky), pipeline.render(sun)
    assert a.rgb.max() > 0.5
    np.testing.assert_allclose(a.rgb, b.rgb, rtol=1e-6)
    fx = effects.analyse(sky)
    assert fx["sky lights"].on and fx["directional lights"].on is False
    from bench import llvmpipe
    assert sky.lights[0].mitsuba(1.0)["type"] == "directional"
    assert "vec3 E = vec3(2.0);" in llvmpipe.fragment_source(sky, False, True, False)
