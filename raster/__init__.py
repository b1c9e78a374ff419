"""raster: the shading lecture's real-time pipeline as a Dr.Jit rasterizer.

Stages, one module each: vertex, clip, coverage, depth, interpolate, fragment (with shade
and texture), resolve; pipeline chains them. scene reads scene files, geometry builds meshes,
image writes EXR/PNG.
"""
__version__ = "0.1.0"
