"""Image output through OpenImageIO: linear float EXR, or an 8-bit sRGB PNG preview.

Files are written to a temporary name beside the target and renamed into place,
so a failed or interrupted write never leaves a truncated file.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from .errors import RasterError, classify, committing, quiet_stderr

AOV_CHANNELS = {"position": ["P.X", "P.Y", "P.Z"], "normal": ["N.X", "N.Y", "N.Z"], "uv": ["uv.U", "uv.V"], "triangle": ["triangle"]}


def atomic_write(path: Path, write, verify=None) -> None:
    """``write(tmp)`` to a temporary file beside ``path``, then rename it into place: a failure, a
    signal or a full disk mid-write leaves the previous file (or none), never a truncated one.

    The output is complete and verified before the rename, or the write fails: the temporary file
    is flushed to the disk (fsync: a full disk can refuse the data only then) and ``verify(tmp)``
    (reading it back: libpng reports a write past a full disk, or a file-size limit, to no one)
    raises if it is not whole. The rename and the clean-up are one commit a signal does not split
    (errors.committing). The file system's refusals (full, a file-size limit, a name too long) are
    one-line errors naming the file (errors.classify)."""
    atomic_write_all([(path, write, verify)])


def atomic_write_all(outputs) -> None:
    """atomic_write of several files ``[(path, write, verify)]`` as one: every one is written and
    verified before any is renamed into place, so a failure leaves all the previous files."""
    staged = []
    where = None
    try:
        for path, write, verify in outputs:
            path = where = Path(path)
            fd, tmp = tempfile.mkstemp(prefix=".raster-", suffix=path.suffix, dir=path.parent)
            os.close(fd)
            staged.append([tmp, path])
            write(tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            if verify is not None:
                verify(tmp)
            umask = os.umask(0); os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)              # mkstemp makes it private; give it the usual mode
        with committing():
            for item in staged:
                os.replace(item[0], item[1])
                item[0] = None
    except OSError as e:
        import errno
        if e.errno in (errno.ENOENT, errno.ENOTDIR, errno.EISDIR):
            raise RasterError("the output folder does not exist" if e.errno != errno.EISDIR else
                              "the output is a folder", str(where)) from None
        err = classify(e)
        if err is None:
            raise
        raise RasterError(err.message, str(where)) from None
    finally:
        for tmp, _ in staged:
            if tmp is not None and os.path.lexists(tmp):
                os.unlink(tmp)


def atomic_write_bytes(path: Path, data: bytes | str) -> None:
    """``data`` (str: UTF-8) to ``path`` atomically, read back and compared before the rename."""
    data = data.encode() if isinstance(data, str) else bytes(data)

    def same(tmp):
        if Path(tmp).read_bytes() != data:
            raise RasterError("the file written does not read back as written (the disk refused part of it)",
                              str(path))
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data), same)


def verify_image(path: str | Path, where: str | Path | None = None, shape: tuple | None = None) -> None:
    """Raise unless ``path`` is a whole image (of ``shape`` (H, W, C) when given), without decoding it
    all: a PNG's chunks each with its CRC, IEND last at the end of the file (a full disk cut the
    PNG short with no error); any other file's header and its last scanline (an EXR's last chunk,
    found through its offset table: a cut-short EXR fails to read it). 1024^2: a few ms, where a
    full decode of a noisy EXR took 0.5 s here."""
    where = str(where or path)
    err, png = None, False
    with open(path, "rb") as f:
        png = f.read(8) == b"\x89PNG\r\n\x1a\n"
        if png:
            err = _png_chunks(f.read())
    if err is None:
        with quiet_stderr(), oiio_path(path) as name:
            inp = oiio.ImageInput.open(name)
            if inp is None:
                err = (oiio.geterror() or "it does not open").strip()
            else:
                spec = inp.spec()
                if png:
                    px = True                       # its chunks were read whole: the header is enough
                elif spec.tile_width:
                    px = inp.read_image(0, 0, 0, spec.nchannels, oiio.UNKNOWN)
                else:
                    px = inp.read_scanline(spec.y + spec.height - 1, spec.z, oiio.UNKNOWN)
                if px is None or inp.has_error:
                    err = (inp.geterror() or "its last scanline does not read").strip()
                elif shape is not None and (spec.height, spec.width, spec.nchannels) != tuple(shape):
                    err = f"it is {spec.width}x{spec.height}x{spec.nchannels}"
                inp.close()
    if err:
        raise RasterError(f"the image written does not read back whole ({(err.splitlines() or ['truncated'])[0][:120]}):"
                          f" the disk is full or a file-size limit was reached", where)


def _png_chunks(data: bytes) -> str | None:
    """Why the chunks after a PNG's signature are not whole (None: they are)."""
    import struct
    import zlib
    at = 0
    while at + 12 <= len(data):
        n, = struct.unpack_from(">I", data, at)
        kind = data[at + 4:at + 8]
        end = at + 12 + n
        if end > len(data):
            return f"its {kind.decode('latin-1')} chunk is cut short"
        if zlib.crc32(data[at + 4:end - 4]) != struct.unpack_from(">I", data, end - 4)[0]:
            return f"its {kind.decode('latin-1')} chunk fails its CRC"
        if kind == b"IEND":
            return None if end == len(data) else "bytes after its IEND chunk"
        at = end
    return "no IEND chunk: the file is cut short"


@contextlib.contextmanager
def oiio_path(path):
    """A name of ``path`` that OpenImageIO's binding takes.

    Linux file names are bytes; Python spells one that is not UTF-8 with surrogate escapes, which
    the binding cannot encode (a TypeError, not a message). Such a path is reached through a
    symlink with an ASCII name in a temporary folder; any other is passed as it is.
    """
    name = str(path)
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        with tempfile.TemporaryDirectory(prefix="raster-") as folder:
            link = os.path.join(folder, "file" + "".join(c for c in Path(name).suffix if c.isascii()))
            os.symlink(os.path.abspath(name), link)
            yield link
        return
    yield name


