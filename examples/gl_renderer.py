"""An OpenGL renderer of the suite's exported scenes, as a user would write one: an example adapter.

    raster suite run --renderer '.venv/bin/python examples/gl_renderer.py {scene} {out}'

It reads NAME.json, NAME.glb or NAME.obj (`raster suite export`, any one), draws it with moderngl (Mesa's llvmpipe on a machine
without a GPU) and writes a linear float EXR. Antialiasing by supersampling: the film is drawn
at k times its size and each pixel is the mean of its k x k samples, a box filter, written as
the EXR attribute raster:spp = k^2 so that the judge knows the sample count.

The shading is the lecture's Blinn-Phong at the exported frequency (phong: per fragment with the
interpolated, re-normalized normal; gouraud: per vertex; flat: per face, each corner lit at the
centroid with the face normal), with GL doing the perspective-correct
interpolation. The texture is decoded from sRGB to linear on the CPU, by the curve's formula, and
uploaded as float texels: Mesa llvmpipe's own decoding of a GL_SRGB8 texture is up to 2.5% off the sRGB
curve (0.7% at mid-grey, measured), which the suite's spot check catches (``--gl-srgb``).

``--bug`` plants one of three classic mistakes, to show what the suite catches:
reflect (Phong's reflection vector instead of the half vector), no-falloff (E = I, no 1/r^2),
gouraud (per-vertex shading where the scene asks for Phong).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

MAX_LIGHTS = 8

VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_pos; in vec3 in_nrm; in vec2 in_uv; in vec3 in_lit;
out vec3 v_pos; out vec3 v_nrm; out vec2 v_uv; out vec3 v_diffuse; out vec3 v_specular;
%(lighting)s
void main() {
    v_pos = in_pos; v_nrm = in_nrm; v_uv = in_uv;
    v_diffuse = vec3(0.0); v_specular = vec3(0.0);
    if (per_vertex) light(in_lit, normalize(in_nrm), v_diffuse, v_specular);
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""

FRAGMENT = """
#version 330
uniform vec3 ka; uniform vec3 kd; uniform vec3 ambient;
uniform bool textured; uniform sampler2D tex;
in vec3 v_pos; in vec3 v_nrm; in vec2 v_uv; in vec3 v_diffuse; in vec3 v_specular;
out vec4 color;
%(lighting)s
void main() {
    vec3 diffuse = v_diffuse, specular = v_specular;
    if (!per_vertex) { diffuse = vec3(0.0); specular = vec3(0.0); light(v_pos, normalize(v_nrm), diffuse, specular); }
    vec3 k = textured ? texture(tex, v_uv).rgb : kd;
    color = vec4(ka * ambient + k * diffuse + specular, 1.0);
}
"""

# shared by both stages: the sum over the lights of E max(0, n.l) and E k_s max(0, n.h)^p
LIGHTING = """
uniform bool per_vertex; uniform vec3 eye; uniform vec3 ks; uniform float p;
uniform int n_lights; uniform vec4 light_where[%(n)d]; uniform vec3 light_E[%(n)d];
void light(vec3 x, vec3 n, inout vec3 diffuse, inout vec3 specular) {
    vec3 v = normalize(eye - x);
    for (int i = 0; i < n_lights; ++i) {
        vec3 l; vec3 E = light_E[i];
        if (light_where[i].w == 1.0) {            // point light: E = I / r^2
            vec3 d = light_where[i].xyz - x; float r2 = dot(d, d);
            l = d * inversesqrt(r2); E = E / %(falloff)s;
        } else {                                  // directional: travels along light_where.xyz
            l = -normalize(light_where[i].xyz);
        }
        float nl = dot(n, l);
        if (nl <= 0.0) continue;
        diffuse += E * nl;
        %(specular)s
        specular += E * ks * (p == 0.0 ? 1.0 : pow(c, p));
    }
}
"""
HALF = "vec3 h = normalize(l + v); float c = max(dot(n, h), 0.0);"
REFLECT = "vec3 r = reflect(-l, n); float c = max(dot(r, v), 0.0);"      # the planted bug


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """The sRGB decoding curve (IEC 61966-2-1)."""
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def load(path: Path) -> dict:
    """The scene as NAME.json holds it, from any of the three exports."""
    if path.suffix == ".glb":
        return load_gltf(path)
    if path.suffix == ".obj":
        return load_obj(path)
    scene = json.loads(path.read_text())
    if scene.get("format") != "raster-suite":
        sys.exit(f"{path}: not a raster suite scene")
    return scene


def load_gltf(path: Path) -> dict:
    """NAME.glb: meshes through trimesh; camera, lights and materials from the glTF tree itself."""
    import struct
    import trimesh
    data = path.read_bytes()
    length = struct.unpack_from("<I", data, 12)[0]             # the first chunk is the JSON
    tree = json.loads(data[20:20 + length])
    scene = dict(tree["scenes"][0]["extras"]["raster"])        # film, camera, lights, ambient, conventions
    meshes = trimesh.load(path, process=False).geometry
    scene["objects"] = []
    for node in tree["nodes"]:
        if "mesh" not in node:
            continue
        mesh = tree["meshes"][node["mesh"]]
        m = meshes[mesh["name"]]
        bp = tree["materials"][mesh["primitives"][0]["material"]]["extras"]["blinn_phong"]
        obj = {"positions": m.vertices, "normals": m.vertex_normals, "triangles": m.faces, "material": dict(bp)}
        uv = getattr(m.visual, "uv", None)
        if uv is not None:
            obj["uv"] = uv                       # trimesh turns glTF's 1 - v back into v
        if "kd_texture" in bp:                   # the image embedded in the .glb
            image = m.visual.material.baseColorTexture
            obj["material"]["kd_texture"] = dict(bp["kd_texture"], image=np.asarray(image.convert("RGB")))
        scene["objects"].append(obj)
    return scene


def load_obj(path: Path) -> dict:
    """NAME.obj: geometry through trimesh; the '# raster KEY value' lines and the MTL by hand."""
    import trimesh
    scene, mtl = {}, {}
    for line in path.read_text().splitlines():
        if line.startswith("# raster "):
            key, value = line[len("# raster "):].split(" ", 1)
            scene[key] = json.loads(value)
        elif line.startswith("mtllib "):
            name = None
            for m in (path.parent / line.split(None, 1)[1]).read_text().splitlines():
                word = m.split()
                if not word:
                    continue
                if word[0] == "newmtl":
                    name = word[1]
                    mtl[name] = {}
                elif word[0] in ("Ka", "Kd", "Ks"):
                    mtl[name][word[0].lower()] = [float(x) for x in word[1:4]]
                elif word[0] == "Ns":
                    mtl[name]["p"] = float(word[1])
                elif word[0] == "map_Kd":
                    mtl[name]["file"] = word[1]
                elif m.startswith("# filter"):          # "# filter bilinear, wrap repeat"
                    mtl[name]["filter"], mtl[name]["wrap"] = word[2].rstrip(","), word[4]
    shading = scene.pop("shading")
    loaded = trimesh.load(path, process=False, group_material=False, split_object=True, maintain_order=True)
    geometry = loaded.geometry if hasattr(loaded, "geometry") else {"object0": loaded}
    scene["objects"] = []
    def index(n):
        # each object's material is usemtl object{i}; trimesh names the geometries in its own order
        # (object0 holds the last object of three), so the material names the object
        mat = getattr(getattr(geometry[n], "visual", None), "material", None)
        return int("".join(c for c in (getattr(mat, "name", None) or n) if c.isdigit()) or 0)
    for i, name in enumerate(sorted(geometry, key=index)):
        m, props = geometry[name], mtl[f"object{i}"]
        mat = {"ka": props["ka"], "kd": props["kd"], "ks": props["ks"], "p": props["p"], "shading": shading[i]}
        if "file" in props:
            mat["kd_texture"] = {"file": props["file"], "filter": props["filter"], "wrap": props["wrap"]}
        obj = {"positions": m.vertices, "normals": m.vertex_normals, "triangles": m.faces, "material": mat}
        uv = getattr(m.visual, "uv", None)
        if uv is not None:
            obj["uv"] = uv
        scene["objects"].append(obj)
    return scene


def draw(scene: dict, folder: Path, k: int, bug: str | None, gl_srgb: bool = False) -> np.ndarray:
    import moderngl
    import OpenImageIO as oiio
    ctx = moderngl.create_context(standalone=True, backend="egl")
    W, H = scene["film"]["width"], scene["film"]["height"]
    cam = scene["camera"]
    mvp = np.asarray(cam["projection"]) @ np.asarray(cam["view"])
    lights = [l for l in scene["lights"] if l["type"] != "ambient"][:MAX_LIGHTS]
    frag_lighting = LIGHTING % {"n": MAX_LIGHTS, "falloff": "1.0" if bug == "no-falloff" else "r2",
                                "specular": REFLECT if bug == "reflect" else HALF}
    prog = ctx.program(vertex_shader=VERTEX % {"lighting": frag_lighting},
                       fragment_shader=FRAGMENT % {"lighting": frag_lighting})
    prog["mvp"].write(mvp.T.astype("f4").tobytes())          # GL is column-major
    prog["eye"].value = tuple(cam["eye"])
    prog["ambient"].value = tuple(scene["ambient"])
    prog["n_lights"].value = len(lights)
    where = np.zeros((MAX_LIGHTS, 4), "f4")
    E = np.zeros((MAX_LIGHTS, 3), "f4")
    for i, l in enumerate(lights):
        if l["type"] == "point":
            where[i] = (*l["position"], 1.0)
            E[i] = l["intensity"]
        else:
            where[i] = (*l["direction"], 0.0)
            E[i] = l["irradiance"]
    prog["light_where"].write(where.tobytes())
    prog["light_E"].write(E.tobytes())

    fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W * k, H * k), 4, dtype="f4")],
                          depth_attachment=ctx.depth_renderbuffer((W * k, H * k)))
    fbo.use()
    ctx.enable(moderngl.DEPTH_TEST)
    if scene["cull_backfaces"]:
        ctx.enable(moderngl.CULL_FACE)
    fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
    for obj in scene["objects"]:
        mat = obj["material"]
        pos = np.asarray(obj["positions"], "f4")
        uv = np.asarray(obj.get("uv", np.zeros((len(pos), 2))), "f4")
        nrm, tris = np.asarray(obj["normals"], "f4"), np.asarray(obj["triangles"], "i4").reshape(-1, 3)
        lit = pos
        if mat["shading"] == "flat":          # per face: its three corners lit at the centroid, face normal
            p3 = pos[tris]
            fn = np.cross(p3[:, 1] - p3[:, 0], p3[:, 2] - p3[:, 0])
            pos, uv = p3.reshape(-1, 3), np.repeat(uv[tris].mean(axis=1), 3, 0)
            lit, nrm = np.repeat(p3.mean(axis=1), 3, 0), np.repeat(fn, 3, 0)
            tris = np.arange(len(pos), dtype="i4").reshape(-1, 3)
        data = np.concatenate([pos, nrm, uv, lit], 1).astype("f4")
        vao = ctx.vertex_array(prog, [(ctx.buffer(data.tobytes()), "3f 3f 2f 3f", "in_pos", "in_nrm", "in_uv",
                                       "in_lit")], ctx.buffer(tris.tobytes()))
        prog["ka"].value, prog["kd"].value, prog["ks"].value = mat["ka"], mat["kd"], mat["ks"]
        prog["p"].value = mat["p"]
        prog["per_vertex"].value = mat["shading"] in ("gouraud", "flat") or bug == "gouraud"
        prog["textured"].value = "kd_texture" in mat
        if "kd_texture" in mat:
            t = mat["kd_texture"]
            if "image" in t:
                texels = t["image"]
            else:
                img = oiio.ImageBuf(str(folder / t["file"]))
                texels = np.asarray(img.get_pixels(oiio.UINT8)).reshape(img.spec().height, img.spec().width, -1)
            rgb = np.ascontiguousarray(np.repeat(texels[..., :1], 3, 2) if texels.shape[2] < 3 else texels[..., :3])
            if not gl_srgb:                  # decoded exactly, to linear float texels
                rgb = srgb_to_linear(rgb / 255.0).astype("f4")
            # v = 0 is the image's bottom row, GL's first row is t = 0: upload it upside down
            data = np.ascontiguousarray(rgb[::-1]).tobytes()
            if gl_srgb:                      # GL_SRGB8: GL decodes before filtering
                tex = ctx.texture((rgb.shape[1], rgb.shape[0]), 3, data, internal_format=0x8C41)
            else:
                tex = ctx.texture((rgb.shape[1], rgb.shape[0]), 3, data, dtype="f4")
            f = moderngl.NEAREST if t["filter"] == "nearest" else moderngl.LINEAR
            if t["filter"] in ("trilinear", "anisotropic"):        # GL's own mip-map of the linear texels
                tex.build_mipmaps()
                tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
                tex.anisotropy = 16.0 if t["filter"] == "anisotropic" else 1.0
            else:
                tex.filter = (f, f)
            tex.repeat_x = tex.repeat_y = t["wrap"] == "repeat"      # (mirror: not written here)
            tex.use(0)
            prog["tex"].value = 0
        vao.render()
    big = np.frombuffer(fbo.read(components=4, dtype="f4"), "f4").reshape(H * k, W * k, 4)[::-1]
    return big.reshape(H, k, W, k, 4).mean(axis=(1, 3))     # the box filter: each pixel's k x k samples


UNAVAILABLE = 69     # EX_UNAVAILABLE: raster suite run stops at once and prints the line, a set-up hint


def unavailable() -> str | None:
    """Why this adapter cannot run here, as one line naming the set-up step; None when it can."""
    try:
        import OpenImageIO  # noqa: F401
    except ImportError:
        return ("examples/gl_renderer.py needs the project's environment: run it as "
                "'.venv/bin/python examples/gl_renderer.py' (bash setup.sh makes .venv)")
    try:
        import moderngl
    except ImportError:
        return "examples/gl_renderer.py needs moderngl and Mesa's EGL: bash setup.sh --bench"
    try:
        moderngl.create_context(standalone=True, backend="egl").release()
    except Exception as e:
        return f"examples/gl_renderer.py found no OpenGL context ({' '.join(str(e).split())[:120]}): bash setup.sh --bench"
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path, help="NAME.json, NAME.glb or NAME.obj from raster suite export")
    ap.add_argument("out", type=Path, help="the EXR to write")
    ap.add_argument("--supersample", type=int, default=4, help="k: k x k samples per pixel (default 4)")
    ap.add_argument("--bug", choices=["reflect", "no-falloff", "gouraud"], default=None)
    ap.add_argument("--gl-srgb", action="store_true",
                    help="let GL decode the sRGB texture (GL_SRGB8): llvmpipe's decoding is up to 2.5%% off")
    a = ap.parse_args(argv)
    why = unavailable()
    if why:
        print(why, file=sys.stderr)
        return UNAVAILABLE
    import OpenImageIO as oiio
    scene = load(a.scene)
    px = draw(scene, a.scene.parent, a.supersample, a.bug, a.gl_srgb)
    if a.out.suffix.lower() == ".png":         # 8-bit sRGB, as PNGs are
        x = np.clip(px[..., :3], 0.0, 1.0)
        enc = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
        pixels, spec = np.rint(enc * 255).astype("u1"), oiio.ImageSpec(px.shape[1], px.shape[0], 3, oiio.UINT8)
    else:                                       # EXR, PFM: linear float
        channels = 4 if a.out.suffix.lower() == ".exr" else 3
        pixels, spec = px[..., :channels], oiio.ImageSpec(px.shape[1], px.shape[0], channels, oiio.FLOAT)
        spec.channelnames = ("R", "G", "B", "A")[:channels]
    spec.attribute("raster:spp", a.supersample ** 2)
    out = oiio.ImageOutput.create(str(a.out))
    out.open(str(a.out), spec)
    out.write_image(np.ascontiguousarray(pixels))
    out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
