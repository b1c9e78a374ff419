"""A structure-aware fuzzer: hypothesis builds whole scene documents from the scene grammar (every
table, key and light or object kind, with values that are valid, extreme or of the wrong type), not
mutations of one base scene. Each renders to a finite image or fails with exit code 2 and one line;
exit 70 (a bug) or a traceback fails the test, and hypothesis shrinks it to a minimal scene."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from cli.main import main
from test_fuzz import document

EXAMPLES = int(os.environ.get("RASTER_GRAMMAR_CASES", "300"))     # the full tier's documents
QUICK = min(60, EXAMPLES)       # the quick tier's (hypothesis's own random draws: another 240 in the full tier)
finite = st.floats(-1e3, 1e3, allow_nan=False)
extreme = st.sampled_from([0.0, -0.0, 1e-320, 1e308, -1e308, math.inf, -math.inf, math.nan])
number = st.one_of(finite, finite, finite, extreme, st.integers(-10, 10))
# no surrogates: TOML cannot spell them (the file would only test the TOML parser)
wrong = st.one_of(st.text(st.characters(blacklist_categories=("Cs",)), max_size=5), st.booleans(),
                  st.lists(st.integers(), max_size=2), st.just({}))
good3 = st.lists(finite, min_size=3, max_size=3)


def pick(valid, invalid):
    """Mostly a valid value (so that many scenes get as far as rendering), one time in ten an invalid one."""
    return st.sampled_from([True] * 9 + [False]).flatmap(lambda ok: valid if ok else invalid)


vec3 = pick(good3, st.one_of(st.lists(number, min_size=3, max_size=3), st.lists(number, max_size=5), wrong))
colour = pick(st.one_of(st.lists(st.floats(0, 50), min_size=3, max_size=3), st.floats(0, 50)), st.one_of(number, vec3))


def maybe(d: dict, draw) -> dict:
    """Some keys dropped (defaults), and now and then an unknown one."""
    out = {k: v for k, v in d.items() if draw(st.booleans()) or draw(st.booleans())}
    if not draw(st.sampled_from([True] * 40 + [False])):
        out[draw(st.sampled_from(["fvo", "colour", "x" * 40]))] = draw(number)
    return out


@st.composite
def camera(draw):
    return maybe({"eye": draw(vec3), "target": draw(vec3), "up": draw(vec3),
                  "fov": draw(pick(st.floats(1, 179), number)), "near": draw(pick(st.floats(0.001, 1), number)),
                  "far": draw(pick(st.floats(2, 1e4), number))}, draw)


@st.composite
def film(draw):
    size = pick(st.integers(1, 24), st.one_of(st.integers(-2, 0), st.just(100000), wrong))
    return maybe({"width": draw(size), "height": draw(size)}, draw)


@st.composite
def render(draw):
    return maybe({"spp": draw(pick(st.sampled_from([1, 2, 4, 9]), st.one_of(st.integers(-1, 5000), wrong))),
                  "shading": draw(pick(st.sampled_from(["flat", "gouraud", "phong"]), wrong)),
                  "precision": draw(pick(st.sampled_from(["single", "double"]), wrong)),
                  "cull_backfaces": draw(pick(st.booleans(), wrong)),
                  "shading_rate": draw(pick(st.sampled_from(["sample", "pixel"]), wrong)),
                  "shader": draw(pick(st.sampled_from(["blinn_phong", "normal", "depth", "diffuse_texture"]),
                                       st.one_of(st.sampled_from(["none:f", "x\x00y"]), wrong))),
                  # coverage and shading samples now and then (each new pattern compiles its kernels)
                  **({"coverage_samples": draw(pick(st.sampled_from([4, 16]), st.one_of(st.integers(-1, 70), wrong))),
                      "shading_samples": draw(pick(st.sampled_from([1, 4, 16]), st.one_of(st.integers(-1, 20), wrong)))}
                     if draw(st.sampled_from([True] + [False] * 4)) else {})}, draw)


@st.composite
def light(draw):
    kind = draw(pick(st.sampled_from(["point", "directional", "ambient"]), wrong))
    return maybe({"type": kind, "position": draw(vec3), "direction": draw(vec3),
                  "intensity": draw(colour), "irradiance": draw(colour)}, draw)


@st.composite
def material(draw):
    return maybe({"ka": draw(colour), "kd": draw(colour), "ks": draw(colour),
                  "p": draw(pick(st.floats(0, 200), number)),
                  "texture": draw(pick(st.just("t.png"), st.sampled_from(["missing.png", ".", "/dev/zero", "a\x00b.png"]))),
                  "filter": draw(pick(st.sampled_from(["nearest", "bilinear"]), wrong)),
                  "wrap": draw(pick(st.sampled_from(["repeat", "clamp", "mirror"]), wrong))}, draw)


@st.composite
def obj(draw):
    d = {"shape": draw(pick(st.sampled_from(["sphere", "uv_sphere", "plane", "cube"]), wrong)),
         "mesh": draw(pick(st.just("m.obj"), st.sampled_from(["missing.obj", "/dev/zero", ".."]))),
         "radius": draw(pick(st.floats(0.1, 3), number)), "subdivisions": draw(pick(st.integers(0, 3), st.one_of(st.integers(-3, 40), wrong))),
         "segments": draw(pick(st.integers(3, 16), number)), "size": draw(pick(st.floats(0.1, 5), number)),
         "translate": draw(vec3), "rotate": draw(vec3), "scale": draw(pick(st.floats(0.1, 3), number)),
         "shading": draw(pick(st.sampled_from(["flat", "gouraud", "phong"]), wrong)),
         "normals": draw(pick(st.sampled_from(["average", "area", "angle", "analytic", "file"]), wrong)),
         "material": draw(material())}
    d = maybe(d, draw)
    if "shape" in d and "mesh" in d and draw(st.booleans()):
        del d[draw(st.sampled_from(["shape", "mesh"]))]     # mostly exactly one of them, as the grammar wants
    return d


@st.composite
def scene(draw):
    doc = {"camera": draw(camera()), "film": draw(film()), "render": draw(render()),
           "lights": draw(st.lists(light(), max_size=3)), "objects": draw(st.lists(obj(), max_size=3))}
    return maybe(doc, draw)


def test_generated_scenes_render_or_fail_in_one_line(tmp_path_factory):
    settings(max_examples=QUICK, deadline=None, suppress_health_check=list(HealthCheck))(
        given(scene())(lambda doc: one_document(tmp_path_factory, doc)))()


@pytest.mark.slow
def test_generated_scenes_render_or_fail_in_one_line_full_count(tmp_path_factory):
    if EXAMPLES > QUICK:
        settings(max_examples=EXAMPLES - QUICK, deadline=None, suppress_health_check=list(HealthCheck))(
            given(scene())(lambda doc: one_document(tmp_path_factory, doc)))()


def one_document(tmp_path_factory, doc):
    tmp = tmp_path_factory.mktemp("g")
    (tmp / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    from test_fuzz_files import image
    image(tmp / "t.png", 4, 4, 3)
    path = tmp / "s.toml"
    path.write_text(document(doc), encoding="utf-8")
    out = tmp / "o.exr"
    import io
    import contextlib
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["render", str(path), "-o", str(out)])
    err = err.getvalue()
    assert code in (0, 2), f"exit {code}: {err}\n{document(doc)}"
    if code == 2:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert not out.exists()
    else:
        from raster import compare
        px, names, _ = compare.read(out)
        assert np.isfinite(px[..., [names.index(c) for c in "RGBA"]]).all(), document(doc)
