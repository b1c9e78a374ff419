"""Vertex shaders and custom per-vertex attributes, against invariances and the pipeline's own
exact paths: a vertex shader that translates is the object's translate, one that sets a sphere's
normals to its radial direction is the analytic normals, and an attribute equal to a coordinate
interpolates to the surface point's coordinate."""
from __future__ import annotations

import numpy as np
import pytest

import raster
from cli.main import main
from raster.errors import RasterError

LIGHTS = [{"type": "point", "position": [2.0, 3.0, 2.0], "intensity": [10.0, 10.0, 10.0]},
          {"type": "ambient", "intensity": [0.05, 0.05, 0.05]}]

SHADERS = '''
import drjit as dr

def shift(v):
    v.position = v.position + type(v.position)(0.25, -0.1, 0.3)
    return v

def radial(v):
    v.normal = v.position                  # the sphere is at the origin: normalized after the shader
    return v

def height(v):
    v.attributes["height"] = v.position.y
    return v

def wobble(v):
    v.position = v.position + v.normal * (0.05 * dr.sin(8.0 * v.position.y + 3.0 * v.time))
    return v

def not_a_vertex(v):
    return 3

def show_temp(frag, mat, lights):
    t = frag.attributes["temp"]
    return type(frag.position)(t, t, t)

def show_height(frag, mat, lights):
    t = frag.attributes["height"]
    return type(frag.position)(t, t, t)
'''


def scene(tmp_path, objects, render=None):
    (tmp_path / "progs.py").write_text(SHADERS)
    return raster.load_scene({"camera": {"eye": [0.5, 1.5, 3.5], "fov": 40.0}, "film": {"width": 48, "height": 40},
                              "render": {"spp": 1, **(render or {})}, "lights": LIGHTS, "objects": objects},
                             base=tmp_path)


SPHERE = {"shape": "sphere", "subdivisions": 3, "material": {"kd": 0.6, "ks": 0.3, "p": 20.0}}


def test_a_translating_vertex_shader_is_the_object_s_translate(tmp_path):
    shifted = raster.render(scene(tmp_path, [SPHERE], {"vertex_shader": "progs:shift"}))
    moved = raster.render(scene(tmp_path, [{**SPHERE, "translate": [0.25, -0.1, 0.3]}]))
    assert shifted.alpha.sum() > 200
    np.testing.assert_array_equal(shifted.alpha, moved.alpha)
    np.testing.assert_allclose(shifted.rgb, moved.rgb, rtol=1e-5, atol=1e-6)
    unshifted = raster.render(scene(tmp_path, [SPHERE]))
    assert np.abs(unshifted.rgb - moved.rgb).max() > 0.05          # and the shift shows


def test_a_vertex_shader_s_normals_are_used_and_renormalized(tmp_path):
    """Radial normals set by the shader (length 1 only after re-normalization) shade as the
    sphere's analytic normals do."""
    radial = raster.render(scene(tmp_path, [SPHERE], {"vertex_shader": "progs:radial"}))
    analytic = raster.render(scene(tmp_path, [{**SPHERE, "normals": "analytic"}]))
    np.testing.assert_allclose(radial.rgb, analytic.rgb, rtol=1e-5, atol=1e-6)
    average = raster.render(scene(tmp_path, [SPHERE]))
    assert np.abs(average.rgb - analytic.rgb).max() > 1e-3        # the normals mode matters at this size


def test_a_custom_attribute_interpolates_perspective_correctly(tmp_path):
    """An attribute equal to each vertex's x, interpolated, is the surface point's x (the position AOV,
    which comes from the camera ray, not from the attribute)."""
    plane = {"shape": "plane", "size": 3.0, "segments": 3, "rotate": [0.0, 25.0, 0.0]}
    from raster import geometry
    sc = scene(tmp_path, [plane])
    xs = geometry.object_mesh(sc.objects[0]).positions[:, 0]
    model = geometry.model_matrix(sc.objects[0])
    world_x = (model[:3, :3] @ geometry.object_mesh(sc.objects[0]).positions.T)[0] + model[0, 3]
    sc = scene(tmp_path, [{**plane, "attributes": {"temp": world_x}}], {"shader": "progs:show_temp"})
    img = raster.render(sc, aovs=("position",))
    on = img.alpha > 0
    assert on.sum() > 500 and len(xs) == 16
    np.testing.assert_allclose(img.rgb[..., 0][on], img.aovs["position"][..., 0][on], atol=2e-5)


