"""Texture mapping: every surface point maps through its (u, v) to a point of a 2D image.

Images are read with OpenImageIO; 8-bit (and 16-bit integer) images are taken as
sRGB and decoded to linear, float images are used as they are. Lookups are Dr.Jit's
hardware-style ``Texture2f`` (the one Mitsuba's ``bitmap`` texture uses), bit for bit, written out
with the texture's size compiled in (Texels), so the
conventions are Mitsuba's: texel (i, j) has its centre at ((i + 0.5)/W, (j + 0.5)/H),
``nearest`` takes the texel containing the point, ``bilinear`` blends the four nearest
texel centres, and ``repeat`` / ``clamp`` / ``mirror`` extend the image past [0, 1].

Minification (one pixel covering many texels) uses a mip-map: a pyramid of the image, each level
half the last (floor, down to 1 x 1), every texel the exact area average of level 0 in linear
space (any size, not only powers of two). ``trilinear`` picks the level of detail from the
fragment's screen-space UV derivatives with GL's formula, lambda = log2(max(rho_x, rho_y)) +
lod_bias with rho = |(du/d., dv/d.)| in texels, and blends bilinear lookups of the two levels
around it; ``anisotropic``, as GL's EXT_texture_filter_anisotropic, takes N = ceil(rho_max /
rho_min) trilinear taps (up to 16) along the major axis at lambda = log2(rho_max / N).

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

from .backend import Types, from_numpy, get, packets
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


def srgb_to_linear(c: np.ndarray, dtype=np.float32) -> np.ndarray:
    """The exact sRGB decoding curve (IEC 61966-2-1), as Mitsuba applies it to 8-bit bitmaps.

    Not OpenImageIO's colorconvert: its OCIO processor was measured here off by up to
    2.4e-5 (255 decodes to 1.000024), enough to show in a comparison with Mitsuba.
    """
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(dtype)


_SRGB8 = srgb_to_linear(np.arange(256).astype(np.float32) * np.float32(1 / 255))


MIP_FILTERS = ("trilinear", "anisotropic")
MAX_ANISOTROPY = 16


def _box_matrix(n: int, m: int) -> np.ndarray:
    """(m, n): row i averages the part of [0, n) that output texel i of m covers (exact areas)."""
    edges = np.arange(m + 1) * (n / m)
    lo, hi = edges[:-1, None], edges[1:, None]
    j = np.arange(n)[None, :]
    return np.clip(np.minimum(hi, j + 1) - np.maximum(lo, j), 0, None) / (n / m)


def pyramid(rgb: np.ndarray) -> list:
    """The mip levels of (h, w, c) linear texels: level k is (max(1, h >> k), max(1, w >> k)), each
    texel the area average of the level-0 texels under it (computed from level 0, not chained)."""
    h, w = rgb.shape[:2]
    levels, k = [np.asarray(rgb, np.float64)], 1
    while levels[-1].shape[:2] != (1, 1):
        hk, wk = max(1, h >> k), max(1, w >> k)
        R, C = _box_matrix(h, hk), _box_matrix(w, wk)
        # separable: rows then columns (two matrix products per channel, not one 4-index contraction)
        levels.append(np.stack([R @ levels[0][..., c] @ C.T for c in range(rgb.shape[2])], -1))
        k += 1
    return [lv.astype(np.float32) for lv in levels]


def _padded(F, texels: np.ndarray):
    """(data, stride, src): the (n, c) ``texels`` as one flat F array, each texel padded with zeros to
    ``stride`` channels, the power of two at or above c, so that a texel is one packet gather (as
    Dr.Jit's Texture2f stores them); ``src``, the array the padding kernel reads, is ``texels``' own
    memory, for the caller to keep while that kernel may run.

    The padding is a kernel (1.3 ms for Spot's 1024 x 1024 texels, 15 ms with its compile), where
    numpy's strided copy took 28 ms, into memory Dr.Jit allocates. Dr.Jit takes a numpy array's
    memory as it is, and makes a packet gather from memory not aligned to its packet (32 bytes here)
    separate gathers, one per channel (Dr.Jit-core's jitc_var_gather_packet, "unaligned"): Spot's
    shading kernel took 4.1-4.3 ms so, against 3.5-3.6 aligned (1024^2, four rounds of 11 frames each
    way, alternating, a throwaway script). A sync after the kernel, in place of keeping ``src``,
    would wait, in a render, for the z-buffer's kernels queued before."""
    n, c = texels.shape
    stride = 1 << (c - 1).bit_length()
    src = from_numpy(F, texels)          # (aligned: the padding kernel the same in every process)
    i = dr.arange(dr.uint32_array_t(F), n * stride)
    k = i & (stride - 1)
    data = dr.select(k < c, dr.gather(F, src, (i >> (stride - 1).bit_length()) * c + k, k < c), 0.0)
    dr.eval(data)
    return data, stride, src


class MipMap:
    """The pyramid packed into one flat array (level after level, row-major, a texel's c floats padded
    to a power of two: _padded), and the lookups the mip filters make: bilinear at a per-lane level,
    trilinear, anisotropic."""

    def __init__(self, T: Types, rgb: np.ndarray, wrap: str):
        self.T, self.wrap = T, wrap
        levels = pyramid(rgb)
        self.levels, self.channels = len(levels), rgb.shape[2]
        sizes = [lv.shape[:2] for lv in levels]
        offsets = np.cumsum([0] + [h * w for h, w in sizes[:-1]])
        self.data, self.stride, self._src = _padded(T.Float32, np.concatenate([lv.reshape(-1, self.channels)
                                                                               for lv in levels]))
        self.offset = T.UInt32([int(o) for o in offsets])
        self.width = T.Float32([float(w) for _, w in sizes])
        self.height = T.Float32([float(h) for h, _ in sizes])
        self.size0 = (sizes[0][1], sizes[0][0])

    def _wrap(self, i, n):
        """Integer texel index i (Float32, whole numbers) into [0, n) by the wrap mode (Dr.Jit's rules).

        For repeat and mirror, i is within one texel of a period [0, p) (bilinear reduces (u, v) to
        the period first, so i is in [-1, p]): one period added or taken away, the same values as
        i - p floor(i / p) with no division (four a bilinear lookup)."""
        if self.wrap == "clamp":
            return dr.clip(i, 0.0, n - 1.0)
        p = n if self.wrap == "repeat" else 2.0 * n
        m = dr.select(i < 0.0, i + p, dr.select(i >= p, i - p, i))
        return m if self.wrap == "repeat" else dr.select(m < n, m, 2.0 * n - 1.0 - m)

    def level(self, level):
        """(w, h, base): mip ``level``'s (UInt32 per lane) size and first texel; apart from bilinear so
        that the anisotropic taps, all at one level a lane, gather them once, not once a tap."""
        F = self.T.Float32
        return (dr.gather(F, self.width, level), dr.gather(F, self.height, level),
                dr.gather(self.T.UInt32, self.offset, level))

    def bilinear(self, level, u, v):
        """The four texel centres around (u, v) blended, at a mip level given as ``level()`` gives it."""
        T, F = self.T, self.T.Float32
        w, h, base = level
        # the period first, in texture coordinates: u = 1e6 + 1/4 keeps its quarter (u w would not)
        if self.wrap == "repeat":
            u, v = u - dr.floor(u), v - dr.floor(v)
        elif self.wrap == "mirror":
            u, v = u - 2.0 * dr.floor(0.5 * u), v - 2.0 * dr.floor(0.5 * v)
        x, y = u * w - 0.5, (1.0 - v) * h - 0.5              # row 0 at the top: v = 1
        x0, y0 = dr.floor(x), dr.floor(y)
        fx, fy = x - x0, y - y0
        xs = [self._wrap(x0, w), self._wrap(x0 + 1.0, w)]
        ys = [self._wrap(y0, h), self._wrap(y0 + 1.0, h)]
        F3 = dr.float32_array_t(T.Array3f)
        V = {1: F, 3: F3}.get(self.channels)
        c, stride = self.channels, self.stride

        def texel(ix, iy):
            i = base + T.UInt32(iy) * T.UInt32(w) + T.UInt32(ix)
            if c == 1:
                return dr.gather(F, self.data, i)
            t = packets(self.data, i, stride)                                        # one packet
            return F3(t[0], t[1], t[2]) if c == 3 else [t[k] for k in range(c)]

        t = [[texel(xs[a], ys[b]) for a in (0, 1)] for b in (0, 1)]
        if V is None:
            return [(t[0][0][k] * (1 - fx) + t[0][1][k] * fx) * (1 - fy) + (t[1][0][k] * (1 - fx) + t[1][1][k] * fx) * fy
                    for k in range(c)]
        return (t[0][0] * (1 - fx) + t[0][1] * fx) * (1 - fy) + (t[1][0] * (1 - fx) + t[1][1] * fx) * fy

    def levels_around(self, lod):
        """(level 0, level 1, t): the two levels around ``lod`` (clamped to the pyramid), each as
        ``level()``, and the fraction that blends them."""
        T = self.T
        # -inf (no footprint: magnified) is level 0, +inf and NaN (an edge-on triangle) the coarsest
        lod = dr.clip(dr.select(dr.isnan(lod), float(self.levels - 1), lod), 0.0, float(self.levels - 1))
        l0 = dr.floor(lod)
        i0 = T.UInt32(l0)
        return self.level(i0), self.level(dr.minimum(i0 + 1, self.levels - 1)), lod - l0

    def trilinear(self, lod, u, v, around=None):
        """Bilinear at the two levels around ``lod`` (or ``around``, its levels_around), blended by
        its fraction."""
        a, b, t = around or self.levels_around(lod)
        return self.bilinear(a, u, v) * (1.0 - t) + self.bilinear(b, u, v) * t

    def rho(self, d):
        """|(du, dv)| in level-0 texels."""
        return dr.sqrt(dr.square(d.x * self.size0[0]) + dr.square(d.y * self.size0[1]))

    def lookup(self, uv, dx, dy, filter: str, bias: float = 0.0):
        """k_d at ``uv`` with screen-space derivatives dx, dy (Array2f each) by ``filter``."""
        F = self.T.Float32
        u, v = F(uv.x), F(uv.y)
        rx, ry = self.rho(dx), self.rho(dy)
        if filter == "trilinear":
            return self.trilinear(dr.log2(dr.maximum(rx, ry)) + bias, u, v)
        major = dr.select(rx >= ry, dx, dy)
        hi, lo = dr.maximum(rx, ry), dr.minimum(rx, ry)
        n = dr.clip(dr.ceil(hi / dr.maximum(lo, 1e-30)), 1.0, float(MAX_ANISOTROPY))
        n = dr.select(dr.isfinite(n), n, float(MAX_ANISOTROPY))
        lod = dr.log2(hi / n) + bias
        mx, my = F(major.x), F(major.y)

        around = self.levels_around(lod)        # every tap at the same two levels: gathered once

        def tap(k, total):                      # at the centres of n equal steps along the major axis
            s = (F(k) + 0.5) / n - 0.5
            return k + 1, _add(total, self.trilinear(lod, u + s * mx, v + s * my, around))

        # a loop of n taps a lane (a SIMD packet runs to its largest n): the near field's single tap no
        # longer pays for sixteen (all sixteen, selected, were 3.2x trilinear's frame on the horizon)
        width = dr.width(u)
        T = self.T                              # (the taps' type: the level's fraction is T's precision)
        zero = dr.zeros(T.Float, width) if self.channels == 1 else dr.zeros(T.Array3f, width) \
            if self.channels == 3 else [dr.zeros(T.Float, width) for _ in range(self.channels)]
        _, total = dr.while_loop(state=(dr.zeros(F, width), zero), cond=lambda k, _: k < n, body=tap)
        return [c / n for c in total] if isinstance(total, list) else total / n


def _add(total, tap):
    return [a + b for a, b in zip(total, tap)] if isinstance(total, list) else total + tap


# The nearest and bilinear lookups written out here with the texture's size as constants (Texels),
# where Dr.Jit's Texture2f reads the size as opaque values: a repeat or mirror wrap was then a
# division by magic numbers with 64-bit products, four a bilinear lookup. The same arithmetic, in
# Dr.Jit's order, so the same bits (tests/test_texture_normals.py). Off: Dr.Jit's Texture2f.eval (for
# bench.experiments toggle).
LITERAL_SIZE = True


class Texels:
    """An image's texels and Dr.Jit 1.5's nearest / bilinear lookup (drjit/texture_impl.h, tex_eval and
    tex_wrap) with its size, filter and wrap compiled in.

    With (x, y) = (u w - 1/2, (1 - v) h - 1/2) and (i, j) = floor(x, y), bilinear is
    sum over the corners (a, b) of t[wrap(j + b), wrap(i + a)] w_x[a] w_y[b], with w_x = (1 - f, f),
    f = x - i, accumulated by fma in the corner order (0, 0), (1, 0), (0, 1), (1, 1); nearest reads
    t[wrap(floor((1 - v) h)), wrap(floor(u w))]. The channels are padded to a power of two, as Dr.Jit
    stores them, so that a texel is one packet gather."""

    def __init__(self, F, rgb: np.ndarray, filter: str, wrap: str):
        h, w, c = rgb.shape
        self.size, self.channels, self.filter, self.wrap = (w, h), c, filter, wrap
        self.data, self.stride, self._src = _padded(F, rgb.reshape(-1, c))

    def _wrap(self, i, n: int):
        """Integer texel coordinate i into [0, n): Dr.Jit's clamp, repeat (Euclidean modulo) and mirror
        (period 2n, its second half reversed)."""
        if self.wrap == "clamp":
            return dr.clip(i, 0, n - 1)
        period = n if self.wrap == "repeat" else 2 * n
        if period & (period - 1) == 0:
            m = i & (period - 1)                  # two's complement: the Euclidean modulo of a power of 2
        else:
            m = i % period                        # Dr.Jit's % truncates: negative remainders moved up
            m = dr.select(m < 0, m + period, m)
        return m if self.wrap == "repeat" else dr.select(m < n, m, 2 * n - 1 - m)

    def _texel(self, I, ix, iy):
        U = dr.uint32_array_t(I)
        idx = U(self._wrap(iy, self.size[1])) * self.size[0] + U(self._wrap(ix, self.size[0]))
        if self.stride == 1:
            return [dr.gather(type(self.data), self.data, idx)]
        t = packets(self.data, idx, self.stride)
        return [t[k] for k in range(self.channels)]

    def eval(self, x, y):
        """The channels (list) at texture position (x, y) = (u, 1 - v)."""
        F = type(x)
        I = dr.int32_array_t(F)
        (w, h) = self.size
        if self.filter == "nearest":
            return self._texel(I, I(dr.floor(x * w)), I(dr.floor(y * h)))
        px, py = dr.fma(x, w, -0.5), dr.fma(y, h, -0.5)
        ix, iy = I(dr.floor(px)), I(dr.floor(py))
        fx, fy = px - F(ix), py - F(iy)
        wx, wy = (1.0 - fx, fx), (1.0 - fy, fy)
        out = None
        for a, b in ((0, 0), (1, 0), (0, 1), (1, 1)):
            weight = wx[a] * wy[b]
            t = self._texel(I, ix + a, iy + b)
            out = [dr.fma(t[k], weight, 0.0) for k in range(self.channels)] if out is None else \
                [dr.fma(t[k], weight, out[k]) for k in range(self.channels)]
        return out


def _module(F):
    """(Dr.Jit's module of F's backend, whether F is Float64)."""
    return (dr.llvm if dr.backend_v(F) == dr.JitBackend.LLVM else dr.cuda), dr.type_v(F) == dr.VarType.Float64


def _packet(F, n: int):
    """Dr.Jit's array type of n values of F (what a packet gather returns, what Texture2f.eval does)."""
    m, double = _module(F)
    return getattr(m, f"Array{n}f64" if double else f"Array{n}f")


@dataclasses.dataclass
class Texture:
    """A loaded texture: its texels (Texels; for the mip filters, its mip-map) and what it was made
    from; ``tex`` makes Dr.Jit's texture object of the same texels (LITERAL_SIZE off)."""
    texels: Texels | None
    path: Path
    filter: str
    wrap: str
    size: tuple
    mip: MipMap | None = None

    @functools.cached_property
    def tex(self):
        t = self.texels
        rgb = np.ascontiguousarray(t.data.numpy().reshape(self.size[1], self.size[0], t.stride)[..., :t.channels])
        m, double = _module(type(t.data))
        tensor = (m.TensorXf64 if double else m.TensorXf)(rgb)
        return (m.Texture2f64 if double else m.Texture2f)(tensor, use_accel=False, migrate=False,
                                                          filter_mode=_FILTER[self.filter], wrap_mode=_WRAP[self.wrap])

    def fetch(self, uv, derivatives=None, bias: float = 0.0):
        """k_d at texture coordinates uv (Array2f): the texture at (u, 1 - v). The mip filters need
        ``derivatives`` = (d uv/dx, d uv/dy); without them (per-vertex, per-face shading) they read
        level 0 bilinearly."""
        if self.mip is not None:
            T = self.mip.T
            if derivatives is None:
                level0 = self.mip.level(dr.zeros(T.UInt32, dr.width(uv)))
                out = self.mip.bilinear(level0, T.Float32(uv.x), T.Float32(uv.y))
            else:
                out = self.mip.lookup(uv, derivatives[0], derivatives[1], self.filter, bias)
            return T.Array3f(out)
        if LITERAL_SIZE:
            return _packet(type(uv.x), self.texels.channels)(*self.texels.eval(uv.x, 1.0 - uv.y))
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
    if filter in MIP_FILTERS:
        return Texture(None, Path(path), filter, wrap, (rgb.shape[1], rgb.shape[0]), MipMap(T, rgb, wrap))
    return Texture(Texels(T.Float, rgb, filter, wrap), Path(path), filter, wrap, (rgb.shape[1], rgb.shape[0]))


def texture(tex, uv, filter: str = "bilinear", wrap: str = "repeat", uv_dx=None, uv_dy=None,
            lod_bias: float = 0.0, backend: str = "llvm"):
    """The texture ``tex`` at texture coordinates ``uv``, with the renderer's filters and wraps.

    tex: (h, w, c) linear values, row 0 at the top (numpy; c = 1 to 4), or an image file (8-bit
    images decoded from sRGB, as for a scene's texture); uv: (..., 2) in the OBJ convention (v = 0
    at the bottom row); uv_dx, uv_dy: (..., 2) screen-space derivatives, which the mip filters
    (trilinear, anisotropic) take their level of detail from (without them: level 0). Returns
    (..., c) float32 numpy.
    """
    if (filter not in _FILTER and filter not in MIP_FILTERS) or wrap not in _WRAP:
        raise RasterError(f"unknown filter {filter!r} or wrap {wrap!r} (filters: {', '.join([*_FILTER, *MIP_FILTERS])}; "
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
    flat = uv.reshape(-1, 2)
    if filter in MIP_FILTERS:
        chans = _mip_lookup(T, tex, flat, uv.shape, filter, wrap, uv_dx, uv_dy, lod_bias)
    else:
        chans = Texels(T.Float, tex, filter, wrap).eval(T.Float(flat[:, 0].tolist()), T.Float((1.0 - flat[:, 1]).tolist()))
    return np.stack([np.array(c) for c in chans], -1).reshape(uv.shape[:-1] + (tex.shape[2],)).astype(np.float32)


def _mip_lookup(T, tex, flat, shape, filter, wrap, uv_dx, uv_dy, lod_bias) -> list:
    """raster.texture's mip filters: the channels at the (n, 2) UVs ``flat``."""
    if tex.shape[2] not in (1, 3):
        raise RasterError(f"the mip filters take (h, w, 1) or (h, w, 3) textures, got shape {tex.shape}")
    mip = MipMap(T, tex, wrap)
    u, v = T.Float32(flat[:, 0].tolist()), T.Float32(flat[:, 1].tolist())
    if uv_dx is None or uv_dy is None:
        out = mip.bilinear(mip.level(dr.zeros(T.UInt32, len(flat))), u, v)
    else:
        d = [np.broadcast_to(np.asarray(a, dtype=np.float64), shape).reshape(-1, 2) for a in (uv_dx, uv_dy)]
        out = mip.lookup(T.Array2f(u, v), *[T.Array2f(x[:, 0].tolist(), x[:, 1].tolist()) for x in d], filter,
                         float(lod_bias))
    return [out] if tex.shape[2] == 1 else [out[k] for k in range(3)]


callable_module(__name__, texture)
