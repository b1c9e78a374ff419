"""A raster scene, translated to Mitsuba 3 (``mi.load_dict``), and rendered in batches.

The one place where raster's conventions meet Mitsuba's (see ../shared/FACTS.md):

- geometry: the very triangles raster renders, world space, through ``mi.Mesh``
  (vertex normals for Gouraud and Phong objects, none for flat ones, so Mitsuba shades
  those with the face normal); or Mitsuba's analytic sphere / rectangle / cube when
  ``[reference] geometry = "analytic"``;
- camera: ``perspective`` with fov_axis = "y" and look_at(eye, target, up), whose rays are
  raster's pinhole rays; a ``box`` pixel filter and a float32 ``hdrfilm``, so that a pixel
  is its area average in both renderers;
- UVs: raster's (u, v) (OBJ convention, v up) become (u, 1 - v), since Mitsuba's bitmap
  puts v = 0 at the image's first row;
- lights: ``point`` (intensity I, 1/r^2 built in) and ``directional`` (irradiance); the
  ambient term k_a I_a is an ``area`` emitter of that radiance on each shape;
- materials: Mitsuba's own ``diffuse`` where no object has k_s > 0 (reflectance k_d, and
  every light scaled by pi, since Mitsuba's diffuse is k_d / pi), else the project's
  Blinn-Phong BSDF plugin (references/plugins.py).
"""
from __future__ import annotations

import math

import numpy as np

from raster import geometry, vertex
from raster.lights import ambient_sum
from raster.errors import RasterError
from raster.scene import Scene

from . import tables


def _mi():
    import mitsuba as mi
    return mi


def set_variant(variant: str = "llvm_ad_rgb"):
    mi = _mi()
    if mi.variant() != variant:
        try:
            mi.set_variant(variant)
        except Exception as e:
            raise RasterError(f"Mitsuba variant {variant!r} is not available here ({e})", "[reference] variant")
    from . import plugins
    plugins.register()
    return mi


def uses_mitsuba_diffuse(scene: Scene) -> bool:
    choice = (scene.reference or {}).get("bsdf", "auto")
    if choice == "auto":
        return all(max(o.material.ks) == 0 for o in scene.objects)
    return choice == "diffuse"


def _world_mesh(mi, name: str, obj, mesh: geometry.Mesh, with_normals: bool, children: dict):
    """An mi.Mesh holding the object's triangles in world space (raster's model transform);
    ``children`` (bsdf, emitter) are Mitsuba dicts attached to it."""
    pos, nrm = vertex.to_world(geometry.model_matrix(obj), mesh.positions, mesh.normals)
    has_uv = mesh.uv is not None
    props = mi.Properties()
    for key, child in children.items():
        props[key] = mi.load_dict(child)
    m = mi.Mesh(name, vertex_count=len(pos), face_count=len(mesh.faces), props=props,
                has_vertex_normals=with_normals, has_vertex_texcoords=has_uv)
    params = mi.traverse(m)
    params["vertex_positions"] = np.ravel(pos.astype(np.float32))
    params["faces"] = np.ravel(mesh.faces.astype(np.uint32))
    if with_normals:
        params["vertex_normals"] = np.ravel(nrm.astype(np.float32))
    if has_uv:
        uv = np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]], 1)
        params["vertex_texcoords"] = np.ravel(uv.astype(np.float32))
    params.update()
    return m


def _analytic(mi, obj):
    """Mitsuba's exact shape for a built-in object."""
    T = mi.ScalarTransform4f
    M = geometry.model_matrix(obj)
    if obj.shape in ("sphere", "uv_sphere"):
        return {"type": "sphere", "to_world": T(M.tolist()) @ T().scale(obj.radius)}
    if obj.shape == "plane":      # Mitsuba's rectangle is [-1, 1]^2 in z = 0 facing +z; ours lies in y = 0 facing +y
        return {"type": "rectangle", "to_world": T(M.tolist()) @ T().rotate([1, 0, 0], -90) @ T().scale(obj.size / 2)}
    if obj.shape == "cube":
        return {"type": "cube", "to_world": T(M.tolist()) @ T().scale(obj.size / 2)}
    raise RasterError("analytic geometry exists for the built-in shapes only", f"{obj.where}")


def _kd(mi, obj):
    m = obj.material
    if m.texture is not None:
        # the mip filters' truth is the pixel average, which Mitsuba's bilinear bitmap at high spp converges to
        filt = "nearest" if m.filter == "nearest" else "bilinear"
        return {"type": "bitmap", "filename": str(m.texture), "filter_type": filt, "wrap_mode": m.wrap}
    return {"type": "rgb", "value": list(m.kd)}


