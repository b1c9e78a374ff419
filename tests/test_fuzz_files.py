"""Damaged asset files, format by format: meshes (OBJ, PLY, STL, glTF binary) and textures (PNG, EXR,
HDR) that are truncated, hold NaN, index past their vertices, have the wrong channel count or size,
or have names that are not UTF-8. Each renders to a finite image or fails with exit code 2 and one
line naming the file: never a traceback, never exit 70, never a file left behind."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from cli.main import main
from raster import geometry
from test_cli import GOOD

ROOT = Path(__file__).resolve().parents[1]
# test_cli's scene, with its object left to each case
SCENE = GOOD.replace('shape = "sphere"\nsubdivisions = 2\n', "{object}\n")
assert "{object}" in SCENE


def _mesh():
    return geometry._trimesh().creation.icosphere(subdivisions=1)


def mesh_bytes(fmt: str) -> bytes:
    data = _mesh().export(file_type=fmt)
    return data.encode() if isinstance(data, str) else data


def obj_text(vertices, faces) -> bytes:
    return ("".join(f"v {x} {y} {z}\n" for x, y, z in vertices)
            + "".join(f"f {a} {b} {c}\n" for a, b, c in faces)).encode()


def ply_text(vertices, faces) -> bytes:
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(vertices)}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    return (head + "".join(f"{x} {y} {z}\n" for x, y, z in vertices)
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)).encode()


def stl_text(triangles) -> bytes:
    body = "".join("facet normal 0 0 1\nouter loop\n" + "".join(f"vertex {x} {y} {z}\n" for x, y, z in t)
                   + "endloop\nendfacet\n" for t in triangles)
    return f"solid s\n{body}endsolid s\n".encode()


TRI = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)]
MESHES = {
    "obj valid": ("obj", lambda: mesh_bytes("obj")),
    "ply valid": ("ply", lambda: mesh_bytes("ply")),
    "stl valid": ("stl", lambda: mesh_bytes("stl")),
    "glb valid": ("glb", lambda: mesh_bytes("glb")),
    **{f"{fmt} truncated {q}": (fmt, (lambda fmt=fmt, q=q: mesh_bytes(fmt)[: int(len(mesh_bytes(fmt)) * q)]))
       for fmt in ("obj", "ply", "stl", "glb") for q in (0.0, 0.1, 0.5, 0.97)},
    "obj nan": ("obj", lambda: obj_text([(float("nan"), 0, 0), *TRI[1:]], [(1, 2, 3)])),
    "obj inf": ("obj", lambda: obj_text([(1e400, 0, 0), *TRI[1:]], [(1, 2, 3)])),
    "obj index past the end": ("obj", lambda: obj_text(TRI, [(1, 2, 9)])),
    "obj index zero": ("obj", lambda: obj_text(TRI, [(0, 1, 2)])),
    "ply nan": ("ply", lambda: ply_text([(float("nan"), 0, 0), *TRI[1:]], [(0, 1, 2)])),
    "ply index past the end": ("ply", lambda: ply_text(TRI, [(0, 1, 7)])),
    "ply negative index": ("ply", lambda: ply_text(TRI, [(0, 1, -5)])),
    "stl nan": ("stl", lambda: stl_text([[(float("nan"), 0, 0), *TRI[1:]]])),
    "stl empty": ("stl", lambda: b"solid s\nendsolid s\n"),
    "glb garbage": ("glb", lambda: b"glTF" + bytes(range(256)) * 4),
    "obj not utf-8 inside": ("obj", lambda: b"# \xff\xfe\n" + obj_text(TRI, [(1, 2, 3)])),
}


def check(code: int, err: str, out: Path, name: str):
    assert code in (0, 2), f"{name}: exit {code}: {err}"
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, f"{name}: {err}"
        assert not out.exists(), f"{name}: output left after an error"
    else:
        from raster import compare
        px, names, _ = compare.read(out)
        rgba = px[..., [names.index(c) for c in "RGBA"]]      # (Z is inf where nothing is seen)
        assert np.isfinite(rgba).all(), f"{name}: NaN or Inf rendered"


def render(tmp_path: Path, obj_line: str, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE.format(object=obj_line))
    out = tmp_path / "o.exr"
    code = main(["render", str(scene), "-o", str(out)])
    return code, capsys.readouterr().err, out


@pytest.mark.parametrize("case", list(MESHES))
def test_damaged_meshes(case, tmp_path, capsys):
    fmt, make = MESHES[case]
    (tmp_path / f"m.{fmt}").write_bytes(make())
    code, err, out = render(tmp_path, f'mesh = "m.{fmt}"', capsys)
    check(code, err, out, case)
    if "valid" in case:
        assert code == 0, err
    if code == 2:
        assert f"m.{fmt}" in err                             # the message names the file
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([f"m.{fmt}", "s.toml"] + (["o.exr"] if code == 0 else []))


def image(path: Path, w: int, h: int, c: int, fmt=oiio.UINT8):
    spec = oiio.ImageSpec(w, h, c, fmt)
    buf = oiio.ImageBuf(spec)
    buf.set_pixels(oiio.ROI(), np.full((h, w, c), 0.5, np.float32))
    from raster.image import oiio_path
    with oiio_path(path) as name:
        assert buf.write(name), buf.geterror()


IMAGES = {
    **{f"{ext} {c} channels": (ext, c, 4, 4) for ext in ("png", "exr", "hdr") for c in (1, 2, 3, 4)
       if not (ext == "hdr" and c != 3)},
    "png 65536x1": ("png", 3, 65536, 1),
    "exr 1x65536": ("exr", 3, 1, 65536),
}


@pytest.mark.parametrize("case", list(IMAGES))
@pytest.mark.parametrize("truncate", [None, 0.0, 0.3, 0.9])
def test_damaged_textures(case, truncate, tmp_path, capsys):
    ext, c, w, h = IMAGES[case]
    path = tmp_path / f"t.{ext}"
    image(path, w, h, c, oiio.FLOAT if ext in ("exr", "hdr") else oiio.UINT8)
    if truncate is not None:
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * truncate)])
    code, err, out = render(tmp_path, f'shape = "plane"\nmaterial = {{ texture = "t.{ext}" }}', capsys)
    name = f"{case}, truncated to {truncate}" if truncate is not None else case
    check(code, err, out, name)
    if truncate is None:
        assert code == 0, f"{name}: {err}"
    if code == 2:
        assert f"t.{ext}" in err


@pytest.mark.parametrize("w,h", [(0, 4), (4, 0), (0, 0)])
def test_a_png_with_no_pixels(w, h, tmp_path, capsys):
    """A PNG whose header says 0 x 4, 4 x 0 or 0 x 0 (libpng refuses it): one line, exit 2."""
    image(tmp_path / "t.png", 4, 4, 3)
    data = bytearray((tmp_path / "t.png").read_bytes())
    data[16:20] = w.to_bytes(4, "big")                       # IHDR width
    data[20:24] = h.to_bytes(4, "big")                       # and height
    (tmp_path / "t.png").write_bytes(bytes(data))
    code, err, out = render(tmp_path, 'shape = "plane"\nmaterial = { texture = "t.png" }', capsys)
    check(code, err, out, f"{w}x{h} png")
    assert code == 2


def test_file_names_that_are_not_utf8(tmp_path, capsys):
    """Linux names are bytes: a folder, scene, mesh, texture and output whose names are not UTF-8
    (Python sees them with surrogate escapes; OpenImageIO's binding refused them with a TypeError).
    They render, and a message about one is still one printable line."""
    folder = tmp_path / os.fsdecode(b"d\xff")
    folder.mkdir()
    image(folder / "t.png", 4, 4, 3)
    (folder / "m.obj").write_bytes(obj_text(TRI, [(1, 2, 3)]))
    scene = folder / (os.fsdecode(b"s\xfe") + ".toml")
    scene.write_text(SCENE.format(object='mesh = "m.obj"\nmaterial = { texture = "t.png" }')
                     .replace("[0.0, 1.0, 3.0]", "[0.3, 0.3, 3.0]\ntarget = [0.3, 0.3, 0.0]"))
    out = folder / (os.fsdecode(b"o\xfd") + ".exr")
    code = main(["render", str(scene), "-o", str(out)])
    err = capsys.readouterr().err
    check(code, err, out, "non-UTF-8 names")
    assert code == 0, err
    from raster import compare
    px, names, _ = compare.read(out)
    assert px[..., names.index("A")].sum() > 0
    assert sorted(os.fsencode(p.name) for p in folder.iterdir()) == sorted([b"m.obj", b"o\xfd.exr", b"s\xfe.toml",
                                                                            b"t.png"])
    scene.write_text(SCENE.format(object='mesh = "missing.obj"'))
    code = main(["render", str(scene), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "\\udcfe" in err, err
