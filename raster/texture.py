"""Texture mapping: every surface point maps through its (u, v) to a point of a 2D image.

Images are read with OpenImageIO; 8-bit (and 16-bit integer) images are taken as
sRGB and decoded to linear, float images are used as they are. Lookups use Dr.Jit's
hardware-style ``Texture2f`` (the one Mitsuba's ``bitmap`` texture uses), so the
conventions are Mitsuba's: texel (i, j) has its centre at ((i + 0.5)/W, (j + 0.5)/H),
``nearest`` takes the texel containing the point, ``bilinear`` blends the four nearest
texel centres, and ``repeat`` / ``clamp`` / ``mirror`` extend the image past [0, 1].

UVs follow the OBJ convention (v = 0 at the image's bottom row, as trimesh gives them
and as Mitsuba's OBJ loader flips them to), so a lookup at (u, v) reads the image at
(u, 1 - v) with row 0 at the top.

``raster.texture(tex, uv)`` is the primitive: an image (numpy or a file) looked up at any UVs.
"""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import drjit as dr
import numpy as np
import OpenImageIO as oiio

from .backend import Types
from .errors import RasterError, quiet_stderr
from .primitive import callable_module

_FILTER = {"nearest": dr.FilterMode.Nearest, "bilinear": dr.FilterMode.Linear}
_WRAP = {"repeat": dr.WrapMode.Repeat, "clamp": dr.WrapMode.Clamp, "mirror": dr.WrapMode.Mirror}


def read_linear(path: Path, where: str) -> np.ndarray:
    """(H, W, 3) float32 linear RGB of an image file (grey replicated, alpha dropped)."""
    if not Path(path).is_file():
        raise RasterError("texture file not found", f"{where} ({path})")
    from .image import oiio_path
    with quiet_stderr(), oiio_path(path) as name:
        buf = oiio.ImageBuf(name)
        buf.read(force=True)                # now: the name may not outlive this block
        if buf.has_error or buf.spec().width == 0:
            raise RasterError(f"cannot read the texture: {buf.geterror() or 'unknown format'}", f"{where} ({path})")
        spec = buf.spec()
        is_float = spec.format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
        is_8bit = spec.format.basetype == oiio.UINT8
        pixels = buf.get_pixels(oiio.UINT8 if is_8bit else oiio.FLOAT)
    if pixels is None or buf.has_error:
        raise RasterError(f"cannot read the texture: {buf.geterror()}", f"{where} ({path})")
    pixels = np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels)
    rgb = np.repeat(pixels[..., :1], 3, axis=2) if spec.nchannels < 3 else pixels[..., :3]
    if is_8bit:
        # the decoding curve at the 256 values OpenImageIO gives 8-bit texels (k * (1/255) in float32),
        # looked up: the same values as decoding every texel, in 10 ms instead of 210 (1024^2 Spot)
        return _SRGB8[rgb]
    rgb = rgb.astype(np.float32, copy=False)
    if not np.isfinite(rgb).all():
        raise RasterError("the texture holds NaN or Inf texels", f"{where} ({path})")
    if not is_float:
        rgb = srgb_to_linear(rgb)
    return np.ascontiguousarray(rgb)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The exact sRGB decoding curve (IEC 61966-2-1), as Mitsuba applies it to 8-bit bitmaps.

    Not OpenImageIO's colorconvert: its OCIO processor was measured here off by up to
    2.4e-5 (255 decodes to 1.000024), enough to show in a comparison with Mitsuba.
    """
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


_SRGB8 = srgb_to_linear(np.arange(256).astype(np.float32) * np.float32(1 / 255))


@dataclasses.dataclass
class Texture:
    """A loaded texture: the Dr.Jit texture object and what it was made from."""
    tex: object
    path: Path
    filter: str
    wrap: str
    size: tuple

    def fetch(self, uv):
        """k_d at texture coordinates uv (Array2f): the texture at (u, 1 - v)."""
        return self.tex.eval(type(uv)(uv.x, 1.0 - uv.y))


def load(T: Types, path: Path, filter: str, wrap: str, where: str) -> Texture:
    """The texture at ``path`` on T's backend; cached by path, modification time and size."""
    p = Path(path)
    st = p.stat() if p.is_file() else None
    if st is None:
        return _load(T, str(p), 0, 0, filter, wrap, where)          # raises "not found"
    return _load(T, str(p), st.st_mtime_ns, st.st_size, filter, wrap, where)


@functools.lru_cache(maxsize=32)
def _load(T: Types, path: str, mtime_ns: int, size: int, filter: str, wrap: str, where: str) -> Texture:
    rgb = read_linear(Path(path), where)
    tensor = T.TensorXf(rgb)
    tex = T.Texture2f(tensor, use_accel=False, migrate=False, filter_mode=_FILTER[filter], wrap_mode=_WRAP[wrap])
    return Texture(tex, Path(path), filter, wrap, (rgb.shape[1], rgb.shape[0]))


def texture(tex, uv, filter: str = "bilinear", wrap: str = "repeat", backend: str = "llvm"):
    """The texture ``tex`` at texture coordinates ``uv``, with the renderer's filters and wraps.

    tex: (h, w, c) linear values, row 0 at the top (numpy; c = 1 to 4), or an image file (8-bit
    images decoded from sRGB, as for a scene's texture); uv: (..., 2) in the OBJ convention (v = 0
    at the bottom row). Returns (..., c) float32 numpy.
    """
    from .backend import get
    if filter not in _FILTER or wrap not in _WRAP:
        raise RasterError(f"unknown filter {filter!r} or wrap {wrap!r} (filters: {', '.join(_FILTER)}; "
                          f"wraps: {', '.join(_WRAP)})")
    if isinstance(tex, (str, Path)):
        tex = read_linear(Path(tex), "texture")
    tex = np.asarray(tex, dtype=np.float32)
    tex = tex[..., None] if tex.ndim == 2 else tex
    if tex.ndim != 3 or not 1 <= tex.shape[2] <= 4 or tex.shape[0] < 1 or tex.shape[1] < 1:
        raise RasterError(f"tex must be (h, w, c) with 1 to 4 channels, got shape {tex.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.shape[-1:] != (2,):
        raise RasterError(f"uv must be (..., 2), got shape {uv.shape}")
    if not (np.isfinite(tex).all() and np.isfinite(uv).all()):
        raise RasterError("tex or uv holds NaN or Inf")
    T = get(backend, "single")
    t = T.Texture2f(T.TensorXf(np.ascontiguousarray(tex)), use_accel=False, migrate=False,
                    filter_mode=_FILTER[filter], wrap_mode=_WRAP[wrap])
    flat = uv.reshape(-1, 2)
    out = t.eval(T.Array2f(flat[:, 0].tolist(), (1.0 - flat[:, 1]).tolist()))
    return np.stack([np.array(c) for c in out], -1).reshape(uv.shape[:-1] + (tex.shape[2],)).astype(np.float32)


callable_module(__name__, texture)
