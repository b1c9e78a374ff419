"""`raster suite`: the checks exported for other renderers, and those renderers judged.

The oracles: the exports agree with the scene's own arrays (trimesh reads the glTF and the OBJ back);
a correct OpenGL renderer (examples/gl_renderer.py) passes reading any of the three formats, and so
does Mitsuba at moderate spp; each classic shading mistake planted in the GL renderer fails exactly
the checks whose physics it breaks, a set derived here from the scenes themselves (k_s > 0, a point
light, lighting that is not affine over a triangle), not from the suite's answers.
"""
from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from raster import geometry, image, texture, vertex
from references import export, store, suite, validate

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
GL = f"{PY} {ROOT / 'examples' / 'gl_renderer.py'}"
MITSUBA = f"{PY} {ROOT / 'examples' / 'mitsuba_renderer.py'}"
CHECKS = {p.stem: p for p in store.check_scenes()}


def scene(name):
    return validate.check_scene(CHECKS[name])


def needs_gl():
    pytest.importorskip("moderngl")
    from bench.llvmpipe import LLVMpipe
    try:
        LLVMpipe()
    except Exception as e:      # no EGL here: the GL renderer cannot run
        pytest.skip(f"no OpenGL context: {e}")


def failing(outcomes) -> set:
    return {o.name for o in outcomes if not o.passed}


# --------------------------------------------------------------------------- the exports
def _glb_tree(path: Path) -> dict:
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + n])


@pytest.mark.parametrize("name", ["spot", "falloff_angle", "cosine_30"])
def test_every_format_holds_the_scenes_own_triangles_camera_and_lights(name, tmp_path):
    sc = scene(name)
    files = export.export(sc, tmp_path)
    obj = sc.objects[0]
    m = geometry.object_mesh(obj)
    pos, nrm = vertex.to_world(geometry.model_matrix(obj), m.positions, m.normals)
    d = json.loads(files["json"].read_text())
    o = d["objects"][0]
    assert np.allclose(o["positions"], pos, atol=1e-9) and np.array_equal(o["triangles"], m.faces)
    assert np.allclose(o["normals"], nrm, atol=1e-9)
    # the matrices project a vertex where raster's own vertex stage does
    W, H = sc.film.width, sc.film.height
    clip = np.asarray(d["camera"]["projection"]) @ np.asarray(d["camera"]["view"]) @ np.append(pos[0], 1.0)
    ours = vertex.perspective(sc.camera.fov, W / H, sc.camera.near, sc.camera.far) @ \
        vertex.look_at(sc.camera.eye, sc.camera.target, sc.camera.up) @ np.append(pos[0], 1.0)
    assert np.allclose(clip, ours, rtol=1e-12)
    import trimesh
    g = trimesh.load(files["gltf"], process=False).geometry["object0"]
    assert np.allclose(g.vertices, pos, atol=1e-6) and np.allclose(g.vertex_normals, nrm, atol=1e-6)
    tree = _glb_tree(files["gltf"])
    cam_node = next(n for n in tree["nodes"] if "camera" in n)
    to_world = np.asarray(cam_node["matrix"]).reshape(4, 4).T
    assert np.allclose(to_world[:3, 3], sc.camera.eye)
    assert np.isclose(tree["cameras"][0]["perspective"]["yfov"], np.radians(sc.camera.fov))
    bp = tree["materials"][0]["extras"]["blinn_phong"]
    assert bp["ks"] == list(obj.material.ks) and bp["p"] == obj.material.p and bp["ka"] == list(obj.material.ka)
    lights = tree["extensions"]["KHR_lights_punctual"]["lights"]
    direct = [l for l in sc.lights if l.direct]
    assert len(lights) == len(direct)
    for gl_light, node in zip(lights, [n for n in tree["nodes"] if "extensions" in n]):
        l = direct[lights.index(gl_light)]
        value = l.intensity if l.type == "point" else l.irradiance
        assert np.allclose(np.asarray(gl_light["color"]) * gl_light["intensity"], value)
        if l.type == "point":
            assert np.allclose(node["translation"], l.position)
        else:        # the node's rotation turns glTF's -z into the light's direction of travel
            x, y, z, w = node["rotation"]
            R = trimesh.transformations.quaternion_matrix([w, x, y, z])[:3, :3]
            assert np.allclose(R @ [0, 0, -1], np.asarray(l.direction) / np.linalg.norm(l.direction))
    ob = trimesh.load(files["obj"], process=False)
    ob = ob.geometry["object0"] if hasattr(ob, "geometry") else ob
    assert np.allclose(ob.vertices, pos, atol=1e-8) and np.allclose(ob.vertex_normals, nrm, atol=1e-8)
    mtl = {ln.split()[0]: ln.split()[1:] for ln in (tmp_path / f"{name}.mtl").read_text().splitlines()
           if ln and not ln.startswith("#")}
    assert float(mtl["Ns"][0]) == obj.material.p
    assert [float(x) for x in mtl["Ks"]] == list(obj.material.ks) and [float(x) for x in mtl["Ka"]] == list(obj.material.ka)
    header = {ln.split(" ", 3)[2]: json.loads(ln.split(" ", 3)[3]) for ln in files["obj"].read_text().splitlines()
              if ln.startswith("# raster ")}
    assert header["camera"] == d["camera"] and header["lights"] == d["lights"]
    if obj.material.texture is not None:
        # the UVs: v as raster reads it in JSON and OBJ, 1 - v (glTF's top-left origin) in the .glb
        assert np.allclose(o["uv"], m.uv, atol=1e-9) and np.allclose(ob.visual.uv, m.uv, atol=1e-8)
        acc = tree["accessors"][tree["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"]]
        raw = _accessor(files["gltf"], tree, acc)
        assert np.allclose(raw[:, 1], 1 - m.uv[:, 1], atol=1e-6)
        texels = np.asarray(g.visual.material.baseColorTexture.convert("RGB"))
        assert np.array_equal(texels, image.read(obj.material.texture)[0][..., :3].__mul__(255).round().astype("u1"))
        assert np.array_equal(texture.read_linear(tmp_path / o["material"]["kd_texture"]["file"], "t"),
                              texture.read_linear(obj.material.texture, "t"))


