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
