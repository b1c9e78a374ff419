"""The resource guard: estimate a render's memory before allocating it, refuse what cannot fit.

The estimate counts the Dr.Jit arrays the pipeline keeps alive at its peak, per element:
vertices (positions, normals, UVs, clip coordinates), triangles (assembled, clipped and
set up: vertices, weights, fixed-point and float screen positions), samples (the 64-bit
visibility buffer, the colour and coverage samples, the compressed indices), and, once the
triangles are set up, the coverage candidates (two 32-bit words each). The limit is the
memory the arrays will live in: on the llvm (CPU) backend the machine's available memory
(``/proc/meminfo``'s MemAvailable), on cuda the GPU's free memory (``cuMemGetInfo``, after Dr.Jit
has handed its cached blocks back); RASTER_MEMORY_LIMIT (bytes, or with a K/M/G suffix)
overrides both. On llvm the process's own limits count too: its address-space limit (``ulimit -v``)
and its cgroup's memory limit. Textures are estimated from their files' headers, before they are
decoded (texture_bytes).
"""
from __future__ import annotations

import functools
import os

from .errors import RasterError

# Bytes per element at the pipeline's peak, fitted to Dr.Jit's own watermark
# (dr.detail.malloc_watermark, tests/test_hard_cases.py::test_memory_estimate_matches_the_measured_peak):
# a sample holds its 64-bit visibility key, its colour and coverage and their compressed indices
# (and past 16 spp the float64 resolve's temporaries); a triangle its assembled, clipped and set-up forms
# and its packed rows (the z-buffer's and the fragments': coverage.rows, setup.packed_rows).
# Per z-buffer slot, the colour samples are spp to a pixel where the slots are spp + 1 (fragment.COLOUR_STRIDE);
# MSAA's shading rate keeps more alive (the leaders' search, fragment.pixel_rate). Measured peaks per
# slot: 29.6-38.7 B at sample rate up to 16 spp, 51.0 at 1024 spp, 52.3-53.6 at pixel rate, 43.5-63.0 in
# double precision (1 to 1024 spp, both rates).
VERTEX_BYTES = 64          # float32; double precision doubles the float parts
TRIANGLE_BYTES = 720
SAMPLE_BYTES = 42
SAMPLE_BYTES_1SPP = 36     # one slot a pixel: the shading writes straight into the image (fragment.stage)
SAMPLE_BYTES_F64_RESOLVE = 56
SAMPLE_BYTES_PIXEL_RATE = 58
SAMPLE_BYTES_COVERAGE = 10  # [render] coverage_samples (masks.py), at worst a key a slot (every pixel through
PIXEL_BYTES_COVERAGE = 190  # the keys), and per pixel its sums, fragments and colours: measured 304 B a pixel at
                            # 16 samples, 695 at 64 (8.1 a slot + 165), 0.6-0.3x that with most pixels plain
SHADING_SAMPLE_BYTES_COVERAGE = 64   # per pixel and shading sample past the first ([render] shading_samples):
                                     # the cells' lanes, their centroids, colours and table (masks.cells)
SAMPLE_BYTES_DOUBLE = 70
# Samples per pixel past which the box filter (resolve.box) sums in float64: its temporaries are
# SAMPLE_BYTES_F64_RESOLVE's. Defined here, below every stage, as the guard and the filter both read it
FLOAT64_PAST = 16
AOV_BYTES = 9              # per pixel and AOV channel: the channel and its interleaved copy
CANDIDATE_BYTES = 8


def cuda_free() -> int | None:
    """Free memory of the GPU Dr.Jit renders on (device 0, its primary context), or None if the
    driver cannot say."""
    import ctypes
    try:
        cuda = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return None
    import drjit as dr
    dr.flush_malloc_cache()                    # blocks Dr.Jit keeps for reuse count as free
    ctx, dev = ctypes.c_void_p(), ctypes.c_int(0)
    if cuda.cuInit(0) != 0 or cuda.cuDeviceGet(ctypes.byref(dev), 0) != 0:
        return None
    if cuda.cuDevicePrimaryCtxRetain(ctypes.byref(ctx), dev) != 0:
        return None
    try:
        if cuda.cuCtxPushCurrent_v2(ctx) != 0:
            return None
        free, total = ctypes.c_size_t(), ctypes.c_size_t()
        ok = cuda.cuMemGetInfo_v2(ctypes.byref(free), ctypes.byref(total)) == 0
        cuda.cuCtxPopCurrent_v2(ctypes.byref(ctypes.c_void_p()))
        return free.value if ok else None
    finally:
        cuda.cuDevicePrimaryCtxRelease_v2(dev)


