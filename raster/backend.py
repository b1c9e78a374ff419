"""Dr.Jit backend selection: the same pipeline code on drjit.llvm (CPU) and drjit.cuda (GPU).

Every stage receives a :class:`Types` namespace and builds its arrays from it, so
no module imports a backend directly. ``precision`` picks Float32 or Float64 for
geometry and shading; integer types are the same for both.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import sys

import drjit as dr

from .errors import RasterError
from .opaque import parameter  # noqa: F401 (backend.parameter, for the stages above)
from .scene import BACKENDS, PRECISIONS

# LLVM lowers a masked gather to the AVX2 gather instruction only on CPUs it tunes as having fast
# gathers (Intel from Skylake on, and any CPU with AVX-512). On the others, AMD's Zen among them, it
# expands every gather into one branch and one load per lane, which costs some 3 ms of LLVM compile
# per gather in a kernel. At run time the expanded gathers were the faster ones here in the passes
# over samples (the shading, the resolve and the pixel rate's kernels took 7-65% longer with the
# instruction, the quad's tiled pass 7%). So, with FAST_GATHER, only the packed tables' kernels
# (setup.prepare_rows: one row per triangle, 18 gathers in Spot's) are compiled with LLVM's
# "+fast-gather" tuning added to Dr.Jit's LLVM target (gathers(T, fast=True)); every other kernel
# with Dr.Jit's own target, but in raster render's one small render (ONE_RENDER_SAMPLES). Either
# way every value is the same bits.
FAST_GATHER = True

# Batch.compact evaluates its flags with the fields and counts them as one reduction (off: a kernel
# that counts them, then one for the fields; for bench.experiments toggle)
COUNT_WITH_FIELDS = True


def _core():
    """libdrjit-core's target entry points (C++ names), or None where this Dr.Jit lacks them."""
    import ctypes
    import os
    try:
        lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
        cpu, features = lib._Z19jit_llvm_target_cpuv, lib._Z24jit_llvm_target_featuresv
        width, set_target = lib._Z21jit_llvm_vector_widthv, lib._Z19jit_llvm_set_targetPKcS0_j
    except (OSError, AttributeError):
        return None
    cpu.restype = features.restype = ctypes.c_char_p
    width.restype = ctypes.c_uint32
    set_target.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    return cpu, features, width, set_target


_target = {}        # Dr.Jit's own target ("cpu", "base", "width"), the fast one ("fast"), the one set ("set",
                    # at "set_width")


def llvm_target(fast_gather: bool = False, wide: bool = False) -> str:
    """Set Dr.Jit's LLVM target: its own, or with "+fast-gather" added when ``fast_gather`` and
    FAST_GATHER are set and LLVM would otherwise expand gathers (AVX2 without AVX-512), at Dr.Jit's
    packet width or, ``wide`` with WIDE, twice it. A comparison
    when nothing changes (every call split the feature string at first: 0.5 ms of a 16 x 16 frame).
    Dr.Jit reads the target when it assembles a kernel, and kernels compiled for the other target
    stay cached apart (the target is part of a kernel's code). Returns the features in use."""
    if "core" not in _target:
        _target["core"] = core = _core()
        if core is not None:
            cpu, features, width, _ = core
            base = features() or b""
            flags = base.split(b",")
            expands = b"+avx2" in flags and b"+avx512f" not in flags and b"+fast-gather" not in flags
            _target.update(cpu=cpu(), width=width(), base=base, set=base, set_width=width(),
                           fast=base + b",+fast-gather" if expands else base)
    if _target["core"] is None:
        return ""
    want = _target["fast"] if (fast_gather or _EVERYWHERE) and FAST_GATHER else _target["base"]
    width = _target["width"] * (2 if wide and WIDE else 1)
    if want is not _target["set"] or width != _target["set_width"]:       # (the same objects: identity is enough)
        _target["core"][3](_target["cpu"], want, width)
        _target["set"], _target["set_width"] = want, width
    return want.decode()