def _accessor(path: Path, tree: dict, acc: dict) -> np.ndarray:
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    binary = data[20 + n + 8:]
    view = tree["bufferViews"][acc["bufferView"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    k = {"VEC2": 2, "VEC3": 3}[acc["type"]]
    return np.frombuffer(binary[start:start + acc["count"] * k * 4], "<f4").reshape(-1, k)


def test_export_refuses_to_overwrite_and_names_a_bad_format(tmp_path, capsys):
    assert main(["suite", "export", str(tmp_path), str(CHECKS["cosine_00"])]) == 0
    before = (tmp_path / "cosine_00.json").read_bytes()
    assert main(["suite", "export", str(tmp_path), str(CHECKS["cosine_00"])]) == 2
    err = capsys.readouterr().err
    assert "exist" in err and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "cosine_00.json").read_bytes() == before
    assert main(["suite", "export", str(tmp_path), "--format", "fbx"]) == 2
    assert "fbx" in capsys.readouterr().err
    assert main(["suite", "export", str(tmp_path), str(CHECKS["cosine_00"]), "--overwrite", "--format", "obj"]) == 0


# --------------------------------------------------------------------------- real renderers
@pytest.mark.slow
@pytest.mark.parametrize("fmt", export.FORMATS)
def test_an_opengl_renderer_passes_every_check_from_any_format(fmt, tmp_path):
    needs_gl()
    out = suite.run(f"{GL} {{scene}} {{out}}", folder=tmp_path, fmt=fmt)
    assert len(out) == len(CHECKS) and failing(out) == set(), [o.note for o in out if not o.passed]
    judged = {o.name: {r.metric for r in o.rows if r.passed is not None} for o in out}
    bands = {n for n in CHECKS if scene(n).check.get("bands")}
    assert bands == {"horizon"}
    # something was judged in each: its pixels, or (a mip-mapped texture) its bands' means
    assert all(("pixels: max |z|" in m) != (n in bands) for n, m in judged.items())
    assert all(any(x.startswith("band 3 mean") for x in judged[n]) for n in bands)
    assert all(any(m.startswith("highlight peak") for m in judged[n]) for n in judged if n.startswith("highlight"))


@pytest.mark.slow
def test_mitsuba_at_64_spp_passes_every_check(tmp_path):
    """Every check Mitsuba can render: it shades per sample (phong), not flat or Gouraud."""
    phong = [p for n, p in CHECKS.items() if all(scene(n).shading_of(o) == "phong" for o in scene(n).objects)]
    assert len(phong) < len(CHECKS)
    out = suite.run(f"{MITSUBA} --spp 64 {{scene}} {{out}}", phong, folder=tmp_path)
    assert failing(out) == set(), [o.note for o in out if not o.passed]
    assert all(next(r.value for r in o.rows if r.metric.startswith("samples per pixel")) == 64 for o in out)


def _has_point(sc):
    return any(l.type == "point" for l in sc.lights)


def _one_normal(o):
    """A surface shaded with one normal everywhere (a plane, or a mesh whose vertex normals agree)."""
    n = np.asarray(geometry.object_mesh(o).normals, np.float64)
    return o.shape == "plane" or bool(np.all(n @ n[0] > 1 - 1e-9))


# Which checks each mistake must fail, from the scenes' physics alone
EXPECTED = {
    # the reflection vector changes the lobe wherever there is one
    "reflect": lambda sc: any(max(o.material.ks) > 0 for o in sc.objects),
    # 1/r^2 matters wherever a point light is
    "no-falloff": _has_point,
    # per-vertex shading is exact only where the lighting is affine over each triangle: a plane
    # (one normal) under directional light (one l, one E); a point light or a curved surface breaks it;
    # it changes only what the scene shades per sample (phong)
    "gouraud": lambda sc: (_has_point(sc) or not all(_one_normal(o) for o in sc.objects))
    and any(sc.shading_of(o) == "phong" for o in sc.objects),
}


@pytest.mark.slow
@pytest.mark.parametrize("bug", sorted(EXPECTED))
def test_each_planted_mistake_fails_exactly_the_checks_that_should_catch_it(bug, tmp_path):
    needs_gl()
    should = {n for n in CHECKS if EXPECTED[bug](scene(n))}
    assert should and should != set(CHECKS)          # the oracle separates the checks
    out = suite.run(f"{GL} --bug {bug} {{scene}} {{out}}", folder=tmp_path)
    assert failing(out) == should


def test_llvmpipes_own_srgb_decoding_fails_the_checks_with_mid_tone_texels(tmp_path):
    """GL_SRGB8 on llvmpipe decodes up to 2.5% off the sRGB curve; the checkerboard's texels are 0
    and 255, which decode exactly, Spot's and the magnified mosaic's are mid-tones."""
    needs_gl()
    names = ["checkerboard", "spot", "magnify"]
    mid = {n for n in names if not np.isin(np.unique(image.read(scene(n).objects[0].material.texture)[0][..., :3]
                                                     * 255).round(), (0, 255)).all()}
    assert mid == {"spot", "magnify"}
    out = suite.run(f"{GL} --gl-srgb {{scene}} {{out}}", [CHECKS[n] for n in names], folder=tmp_path)
    assert failing(out) == mid


@pytest.mark.parametrize("fmt", ["png", "pfm"])
def test_png_and_pfm_outputs_are_read_in_their_own_conventions(fmt, tmp_path):
    """PNG as 8-bit sRGB with its rounding allowed, PFM with its rows bottom to top."""
    needs_gl()
    names = ["falloff_angle", "spot"]
    out = suite.run(f"{GL} {{scene}} {{out}}", [CHECKS[n] for n in names], folder=tmp_path, output_format=fmt)
    assert failing(out) == set(), [o.note for o in out]
    if fmt == "pfm":             # the same image with its rows the wrong way up fails
        flip = tmp_path / "flip.py"
        # OpenImageIO's reader keeps the file's row order unless told, its writer reverses it: the
        # rows read plainly and written back come out top to bottom, against the format
        flip.write_text("import sys, OpenImageIO as oiio, numpy as np\n"
                        "b = oiio.ImageBuf(sys.argv[1]); px = np.asarray(b.get_pixels(oiio.FLOAT))\n"
                        "o = oiio.ImageOutput.create(sys.argv[2]); o.open(sys.argv[2], b.spec())\n"
                        "o.write_image(np.ascontiguousarray(px)); o.close()\n")
        src = tmp_path / "images" / "falloff_angle.pfm"
        r = suite.render(f"{PY} {flip} {src} {{out}} # {{scene}}", tmp_path / "x.json",
                         tmp_path / "flipped.pfm", 60)
        o = suite.judge(scene("falloff_angle"), r, store.reference(CHECKS["falloff_angle"], scene("falloff_angle"),
                                                                    store.Store()), 16)
        assert not o.passed


def test_a_renderer_without_antialiasing_is_judged_at_interior_pixels_and_its_edges_apart(tmp_path):
    needs_gl()
    names = ["checkerboard", "highlight_p100"]
    out = suite.run(f"{GL} --supersample 1 {{scene}} {{out}}", [CHECKS[n] for n in names], folder=tmp_path)
    assert failing(out) == set()
    rows = {r.metric: r for o in out for r in o.rows}
    assert rows["samples per pixel judged (image)"].value == 1
    assert rows["edges past 0.05 x peak [edges: reported apart]"].passed is None
    # under --judge-edges the limit knows m: judged as the one sample it says it took, its edges are
    # one sample's noise; the same image said to hold 16 samples fails, its texel boundaries unresolved
    judged = suite.run(f"{GL} --supersample 1 {{scene}} {{out}}", [CHECKS["checkerboard"]], folder=tmp_path,
                       judge_edges=True)
    assert failing(judged) == set()
    image_1spp = suite.read_image(tmp_path / "images" / "checkerboard.exr")
    ref = store.reference(CHECKS["checkerboard"], scene("checkerboard"), store.Store())
    as_16 = suite.judge(scene("checkerboard"), image_1spp, ref, 16, judge_edges=True)
    assert not as_16.passed and any(r.metric.startswith("edges") and r.passed is False for r in as_16.rows)


def test_the_power_row_is_the_gain_at_which_the_check_starts_failing(tmp_path):
    needs_gl()
    o = suite.run(f"{GL} {{scene}} {{out}}", [CHECKS["falloff_above"]], folder=tmp_path, power=True)[0]
    up = next(r.value for r in o.rows if r.metric.endswith("1 + e"))
    assert 1e-5 < up < 1e-2
    r = suite.read_image(tmp_path / "images" / "falloff_above.exr")
    ref = store.reference(CHECKS["falloff_above"], scene("falloff_above"), store.Store())
    import dataclasses
    for g, passes in ((1 + 0.8 * up, True), (1 + 1.25 * up, False)):
        assert suite.judge(scene("falloff_above"), dataclasses.replace(r, rgb=r.rgb * g), ref, 16).passed == passes


# --------------------------------------------------------------------------- failures of the renderer
def test_a_crash_a_timeout_a_missing_or_wrong_sized_image_fail_that_check_only(tmp_path):
    paths = [CHECKS["cosine_00"]]
    cases = {"false {scene} {out}": "exit code 1",
             "sleep 30; echo {scene} {out}": "timed out",
             "true {scene} {out}": "wrote no image",
             f"cp {ROOT / 'docs' / 'images' / 'spot.png'} {{out}} # {{scene}}": "the film"}
    for cmd, why in cases.items():
        fmt = "png" if cmd.startswith("cp") else "exr"
        o = suite.run(cmd, paths, folder=tmp_path, timeout=1.0, output_format=fmt)[0]
        assert not o.passed and why in o.note, (cmd, o.note)


def test_cli_exit_codes_and_a_command_without_its_placeholders(tmp_path, capsys):
    args = ["suite", "run", str(CHECKS["cosine_00"]), "--report", str(tmp_path / "r")]
    assert main(args + ["--renderer", "my_renderer {scene}"]) == 2
    err = capsys.readouterr().err
    assert "{out}" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "r").exists()
    assert main(args + ["--renderer", "false {scene} {out}"]) == 1
    assert (tmp_path / "r" / "index.html").is_file()
    capsys.readouterr()
    assert main(args + ["--renderer", f"{MITSUBA} --spp 16 {{scene}} {{out}}", "--json", str(tmp_path / "j.json")]) == 0
    rows = json.loads((tmp_path / "j.json").read_text())["rows"]
    assert any(r["metric"] == "pixels: max |z|" and r["verdict"] == "pass" for r in rows)