_HOST_READ = [-1.0, 0]        # (monotonic time, bytes) of the last /proc/meminfo read


def host_available() -> int:
    """The machine's available memory (MemAvailable), or all of it where /proc/meminfo is absent, and
    no more than this process's own limits allow (process_limit).

    Read at most every half second: every render checks it twice (0.16 ms a frame), and a figure
    half a second old is as good a guide to what will fit.
    """
    import time
    now = time.monotonic()
    if now - _HOST_READ[0] < 0.5:
        return _HOST_READ[1]
    _HOST_READ[:] = [now, _read_host_available()]
    return _HOST_READ[1]


def _read_host_available() -> int:
    own = process_limit()
    return _mem_available() if own is None else min(_mem_available(), own)


def _mem_available() -> int:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def process_limit() -> int | None:
    """What this process may still allocate under its own limits, or None where none is set: the
    address-space limit (RLIMIT_AS, ``ulimit -v``) less the address space in use (VmSize), and the
    cgroup's memory limit (memory.max, v2; memory.limit_in_bytes, v1) less its usage. A 2M-triangle
    render under ``ulimit -v`` crashed (SIGSEGV) where MemAvailable alone said it would fit."""
    limits = []
    try:
        import resource
        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            with open("/proc/self/status") as f:
                size = next((int(l.split()[1]) * 1024 for l in f if l.startswith("VmSize:")), 0)
            limits.append(max(soft - size, 0))
    except (ImportError, OSError, ValueError):
        pass
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(limit) as f:
                text = f.read().strip()
            if text == "max" or int(text) >= 1 << 60:
                continue
            with open(usage) as f:
                limits.append(max(int(text) - int(f.read().strip()), 0))
            break
        except (OSError, ValueError):
            continue
    return min(limits) if limits else None


def available(backend: str = "llvm") -> int:
    """Bytes the render may use on ``backend`` (see the module's docstring): on llvm the least of the
    machine's available memory and this process's own limits (process_limit)."""
    env = os.environ.get("RASTER_MEMORY_LIMIT")
    if env:
        units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
        env = env.strip().upper().rstrip("B")
        try:
            return int(float(env[:-1]) * units[env[-1]]) if env[-1] in units else int(float(env))
        except (ValueError, IndexError):
            raise RasterError(f"RASTER_MEMORY_LIMIT={os.environ['RASTER_MEMORY_LIMIT']!r} is not a size "
                              f"(bytes, or a number with K, M or G)") from None
    if backend == "cuda":
        free = cuda_free()
        if free is not None:
            return free
    return host_available()


# Bytes per texel of a texture at its peak (host memory on llvm; the texels live in Dr.Jit's arrays),
# fitted to the process's peak resident size (VmHWM) over a warm render of a 4096^2 PNG on a 64^2 film
# (tests/test_hostile.py::test_memory_estimate_covers_a_large_texture): the linear float32 RGB (12 B)
# and its texels padded to 4 channels (16 B, 32 in double precision; texture._padded); with a mip
# filter the pyramid is built in float64 from level 0 (4/3 x 24 B), cast to float32 (4/3 x 12 B) and
# packed and padded (4/3 x 16 B; texture.MipMap): 61 B measured. While the file decodes, OpenImageIO's
# buffer and its copy hold the file's own channels as well (ImageBuf, get_pixels).
TEXEL_BYTES = 28
TEXEL_BYTES_DOUBLE = 68
TEXEL_BYTES_MIP = 62


def texture_bytes(path, filter: str = "bilinear", double: bool = False) -> int:
    """Bytes a render's texture at ``path`` needs at its peak, from its header alone (OpenImageIO reads
    the size without decoding: a 2.6 MB PNG can declare 30000 x 30000 texels, 19.5 GB decoded); 0 for a
    file that does not open (its read then says why). The header is read once per path, modification
    time and size (as the texture itself is: texture.load), not every frame (0.12 ms a frame)."""
    try:
        st = os.stat(path)
    except (OSError, TypeError, ValueError):
        return 0
    return _texture_bytes(str(path), st.st_mtime_ns, st.st_size, filter, double)