# The kernels that write many arrays and compute little (the vertex stage's, Batch.compact's, the
# candidate spans', the tiled binning's counting sort) are compiled for packets of twice Dr.Jit's width: 16 lanes with AVX2, each
# array's store a whole 64-byte line. Dr.Jit's stores are non-temporal; here a kernel writing up to 8
# arrays ran as fast at 8 lanes, but 10 or more ran 6-7x slower than at 16 (python -m
# bench.experiments stores: 12 arrays of 2^18 floats 2.43 against 0.32 ms), as if the CPU's
# write-combining buffers ran out. Off: every kernel at Dr.Jit's width (for bench.experiments toggle)
WIDE = True


@contextlib.contextmanager
def wide(T):
    """Kernels evaluated inside are compiled for packets of twice Dr.Jit's width (WIDE); Dr.Jit's own
    target is set again after. ``T``: the Types, or an array, of the kernels' backend (a no-op off
    LLVM)."""
    if (T.name != "llvm") if isinstance(T, Types) else dr.backend_v(T) != dr.JitBackend.LLVM:
        yield
        return
    if "core" not in _target:
        llvm_target()
    fast = _target.get("set") is not _target.get("base")     # (inside gathers(): kept)
    llvm_target(fast_gather=fast, wide=True)
    try:
        yield
    finally:
        llvm_target(fast_gather=fast)


# A render of at most this many samples (width x height x spp) as a process's only one (raster
# render) compiles every kernel with fast gathers: LLVM's compile, 0.4-0.5 s of a cold start here,
# is then shorter by more than its one frame loses (scenes/spot.toml, 512^2 at 4 spp, fresh processes
# alternating with the usual targets, two sittings: the compile -45 and -93 ms, the run -3 and +17 ms,
# the whole process -24 and -79 ms). The pixels' kernels stay with LLVM's own gathers in every other
# render, where the frame's run time counts.
# 0: never.
ONE_RENDER_SAMPLES = 1 << 21
_EVERYWHERE: list = []


def one_render() -> bool:
    """Whether this is raster render's one small render (fast_gathers_everywhere), whose compile,
    more than its frame, is the cost: a stage may then choose the code that compiles faster, where
    both give the same bits."""
    return bool(_EVERYWHERE)


@contextlib.contextmanager
def fast_gathers_everywhere(backend_name: str, samples: int):
    """Every kernel evaluated inside compiled with fast gathers (FAST_GATHER), for the one render
    of a process when it has at most ONE_RENDER_SAMPLES samples; a no-op otherwise, and off LLVM."""
    if backend_name != "llvm" or not 0 < samples <= ONE_RENDER_SAMPLES:
        yield
        return
    _EVERYWHERE.append(True)
    llvm_target(fast_gather=True)
    try:
        yield
    finally:
        _EVERYWHERE.pop()
        llvm_target(fast_gather=False)


@contextlib.contextmanager
def gathers(T, fast: bool = True):
    """Kernels evaluated inside are compiled with fast gathers (``fast``; see FAST_GATHER), and
    Dr.Jit's own target is set again after. A no-op off the LLVM backend."""
    if T.name != "llvm":
        yield
        return
    llvm_target(fast_gather=fast)
    try:
        yield
    finally:
        llvm_target(fast_gather=False)


def packets(x, pixels, S: int):
    """Each of ``pixels``' S consecutive values of ``x`` (index = pixel * S + s), as the rows of one
    packet gather: Float32, Float64, Bool or UInt64 ``x``; S a packet's size (fills_packets)."""
    mod = sys.modules[type(x).__module__]          # drjit.llvm or drjit.cuda: the backend's row types
    row = {dr.VarType.Float32: mod.ArrayXf, dr.VarType.Float64: mod.ArrayXf64, dr.VarType.Bool: mod.ArrayXb,
           dr.VarType.UInt64: mod.ArrayXu64}
    return dr.gather(row[dr.type_v(x)], x, pixels, shape=(S, dr.width(pixels)))


def fills_packets(samples_per_pixel: int, stride: int) -> bool:
    """Whether a pixel's samples fill its stride and the stride is a packet's size (2, 4, 8 or 16)."""
    return samples_per_pixel == stride and stride in (2, 4, 8, 16)


