"""The comparison for `raster bench`: the same scene in OpenGL 3.3 on Mesa's llvmpipe (moderngl, EGL).

Same triangles (world space from raster's model transform), same camera matrices (raster.vertex),
the same per-pixel Blinn-Phong as raster.shade (point lights with 1/r^2, ambient, k_d from a
linear float texture through (u, 1 - v)), MSAA with spp samples, the image read back as float32.
Optional: ``pip install .[bench]`` and Debian's libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri.
"""
from __future__ import annotations

import numpy as np

from raster import geometry, texture, vertex
from raster.errors import RasterError

VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_pos; in vec3 in_nrm; in vec2 in_uv;
out vec3 v_pos; out vec3 v_nrm; out vec2 v_uv;
void main() { v_pos = in_pos; v_nrm = in_nrm; v_uv = in_uv; gl_Position = mvp * vec4(in_pos, 1.0); }
"""

FRAGMENT = """
#version 400
uniform vec3 eye; uniform vec3 ka; uniform vec3 kd; uniform vec3 ks; uniform float p; uniform vec3 ambient;
uniform int n_lights; uniform vec3 lpos[4]; uniform vec3 lint[4];
uniform bool textured; uniform sampler2D tex;
in vec3 v_pos; in vec3 v_nrm; in vec2 v_uv;
out vec4 color;
void main() {
    vec3 n = normalize(v_nrm);
    vec3 v = normalize(eye - v_pos);
    vec3 k = textured ? texture(tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb : kd;
    vec3 c = ka * ambient;
    for (int i = 0; i < n_lights; ++i) {
        vec3 d = lpos[i] - v_pos;
        float r2 = max(dot(d, d), 1e-20);
        vec3 l = d * inversesqrt(r2);
        vec3 E = lint[i] / r2;
        float nl = dot(n, l);
        c += k * E * max(nl, 0.0);
        if (nl > 0.0) {
            vec3 s = v + l;
            vec3 h = s * inversesqrt(max(dot(s, s), 1e-30));
            c += ks * E * (p == 0.0 ? 1.0 : pow(clamp(dot(n, h), 0.0, 1.0), p));
        }
    }
    color = vec4(c, 1.0);
    SAMPLE_SHADING
}
"""


class LLVMpipe:
    """One EGL context; ``prepare(scene)`` uploads a scene, ``render(prepared)`` draws and reads it back."""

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
        # Reading gl_SampleID makes GL run the shader once per sample (supersampling), the work our
        # pipeline does at spp > 1; plain MSAA would shade once per pixel and do less.
        self.programs = {
            False: self.ctx.program(vertex_shader=VERTEX, fragment_shader=FRAGMENT.replace("SAMPLE_SHADING", "")),
            True: self.ctx.program(vertex_shader=VERTEX, fragment_shader=FRAGMENT.replace(
                "SAMPLE_SHADING", "color.a += 0.0 * float(gl_SampleID);")),
        }
        self.renderer = self.ctx.info["GL_RENDERER"]

    def prepare(self, sc):
        ctx, mgl = self.ctx, self.moderngl
        W, H, spp = sc.film.width, sc.film.height, sc.render.spp
        if spp > 1 and spp > ctx.max_samples:
            return None
        cam = sc.camera
        vp = vertex.perspective(cam.fov, W / H, cam.near, cam.far) @ vertex.look_at(cam.eye, cam.target, cam.up)
        pr = self.programs[spp > 1]
        draws = []
        for obj in sc.objects:
            m = geometry.object_mesh(obj)
            M = geometry.model_matrix(obj)
            pos = m.positions @ M[:3, :3].T + M[:3, 3]
            nrm = m.normals @ np.linalg.inv(M[:3, :3])
            uv = m.uv if m.uv is not None else np.zeros((len(pos), 2))
            data = np.concatenate([pos, nrm, uv], 1).astype("f4")
            vao = ctx.vertex_array(pr, [(ctx.buffer(data.tobytes()), "3f 3f 2f", "in_pos", "in_nrm", "in_uv")],
                                   ctx.buffer(m.faces.astype("i4").tobytes()))
            tex = None
            if obj.material.texture is not None:
                rgb = texture.read_linear(obj.material.texture, obj.where)
                tex = ctx.texture((rgb.shape[1], rgb.shape[0]), 3, np.ascontiguousarray(rgb, "f4").tobytes(), dtype="f4")
                f = mgl.LINEAR if obj.material.filter == "bilinear" else mgl.NEAREST
                tex.filter = (f, f)
                tex.repeat_x = tex.repeat_y = obj.material.wrap == "repeat"
            draws.append((vao, tex, obj.material))
        samples = spp if spp > 1 else 0
        fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 4, samples=samples, dtype="f4")],
                              depth_attachment=ctx.depth_renderbuffer((W, H), samples=samples))
        resolve = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 4, dtype="f4")]) if samples else fbo
        lights = [l for l in sc.lights if l.type == "point"][:4]
        amb = np.sum([l.intensity for l in sc.lights if l.type == "ambient"], axis=0) \
            if any(l.type == "ambient" for l in sc.lights) else np.zeros(3)
        pr["mvp"].write(vp.T.astype("f4").tobytes())           # GL is column-major
        pr["eye"].value = tuple(float(x) for x in cam.eye)
        pr["ambient"].value = tuple(float(x) for x in amb)
        pr["n_lights"].value = len(lights)
        if lights:
            pr["lpos"].write(np.array([l.position for l in lights] + [[0, 0, 0]] * (4 - len(lights)), "f4").tobytes())
            pr["lint"].write(np.array([l.intensity for l in lights] + [[0, 0, 0]] * (4 - len(lights)), "f4").tobytes())
        return {"draws": draws, "fbo": fbo, "resolve": resolve, "size": (W, H), "program": pr}

    def render(self, prep) -> np.ndarray:
        ctx, pr = self.ctx, prep["program"]
        fbo = prep["fbo"]
        fbo.use()
        ctx.enable(self.moderngl.DEPTH_TEST)
        ctx.disable(self.moderngl.CULL_FACE)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        for vao, tex, mat in prep["draws"]:
            pr["ka"].value, pr["kd"].value, pr["ks"].value = tuple(mat.ka), tuple(mat.kd), tuple(mat.ks)
            pr["p"].value = float(mat.p)
            pr["textured"].value = tex is not None
            if tex is not None:
                tex.use(0)
                pr["tex"].value = 0
            vao.render()
        if prep["resolve"] is not fbo:
            ctx.copy_framebuffer(prep["resolve"], fbo)
        W, H = prep["size"]
        px = np.frombuffer(prep["resolve"].read(components=3, dtype="f4"), dtype="f4").reshape(H, W, 3)
        return px[::-1]                                     # GL's row 0 is the bottom
