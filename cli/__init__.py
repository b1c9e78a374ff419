"""The `raster` command line (click); thin: it parses options and calls raster."""