def image_buf(name: str):
    """An OpenImageIO ImageBuf of file ``name``, PFM rows in the format's order: its rows run bottom
    to top, and OpenImageIO's reader keeps them so unless asked (pnm:pfmflip; its writer flips)."""
    import OpenImageIO as oiio
    config = oiio.ImageSpec()
    config.attribute("pnm:pfmflip", 1)
    return oiio.ImageBuf(name, 0, 0, config=config)


def exr_channels(image) -> tuple[np.ndarray, list[str]]:
    """(H, W, C) float32 pixels and channel names: R, G, B, A, Z (where rendered), then the AOVs."""
    planes = [image.rgb, image.alpha[..., None]] + ([image.z[..., None]] if image.z is not None else [])
    names = ["R", "G", "B", "A"] + (["Z"] if image.z is not None else [])
    for name, arr in image.aovs.items():
        planes.append(arr)
        names += AOV_CHANNELS[name]
    return np.concatenate(planes, axis=-1).astype(np.float32), names


def srgb8(rgb: np.ndarray) -> np.ndarray:
    """Linear RGB -> 8-bit sRGB (clipped to [0, 1]; NaN shows as black) through OpenImageIO's colour management."""
    buf = oiio.ImageBuf(oiio.ImageSpec(rgb.shape[1], rgb.shape[0], 3, oiio.FLOAT))
    # contiguous: a channel slice (ref[..., :3]) keeps its strides through clip and astype, and
    # set_pixels refuses it with an error it only prints when the buffer is destroyed
    if not buf.set_pixels(oiio.ROI(), np.ascontiguousarray(np.nan_to_num(np.clip(rgb, 0.0, 1.0)), np.float32)):
        raise RasterError(f"sRGB conversion failed: {buf.geterror()}")
    out = oiio.ImageBufAlgo.colorconvert(buf, "lin_rec709", "srgb_rec709_scene")
    if out.has_error:
        raise RasterError(f"sRGB conversion failed: {out.geterror()}")
    return out.get_pixels(oiio.UINT8)


def check_output(path: str | Path) -> Path:
    """The output path, if raster can write it: its type (.exr or .png), and a folder that exists
    and is writable. Checked before rendering, so that a long render is not lost at the end."""
    path = Path(path)
    try:
        longest = os.pathconf(path.parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        longest = 255
    if len(os.fsencode(path.name)) > longest:
        raise RasterError(f"the file name is too long ({len(os.fsencode(path.name))} bytes; this file system "
                          f"takes at most {longest})", str(path)[:60] + "...")
    if path.suffix.lower() not in (".exr", ".png"):
        raise RasterError(f"cannot write {path.suffix or 'files without an extension'}: use .exr or .png", str(path))
    if path.is_dir():
        raise RasterError("the output is a folder: name a file in it", str(path))   # (the CLI says so first)
    folder = path.parent
    if not folder.is_dir():
        raise RasterError("the output folder does not exist" if not folder.exists() else
                          "the output folder is not a folder", str(folder))
    if not os.access(folder, os.W_OK | os.X_OK):
        raise RasterError("the output folder is not writable", str(folder))
    return path


def write(path: str | Path, image) -> Path:
    """Write ``image`` (pipeline.Image) to ``path``: .exr (all channels) or .png (sRGB preview)."""
    path = check_output(path)
    if path.suffix.lower() == ".exr":
        pixels, names = exr_channels(image)
        return write_channels(path, pixels, names, {"raster:spp": int(image.stats.get("spp", 0))})
    return write_channels(path, srgb8(image.rgb), ["R", "G", "B"])


def write_channels(path: str | Path, pixels: np.ndarray, names: list[str], attributes: dict | None = None) -> Path:
    """Write (H, W, C) pixels with channel names atomically (temporary file, then rename).

    float32 arrays become zip-compressed float EXR channels; uint8 arrays 8-bit images.
    """
    path = Path(path)
    ext = path.suffix.lower()
    fmt = oiio.UINT8 if pixels.dtype == np.uint8 else oiio.FLOAT
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], fmt)
    spec.channelnames = tuple(names)
    if "A" in names:
        spec.alpha_channel = names.index("A")
    if "Z" in names:
        spec.z_channel = names.index("Z")
    if ext == ".exr":
        spec.attribute("compression", "zip")
    for key, value in (attributes or {}).items():
        spec.attribute(key, value)
    if not path.parent.exists():
        raise RasterError("the output folder does not exist", str(path))
    def write(tmp):
        with oiio_path(tmp) as name:
            out = oiio.ImageOutput.create(name)
            if out is None or not out.open(name, spec):
                raise RasterError(f"cannot write the image: {oiio.geterror() or (out.geterror() if out else '')}",
                                  str(path))
            ok = out.write_image(np.ascontiguousarray(pixels))
            err = out.geterror()
            out.close()
        if not ok:
            raise RasterError(f"cannot write the image: {err}", str(path))
    atomic_write(path, write, lambda tmp: verify_image(tmp, path, pixels.shape))
    return path


def read(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """(H, W, C) float32 pixels and channel names of any image OpenImageIO reads."""
    with oiio_path(path) as name:
        buf = oiio.ImageBuf(name)
        buf.read(force=True)                # now: the name may not outlive this block
    if buf.has_error:
        raise RasterError(f"cannot read the image: {buf.geterror()}", str(path))
    return buf.get_pixels(oiio.FLOAT), list(buf.spec().channelnames)