# --------------------------------------------------------------------------- the pytest entry point
def test_the_pytest_plugin_runs_one_test_per_check(tmp_path):
    base = [PY, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--pyargs", "references.conformance",
            "--raster-check", "cosine_00", "--raster-check", "spot", "--raster-report", str(tmp_path)]
    p = subprocess.run(base + ["--raster-renderer", f"{MITSUBA} --spp 16 {{scene}} {{out}}"], cwd=tmp_path,
                       capture_output=True, text=True)
    assert p.returncode == 0 and "2 passed" in p.stdout, p.stdout + p.stderr
    p = subprocess.run(base, cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode == 0 and "2 skipped" in p.stdout, p.stdout + p.stderr
    p = subprocess.run(base + ["--raster-renderer", "false {scene} {out}"], cwd=tmp_path, capture_output=True,
                       text=True)
    assert p.returncode == 1 and "2 failed" in p.stdout and "exit code 1" in p.stdout, p.stdout
    p = subprocess.run(base + ["--raster-check", "nope"], cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode != 0 and "nope" in (p.stdout + p.stderr)


def test_srgb8_takes_a_channel_slice_of_any_layout():
    """The report's PNGs: a non-contiguous view (a channel selection of a wider image) once came out
    as an error printed at exit and an uninitialized image."""
    rng = np.random.default_rng(1)
    wide = rng.random((8, 8, 14))
    view = np.asfortranarray(wide)[..., [0, 1, 2]]
    assert np.array_equal(image.srgb8(view), image.srgb8(np.ascontiguousarray(view)))


@pytest.mark.parametrize("name", ["occlusion", "lights"])
def test_the_gl_example_reads_each_object_of_an_obj_export_with_its_own_material(name, tmp_path):
    """trimesh names a multi-object OBJ's geometries in its own order (object0 held the last object):
    the example must match each to its usemtl, so its triangles and material equal the JSON's."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("gl_renderer", ROOT / "examples" / "gl_renderer.py")
    gl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gl)
    files = export.export(scene(name), tmp_path, ("json", "obj"))
    js, ob = gl.load(files["json"]), gl.load(files["obj"])
    assert len(js["objects"]) == len(ob["objects"]) == len(scene(name).objects) > 1
    for a, b in zip(js["objects"], ob["objects"]):
        ta = np.asarray(a["positions"])[np.asarray(a["triangles"])]
        tb = np.asarray(b["positions"])[np.asarray(b["triangles"])]
        assert ta.shape == tb.shape and np.allclose(np.sort(ta.mean(1), 0), np.sort(tb.mean(1), 0), atol=1e-6)
        assert np.allclose(a["material"]["kd"], b["material"]["kd"]) and np.allclose(a["material"]["ka"],
                                                                                      b["material"]["ka"])


@pytest.mark.parametrize("missing, hint", [("moderngl", "needs moderngl and Mesa's EGL: bash setup.sh --bench"),
                                           ("OpenImageIO", "run it as '.venv/bin/python examples/gl_renderer.py'")])
def test_an_adapter_missing_a_dependency_is_one_hint_before_any_check(missing, hint, tmp_path, capsys):
    """The GL adapter in an environment without moderngl (or without the project's packages: the
    system python): it exits 69 with one line naming the set-up step, and suite run stops at its first
    check with that line and exit 2, judging nothing (no FAIL rows, no report)."""
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / f"{missing}.py").write_text(f"raise ImportError({'No module named ' + missing!r})\n")
    renderer = f"PYTHONPATH={fake} {GL} {{scene}} {{out}}"
    code = main(["suite", "run", "--renderer", renderer, "--report", str(tmp_path / "r")])
    out = capsys.readouterr()
    assert code == 2, out.out[:1500]
    lines = [l for l in out.err.splitlines() if l.strip() and not l.startswith("checks")]   # (the bar's label)
    assert len(lines) == 1 and "the renderer cannot run here" in lines[0] and hint in lines[0], out.err
    assert "FAIL" not in out.out and not (tmp_path / "r" / "index.html").exists()
    assert len(list((tmp_path / "r" / "scenes").glob("*"))) <= 2          # the first check's export only
