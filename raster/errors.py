"""User-facing errors.

Two tiers, as in pbrt: a :class:`RasterError` is the user's to fix (a bad scene,
a missing file, an unavailable backend); the command line prints its one-line
message and exits with code 2. Anything else is a bug in raster.
"""


import contextlib
import os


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
