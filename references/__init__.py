"""The Mitsuba 3 validation harness: the same scenes rendered by a ray tracer, stored as references.

mitsuba_scene translates a raster scene to Mitsuba; plugins holds the Blinn-Phong BSDF and the
local-shading integrator; store builds the reference EXRs and finds them by scene identity;
analytic is the closed form, apart from both renderers; validate judges the rasterizer against
them; power measures what the checks catch and how often a correct render fails them; tables
parses the harness's own tables of a scene file, [reference] and [check].
references imports raster, never the other way round.
"""
from . import tables  # noqa: F401,E402  (registers [reference] and [check] with the scene parser)