@dataclasses.dataclass(frozen=True)
class Types:
    """The array types of one backend and precision."""

    name: str           # "llvm" | "cuda"
    precision: str      # "single" | "double"
    Float: type         # Float32 or Float64
    Float32: type
    Array2f: type
    Array3f: type
    Array4f: type
    Matrix4f: type
    Bool: type
    Int32: type
    UInt32: type
    Int64: type
    UInt64: type
    Array3i64: type     # three fixed-point coordinates per lane
    TensorXf: type
    Texture2f: type
    ArrayXf: type       # Float32 rows of any length (packet gathers of packed tables)
    ArrayXf64: type     # Float64 rows
    ArrayXu: type       # UInt32 rows (packet gathers of adjacent bin cells)
    ArrayXu64: type     # UInt64 rows (the tiled pass's packet scatter of a lane's keys)

    @property
    def backend(self) -> dr.JitBackend:
        return dr.JitBackend.LLVM if self.name == "llvm" else dr.JitBackend.CUDA


@functools.cache
def get(name: str = "llvm", precision: str = "single") -> Types:
    """Return the types for backend ``name``, or raise a RasterError saying why not."""
    if name not in BACKENDS:
        raise RasterError(f"unknown backend {name!r} (choose one of: {', '.join(BACKENDS)})")
    if precision not in PRECISIONS:
        raise RasterError(f"unknown precision {precision!r} (choose single or double)")
    if name == "cuda":
        if not dr.has_backend(dr.JitBackend.CUDA):
            raise RasterError("backend 'cuda' needs an NVIDIA GPU with a CUDA driver, and none was found "
                              "(use backend = \"llvm\")")
        import drjit.cuda as m
    else:
        if not dr.has_backend(dr.JitBackend.LLVM):
            raise RasterError("Dr.Jit's LLVM backend could not load libLLVM: install LLVM 19 "
                              "('apt-get install libllvm19', or run ./setup.sh) or set DRJIT_LIBLLVM_PATH")
        import drjit.llvm as m
    double = precision == "double"
    return Types(
        name=name, precision=precision,
        Float=m.Float64 if double else m.Float, Float32=m.Float,
        Array2f=m.Array2f64 if double else m.Array2f,
        Array3f=m.Array3f64 if double else m.Array3f,
        Array4f=m.Array4f64 if double else m.Array4f,
        Matrix4f=m.Matrix4f64 if double else m.Matrix4f,
        Bool=m.Bool, Int32=m.Int32, UInt32=m.UInt32, Int64=m.Int64, UInt64=m.UInt64,
        Array3i64=m.Array3i64,
        TensorXf=m.TensorXf64 if double else m.TensorXf,
        Texture2f=m.Texture2f64 if double else m.Texture2f,
        ArrayXf=m.ArrayXf, ArrayXf64=m.ArrayXf64, ArrayXu=m.ArrayXu, ArrayXu64=m.ArrayXu64,
    )


@functools.cache
def _field_names(cls) -> tuple:
    """A dataclass's field names, once per class (dataclasses.fields filters its fields on every call,
    and a frame asks a few dozen times)."""
    return tuple(f.name for f in dataclasses.fields(cls))


class Batch:
    """Mixin for dataclasses of Dr.Jit arrays with one lane per item (a batch of triangles)."""

    def fields(self) -> list:
        return [getattr(self, name) for name in _field_names(type(self))]

    def gather(self, index, active=True):
        """The items at ``index``, every field gathered alike.

        A gather needs its source evaluated: all fields together are one kernel, where
        Dr.Jit would otherwise launch one per field.
        """
        dr.eval(*self.fields())
        return type(self)(*[dr.gather(type(v), v, index, active) for v in self.fields()])

    def compact(self, keep, *also):
        """The items where ``keep`` holds; when it holds for all (counted on the host), the batch as it
        is: gathering every field, all kept, was 1-2 ms a frame for 82k triangles. ``also``: arrays
        (one value per item, for every item) evaluated in the same kernel.

        The fields and ``keep`` as 0/1 are evaluated in one kernel, and the count is a reduction of
        the evaluated flags: counting ``keep`` unevaluated was a kernel of its own, which computed
        what the fields' kernel computed again (COUNT_WITH_FIELDS off)."""
        n = len(self)
        if not COUNT_WITH_FIELDS:
            dr.eval(*also)
            if n and int(dr.count(keep)[0]) == n:
                dr.eval(*self.fields())      # one kernel (unevaluated, each reader would compute them again)
                return self
            return self.gather(dr.compress(keep))
        ones = self.flags(keep)
        with wide(ones):
            dr.eval(ones, *self.fields(), *also)  # one kernel
        return self.kept(ones)

    def flags(self, keep):
        """``keep`` as 0/1, one per item (compact's; UInt32)."""
        ones = dr.uint32_array_t(type(keep))(keep)
        if dr.width(ones) != len(self):      # a literal flag: one per item
            ones = ones + dr.zeros(type(ones), len(self))
        return ones

    def kept(self, ones):
        """compact's end: the items whose evaluated flag in ``ones`` (flags) is 1, the fields evaluated."""
        n = len(self)
        if n and int(dr.sum(ones)[0]) == n:
            return self
        return self.gather(dr.compress(ones != 0))

    def __len__(self):
        return dr.width(getattr(self, _field_names(type(self))[0]))


