"""The comparison for `raster bench`: the same scene in OpenGL on Mesa's llvmpipe (moderngl, EGL),
written as a graphics programmer would write it for each scene: at its honest best.

- Specialised, as our kernels are: the lights (count, positions, intensities), whether there is
  an ambient term, a specular term and a texture are compiled into the fragment shader; nothing
  the scene lacks is in it (no loop over a uniform light count, no texture branch).
- The same output as ours: RGBA32F colour, a 4-channel float read-back (we produce R, G, B, A and
  Z), the same back-face culling as the scene's ([render] cull_backfaces; off by default), and
  culling on for each object whose back faces its own front faces hide, where our pipeline drops
  them too (raster.geometry.hidden_back_faces: a closed mesh seen from outside; the same image).
- The same shading rate: at spp > 1, ``sample`` rate reads gl_SampleID (sample shading: the
  shader runs once per sample, as ours does), ``pixel`` rate is plain MSAA (once per pixel and
  triangle, at a covered location: ``centroid`` varyings).
- Same triangles (world space from raster's model transform), same camera matrices
  (raster.vertex), the same per-pixel Blinn-Phong as raster.shade (point lights with 1/r^2,
  ambient, k_d from a linear float texture through (u, 1 - v)).

``fast=True`` draws what GL users usually ship instead: RGBA8 colour and back-face culling on
(information only: it is not the image we produce).
Optional: ``pip install .[bench]`` and Debian's libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri.
"""
from __future__ import annotations

import numpy as np

from raster import effects, geometry, texture, vertex
from raster.errors import RasterError
from raster.lights import ambient_sum

VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_pos; in vec3 in_nrm;{uv_in}
{q}out vec3 v_pos; {q}out vec3 v_nrm;{uv_out}
void main() {{ v_pos = in_pos; v_nrm = in_nrm;{uv_set} gl_Position = mvp * vec4(in_pos, 1.0); }}
"""


def _vec(v) -> str:
    return "vec3(" + ", ".join(f"{float(x):.9g}" for x in v) + ")"


def centroid(sc, sample_rate: bool) -> str:
    """The varyings' qualifier: plain MSAA samples them inside the covered part of the pixel."""
    return "centroid " if sc.render.spp > 1 and not sample_rate else ""


def fragment_source(sc, textured: bool, specular: bool, sample_rate: bool) -> str:
    """The fragment shader for one scene: its lights unrolled as constants."""
    q = centroid(sc, sample_rate)
    lines = ["#version 400", "uniform vec3 ka; uniform vec3 kd; uniform vec3 ks; uniform float p;",
             f"const vec3 eye = {_vec(sc.camera.eye)};",
             f"{q}in vec3 v_pos; {q}in vec3 v_nrm;" + (f" {q}in vec2 v_uv; uniform sampler2D tex;" if textured else ""),
             "out vec4 color;", "void main() {", "    vec3 n = normalize(v_nrm);"]
    if specular:
        lines.append("    vec3 v = normalize(eye - v_pos);")
    lines.append("    vec3 k = " + ("texture(tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb;" if textured else "kd;"))
    amb = ambient_sum(sc.lights)
    lines.append("    vec3 c = " + (f"ka * {_vec(amb)};" if amb else "vec3(0.0);"))
    for l in sc.lights:
        if not l.direct:
            continue
        lines.append(f"    {{ {l.glsl()}")                 # each type its own term (lights.py)
        lines.append("      float nl = dot(n, l); c += k * E * max(nl, 0.0);")
        if specular:
            lines.append("      if (nl > 0.0) { vec3 s = v + l; vec3 h = s * inversesqrt(max(dot(s, s), 1e-30));"
                         " c += ks * E * (p == 0.0 ? 1.0 : pow(clamp(dot(n, h), 0.0, 1.0), p)); }")
        lines.append("    }")
    # reading gl_SampleID makes GL run the shader once per sample (sample shading)
    lines.append("    color = vec4(c, 1.0);" + (" color.a += 0.0 * float(gl_SampleID);" if sample_rate else ""))
    lines.append("}")
    return "\n".join(lines)


