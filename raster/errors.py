"""User-facing errors.

Two tiers, as in pbrt: a :class:`RasterError` is the user's to fix (a bad scene,
a missing file, an unavailable backend); the command line prints its one-line
message and exits with code 2. Anything else is a bug in raster.
"""


import contextlib
import os
import signal
import threading


@contextlib.contextmanager
def quiet_stderr():
    """Silence what C libraries print straight to file descriptor 2 (libpng's "libpng error: ...")
    while reading a user's file: the reader's own error is reported, in one line, instead."""
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


_HOLDING: list = []


@contextlib.contextmanager
def signals_held():
    """SIGINT and SIGTERM noted, not raised, inside (trimesh's import and its work), then delivered
    on leaving, to the handlers as they were: trimesh catches BaseException in 142 places, so the
    KeyboardInterrupt of a Ctrl-C raised inside it can be swallowed (a validate then ran on and
    exited 0, in CI) or turn into another error. A mesh loads in 0.1-0.5 s: that is the delay.
    Holds nothing outside the main thread (only it may set handlers) or under a handler set in C."""
    kinds = (signal.SIGINT, signal.SIGTERM)
    before = {k: signal.getsignal(k) for k in kinds} \
        if threading.current_thread() is threading.main_thread() and not _HOLDING else {}
    if not before or None in before.values():
        yield
        return
    noted = []
    for k in kinds:
        signal.signal(k, lambda signum, frame: noted.append(signum))
    _HOLDING.append(True)
    try:
        yield
    finally:
        _HOLDING.pop()
        for k, handler in before.items():
            signal.signal(k, handler)
        for k in dict.fromkeys(noted):
            signal.raise_signal(k)          # its handler runs here, outside trimesh


class RasterError(Exception):
    """A problem with the user's input, stated in one line with its place."""

    def __init__(self, message: str, where: str | None = None):
        # one line, always: libraries (OpenImageIO, trimesh) give multi-line, repetitive messages
        lines = []
        for line in str(message).splitlines():
            line = line.strip()
            if line and line not in lines:
                lines.append(line)
        message = "; ".join(lines)
        self.message = message
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)


# Signals that arrived while an output was being committed (its rename, the store's manifest):
# the commit completed, and the signal is the caller's to act on (the command line stops at its
# next step, cli.main._signal_check). Outside the command line (DEFER is False) such a signal is
# raised again on leaving, as signals_held does.
DEFERRED: list = []
DEFER = [False]
_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s is not None)


@contextlib.contextmanager
def committing():
    """A commit that a signal must not cut in half (a rename and the manifest that describes it):
    SIGINT, SIGTERM and SIGHUP are noted inside, and after it either left to the command line
    (DEFERRED) or raised again. Nothing is held outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = {k: signal.getsignal(k) for k in _SIGNALS}
    if None in before.values():
        yield
        return
    noted = []
    for k in _SIGNALS:
        signal.signal(k, lambda signum, frame: noted.append(signum))
    try:
        yield
    finally:
        for k, handler in before.items():
            signal.signal(k, handler)
        if DEFER[0]:
            DEFERRED.extend(noted)
        else:
            for k in dict.fromkeys(noted):
                signal.raise_signal(k)


def classify(e: BaseException) -> "RasterError | None":
    """The user's (or the machine's) problem that ``e`` is, as a RasterError, or None for a bug in
    raster: the one place that decides exit 2 against exit 70. Kinds: a file system that refuses a
    write (full, read-only, a file-size limit, a name too long, no permission), memory that ran
    out, a recursion too deep for the input (TOML nested hundreds deep), and an exception raised in
    the user's own code (a shader or vertex program: UserCodeError, raised where it is called)."""
    import errno
    cause = e
    while cause is not None:          # Dr.Jit's symbolic if and loop re-raise what a body raised as a
        if isinstance(cause, RasterError):      # RuntimeError "encountered an exception", caused by it
            return cause
        cause = cause.__cause__
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS,
                                              errno.ENAMETOOLONG, errno.EACCES, errno.EPERM):
        what = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "disk quota exceeded",
                errno.EFBIG: "the file is larger than this process may write (a file-size limit)",
                errno.EROFS: "the file system is read-only", errno.ENAMETOOLONG: "the file name is too long",
                }.get(e.errno, "permission denied")
        return RasterError(f"cannot write: {what}", e.filename and str(e.filename))
    if isinstance(e, MemoryError):
        return RasterError("out of memory (a limit on this process's memory, ulimit -v or a cgroup, "
                           "or the machine's): lower the film size, spp, the mesh or the texture sizes")
    if isinstance(e, RecursionError):
        return RasterError("the input is nested too deeply to read")
    return None


class UserCodeError(RasterError):
    """An exception raised inside the user's own code (a shader program), named by its file and line."""

    @classmethod
    def of(cls, e: BaseException, path: str, what: str) -> "UserCodeError":
        """The error ``e`` raised in ``what`` (e.g. "shader toon:shade"), at the innermost frame of the
        traceback that is in the user's file ``path`` (else the innermost of all)."""
        import os as os_
        import traceback
        frames = traceback.extract_tb(e.__traceback__)
        mine = [f for f in frames if os_.path.abspath(f.filename) == os_.path.abspath(path)]
        f = (mine or frames or [None])[-1]
        place = f"{f.filename}:{f.lineno}" if f is not None else str(path)
        detail = " ".join(str(e).split())
        return cls(f"{what} raised {e.__class__.__name__}" + (f": {detail}" if detail else ""), place)
