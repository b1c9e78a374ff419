"""The Mitsuba harness's own tables in a scene file, [reference] and [check]: their keys, defaults
and checks. The core scene parser keeps these tables as written; importing this module (which
``references`` does) registers the parsers below with it, so every scene the harness loads has
them validated, with the file and the key named in every error. ``ensure`` validates a scene that
was loaded before.
"""
from __future__ import annotations

from raster import scene as scene_mod
from raster.compare import Options
from raster.scene import SHADINGS
from raster.schema import boolean, choice, integer, number, string

from .topics import TOPICS

# The Mitsuba reference of a check scene (references/, `raster reference build`).
REFERENCE_KEYS = {
    "geometry": ("mesh", choice("mesh", "analytic")),   # our triangles, or Mitsuba's exact shapes
    "shadows": (False, boolean),          # cast shadow rays (the rasterizer has no shadows: reference-only)
    "bounces": (0, integer(0, 16)),       # indirect bounces (reference-only)
    "spp": (64, integer(1, 1 << 16)),     # Mitsuba samples per pixel in each batch
    "batches": (64, integer(2, 256)),     # K independent batches: the per-pixel standard error
    "seed": (1, integer(0, 1 << 30)),     # batch k uses seed + k
    # Mitsuba's sampler; each batch is an independent randomization of it. stratified: sharp enough
    # for every mutation the checks must catch, and not so sharp that the rasterizer needs more than
    # 1024 spp to be converged against it (docs/statistics.md)
    "sampler": ("stratified", choice("stratified", "multijitter", "ldsampler", "independent")),
    "variant": ("llvm_ad_rgb", choice("llvm_ad_rgb", "cuda_ad_rgb")),
    "bsdf": ("auto", choice("auto", "diffuse", "blinn_phong")),   # auto: Mitsuba's diffuse where k_s = 0
    # who renders it: Mitsuba, or references/analytic.py's numpy closed form on the scene's own
    # triangles at each object's shading frequency (flat and Gouraud, which Mitsuba cannot shade)
    "renderer": ("mitsuba", choice("mitsuba", "closed_form")),
}
# How `raster validate` judges a check scene against its reference (defaults: raster.compare.Options).
_CMP = Options()                         # the comparison's thresholds are written once, there
CHECK_KEYS = {
    "kind": ("image", choice("image", "highlight")),
    # the lecture's topics this check judges (ids of references/topics.py TOPICS): a grade per topic
    "topics": ([], None),
    "alpha": (_CMP.alpha, number(0, 1, lo_open=True, hi_open=True)),  # chance a correct render fails any test
    "floor": (None, number(0)),          # relative float32 floor (default: the reference's, from its p)
    "floor_abs": (None, number(0)),      # absolute floor, x the reference's peak (default: the reference's)
    "spread": (_CMP.spread, number(0, lo_open=True)),   # within-pixel std / mean that makes a pixel an edge
    "edge_threshold": (_CMP.edge_threshold, number(0)),  # edge pixels: error allowed (x the image's peak) ...
    "edge_fraction": (_CMP.edge_fraction, number(0, 1)), # ... and the fraction of them allowed past it
    # judge the means of this many bands of distance instead of the pixels (mip-mapped textures,
    # biased per pixel by design: raster.compare.Options.bands)
    "bands": (None, integer(2, 64)),
    # highlight checks: the variants reported (the scene as written is the one gated) and the tolerances
    "shadings": (["flat", "gouraud", "phong"], None),
    "subdivisions": ([1, 5], None),
    "gate": (None, string),                  # if given, it must name the scene as written ("phong:7")
    "peak_pixels": (1.5, number(0)),      # peak position, pixels
    "peak_value": (0.03, number(0)),      # peak value, relative
    "half_area": (0.05, number(0)),       # area above half the peak, relative
}


def parse_reference(ctx, raw: dict) -> dict:
    return scene_mod.table(ctx, raw, REFERENCE_KEYS, "[reference]")


def parse_check(ctx, raw: dict) -> dict:
    check = scene_mod.table(ctx, raw, CHECK_KEYS, "[check]")
    if not isinstance(check["shadings"], list) or not isinstance(check["subdivisions"], list):
        ctx.fail("[check]", "shadings and subdivisions must be lists")
    for s_ in check["shadings"]:
        if s_ not in SHADINGS:
            ctx.fail("[check] shadings", f"unknown shading {s_!r} (choose from: {', '.join(SHADINGS)})")
    if not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= 8 for n in check["subdivisions"]):
        ctx.fail("[check] subdivisions", "expected a list of integers 0..8")
    topics = check["topics"]
    if not isinstance(topics, list) or not all(isinstance(t, str) for t in topics):
        ctx.fail("[check] topics", f"expected a list of topic names (choose from: {', '.join(TOPICS)})")
    for t in topics:
        if t not in TOPICS:
            ctx.fail("[check] topics", f"unknown topic {t!r} (choose from: {', '.join(TOPICS)})")
    if len(set(topics)) != len(topics):
        ctx.fail("[check] topics", "names a topic twice")
    return check


def defaults() -> dict:
    """[reference] with every key at its default."""
    return {k: v[0] for k, v in REFERENCE_KEYS.items()}


def ensure(sc: scene_mod.Scene) -> scene_mod.Scene:
    """``sc`` with [reference] and [check] validated (a scene parsed before the harness was imported
    holds them as written)."""
    if not sc.harness_parsed:
        ctx = scene_mod._Ctx(str(sc.path or "scene"))
        if sc.reference is not None:
            sc.reference = parse_reference(ctx, sc.reference)
        if sc.check is not None:
            sc.check = parse_check(ctx, sc.check)
        sc.harness_parsed = True
    return sc


scene_mod.register_table("reference", parse_reference)
scene_mod.register_table("check", parse_check)