def has_specular(scene: Scene) -> bool:
    """Whether the reference evaluates a specular term: the Blinn-Phong BSDF on an object with k_s > 0."""
    return not uses_mitsuba_diffuse(scene) and any(max(o.material.ks) > 0 for o in scene.objects)


def _nearest_texel_size(scene: Scene) -> tuple[int, int] | None:
    """(W, H) of the scene's nearest-filtered texture (None: none); several sizes are refused."""
    import OpenImageIO as oiio
    sizes = set()
    for o in scene.objects:
        if o.material.texture is not None and o.material.filter == "nearest":
            from raster.image import oiio_path
            with oiio_path(o.material.texture) as name:
                spec = oiio.ImageInput.open(name).spec()
            sizes.add((spec.width, spec.height))
    if len(sizes) > 1:
        raise RasterError("the reference marks texel boundaries for one nearest-filtered texture size per scene; "
                          f"this one has {len(sizes)}", str(scene.path))
    return sizes.pop() if sizes else None


def to_dict(scene: Scene, spp: int, sampler: str | None = None, moments: bool = False, terms: str = "all") -> dict:
    """The Mitsuba scene dictionary of ``scene`` (raster's scene object).

    ``sampler``: Mitsuba's sampler (default: the scene's [reference] sampler); ``moments``: the
    integrator also writes the pixel averages of L^2 (L2.R, L2.G, L2.B); ``terms``: "all", or
    "ambient" (no point or directional light) or "no_specular" (k_s = 0 on every object), the
    partial images the store uses to split the reference into regions.
    """
    tables.ensure(scene)
    if scene.render.vertex_shader:
        raise RasterError(f"[render] vertex_shader = {scene.render.vertex_shader!r}: Mitsuba renders the scene's "
                          f"meshes as they are, it cannot run a vertex shader", str(scene.path or "scene"))
    mi = _mi()
    ref = scene.reference or {}
    cam = scene.camera
    T = mi.ScalarTransform4f
    d = {
        "type": "scene",
        "integrator": {"type": "local_shading", "shadows": bool(ref.get("shadows", False)),
                       "bounces": int(ref.get("bounces", 0)), "moments": moments},
        "sensor": {
            "type": "perspective", "fov": cam.fov, "fov_axis": "y",
            "near_clip": cam.near, "far_clip": cam.far,
            "to_world": T().look_at(origin=list(cam.eye), target=list(cam.target), up=list(cam.up)),
            "film": {"type": "hdrfilm", "width": scene.film.width, "height": scene.film.height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgba", "component_format": "float32"},
            "sampler": {"type": sampler or ref.get("sampler", "stratified"), "sample_count": spp},
        },
    }
    diffuse = uses_mitsuba_diffuse(scene)
    if moments:       # where the radiance jumps inside a pixel: the specular cut at n.l = 0, texel boundaries
        if has_specular(scene):
            d["integrator"]["cuts"] = sum(l.direct for l in scene.lights)
        texel = _nearest_texel_size(scene)
        if texel:
            d["integrator"]["texel_w"], d["integrator"]["texel_h"] = texel
    light_scale = math.pi if diffuse else 1.0
    ambient = ambient_sum(scene.lights)
    for i, l in enumerate(scene.lights):
        emitter = l.mitsuba(light_scale) if terms != "ambient" else None   # each type its own (lights.py)
        if emitter is not None:
            d[f"light_{i}"] = emitter
    analytic = ref.get("geometry", "mesh") == "analytic"
    for i, obj in enumerate(scene.objects):
        m = obj.material
        ks = (0.0, 0.0, 0.0) if terms == "no_specular" else m.ks
        children = {"bsdf": {"type": "diffuse", "reflectance": _kd(mi, obj)} if diffuse else
                    {"type": "blinn_phong", "kd": _kd(mi, obj), "ks": mi.ScalarColor3f(ks), "p": float(m.p)}}
        if ambient is not None:
            children["emitter"] = {"type": "area",
                                   "radiance": {"type": "rgb", "value": [float(x) for x in np.array(m.ka) * ambient]}}
        if analytic:
            d[f"object_{i}"] = dict(_analytic(mi, obj), **children)
        else:
            d[f"object_{i}"] = _world_mesh(mi, f"object_{i}", obj, geometry.object_mesh(obj),
                                           scene.shading_of(obj) != "flat", children)
    return d


def _render(mi, mscene, seed: int, spp: int) -> np.ndarray:
    return np.array(mi.render(mscene, seed=seed, spp=spp), dtype=np.float64)


def regions(full: np.ndarray, ambient: np.ndarray, no_specular: np.ndarray) -> np.ndarray:
    """Per pixel: 2 (highlight: the specular term is at least 10% of the pixel), 0 (dim: the
    direct light's diffuse and specular terms together are under 10% of it, or it is black),
    else 1 (lit). From the luminance (mean of R, G, B) of the reference and of its partial
    renders without direct light and without specular."""
    F, A, D = full.mean(-1), ambient.mean(-1), no_specular.mean(-1)
    out = np.ones(F.shape, np.float32)
    out[F - A <= 0.1 * F] = 0
    out[F - D >= 0.1 * np.maximum(F, 1e-30)] = 2
    out[F <= 0] = 0
    return out


FLUSH = 1e-28       # pixel values below this are 0 in every unit (render_unit)


def units(scene: Scene, seed: int | None = None) -> list[tuple[str, int]]:
    """The reference's independent work units, (kind, seed), in the fixed order they are combined:
    K batches of the moments integrator, then the AOVs, then the partial renders that split the image
    into regions (one batch each: they only classify)."""
    ref = scene.reference
    K = ref["batches"]
    seed = ref["seed"] if seed is None else seed
    out = [("moments", seed + k) for k in range(K)] + [("aov", seed + K)]
    if any(l.direct for l in scene.lights):
        out.append(("ambient", seed + K + 1))
        if has_specular(scene):
            out.append(("no_specular", seed + K + 2))
    return out


def unit_dict(scene: Scene, kind: str) -> dict:
    """The Mitsuba scene of one kind of unit."""
    spp = scene.reference["spp"]
    if kind == "moments":
        return to_dict(scene, spp, moments=True)
    if kind == "aov":
        d = to_dict(scene, spp)
        d["integrator"] = {"type": "shape_depth"}     # plugins.ShapeDepth: the shape's place in the scene
        return d
    return to_dict(scene, spp, terms=kind)          # "ambient", "no_specular"


def render_unit(scene: Scene, kind: str, seed: int, cache: dict | None = None) -> np.ndarray:
    """One unit's image, (H, W, C) float64; ``cache`` keeps each kind's loaded Mitsuba scene."""
    mi = set_variant(scene.reference["variant"])
    if cache is None or kind not in cache:
        mscene = mi.load_dict(unit_dict(scene, kind))
        if cache is not None:
            cache[kind] = mscene
    else:
        mscene = cache[kind]
    img = _render(mi, mscene, seed, scene.reference["spp"])
    # Samples in the denormal range (a lobe (n.h)^p underflowing, its square) are flushed to zero
    # or not depending on the process (a fresh Dask worker did, the CLI after its imports did not),
    # which changes a pixel's sum by up to spp x 1.2e-38: visible in the float32 bits only of
    # pixels below about 4e-31. Below FLUSH, physically nothing, every unit says 0, so that a
    # build is bit for bit the same wherever its units ran.
    img[np.abs(img) < FLUSH] = 0.0
    return img[..., -2:] if kind == "aov" else img          # shape, depth (after R, G, B, A)


def serial(scene: Scene, specs: list[tuple[str, int]], progress=None) -> list[np.ndarray]:
    """Run the units here, in order; ``progress(k, K)`` after each moments batch."""
    cache, out = {}, []
    K = sum(kind == "moments" for kind, _ in specs)
    for kind, seed in specs:
        out.append(render_unit(scene, kind, seed, cache))
        if progress and kind == "moments":
            progress(len(out), K)
    return out


def machine_kind(variant: str | None = None) -> dict:
    """What a unit's floating-point result depends on besides its inputs: on Dr.Jit's LLVM backend
    the CPU, its vector features and the packet width (lanes) kernels are compiled for. Two machines
    of one kind give the same bits; an 8-lane AVX2 machine and a 16-lane AVX-512 one differ by float
    rounding (about 1e-6 relative, FACTS.md)."""
    import platform
    if variant is not None and not variant.startswith("llvm"):
        return {"backend": variant, "machine": platform.machine()}
    import drjit as dr
    from raster import backend
    dr.llvm.Float(0)                                     # the LLVM backend initialised (its target known)
    core = backend._core()
    if core is None:
        return {"backend": "llvm", "machine": platform.machine(), "lanes": None, "features": None}
    cpu, features, width, _ = core
    vector = sorted(f for f in (features() or b"").decode().split(",")
                    if f.startswith("+") and any(k in f for k in ("avx", "sse", "fma", "neon", "sve")))
    return {"backend": "llvm", "machine": platform.machine(), "cpu": (cpu() or b"").decode(),
            "lanes": int(width()), "features": ",".join(vector)}


def combine_machines(kinds: list[dict], name: str) -> list[dict]:
    """The machine kinds the units of one reference ran on, with their unit counts; a RasterError
    when they differ in lane width or CPU features: the reference would then depend on which unit
    ran where (docs/distributed.md)."""
    groups = {}
    for k in kinds:
        key = (k.get("backend"), k.get("lanes"), k.get("features"))
        groups.setdefault(key, dict(k, units=0))["units"] += 1
    if len(groups) > 1:
        said = "; ".join(f"{g['units']} unit(s) at {g.get('lanes')} lanes ({g.get('cpu', g.get('machine'))}: "
                         f"{g.get('features') or 'no vector features'})" for g in groups.values())
        raise RasterError(f"its units ran on machines of different kinds ({said}): Dr.Jit's results differ by "
                          f"float rounding between them (about 1e-6 relative), so the reference would depend on "
                          f"where each unit ran; build it on machines of one kind (docs/distributed.md)", name)
    return list(groups.values())


def render_batches(scene: Scene, progress=None, seed: int | None = None, runner=None) -> dict:
    """Render the reference: K batches of spp samples per pixel with seeds seed + k.

    ``runner(scene, units, progress)`` renders the units (:func:`units`) and returns their images
    in the units' order: :func:`serial` by default, or references.distributed's on a Dask cluster.
    They are combined here in that fixed order, so a build is the same wherever its units ran.

    Returns numpy arrays: mean (H, W, 3), se (H, W, 3) (the standard error of the mean
    over the batches: the batches are independent randomizations of the scene's sampler,
    stratified by default, so that se is honest however well the sampler stratifies),
    spread (H, W, 3) (the standard deviation of the radiance inside each pixel, from
    E[L^2] - E[L]^2 over all K spp samples), cut (H, W) (1 where the radiance jumps inside the
    pixel other than at a silhouette: the specular term's cut at n.l = 0, a nearest-filtered
    texel boundary), alpha (H, W) (fraction of rays that hit),
    shape (H, W) and depth (H, W) (pixel averages of the shape hit, by its place in the scene, and
    of the distance to it: plugins.ShapeDepth),
    region (H, W) (see :func:`regions`), and the settings used.
    """
    ref = scene.reference
    K, spp = ref["batches"], ref["spp"]
    seed = ref["seed"] if seed is None else seed
    specs = units(scene, seed)
    rendered = (runner or serial)(scene, specs, progress)
    # a runner's unit may come with the kind of machine it ran on (references.distributed); the
    # serial one's ran here
    here = None
    kinds = []
    for r in rendered:
        if isinstance(r, tuple):
            kinds.append(r[1])
        else:
            here = here or machine_kind(ref["variant"])
            kinds.append(here)
    rendered = [r[0] if isinstance(r, tuple) else r for r in rendered]
    machines = combine_machines(kinds, scene.name)
    images = {kind: img for (kind, _), img in zip(specs[K:], rendered[K:])}
    b = np.stack(rendered[:K])
    mean = b.mean(axis=0)
    se = b[..., :3].std(axis=0, ddof=1) / math.sqrt(K)
    spread = np.sqrt(np.maximum(mean[..., 4:7] - mean[..., :3] ** 2, 0.0))
    # a jump inside the pixel: an indicator (n.l > 0, a texel's parity) that is neither 0 nor 1 all over it
    ind = mean[..., 7:]
    cut = ((ind > 1e-6) & (ind < 1 - 1e-6)).any(-1) if ind.shape[-1] else np.zeros(mean.shape[:2], bool)
    aovs = images["aov"]
    full = mean[..., :3]
    ambient = images["ambient"][..., :3] if "ambient" in images else full
    no_spec = images["no_specular"][..., :3] if "no_specular" in images else full
    return {"mean": full, "se": se, "spread": spread, "alpha": mean[..., 3], "shape": aovs[..., 0],
            "depth": aovs[..., 1], "region": regions(full, ambient, no_spec), "cut": cut.astype(np.float32),
            "settings": {"variant": ref["variant"], "sampler": ref["sampler"], "spp": spp, "batches": K,
                         "seeds": [seed + k for k in range(K)], "machines": machines}}
