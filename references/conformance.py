"""The reference suite as a ready-made pytest module, one test per check:

    pytest --raster-renderer 'python my_renderer.py {scene} {out}' --pyargs references.conformance
"""
from references import suite


def test_check(raster_check, raster_renderer):
    suite.assert_passes(raster_check, raster_renderer)
