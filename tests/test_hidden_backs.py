"""Back faces hidden by a closed mesh's own front faces (raster.geometry.hidden_back_faces): the render
drops them before coverage. The oracle is the render that keeps them: the same image, bit for bit,
with fewer triangles; and where a condition of the proof fails (the eye inside, the near plane cutting
the mesh, a mesh that is open or inside out), nothing is dropped."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from raster import backend, geometry, pipeline
from conftest import CANON, canon_scene, make_scene

pytestmark = pytest.mark.usefixtures("each_backend")   # on llvm, and on cuda where there is a GPU

N = 48
SPHERE = {"shape": "sphere", "subdivisions": 3, "translate": [0.1, -0.05, -3.0], "material": {"ks": 0.5}}
LIGHTS = [{"type": "point", "position": [2, 2, 2]}, {"type": "ambient"}]


def scene(objects, camera=None, **render):
    return make_scene(objects, lights=LIGHTS, camera=camera or dict(CANON), film={"width": N, "height": N},
                      render={"spp": 1, **render})


def drawn(sc) -> int:
    """How many triangles reach coverage."""
    T = backend.get(sc.render.backend, sc.render.precision)
    return len(pipeline.geometry_stages(T, sc, [geometry.object_mesh(o) for o in sc.objects])[1])


def both(sc):
    """(image, triangles drawn) with hidden back faces skipped, and with every back face drawn."""
    out = []
    for skip in (True, False):
        geometry.SKIP_HIDDEN_BACKS = skip
        try:
            out.append((pipeline.render(sc, aovs=("normal", "triangle")), drawn(sc)))
        finally:
            geometry.SKIP_HIDDEN_BACKS = True
    return out


def same_image(a, b):
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.alpha, b.alpha)
    np.testing.assert_array_equal(a.z, b.z)
    for k in a.aovs:
        np.testing.assert_array_equal(a.aovs[k], b.aovs[k])


def box_mesh(inside_out=False):
    m = geometry.object_mesh(dataclasses.replace(make_scene([{"shape": "cube"}]).objects[0]))
    f = m.faces[:, ::-1] if inside_out else m.faces
    return geometry._shared(geometry.from_arrays(m.positions, f, m.normals, m.uv))


def test_closed_meshes_are_told_from_open_and_inside_out_ones():
    sphere = geometry.object_mesh(make_scene([SPHERE]).objects[0])
    assert geometry.closed(sphere)
    assert geometry.closed(box_mesh())                                        # split UV seams, welded
    assert not geometry.closed(geometry.object_mesh(make_scene([{"shape": "plane"}]).objects[0]))
    assert not geometry.closed(box_mesh(inside_out=True))
    # a second piece: closed; one of the two inside out (the total volume still positive): not closed
    p, f = sphere.positions, sphere.faces
    mesh = lambda pos, faces: geometry._shared(geometry.from_arrays(pos, faces))
    assert geometry.closed(mesh(np.concatenate([p, 0.5 * p + 5]), np.concatenate([f, f + len(p)])))
    assert not geometry.closed(mesh(np.concatenate([p, 0.5 * p + 5]), np.concatenate([f, f[:, ::-1] + len(p)])))
    assert not geometry.closed(mesh(p, f[1:]))                                 # one face gone: open
    assert not geometry.closed(mesh(p, np.concatenate([f, f[:1]])))            # one face twice


@pytest.mark.parametrize("render", [{}, {"spp": 4}, {"coverage_samples": 16}, {"spp": 4, "shading_rate": "pixel"},
                                    {"precision": "double"}])
def test_a_closed_mesh_seen_from_outside_renders_the_same_with_half_its_triangles(render):
    (skipped, n_skip), (kept, n_all) = both(scene([SPHERE], **render))
    same_image(skipped, kept)
    assert skipped.alpha.sum() > 0.05 * N * N
    assert n_skip < 0.6 * n_all                     # the back half gone (in the view's frustum)


def test_an_open_mesh_beside_a_closed_one_keeps_its_back_faces():
    # the plane faces away from the eye: drawn (no culling in the scene), while the sphere's backs go
    plane = {"shape": "plane", "size": 40.0, "rotate": [-90.0, 0.0, 0.0], "translate": [0.0, 0.0, -6.0]}
    sc = scene([SPHERE, plane])
    (skipped, n_skip), (kept, n_all) = both(sc)
    same_image(skipped, kept)
    assert geometry.hidden_back_faces(sc, [geometry.object_mesh(o) for o in sc.objects]) == [True, False]
    assert (skipped.alpha == 1).all() and n_skip < n_all


@pytest.mark.parametrize("case", ["eye inside", "near plane cuts it", "inside out", "vertex shader"])
def test_where_the_proof_fails_nothing_is_dropped(case, tmp_path):
    cam, obj, extra = dict(CANON), dict(SPHERE), {}
    if case == "eye inside":            # a big sphere around the eye: every face a back face, all seen
        obj.update(translate=[0.0, 0.0, 0.0], radius=3.0)
    elif case == "near plane cuts it":  # the eye outside the sphere's box, its near plane inside the sphere
        obj.update(translate=[0.0, 0.0, -1.05])
    elif case == "inside out":
        obj = {"data": box_mesh(inside_out=True), "translate": [0.0, 0.0, -3.0]}
    else:
        (tmp_path / "progs.py").write_text("def same(v):\n    return v\n")
        extra = {"vertex_shader": "progs:same"}
    sc = scene([obj], cam, **extra)
    if case == "vertex shader":
        sc = dataclasses.replace(sc, path=tmp_path / "scene.toml")
    meshes = [geometry.object_mesh(o) for o in sc.objects]
    assert geometry.hidden_back_faces(sc, meshes) == [False]
    (skipped, n_skip), (kept, n_all) = both(sc)
    same_image(skipped, kept)
    assert n_skip == n_all and skipped.alpha.sum() > 0