def test_a_vertex_shader_can_add_an_attribute_and_the_fragment_shader_reads_it(tmp_path):
    for shading in ("phong", "gouraud"):
        sc = scene(tmp_path, [{**SPHERE, "shading": shading}], {"vertex_shader": "progs:height",
                                                                "shader": "progs:show_height"})
        img = raster.render(sc, aovs=("position",))
        on = img.alpha > 0
        # phong interpolates the attribute (as the position), gouraud interpolates the shaded vertex values
        tol = 2e-5 if shading == "phong" else 0.05
        np.testing.assert_allclose(img.rgb[..., 1][on], img.aovs["position"][..., 1][on], atol=tol)


def test_time_animates_the_vertex_shader(tmp_path):
    a = raster.render(scene(tmp_path, [SPHERE], {"vertex_shader": "progs:wobble", "time": 0.0}))
    b = raster.render(scene(tmp_path, [SPHERE], {"vertex_shader": "progs:wobble", "time": 0.5}))
    assert (a.alpha != b.alpha).sum() > 3                          # the silhouette moves with time


def test_bad_vertex_shaders_and_attributes_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(RasterError, match="returned int, not the Vertex"):
        raster.render(scene(tmp_path, [SPHERE], {"vertex_shader": "progs:not_a_vertex"}))
    with pytest.raises(RasterError, match="has no function 'nope'"):
        raster.render(scene(tmp_path, [SPHERE], {"vertex_shader": "progs:nope"}))
    with pytest.raises(RasterError, match=r"attributes.temp: 3 rows, but the mesh has \d+ vertices"):
        raster.render(scene(tmp_path, [{**SPHERE, "attributes": {"temp": [1.0, 2.0, 3.0]}}]))
    with pytest.raises(RasterError, match="k = 1 to 4"):
        scene(tmp_path, [{**SPHERE, "attributes": {"temp": np.zeros((642, 5))}}])
    with pytest.raises(RasterError, match="attribute file not found"):
        scene(tmp_path, [{**SPHERE, "attributes": {"temp": "missing.npy"}}])
    # from a scene file: exit 2, one line naming the file and the key
    np.save(tmp_path / "short.npy", np.zeros(5))
    (tmp_path / "s.toml").write_text('[[objects]]\nshape = "sphere"\n[objects.attributes]\ntemp = "short.npy"\n')
    assert main(["render", str(tmp_path / "s.toml"), "-o", str(tmp_path / "x.exr")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "s.toml: objects[0].attributes.temp: 5 rows" in err[0], err
    assert not (tmp_path / "x.exr").exists()


def test_the_reference_refuses_what_it_cannot_render(tmp_path):
    from references import validate
    (tmp_path / "progs.py").write_text(SHADERS)
    (tmp_path / "c.toml").write_text('[render]\nvertex_shader = "progs:shift"\n[reference]\n[check]\n'
                                     '[[objects]]\nshape = "sphere"\n')
    with pytest.raises(RasterError, match="cannot run a vertex shader"):
        validate.check_scene(tmp_path / "c.toml")


def test_info_lists_the_vertex_shader_and_the_attributes(tmp_path, capsys):
    (tmp_path / "progs.py").write_text(SHADERS)
    np.save(tmp_path / "t.npy", np.zeros(642))
    (tmp_path / "s.toml").write_text('[render]\nvertex_shader = "progs:wobble"\n[[objects]]\nshape = "sphere"\n'
                                     '[objects.attributes]\ntemp = "t.npy"\n')
    assert main(["info", str(tmp_path / "s.toml")]) == 0
    out = capsys.readouterr().out
    simulated = out.split("not simulated:")[0]
    assert "vertex shader" in simulated and "progs:wobble" in simulated
    assert "custom attributes" in simulated and "objects[0] (temp)" in simulated


def test_a_shader_module_is_imported_once_per_version_of_its_file(tmp_path):
    """Renders reuse the imported module; an edited file is imported again (its new code is used)."""
    import os
    sc = scene(tmp_path, [SPHERE], {"shader": "progs:show_temp"})
    (tmp_path / "progs.py").write_text("N = []\ndef grey(frag, mat, lights):\n    N.append(1)\n"
                                       "    return type(frag.position)(0.25, 0.25, 0.25)\n")
    sc.render.shader = "progs:grey"
    a = raster.render(sc)
    raster.render(sc)
    from raster import shade
    fn = shade.resolve_shader(sc)
    assert len(fn.__wrapped__.__globals__["N"]) == 2         # one module, run by both renders (fn: checked, shade.py)
    (tmp_path / "progs.py").write_text("def grey(frag, mat, lights):\n    return type(frag.position)(0.5, 0.5, 0.5)\n")
    st = (tmp_path / "progs.py").stat()
    os.utime(tmp_path / "progs.py", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = raster.render(sc)
    assert a.rgb.max() == pytest.approx(0.25) and b.rgb.max() == pytest.approx(0.5)
