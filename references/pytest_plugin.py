"""A pytest plugin: the reference suite as tests of your own renderer (registered as ``raster``).

Installed with raster, it adds ``--raster-renderer 'CMD {scene} {out}'`` to pytest. A test that
takes the ``raster_check`` argument runs once per shipped check; ``raster_renderer`` is the
command (the test is skipped without the option). Five lines in your suite:

    from references import suite

    def test_conformance(raster_check, raster_renderer):
        suite.assert_passes(raster_check, raster_renderer)

    $ pytest --raster-renderer 'python my_renderer.py {scene} {out}' test_my_renderer.py

or, with no file of your own, ``pytest --raster-renderer '...' --pyargs references.conformance``.
Options: ``--raster-format json|gltf|obj``, ``--raster-output-format exr|pfm|png``,
``--raster-spp N``, ``--raster-timeout S``, ``--raster-check NAME`` (repeatable; default: all),
``--raster-judge-edges``, ``--raster-report DIR`` (each check's exported scene, image and HTML
report, default: pytest's temporary folder).
"""
from __future__ import annotations

from pathlib import Path

import pytest


def pytest_addoption(parser):
    g = parser.getgroup("raster", "raster reference suite (raster suite run, as tests)")
    g.addoption("--raster-renderer", default=None, metavar="'CMD {scene} {out}'",
                help="your renderer's command line: {scene} is the exported check, {out} the image to write")
    g.addoption("--raster-format", default="json", choices=["json", "gltf", "obj"], help="which export {scene} is")
    g.addoption("--raster-output-format", default="exr", choices=["exr", "pfm", "png"], help="the extension of {out}")
    g.addoption("--raster-spp", type=int, default=None, help="samples per pixel, where the image does not say")
    g.addoption("--raster-timeout", type=float, default=300.0, help="seconds one render may take")
    g.addoption("--raster-check", action="append", default=[], metavar="NAME", help="only this check (repeatable)")
    g.addoption("--raster-judge-edges", action="store_true", help="judge edge pixels too")
    g.addoption("--raster-report", default=None, metavar="DIR", help="where each check's files and report go")


def pytest_generate_tests(metafunc):
    if "raster_check" in metafunc.fixturenames:
        from references import suite
        wanted = metafunc.config.getoption("--raster-check")
        paths = suite.checks()
        if wanted:
            unknown = sorted(set(wanted) - {p.stem for p in paths})
            if unknown:
                raise pytest.UsageError(f"--raster-check: no check named {', '.join(unknown)} "
                                        f"(checks: {', '.join(p.stem for p in paths)})")
            paths = [p for p in paths if p.stem in wanted]
        metafunc.parametrize("raster_check", paths, ids=[p.stem for p in paths])


@pytest.fixture
def raster_renderer(request, tmp_path):
    """The renderer under test, with the options it runs under (skips the test without --raster-renderer)."""
    c = request.config
    template = c.getoption("--raster-renderer")
    if not template:
        pytest.skip("no --raster-renderer given")
    report = c.getoption("--raster-report")
    from references import suite
    return suite.Renderer(template, c.getoption("--raster-format"), c.getoption("--raster-output-format"),
                          c.getoption("--raster-spp"), c.getoption("--raster-timeout"),
                          c.getoption("--raster-judge-edges"), Path(report) if report else tmp_path)
