"""Scene geometry: built-in shapes, mesh files (through trimesh) and model transforms.

A :class:`Mesh` is plain numpy data in object space, the form every later stage
starts from:

- ``positions``: (V, 3) float64, object-space vertex positions;
- ``faces``: (F, 3) int64, vertex indices, counter-clockwise seen from the front;
- ``normals``: (V, 3) float64, unit vertex normals;
- ``uv``: (V, 2) float64 texture coordinates (OBJ convention: v = 0 at the
  image's bottom row), or None.

Vertex normals are the lecture's N_v = sum(N_i) / |sum(N_i)| over the faces
adjacent to v.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import re

import sys
from pathlib import Path

import drjit as dr
import numpy as np

from .backend import from_numpy
from .errors import RasterError, signals_held
from .scene import Object


@functools.cache
def _trimesh():
    """trimesh, imported on first use (scenes of planes and cubes never need it), without SciPy.

    trimesh's package import pulls in scipy.spatial and scipy.sparse for features we do not use
    (convex hulls, k-d trees, graphs): 0.54 s against 0.18 s without them, a third of a cold
    `raster render`. What we use (loaders, the icosphere, triangle angles) needs no SciPy, and the
    meshes load bit for bit the same (tests/test_texture_normals.py). SciPy stays importable for
    everything after; only trimesh's own optional hooks into it are left unset.

    Nor importlib.metadata, which trimesh imports for its own version string alone (with the email
    and zipfile modules it needs: 25-60 ms of a cold start); trimesh falls back to a version of None,
    which only its URDF exporter prints. Either module already imported is left to trimesh as it is.
    """
    with signals_held():            # (and none between blocking the modules and unblocking them)
        blocked = [name for name in ("scipy", "importlib.metadata") if name not in sys.modules]
        for name in blocked:
            sys.modules[name] = None        # makes "import name" raise ImportError, which trimesh expects
        try:
            import trimesh
        finally:
            for name in blocked:
                del sys.modules[name]
    return trimesh


@dataclasses.dataclass
class Mesh:
    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    uv: np.ndarray | None


def _hash_rows(a: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each row of a float64 array (bit patterns, -0.0 taken as 0.0)."""
    bits = np.ascontiguousarray(a + 0.0, dtype=np.float64).view(np.uint64).reshape(len(a), -1)
    h = np.full(len(a), 0xCBF29CE484222325, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for k in range(bits.shape[1]):
            h = (h ^ bits[:, k]) * np.uint64(0x100000001B3)
            h ^= h >> np.uint64(29)
    return h


def weld_index(positions: np.ndarray) -> np.ndarray:
    """For each vertex, one index shared by every vertex at exactly the same position.

    By 64-bit hash of the coordinates' bits (np.unique over rows took 15 s for 5 M
    vertices); two different positions sharing a hash is a 2^-64 event per pair.
    """
    _, weld = np.unique(_hash_rows(positions), return_inverse=True)
    return weld.ravel()


def face_normals(positions: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals n_f = (p1 - p0) x (p2 - p0) / |.| (zero for degenerate faces) and the unnormalized ones."""
    tri = positions[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(cross, axis=1, keepdims=True)
    return np.divide(cross, length, out=np.zeros_like(cross), where=length > 0), cross


def vertex_normals(positions: np.ndarray, faces: np.ndarray, mode: str = "average") -> np.ndarray:
    """Vertex normals from the faces around each vertex position.

    - "average": the lecture's N_v = sum(N_i) / |sum(N_i)| over the adjacent faces' unit normals;
    - "area": the same sum of the unnormalized normals (p1 - p0) x (p2 - p0), weighting each face by its area;
    - "angle": each unit face normal weighted by the face's angle at the vertex (trimesh's angles).

    Vertices at the same position (seams split for UVs) are welded first, so a seam is
    not a crease. Where the sum cancels (opposite faces), the normal of one adjacent face
    is used; a vertex of no face gets +z: defined, never NaN.
    """
    weld = weld_index(positions)
    wfaces = weld[faces]
    n_unique = int(weld.max()) + 1 if len(weld) else 0
    unit, cross = face_normals(positions, faces)
    if mode == "average":
        weight, normal = np.ones(faces.shape), unit
    elif mode == "area":
        weight, normal = np.ones(faces.shape), cross
    elif mode == "angle":
        weight, normal = np.nan_to_num(_trimesh().triangles.angles(positions[faces])), unit
    else:
        raise ValueError(f"unknown normals mode {mode!r}")
    # sum over each vertex's corners: weight of the corner times its face's normal
    corner = wfaces.ravel()
    summed = np.stack([np.bincount(corner, (weight * normal[:, c:c + 1]).ravel(), minlength=n_unique)
                       for c in range(3)], 1)
    summed = np.nan_to_num(np.asarray(summed, dtype=np.float64))
    length = np.linalg.norm(summed, axis=1, keepdims=True)
    n = np.divide(summed, length, out=np.zeros_like(summed), where=length > 1e-12)
    # fallback: one adjacent face's normal (the last one listed), else +z
    some_face = np.zeros((n_unique, 3))
    some_face[:, 2] = 1.0
    good = np.linalg.norm(unit, axis=1) > 0.5
    for k in range(3):
        some_face[wfaces[good, k]] = unit[good]
    bad = length[:, 0] <= 1e-12
    n[bad] = some_face[bad]
    return n[weld]


# --------------------------------------------------------------------------- built-ins
def _plane(size: float, segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A square of side ``size`` in the xz-plane facing +y, as a segments x segments grid."""
    t = np.linspace(0.0, 1.0, segments + 1)
    u, v = np.meshgrid(t, t, indexing="xy")              # v runs along +z ... see uv below
    x = (u - 0.5) * size
    z = (0.5 - v) * size                                 # v = 0 at z = +size/2 (nearest a default camera)
    pos = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    i = np.arange(segments)
    a = (i[None, :] + (segments + 1) * i[:, None]).ravel()   # lower-left corner of each cell
    b, c, d = a + 1, a + segments + 2, a + segments + 1
    # counter-clockwise seen from +y: a(-x,+z) -> b(+x,+z) -> c(+x,-z)
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return pos, faces, uv


def _cube(size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An axis-aligned cube of side ``size``; each face has its own 4 vertices (sharp edges)."""
    pos, faces, uv = [], [], []
    h = size / 2
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3); n[axis] = sign
            t1 = np.zeros(3); t1[(axis + 1) % 3] = 1.0
            t2 = np.cross(n, t1)
            base = len(pos)
            for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                pos.append(h * (n + su * t1 + sv * t2))
                uv.append(((su + 1) / 2, (sv + 1) / 2))
            faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return np.array(pos), np.array(faces), np.array(uv)


def _uv_sphere(radius: float, segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A latitude-longitude sphere: ``segments`` slices around y, ``segments`` stacks pole to pole."""
    nu, nv = segments, max(segments // 2, 2)
    theta = np.linspace(0.0, math.pi, nv + 1)            # from +y down
    phi = np.linspace(0.0, 2 * math.pi, nu + 1)          # seam duplicated for the UVs
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    pos = radius * np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], -1).reshape(-1, 3)
    pos[np.abs(pos) < 1e-12 * radius] = 0.0              # sin(pi), sin(2 pi): poles and seam copies coincide
    uv = np.stack([ph / (2 * math.pi), 1.0 - th / math.pi], -1).reshape(-1, 2)
    r, c = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
    a = (r * (nu + 1) + c).ravel()
    b, cc, d = a + nu + 1, a + nu + 2, a + 1
    faces = np.concatenate([np.stack([a, b, cc], 1), np.stack([a, cc, d], 1)])
    # drop the zero-area triangles at the poles
    tri = pos[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    faces = faces[area > 1e-12 * radius * radius]
    return pos, faces, uv


@signals_held()
def builtin(obj: Object) -> Mesh:
    """Tessellate a built-in shape, centred at the origin."""
    uv = None
    if obj.shape == "sphere":
        m = _trimesh().creation.icosphere(subdivisions=obj.subdivisions, radius=obj.radius)
        pos, faces = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
    elif obj.shape == "uv_sphere":
        pos, faces, uv = _uv_sphere(obj.radius, obj.segments or 32)
    elif obj.shape == "plane":
        pos, faces, uv = _plane(obj.size, obj.segments or 1)
    else:  # cube
        pos, faces, uv = _cube(obj.size)
    faces = np.asarray(faces, np.int64)
    if obj.normals == "analytic":            # exact sphere normals (scene.py allows it for spheres only)
        normals = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    elif obj.normals == "file":
        raise RasterError("'file' normals need a mesh file (built-in shapes have none)", f"{obj.where}.normals")
    else:
        normals = vertex_normals(pos, faces, obj.normals)
    return Mesh(pos, faces, normals, uv)


@signals_held()
def load_mesh(obj: Object) -> Mesh:
    """Load a mesh file with trimesh, checking what the pipeline relies on."""
    path = obj.mesh
    where = f"{obj.where}.mesh ({path})"
    if not path.is_file():
        raise RasterError("mesh file not found", where)
    precheck(path, where)
    trimesh = _trimesh()
    try:
        # without force="mesh", trimesh keeps the file's own vertex normals
        m = trimesh.load(str(path), process=False)
        if isinstance(m, trimesh.Scene):
            m = m.to_mesh() if m.geometry else None
    except Exception as e:  # trimesh raises many kinds on damaged files
        detail = str(e).splitlines()[0] if str(e) else "no detail"
        raise RasterError(f"cannot read the mesh ({e.__class__.__name__}: {detail})", where) from None
    if m is None or isinstance(m, trimesh.PointCloud):
        raise RasterError("the mesh is empty (no triangles)", where)
    if not isinstance(m, trimesh.Trimesh):
        raise RasterError("the file holds no triangle mesh", where)
    pos = np.asarray(m.vertices, dtype=np.float64)
    faces = np.asarray(m.faces, dtype=np.int64)
    if len(faces) == 0 or len(pos) == 0:
        raise RasterError("the mesh is empty (no triangles)", where)
    check_arrays(pos, faces, where)
    uv = getattr(m.visual, "uv", None)
    uv = None if uv is None or len(uv) != len(pos) else np.asarray(uv, dtype=np.float64)
    if uv is not None and not np.isfinite(uv).all():
        raise RasterError("texture coordinates are NaN or Inf", where)
    if obj.normals == "file":
        if "vertex_normals" not in m._cache:     # trimesh caches the normals the file gave
            raise RasterError("normals = \"file\" but the mesh file has no vertex normals", where)
        normals = np.asarray(m.vertex_normals, dtype=np.float64)
        if not np.isfinite(normals).all():
            raise RasterError("the file's vertex normals are NaN or Inf", where)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = np.where(length > 1e-12, normals / np.maximum(length, 1e-300), vertex_normals(pos, faces))
    else:
        normals = vertex_normals(pos, faces, obj.normals)
    return Mesh(pos, faces, normals, uv)


# An OBJ face index of 0 (OBJ counts from 1; trimesh takes 0 as the last vertex, -1): a component
# 0 or -0 of any vertex reference on an "f" line
_OBJ_ZERO = re.compile(rb"(?m)^[ \t]*f[ \t][^\n]*?(?<=[ \t/])-?0+(?=[/ \t\r]|$)")


def precheck(path: Path, where: str) -> None:
    """What trimesh would misread or fail on with an unclear message, said first: a binary STL
    shorter or longer than its header's triangle count, an OBJ face index of 0, a glTF buffer
    shorter than its buffer views."""
    suffix = path.suffix.lower()
    if suffix == ".stl":
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(84)
        text = head.lstrip().lower().startswith(b"solid") and b"facet" in open(path, "rb").read(4096).lower()
        if not text:
            if size < 84:
                raise RasterError(f"truncated binary STL: {size} bytes, shorter than its 84-byte header", where)
            n = int.from_bytes(head[80:84], "little")
            if size != 84 + 50 * n:
                raise RasterError(f"truncated or damaged binary STL: its header declares {n:,} triangles "
                                  f"(84 + 50 x {n:,} = {84 + 50 * n:,} bytes), the file has {size:,}", where)
    elif suffix == ".obj":
        data = path.read_bytes()
        m = _OBJ_ZERO.search(data)
        if m:
            line = data.count(b"\n", 0, m.start()) + 1
            raise RasterError(f"line {line}: face index 0 (OBJ indices start at 1; negative ones count back "
                              f"from the last vertex)", where)
    elif suffix in (".glb", ".gltf"):
        _gltf_buffers(path, where)


def _gltf_buffers(path: Path, where: str) -> None:
    """A glTF's buffers as long as they say, and its buffer views inside them."""
    import base64
    import json
    import struct
    raw = path.read_bytes()
    binary = None
    try:
        if raw[:4] == b"glTF":
            _, _, total = struct.unpack_from("<III", raw, 0)
            n, kind = struct.unpack_from("<II", raw, 12)
            doc = json.loads(raw[20:20 + n])
            at = 20 + n
            if at + 8 <= len(raw):
                m, kind = struct.unpack_from("<II", raw, at)
                binary = raw[at + 8:at + 8 + m]
            if total > len(raw):
                raise RasterError(f"truncated glTF binary: its header says {total:,} bytes, the file has "
                                  f"{len(raw):,}", where)
        else:
            doc = json.loads(raw)
    except (ValueError, struct.error, UnicodeDecodeError):
        return                                     # not readable as glTF: trimesh's own message then
    if not isinstance(doc, dict):
        return
    lengths = []
    for i, b in enumerate(doc.get("buffers") or []):
        if not isinstance(b, dict):
            return
        uri, declared = b.get("uri"), int(b.get("byteLength", 0) or 0)
        if uri is None:
            have = len(binary) if binary is not None else 0
        elif str(uri).startswith("data:"):
            try:
                have = len(base64.b64decode(str(uri).split(",", 1)[1]))
            except (ValueError, IndexError):
                raise RasterError(f"buffers[{i}]: its data URI is not base64", where) from None
        else:
            file = path.parent / str(uri)
            if not file.is_file():
                raise RasterError(f"buffers[{i}]: its file {uri} is not there", where)
            have = file.stat().st_size
        if have < declared:
            raise RasterError(f"buffers[{i}] holds {have:,} bytes, less than its byteLength {declared:,} "
                              f"(a truncated or short buffer)", where)
        lengths.append(have)
    for i, v in enumerate(doc.get("bufferViews") or []):
        if not isinstance(v, dict):
            return
        b = v.get("buffer", 0)
        end = int(v.get("byteOffset", 0) or 0) + int(v.get("byteLength", 0) or 0)
        if isinstance(b, int) and 0 <= b < len(lengths) and end > lengths[b]:
            raise RasterError(f"bufferViews[{i}] ends at byte {end:,}, past the end of buffers[{b}] "
                              f"({lengths[b]:,} bytes): a short buffer", where)


FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_arrays(pos: np.ndarray, faces: np.ndarray, where: str) -> None:
    """Reject what would silently corrupt a render: non-finite vertices, vertices past float32's
    range (the pipeline's float32 would make them Inf), indices out of range."""
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        raise RasterError(f"{int(bad.sum())} vertices are NaN or Inf (first: vertex {int(np.argmax(bad))})", where)
    big = (np.abs(pos) > FLOAT32_MAX).any(axis=1)
    if big.any():
        i = int(np.argmax(big))
        raise RasterError(f"{int(big.sum())} vertices lie beyond float32's range (+-{FLOAT32_MAX:.4g}; first: "
                          f"vertex {i}, {float(np.abs(pos[i]).max()):.4g})", where)
    if faces.size and (faces.min() < 0 or faces.max() >= len(pos)):
        raise RasterError(f"face indices out of range (the mesh has {len(pos)} vertices, "
                          f"an index is {int(faces.max() if faces.max() >= len(pos) else faces.min())})", where)


def model_matrix(obj: Object) -> np.ndarray:
    """M = T * Rz * Ry * Rx * S: uniform scale, then rotations about x, y, z (degrees), then translation.
    Read-only: one array per transform, kept (the frame's host time made it twice a frame, 0.1-0.2 ms)."""
    return _model_matrix(tuple(float(v) for v in obj.translate), tuple(float(v) for v in obj.rotate),
                         float(obj.scale))


@functools.lru_cache(maxsize=256)
def _model_matrix(translate: tuple, rotate: tuple, scale: float) -> np.ndarray:
    def rot(axis: int, deg: float) -> np.ndarray:
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        r = np.eye(4)
        r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
        return r
    s = np.diag([scale, scale, scale, 1.0])
    t = np.eye(4); t[:3, 3] = translate
    m = t @ rot(2, rotate[2]) @ rot(1, rotate[1]) @ rot(0, rotate[0]) @ s
    m.setflags(write=False)
    return m


def content_key(obj: Object, m: Mesh) -> bytes:
    """A digest of everything that makes an object look as it does (for an order-free object order)."""
    h = hashlib.sha1()
    for a in (m.positions, m.faces, model_matrix(obj)):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((obj.material, obj.shading, obj.normals)).encode())
    return h.digest()


@functools.lru_cache(maxsize=32)
def _cached_file(path: str, mtime_ns: int, size: int, normals: str, where: str) -> Mesh:
    from .scene import Object as _O  # a stand-in carrying what load_mesh reads
    stub = _O(shape=None, mesh=Path(path), radius=1, subdivisions=0, segments=None, size=1, translate=(0, 0, 0),
              rotate=(0, 0, 0), scale=1, shading=None, normals=normals, material=None, where=where)
    return _shared(load_mesh(stub))


@functools.lru_cache(maxsize=64)
def _cached_builtin(shape, radius, subdivisions, segments, size, normals, where) -> Mesh:
    from .scene import Object as _O
    stub = _O(shape=shape, mesh=None, radius=radius, subdivisions=subdivisions, segments=segments, size=size,
              translate=(0, 0, 0), rotate=(0, 0, 0), scale=1, shading=None, normals=normals, material=None,
              where=where)
    return _shared(builtin(stub))


def _shared(m: Mesh) -> Mesh:
    """A cached mesh, shared by every render that uses it: its arrays made read-only, and a place for
    its vertex arrays on each backend (device_arrays)."""
    for a in (m.positions, m.faces, m.normals, m.uv):
        if a is not None:
            a.flags.writeable = False
    m.__dict__["_device"] = {}
    return m


def device_arrays(T, m: Mesh) -> tuple:
    """(positions, normals, uv, faces) of mesh ``m`` as T's arrays (uv zeros where it has none, faces
    3 x UInt32). A cached mesh keeps them, as a GL program keeps its vertex buffers from frame to
    frame (uploading the 327,680-triangle sphere took 2.2 ms of each frame); a caller's own arrays
    are read again every render, since they may change in between."""
    cache = m.__dict__.get("_device")
    if cache is not None and T in cache:
        return cache[T]
    uv = m.uv if m.uv is not None else np.zeros((len(m.positions), 2))
    # (aligned copies: backend.from_numpy)
    col = lambda F, a: [from_numpy(F, a[:, k]) for k in range(a.shape[1])]
    arrays = (T.Array3f(*col(T.Float, m.positions)), T.Array3f(*col(T.Float, m.normals)),
              T.Array2f(*col(T.Float, uv)), tuple(col(T.UInt32, m.faces)))
    if cache is not None:
        dr.eval(*arrays[:3], *arrays[3])
        cache[T] = arrays
    return arrays


def object_mesh(obj: Object) -> Mesh:
    """The object-space mesh of an object: given arrays, a mesh file or a built-in shape.

    Meshes from files and built-ins are cached (by path, modification time and size, or by
    parameters), with their triangles in the file's order; treat them as read-only.
    """
    if obj.data is not None:
        m = obj.data
        if len(m.faces) == 0:
            raise RasterError("the mesh is empty (no triangles)", obj.where)
        check_arrays(m.positions, m.faces, obj.where)
        if m.uv is not None and not np.isfinite(m.uv).all():
            raise RasterError("texture coordinates are NaN or Inf", obj.where)
        if m.normals is None:
            m = dataclasses.replace(m, normals=vertex_normals(m.positions, m.faces))
        return m
    if obj.mesh is not None:
        path = Path(obj.mesh)
        if not path.is_file():
            raise RasterError("mesh file not found", f"{obj.where}.mesh ({path})")
        st = path.stat()
        return _cached_file(str(path), st.st_mtime_ns, st.st_size, obj.normals, obj.where)
    return _cached_builtin(obj.shape, obj.radius, obj.subdivisions, obj.segments, obj.size, obj.normals, obj.where)


def from_arrays(positions, faces, normals=None, uv=None) -> Mesh:
    """A Mesh from arrays (vertex normals computed when not given)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return Mesh(pos, f, None if normals is None else np.asarray(normals, dtype=np.float64),
                None if uv is None else np.asarray(uv, np.float64))


# Back faces that a closed mesh's own front faces hide (hidden_back_faces) are dropped before coverage,
# as back-face culling drops them, where the scene does not cull. Off: every back face rasterized (for
# bench.experiments toggle; the same image but at exact depth ties on a silhouette).
SKIP_HIDDEN_BACKS = True


def closed(m: Mesh) -> bool:
    """Whether a mesh bounds a volume, its faces counter-clockwise seen from outside.

    It does where (vertices welded by position) every directed edge is run by exactly one face and its
    reverse by exactly one other, no face is degenerate, and each connected piece has a positive signed
    volume sum_f p0 . (p1 x p2) / 6. Then a ray from a point outside the mesh's box that reaches a face
    running away from it (a back face) has crossed a face of the same piece toward it first, nearer.
    Not detected: a self-intersecting surface with an inside-out pocket (winding number -1), which
    this takes for closed.

    Cached on a shared mesh (files, built-ins). trimesh's is_volume and split took 0.75 s on the
    327,680-triangle sphere; these sorts and label passes 0.27 s, once."""
    if "_closed" in m.__dict__:
        return m.__dict__["_closed"]
    pos, faces = np.asarray(m.positions, dtype=np.float64), np.asarray(m.faces)
    out = False
    if len(faces):
        weld = weld_index(pos)
        f = weld[faces]
        n = int(weld.max()) + 1
        a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
        if (a != b).all():
            key = np.sort(a.astype(np.uint64) * np.uint64(n) + b.astype(np.uint64))
            rev = np.sort(b.astype(np.uint64) * np.uint64(n) + a.astype(np.uint64))
            if (key[1:] != key[:-1]).all() and np.array_equal(key, rev):
                piece = _pieces(a, b, n)[f[:, 0]]
                tri = pos[faces]
                volume = np.bincount(piece, np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])), n)
                out = bool((volume[np.unique(piece)] > 0).all())
    if "_device" in m.__dict__:                 # a shared mesh (_shared): its arrays never change
        m.__dict__["_closed"] = out
    return out


def _pieces(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """A label per vertex, the same for vertices joined by edges a -> b: hooking every edge's two labels to
    their least, then pointer jumping, until no label moves (O(log n) rounds; scipy's csgraph, which
    does it too, took 0.3 s to import)."""
    label = np.arange(n)
    while True:
        m = np.minimum(label[a], label[b])
        new = label.copy()
        for end in (a, b, label[a], label[b]):
            np.minimum.at(new, end, m)
        while True:
            jumped = new[new]
            if np.array_equal(jumped, new):
                break
            new = jumped
        if np.array_equal(new, label):
            return label
        label = new


def hidden_back_faces(scene, meshes: list[Mesh]) -> list[bool]:
    """Per object: whether its back faces are hidden behind its own front faces in this view, so that
    dropping them changes no sample (but at an exact depth tie on a silhouette, where either is right).

    So it is where the mesh bounds a volume (closed), the model transform keeps its orientation, and the
    mesh's box lies wholly beyond the near plane: clipping there would open the mesh, and the eye (at
    depth 0) is then outside the box. A vertex shader moves the vertices after this test: never. Only a
    shared mesh (a file's or a built-in's) is tested, once; a caller's arrays may change between
    renders."""
    cam = scene.camera
    if not SKIP_HIDDEN_BACKS or scene.render.vertex_shader:
        return [False] * len(meshes)
    eye = np.asarray(cam.eye, dtype=np.float64)
    ahead = np.asarray(cam.target, dtype=np.float64) - eye
    if not np.isfinite(ahead).all() or not (np.linalg.norm(ahead) > 0):
        return [False] * len(meshes)
    ahead /= np.linalg.norm(ahead)
    out = []
    for obj, m in zip(scene.objects, meshes):
        M = model_matrix(obj)
        if "_device" not in m.__dict__ or not closed(m) or not np.linalg.det(M[:3, :3]) > 0:
            out.append(False)
            continue
        if "_corners" not in m.__dict__:        # the box's eight corners, homogeneous (once: a shared mesh)
            lo, hi = m.positions.min(0), m.positions.max(0)
            m.__dict__["_corners"] = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                               for z in (lo[2], hi[2])])
        depth = (m.__dict__["_corners"] @ M.T)[:, :3] @ ahead - eye @ ahead
        out.append(bool((depth > cam.near * (1.0 + 1e-6)).all()))
    return out
