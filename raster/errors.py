"""User-facing errors.

Two tiers, as in pbrt: a :class:`RasterError` is the user's to fix (a bad scene,
a missing file, an unavailable backend); the command line prints its one-line
message and exits with code 2. Anything else is a bug in raster.
"""


class RasterError(Exception):
    """A problem with the user's input, stated in one line with its place."""

    def __init__(self, message: str, where: str | None = None):
        self.message = message
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)