_DTYPES = {dr.VarType.Float32: "float32", dr.VarType.Float64: "float64", dr.VarType.UInt32: "uint32",
           dr.VarType.Int32: "int32", dr.VarType.UInt64: "uint64", dr.VarType.Bool: "bool"}


def from_numpy(F, a):
    """The numpy array ``a`` as the Dr.Jit array ``F`` (Float, UInt32, ...), through a copy aligned to
    64 bytes.

    Dr.Jit takes a numpy array's memory as it lies and compiles its alignment into the kernels that
    read it (an aligned packet load, or one of 1 byte): numpy's allocations fall at any multiple of
    16, so the same vertex kernel hashed differently from one process to the next, and missed
    Dr.Jit's kernel cache on disk (a 20-100 ms compile) about half the time."""
    import numpy as np
    a = np.ascontiguousarray(a, dtype=_DTYPES[dr.type_v(F)]).reshape(-1)
    buf = np.empty(a.nbytes + 64, np.uint8)
    start = -buf.ctypes.data % 64
    out = buf[start:start + a.nbytes].view(a.dtype)
    out[...] = a
    return F(out)


def cat(arrays: list):
    """Concatenate 1D Dr.Jit arrays, or vectors of them (Array3f, ...) component by component."""
    arrays = [a for a in arrays if dr.width(a) > 0] or arrays[:1]
    if len(arrays) == 1:
        return arrays[0]
    first = arrays[0]
    if dr.depth_v(first) > 1:
        return type(first)(*[dr.concat([a[i] for a in arrays]) for i in range(len(first))])
    return dr.concat(arrays)


def interleave(T, a, scattered: bool = False):
    """A vector of k channels as one flat Float32 array, pixel-major (r g b r g b ...).

    ``scattered``: ``a`` was written by a scatter; it is evaluated first (Dr.Jit 1.5 aborts,
    "dirty variable encountered", when a pending scatter's target is scattered from).

    Dr.Jit stores channels apart; numpy's image wants them together. Doing the shuffle in a
    kernel costs ~1 ms at 1024^2 against ~10 ms for numpy's stack of three channels.
    """
    if dr.depth_v(a) == 1:
        return T.Float32(a)
    if scattered:
        dr.eval(a)
    n = dr.width(a[0])
    flat = dr.empty(T.Float32, len(a) * n)
    # a vector scattered into a flat array writes flat[k i + c]: one kernel (one scatter per channel
    # made one kernel each)
    dr.scatter(flat, dr.float32_array_t(type(a))(a), dr.arange(T.UInt32, n))
    return flat


# The frame's colour and alpha as one RGBA image (rgba): a packet scatter of 4 channels, where three
# channels and a plane of alpha were three lane-by-lane scatters and a store (AVX2 has no scatter
# instruction). Off: RGB and alpha apart (for bench.experiments toggle).
RGBA = True


def rgba(T, rgb, alpha):
    """Colour (Array3f) and alpha (Float) as one flat Float32 array, r g b a r g b a ...: what GL's
    RGBA read-back gives; the Image's rgb and alpha are views of it (to_numpy)."""
    return interleave(T, T.Array4f(rgb[0], rgb[1], rgb[2], alpha))


def to_numpy(flat, H, W, k=None):
    # a view of Dr.Jit's buffer, which the array keeps alive: no copy (3 ms of a 1024^2 frame)
    return flat.numpy().reshape((H, W) if k is None else (H, W, k))
