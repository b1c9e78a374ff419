"""`raster suite export`: every check scene in formats other renderers read.

Each check NAME becomes three files, each complete on its own (a renderer that reads any one
of them has all it needs), plus its textures:

- ``NAME.json``: the scene as arrays: world-space triangles, vertex normals and UVs per
  object; the camera's exact matrices (OpenGL conventions, row-major) and the viewport; the
  lights with their units; the Blinn-Phong constants; the shading frequency, the sample count
  and the output conventions (:data:`CONVENTIONS`).
- ``NAME.glb``: glTF 2.0. The meshes (world space, normals, TEXCOORD_0 in glTF's top-left
  convention) and the texture come from trimesh's exporter; the camera, KHR_lights_punctual
  lights and, in ``extras``, the Blinn-Phong k_a, k_d, k_s, p, the ambient light and the rest of
  the JSON's settings are added to its tree.
- ``NAME.obj`` and ``NAME.mtl``: v, vn, vt and usemtl per object, an MTL with Ka/Kd/Ks/Ns = p
  and map_Kd, both written here (trimesh's OBJ exporter recomputes the normals of a scene and
  its MTL rounds colours to 8 bits), and the camera, lights and conventions as ``# raster ...`` comment lines
  at the top of the OBJ, one JSON object per line.

Units: the lecture's. A point light of intensity I gives E = I / r^2 at distance r; a
directional light gives E = its irradiance on a surface facing it; the shading is
L = k_a I_a + sum over lights of E (k_d max(0, n.l) + k_s max(0, n.h)^p [n.l > 0]).
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np

from raster import geometry, vertex
from raster.errors import RasterError, signals_held
from raster.lights import ambient_sum

FORMAT_VERSION = 1
FORMATS = ("json", "gltf", "obj")
SUFFIX = {"json": ".json", "gltf": ".glb", "obj": ".obj"}
DEFAULT_SPP = 16          # the samples per pixel a renderer is asked for (it may take more, and say so)

CONVENTIONS = {
    "colour": "linear RGB radiance, float (no tone mapping, no sRGB encoding, no clamping)",
    "pixel": "each pixel is the box-filtered average of the radiance over its square; pixel (i, j) "
             "covers x in [i, i + 1], y in [j, j + 1] in screen space, its centre at (i + 0.5, j + 0.5)",
    "rows": "row 0 is the top of the image",
    "screen": "x_s = (x_ndc + 1) W / 2, y_s = (1 - y_ndc) H / 2 (NDC = clip xyz / w, OpenGL's [-1, 1]^3)",
    "background": "0 (black) where no surface is seen, A = 0",
    "A": "fraction of the pixel covered by a surface (optional in your output)",
    "Z": "view depth w = -z_camera of the nearest surface at the pixel centre (optional in your output)",
    "samples": "samples_per_pixel is what the judge assumes; write the count you took as the EXR "
               "attribute raster:spp, or pass --spp to raster suite run",
    "texture_v": "v = 0 is the bottom row of the texture image (OpenGL, OBJ); glTF's TEXCOORD_0 holds 1 - v",
    "texture_colour": "8-bit sRGB texels are decoded to linear before filtering (k_d is linear)",
    "backfaces": "no culling: both sides of a triangle are drawn; n is the interpolated vertex normal as "
                 "given (flat: the face normal cross(p1 - p0, p2 - p0)), not flipped towards the viewer",
    "shading": "L = ka * Ia + sum over direct lights of E * (kd * max(0, n.l) + ks * max(0, n.h)^p if n.l > 0), "
               "h = normalize(l + v), v towards the eye, l towards the light; max(0, n.h)^0 = 1",
    "frequency": "flat: once per triangle with the face normal; gouraud: per vertex with the vertex normal, "
                 "colours interpolated; phong: per sample with the interpolated, re-normalized normal "
                 "(perspective-correct interpolation in all cases)",
    "directions": "l: the unit vector from the surface point towards the light ((p_light - x) / r for a point "
                  "light, -direction / |direction| for a directional one); v: the unit vector from the surface "
                  "point towards the eye",
    "ambient": "the top-level ambient is the sum of the {type: ambient} lights: the same light, count it once",
    "clipping": "triangles are clipped against the near plane (clip z >= -w); samples whose view depth is "
                "outside [near, far] are not drawn",
    "texels": "texel (i, j) of a W x H image (row j = 0 at the image's top) has its centre at u = (i + 0.5) / W, "
              "v = 1 - (j + 0.5) / H; wrap repeat: u - floor(u); clamp: the border texel beyond [0, 1]; "
              "mirror: period 2, the second half reversed",
    "texture_frequency": "phong: k_d read at each sample's uv; gouraud: at each vertex's uv (a mip filter reads "
                         "level 0 bilinearly there), the texture then in the vertex colours that are "
                         "interpolated; flat: at the centroid's uv",
    "level_of_detail": "per sample: lambda = log2(max(rho_x, rho_y)) + lod_bias, rho_x = |(du/dx W, dv/dx H)| "
                       "(and rho_y with d/dy): the texel coordinates' perspective-correct derivatives per screen "
                       "pixel, times 1 / sqrt(spp) where each of spp samples shades (its footprint; the samples' "
                       "average filters the rest); trilinear blends the two levels around lambda",
}


FILTERS = ("nearest: the texel holding the point; bilinear: the 4 nearest texels; trilinear: a mip-map "
           "(each level the area average of the one below, in linear space), GL's level of detail from the "
           "screen-space UV derivatives, two levels blended; anisotropic: up to 16 trilinear taps along the "
           "footprint's major axis (EXT_texture_filter_anisotropic)")


def _lights(sc) -> list[dict]:
    out = []
    for l in sc.lights:
        if l.type == "point":
            out.append({"type": "point", "position": list(map(float, l.position)),
                        "intensity": list(map(float, l.intensity)),
                        "units": "intensity I: irradiance E = I / r^2 at distance r"})
        elif l.type == "directional":
            out.append({"type": "directional", "direction": list(map(float, l.direction)),
                        "irradiance": list(map(float, l.irradiance)),
                        "units": "irradiance E on a surface facing the light; direction: the way the light "
                                 "travels (l = -direction / |direction|)"})
        elif l.type == "ambient":
            out.append({"type": "ambient", "intensity": list(map(float, l.intensity)),
                        "units": "I_a: adds ka * I_a everywhere"})
        else:
            raise RasterError(f"the suite export knows point, directional and ambient lights, not {l.type!r}",
                              str(sc.path))
    return out


def _camera(sc) -> dict:
    c, W, H = sc.camera, sc.film.width, sc.film.height
    view = vertex.look_at(c.eye, c.target, c.up)
    proj = vertex.perspective(c.fov, W / H, c.near, c.far)
    return {"eye": list(map(float, c.eye)), "target": list(map(float, c.target)), "up": list(map(float, c.up)),
            "fov_y_degrees": float(c.fov), "near": float(c.near), "far": float(c.far),
            "view": view.tolist(), "projection": proj.tolist(),
            "matrices": "row-major 4x4; clip = projection @ view @ (x, y, z, 1) of a world point (OpenGL: "
                        "the camera looks down -z, NDC z = -1 at near)",
            "viewport": {"x": 0, "y": 0, "width": W, "height": H}}


def _texture_name(name: str, i: int, src: Path) -> str:
    return f"{name}.object{i}.kd{src.suffix.lower()}"


def objects(sc) -> list[dict]:
    """Per object: world-space arrays and its material (texture as its source path)."""
    out = []
    for i, o in enumerate(sc.objects):
        m = geometry.object_mesh(o)
        pos, nrm = vertex.to_world(geometry.model_matrix(o), m.positions, m.normals)
        mat = o.material
        out.append({"positions": pos, "normals": nrm, "uv": m.uv, "faces": m.faces,
                    "shading": sc.shading_of(o), "normals_mode": o.normals,
                    "ka": list(map(float, mat.ka)), "kd": list(map(float, mat.kd)), "ks": list(map(float, mat.ks)),
                    "p": float(mat.p), "texture": mat.texture, "filter": mat.filter, "wrap": mat.wrap})
    return out


def description(sc) -> dict:
    """Everything but the arrays: the settings every format carries."""
    amb = ambient_sum(sc.lights)
    return {"format": "raster-suite", "version": FORMAT_VERSION, "check": sc.name,
            "film": {"width": sc.film.width, "height": sc.film.height},
            "camera": _camera(sc), "lights": _lights(sc),
            "ambient": list(amb) if amb else [0.0, 0.0, 0.0],
            "samples_per_pixel": DEFAULT_SPP, "cull_backfaces": bool(sc.render.cull_backfaces),
            "conventions": CONVENTIONS}


def _material(o: dict, texture_file: str | None) -> dict:
    d = {"ka": o["ka"], "kd": o["kd"], "ks": o["ks"], "p": o["p"], "shading": o["shading"]}
    if texture_file:
        d["kd_texture"] = {"file": texture_file, "filter": o["filter"], "wrap": o["wrap"],
                           "meaning": "k_d = the filtered texel (linear); the kd constant is ignored",
                           "filters": FILTERS}
    return d


def write_json(sc, desc: dict, obs, folder: Path, textures: dict) -> Path:
    d = dict(desc)
    d["objects"] = []
    for i, o in enumerate(obs):
        e = {"material": _material(o, textures.get(i)), "normals_mode": o["normals_mode"],
             "positions": np.round(o["positions"], 9).tolist(), "normals": np.round(o["normals"], 9).tolist(),
             "triangles": o["faces"].tolist()}
        if o["uv"] is not None:
            e["uv"] = np.round(o["uv"], 9).tolist()
        d["objects"].append(e)
    path = folder / f"{sc.name}.json"
    path.write_text(json.dumps(d, indent=None, separators=(",", ":")))
    return path


@signals_held()
def _trimesh_scene(obs):
    trimesh = geometry._trimesh()
    from PIL import Image
    s = trimesh.Scene()
    for i, o in enumerate(obs):
        kw = {}
        if o["uv"] is not None:
            image = Image.open(o["texture"]) if o["texture"] is not None else None
            mat = trimesh.visual.material.PBRMaterial(name=f"object{i}", baseColorTexture=image)
            kw["visual"] = trimesh.visual.TextureVisuals(uv=o["uv"], material=mat)
        mesh = trimesh.Trimesh(o["positions"], o["faces"], vertex_normals=o["normals"], process=False, **kw)
        s.add_geometry(mesh, geom_name=f"object{i}", node_name=f"object{i}")
    return s


def _quaternion_to(d) -> list[float]:
    """The rotation (x, y, z, w) that turns -z (a glTF light's direction) into unit vector d."""
    a = np.array([0.0, 0.0, -1.0])
    d = np.asarray(d, float) / np.linalg.norm(d)
    c = float(a @ d)
    if c < -1 + 1e-12:
        return [1.0, 0.0, 0.0, 0.0]          # half a turn about x
    axis = np.cross(a, d)
    w = 1.0 + c
    q = np.array([*axis, w]) / math.sqrt(float(axis @ axis) + w * w)
    return q.tolist()


@signals_held()
def write_gltf(sc, desc: dict, obs, folder: Path) -> Path:
    trimesh = geometry._trimesh()

    def post(tree):
        mats = tree.setdefault("materials", [])
        for mesh in tree["meshes"]:
            i = int(mesh["name"].removeprefix("object"))
            o = obs[i]
            prim = mesh["primitives"][0]
            if "material" not in prim:
                mats.append({"name": f"object{i}"})
                prim["material"] = len(mats) - 1
            m = mats[prim["material"]]
            pbr = m.setdefault("pbrMetallicRoughness", {})
            pbr["baseColorFactor"] = [*o["kd"], 1.0] if o["texture"] is None else [1.0, 1.0, 1.0, 1.0]
            pbr["metallicFactor"], pbr["roughnessFactor"] = 0.0, 1.0
            m["doubleSided"] = not sc.render.cull_backfaces
            m["extras"] = {"blinn_phong": _material(o, "embedded (baseColorTexture)" if o["texture"] else None)}
            if o["texture"] is not None:
                mag = 9728 if o["filter"] == "nearest" else 9729           # NEAREST, LINEAR
                mip = o["filter"] in ("trilinear", "anisotropic")
                wrap = {"repeat": 10497, "mirror": 33648}.get(o["wrap"], 33071)   # REPEAT, MIRRORED, CLAMP
                tree.setdefault("samplers", []).append({"magFilter": mag, "minFilter": 9987 if mip else mag,
                                                        "wrapS": wrap, "wrapT": wrap})   # 9987: LINEAR_MIPMAP_LINEAR
                tex = tree["textures"][pbr["baseColorTexture"]["index"]]
                tex["sampler"] = len(tree["samplers"]) - 1
        nodes, root = tree["nodes"], tree["scenes"][0]["nodes"]
        cam = desc["camera"]
        tree["cameras"] = [{"type": "perspective", "perspective": {
            "yfov": math.radians(cam["fov_y_degrees"]), "aspectRatio": sc.film.width / sc.film.height,
            "znear": cam["near"], "zfar": cam["far"]}}]
        to_world = np.linalg.inv(np.asarray(cam["view"]))
        nodes.append({"name": "camera", "camera": 0, "matrix": to_world.T.ravel().tolist()})   # column-major
        root.append(len(nodes) - 1)
        lights = []
        for k, l in enumerate(desc["lights"]):
            if l["type"] == "ambient":
                continue
            value = l["intensity"] if l["type"] == "point" else l["irradiance"]
            peak = max(max(value), 1e-30)
            lights.append({"type": l["type"], "name": f"light{k}", "color": [v / peak for v in value],
                           "intensity": peak, "extras": {"raster": l}})
            node = {"name": f"light{k}", "extensions": {"KHR_lights_punctual": {"light": len(lights) - 1}}}
            if l["type"] == "point":
                node["translation"] = l["position"]
            else:
                node["rotation"] = _quaternion_to(l["direction"])
            nodes.append(node)
            root.append(len(nodes) - 1)
        if lights:
            tree.setdefault("extensionsUsed", []).append("KHR_lights_punctual")
            tree.setdefault("extensions", {})["KHR_lights_punctual"] = {"lights": lights}
        tree["scenes"][0]["extras"] = {"raster": desc}
        tree["asset"]["extras"] = {"note": "lights: KHR_lights_punctual's intensity is the lecture's I (point, "
                                           "E = I / r^2) or E (directional), in the scene's own units"}

    data = trimesh.exchange.gltf.export_glb(_trimesh_scene(obs), include_normals=True, unitize_normals=False,
                                            tree_postprocessor=post)
    path = folder / f"{sc.name}.glb"
    path.write_bytes(data)
    return path


def _rows(prefix: str, a: np.ndarray) -> list[str]:
    return [prefix + " " + " ".join(f"{x:.9g}" for x in row) for row in a]


def write_obj(sc, desc: dict, obs, folder: Path, textures: dict) -> Path:
    """OBJ written here: trimesh's exporter merges the objects of a scene and recomputes their
    normals on the way (its own angle-weighted ones, 1.5 s on a 20k-triangle sphere), where this
    file must hold the scene's normals as they are."""
    name = sc.name
    body, base, base_t = [], 1, 1
    for i, o in enumerate(obs):
        n, uv = len(o["positions"]), o["uv"]
        body += [f"o object{i}", f"usemtl object{i}"]
        body += _rows("v", o["positions"]) + _rows("vn", o["normals"])
        f = o["faces"] + base
        if uv is not None:
            body += _rows("vt", uv)
            ft = o["faces"] + base_t
            body += [f"f {a}/{at}/{a} {b}/{bt}/{b} {c}/{ct}/{c}" for (a, b, c), (at, bt, ct) in zip(f, ft)]
            base_t += n
        else:
            body += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in f]
        base += n
    head = [f"# raster-suite export of check {name}, format version {FORMAT_VERSION}. Each line '# raster KEY VALUE' "
            f"holds one JSON value; the geometry is in world space", f"mtllib {name}.mtl"]
    for key in ("film", "camera", "lights", "ambient", "samples_per_pixel", "cull_backfaces", "conventions"):
        head.append(f"# raster {key} {json.dumps(desc[key], separators=(',', ':'))}")
    head.append("# raster shading " + json.dumps([o["shading"] for o in obs]))
    (folder / f"{name}.obj").write_text("\n".join(head + body) + "\n")
    mtl = [f"# Blinn-Phong materials of check {name}: Ka = k_a, Kd = k_d, Ks = k_s, Ns = p (exact)"]
    for i, o in enumerate(obs):
        mtl += [f"newmtl object{i}", "Ka " + " ".join(f"{x:.9g}" for x in o["ka"]),
                "Kd " + " ".join(f"{x:.9g}" for x in o["kd"]), "Ks " + " ".join(f"{x:.9g}" for x in o["ks"]),
                f"Ns {o['p']:.9g}", "illum 2"]
        if i in textures:
            mtl.append(f"# filter {o['filter']}, wrap {o['wrap']}")
            mtl.append(f"map_Kd {textures[i]}")
    (folder / f"{name}.mtl").write_text("\n".join(mtl) + "\n")
    return folder / f"{name}.obj"


def export(sc, folder: Path, formats=FORMATS) -> dict:
    """Write check scene ``sc`` into ``folder``: {format: path}."""
    folder.mkdir(parents=True, exist_ok=True)
    obs = objects(sc)
    textures = {}
    for i, o in enumerate(obs):
        if o["texture"] is not None:
            if o["uv"] is None:
                raise RasterError("a texture on a mesh without UVs", f"{sc.path} objects[{i}]")
            textures[i] = _texture_name(sc.name, i, Path(o["texture"]))
            shutil.copyfile(o["texture"], folder / textures[i])
    out, desc = {}, description(sc)         # the settings every format carries, once
    if "json" in formats:
        out["json"] = write_json(sc, desc, obs, folder, textures)
    if "gltf" in formats:
        out["gltf"] = write_gltf(sc, desc, obs, folder)
    if "obj" in formats:
        out["obj"] = write_obj(sc, desc, obs, folder, textures)
    return out
