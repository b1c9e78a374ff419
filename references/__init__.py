"""The Mitsuba 3 validation harness: the same scenes rendered by a ray tracer, stored as references.

mitsuba_scene translates a raster scene to Mitsuba; plugins holds the Blinn-Phong BSDF and the
local-shading integrator; store builds and tracks the reference EXRs; validate judges the
rasterizer against them. references imports raster, never the other way round.
"""