class LLVMpipe:
    """One EGL context; ``prepare(scene)`` uploads a scene and compiles its program, ``render(prepared)``
    draws it and reads the image back."""

    def __init__(self):
        try:
            import moderngl
        except ImportError:
            raise RasterError("--compare-llvmpipe needs moderngl: pip install '.[bench]' (and Debian's libegl1 "
                              "libegl-mesa0 libgl1 libgl1-mesa-dri)") from None
        try:
            self.ctx = moderngl.create_context(standalone=True, backend="egl")
        except Exception as e:
            raise RasterError(f"no EGL/OpenGL context ({e}); install libegl1 libegl-mesa0 libgl1 "
                              f"libgl1-mesa-dri") from None
        self.moderngl = moderngl
        self.renderer = self.ctx.info["GL_RENDERER"]

    def prepare(self, sc, fast: bool = False):
        """Upload ``sc`` and compile its program; None where llvmpipe has no such MSAA mode."""
        ctx, mgl = self.ctx, self.moderngl
        if any(o.material.texture is not None and o.material.filter not in ("nearest", "bilinear") for o in sc.objects):
            raise RasterError("the GL peer is written for nearest and bilinear textures", str(sc.path or "scene"))
        if sc.render.vertex_shader or sc.render.shader != "blinn_phong":
            raise RasterError("the GL peer is written for the lecture's Blinn-Phong, without a vertex shader",
                              str(sc.path or "scene"))
        W, H, spp = sc.film.width, sc.film.height, sc.render.spp
        if spp > 1 and spp > ctx.max_samples:
            return None
        sample_rate = spp > 1 and getattr(sc.render, "shading_rate", "sample") == "sample"
        cam = sc.camera
        vp = vertex.perspective(cam.fov, W / H, cam.near, cam.far) @ vertex.look_at(cam.eye, cam.target, cam.up)
        specular = effects.analyse(sc)["specular term"].on is not False
        draws, programs = [], {}
        hidden = geometry.hidden_back_faces(sc, [geometry.object_mesh(o) for o in sc.objects])
        for obj, skip_backs in zip(sc.objects, hidden):
            textured = obj.material.texture is not None
            if textured not in programs:
                q = centroid(sc, sample_rate)
                uv = ("", "", "") if not textured else (" in vec2 in_uv;", f" {q}out vec2 v_uv;", " v_uv = in_uv;")
                programs[textured] = ctx.program(
                    vertex_shader=VERTEX.format(uv_in=uv[0], uv_out=uv[1], uv_set=uv[2], q=q),
                    fragment_shader=fragment_source(sc, textured, specular, sample_rate))
            pr = programs[textured]
            m = geometry.object_mesh(obj)
            pos, nrm = vertex.to_world(geometry.model_matrix(obj), m.positions, m.normals)
            cols, fmt, names = [pos, nrm], "3f 3f", ["in_pos", "in_nrm"]
            if textured:
                cols, fmt, names = cols + [m.uv], fmt + " 2f", names + ["in_uv"]
            data = np.concatenate(cols, 1).astype("f4")
            vao = ctx.vertex_array(pr, [(ctx.buffer(data.tobytes()), fmt, *names)],
                                   ctx.buffer(m.faces.astype("i4").tobytes()))
            tex = None
            if textured:
                rgb = texture.read_linear(obj.material.texture, obj.where)
                tex = ctx.texture((rgb.shape[1], rgb.shape[0]), 3, np.ascontiguousarray(rgb, "f4").tobytes(), dtype="f4")
                f = mgl.LINEAR if obj.material.filter == "bilinear" else mgl.NEAREST
                tex.filter = (f, f)
                tex.repeat_x = tex.repeat_y = obj.material.wrap == "repeat"
            draws.append((vao, tex, obj.material, pr, fast or sc.render.cull_backfaces or skip_backs))
        for pr in programs.values():
            pr["mvp"].write(vp.T.astype("f4").tobytes())       # GL is column-major
        samples = spp if spp > 1 else 0
        dtype = "f1" if fast else "f4"
        fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 4, samples=samples, dtype=dtype)],
                              depth_attachment=ctx.depth_renderbuffer((W, H), samples=samples))
        resolve = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 4, dtype=dtype)]) if samples else fbo
        return {"draws": draws, "fbo": fbo, "resolve": resolve, "size": (W, H), "dtype": dtype}

    def render(self, prep) -> np.ndarray:
        """Draw and read back: (H, W, 4) float32 (RGBA8 read as bytes and scaled in ``fast`` mode)."""
        ctx, mgl = self.ctx, self.moderngl
        fbo = prep["fbo"]
        fbo.use()
        ctx.enable(mgl.DEPTH_TEST)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        for vao, tex, mat, pr, cull in prep["draws"]:
            (ctx.enable if cull else ctx.disable)(mgl.CULL_FACE)
            for key in ("ka", "kd", "ks"):              # what the compiler kept of the material
                if pr.get(key, None) is not None:
                    pr[key].value = tuple(float(x) for x in getattr(mat, key))
            if pr.get("p", None) is not None:
                pr["p"].value = float(mat.p)
            if tex is not None:
                tex.use(0)
            vao.render()
        if prep["resolve"] is not fbo:
            ctx.copy_framebuffer(prep["resolve"], fbo)
        W, H = prep["size"]
        raw = prep["resolve"].read(components=4, dtype=prep["dtype"])
        px = np.frombuffer(raw, dtype="f4" if prep["dtype"] == "f4" else "u1").reshape(H, W, 4)
        if prep["dtype"] != "f4":
            px = px * np.float32(1 / 255)
        return px[::-1]                                     # GL's row 0 is the bottom