@functools.lru_cache(maxsize=64)
def _texture_bytes(path: str, mtime_ns: int, size: int, filter: str, double: bool) -> int:
    import OpenImageIO as oiio
    from .errors import quiet_stderr
    from .image import oiio_path
    try:
        with quiet_stderr(), oiio_path(path) as name:
            inp = oiio.ImageInput.open(name)
            if inp is None:
                return 0
            spec = inp.spec()
            inp.close()
    except (OSError, TypeError):
        return 0
    n = spec.width * spec.height
    decode = n * spec.nchannels * (spec.format.size() + (1 if spec.format.basetype == oiio.UINT8 else 4)) + 12 * n
    per = TEXEL_BYTES_MIP if filter in ("trilinear", "anisotropic") else TEXEL_BYTES_DOUBLE if double else TEXEL_BYTES
    return max(decode, n * per)


def gib(n: float) -> str:
    return f"{n / (1 << 30):.2f} GiB" if n >= 1 << 28 else f"{n / (1 << 20):.1f} MiB"


def estimate(vertices: int, triangles: int, width: int, height: int, slots: int, double: bool,
             aov_channels: int = 0, pixel_rate: bool = False, textures: int = 0, coverage: bool = False,
             shading_samples: int = 1) -> dict:
    """Bytes at the render's peak, by part; ``aov_channels``: the channels of the AOVs asked for;
    ``pixel_rate``: MSAA's shading rate (shading_rate = "pixel"); ``textures``: the textures' bytes
    (texture_bytes); ``coverage``: coverage samples ([render] coverage_samples), with ``shading_samples``
    a fragment."""
    f = 2 if double else 1
    per = SAMPLE_BYTES_DOUBLE if double else SAMPLE_BYTES_1SPP if slots == 1 else \
        SAMPLE_BYTES_COVERAGE if coverage else \
        SAMPLE_BYTES_PIXEL_RATE if pixel_rate else SAMPLE_BYTES_F64_RESOLVE if slots > FLOAT64_PAST + 1 else \
        SAMPLE_BYTES
    fixed = PIXEL_BYTES_COVERAGE if coverage and not double else 0
    fixed += (shading_samples - 1) * SHADING_SAMPLE_BYTES_COVERAGE * f if coverage else 0
    parts = {"vertices": vertices * VERTEX_BYTES * f, "triangles": triangles * TRIANGLE_BYTES,
             "samples": width * height * (slots * per + fixed + aov_channels * AOV_BYTES * f), "textures": textures}
    parts["total"] = sum(parts.values())
    return parts


def _where(backend: str) -> str:
    return "available on the GPU" if backend == "cuda" else "available"


def check(vertices: int, triangles: int, width: int, height: int, slots: int, double: bool,
          backend: str = "llvm", aov_channels: int = 0, pixel_rate: bool = False, textures: int = 0,
          coverage: bool = False, shading_samples: int = 1) -> dict:
    """Raise a RasterError naming the estimate and what to lower when the render cannot fit;
    ``textures``: bytes, or {file: bytes} (then the largest is named)."""
    files = textures if isinstance(textures, dict) else {}
    textures = sum(files.values()) if isinstance(textures, dict) else textures
    e = estimate(vertices, triangles, width, height, slots, double, aov_channels, pixel_rate, textures, coverage,
                 shading_samples)
    limit = available(backend)
    if e["total"] > limit:
        biggest = max(("triangles", "samples", "vertices", "textures"), key=lambda k: e[k])
        advice = {"triangles": "use a coarser mesh (fewer triangles)",
                  "vertices": "use a coarser mesh (fewer vertices)",
                  "samples": "lower spp or the film size",
                  "textures": "use smaller textures (fewer texels)" +
                              (f": {max(files, key=files.get)} is {gib(max(files.values()))}" if files else "")}[biggest]
        tex = f"; textures: {gib(textures)}" if textures else ""
        raise RasterError(f"this render needs about {gib(e['total'])} ({triangles:,} triangles: "
                          f"{gib(e['triangles'])}; {width}x{height} pixels x {slots} samples: {gib(e['samples'])}"
                          f"{tex}), more than the {gib(limit)} {_where(backend)}: {advice}")
    return e


def check_candidates(count: int, base: int, backend: str = "llvm") -> None:
    """After triangle setup: the coverage candidates on top of what is already allocated."""
    need = base + count * CANDIDATE_BYTES
    limit = available(backend)
    if need > limit:
        raise RasterError(f"the triangles' bounding boxes hold {count:,} (pixel, triangle) candidates: "
                          f"about {gib(need)} in all, more than the {gib(limit)} {_where(backend)}: "
                          f"lower the film size, or split huge triangles")
