"""Mitsuba 3 as a renderer of the suite's exported scenes: an example adapter.

    raster suite run --renderer '.venv/bin/python examples/mitsuba_renderer.py --spp 64 {scene} {out}'

It reads NAME.json (`raster suite export`) and builds the Mitsuba scene from it alone: the
triangles as an mi.Mesh filled from the arrays, the camera from the exported eye, target, up and
field of view, a box reconstruction filter (each pixel its own area average), the lights as
Mitsuba's point and directional emitters, the ambient term as an area emitter of radiance
k_a I_a, and the lecture's Blinn-Phong as the harness's BSDF with its local-shading integrator
(references/plugins.py: direct light from every emitter, no shadows). With Mitsuba's independent
sampler at m spp a pixel is an average of m independent samples, the judge's model of a renderer;
m is written as the EXR attribute raster:spp.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def build(scene: dict, folder: Path, spp: int, sampler: str) -> dict:
    import mitsuba as mi
    cam = scene["camera"]
    T = mi.ScalarTransform4f
    d = {"type": "scene",
         "integrator": {"type": "local_shading"},
         "sensor": {"type": "perspective", "fov": cam["fov_y_degrees"], "fov_axis": "y",
                    "near_clip": cam["near"], "far_clip": cam["far"],
                    "to_world": T().look_at(origin=cam["eye"], target=cam["target"], up=cam["up"]),
                    "film": {"type": "hdrfilm", "width": scene["film"]["width"], "height": scene["film"]["height"],
                             "rfilter": {"type": "box"}, "pixel_format": "rgb", "component_format": "float32"},
                    "sampler": {"type": sampler, "sample_count": spp}}}
    for i, l in enumerate(scene["lights"]):
        if l["type"] == "point":
            d[f"light{i}"] = {"type": "point", "position": l["position"],
                              "intensity": {"type": "rgb", "value": l["intensity"]}}
        elif l["type"] == "directional":
            d[f"light{i}"] = {"type": "directional", "direction": l["direction"],
                              "irradiance": {"type": "rgb", "value": l["irradiance"]}}
    for i, obj in enumerate(scene["objects"]):
        mat = obj["material"]
        if mat["shading"] != "phong":
            sys.exit("Mitsuba shades per sample: phong shading only")
        if "kd_texture" in mat:
            t = mat["kd_texture"]
            kd = mi.load_dict({"type": "bitmap", "filename": str(folder / t["file"]), "wrap_mode": t["wrap"],
                               # no mip-maps in Mitsuba: at high spp its bilinear bitmap is the true average
                               "filter_type": "nearest" if t["filter"] == "nearest" else "bilinear"})
        else:
            kd = mi.load_dict({"type": "rgb", "value": mat["kd"]})
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": "blinn_phong", "kd": kd, "ks": mi.ScalarColor3f(mat["ks"]),
                                      "p": float(mat["p"])})
        emitted = np.asarray(mat["ka"]) * np.asarray(scene["ambient"])
        if emitted.any():
            props["emitter"] = mi.load_dict({"type": "area", "radiance": {"type": "rgb", "value": emitted.tolist()}})
        pos, faces = np.asarray(obj["positions"], "f4"), np.asarray(obj["triangles"], "u4")
        m = mi.Mesh(f"object{i}", vertex_count=len(pos), face_count=len(faces), props=props,
                    has_vertex_normals=True, has_vertex_texcoords="uv" in obj)
        params = mi.traverse(m)
        params["vertex_positions"] = pos.ravel()
        params["faces"] = faces.ravel()
        params["vertex_normals"] = np.asarray(obj["normals"], "f4").ravel()
        if "uv" in obj:
            uv = np.asarray(obj["uv"], "f4")
            params["vertex_texcoords"] = np.stack([uv[:, 0], 1 - uv[:, 1]], 1).ravel()   # Mitsuba's v = 0: row 0
        params.update()
        d[f"object{i}"] = m
    return d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path, help="NAME.json from raster suite export")
    ap.add_argument("out", type=Path, help="the EXR to write")
    ap.add_argument("--spp", type=int, default=64, help="samples per pixel (default 64)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    from references import plugins            # the lecture's Blinn-Phong and the local-shading integrator
    plugins.register()
    scene = json.loads(a.scene.read_text())
    img = np.array(mi.render(mi.load_dict(build(scene, a.scene.parent, a.spp, "independent")), seed=a.seed,
                             spp=a.spp), np.float32)
    import OpenImageIO as oiio
    spec = oiio.ImageSpec(img.shape[1], img.shape[0], 3, oiio.FLOAT)
    spec.attribute("raster:spp", a.spp)
    out = oiio.ImageOutput.create(str(a.out))
    out.open(str(a.out), spec)
    out.write_image(np.ascontiguousarray(img[..., :3]))
    out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
