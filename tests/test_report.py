"""The HTML report of raster validate, opened in headless Chromium and judged by what a person sees:
the summary first with the failing checks on top, every image loaded, a slider between the
rasterizer and the reference that shows each in full at its ends, and a legend for the difference map."""
from __future__ import annotations

import io
import shutil

import numpy as np
import pytest

from references import validate as val

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
playwright = pytest.importorskip("playwright.sync_api", reason="pip install playwright (setup.sh --browser)")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no chromium (apt-get install chromium; setup.sh --browser)")


def outcome(name, passed, seed):
    # smooth images (a screenshot may sit a pixel off the page's grid), different everywhere
    ras = np.zeros((24, 32, 3), np.float32)
    ras[..., 0] = np.linspace(0.2, 0.9, 32)[None, :] * (0.5 + 0.1 * seed)
    ref = np.zeros_like(ras)
    ref[..., 2] = np.linspace(0.9, 0.2, 24)[:, None]
    rows = [val.Row(name, "pixels: max |z|", 2.0 if passed else 9.0, "|z| <= 5.8 (p >= 2.0e-07, Sidak)", passed),
            val.Row(name, "rel MSE", 1e-6, "", None)]
    return val.Outcome(name, rows, {"rasterizer": ras, "reference": ref, "difference": np.abs(ras - ref),
                                    "failing": np.zeros_like(ras)}, passed)


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    folder = tmp_path_factory.mktemp("report")
    index = val.report([outcome("a_pass", True, 1), outcome("z_fail", False, 2), outcome("b_pass", True, 3)], folder)
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        pg = browser.new_page(viewport={"width": 1200, "height": 900})
        pg.goto(index.as_uri())
        pg.wait_for_load_state("load")
        yield pg
        browser.close()


def test_the_summary_comes_first_with_the_failing_checks_on_top(page):
    first = page.evaluate("document.body.children[1].id || document.body.children[1].tagName")
    assert page.evaluate("document.body.children[0].tagName") == "H1" and first == "summary"
    assert "1 failing of 3" in page.inner_text("h1")
    rows = page.locator("#summary tr").all_inner_texts()[1:]
    assert rows[0].startswith("z_fail") and "FAIL" in rows[0] and "pixels: max |z|" in rows[0]
    assert [r.split("\t")[0] for r in rows] == ["z_fail", "a_pass", "b_pass"]
    sections = page.locator("h2").all_inner_texts()
    assert sections[0].startswith("z_fail")


def test_every_image_loads(page):
    n, broken = page.evaluate("[document.images.length, [...document.images]"
                              ".filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.src)]")
    assert n >= 3 * 6 and broken == []


def pixels(png: bytes) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)


def test_the_slider_shows_the_rasterizer_and_the_reference_at_its_ends(page):
    """At 100 the widget looks like the rasterizer's own figure, at 0 like the reference's, and at 50
    like the rasterizer left of the cut and the reference right of it (screenshots, as shown)."""
    flip = page.locator("figure.flip").first
    slider, widget = flip.locator("input"), flip.locator(".slider")
    own = {label: pixels(page.locator(f"img[alt='{label}']").first.screenshot()) for label in ("rasterizer", "reference")}
    shots = {}
    for value in ("100", "0", "50"):
        slider.fill(value)
        slider.dispatch_event("input")
        shots[value] = pixels(widget.screenshot())
    h = min(a.shape[0] for a in [*own.values(), *shots.values()])
    w = min(a.shape[1] for a in [*own.values(), *shots.values()])
    crop = lambda a, x0=0, x1=None: a[2:h - 2, max(x0, 2):(x1 or w) - 2]
    d = lambda a, b, x0=0, x1=None: float(np.abs(crop(a, x0, x1) - crop(b, x0, x1)).mean())
    assert d(own["rasterizer"], own["reference"]) > 40                  # the two look different
    assert d(shots["100"], own["rasterizer"]) < 4 and d(shots["0"], own["reference"]) < 4
    half = w // 2
    assert d(shots["50"], own["rasterizer"], 0, half - 4) < 4 and d(shots["50"], own["reference"], half + 4) < 4
    assert d(shots["50"], own["rasterizer"], half + 4) > 40


def test_the_difference_map_has_a_legend(page):
    legend = page.locator("figure.legend").first
    assert legend.locator("img.ramp").evaluate("i => i.complete && i.naturalWidth == 256")
    text = legend.inner_text()
    assert "0 (black)" in text and "and above (white)" in text and "peak" in text
    # the ramp runs from black through red and yellow to white, as the map's colours do
    ramp = pixels(legend.locator("img.ramp").screenshot())
    row = ramp[ramp.shape[0] // 2]
    assert row[2].max() < 60 and row[-3].min() > 245                  # (the outer pixels meet the page)
    mid = row[len(row) // 3 + 4]
    assert mid[0] > 200 and mid[2] < 60                                 # red a third of the way


def test_images_have_an_outline_and_a_scale_and_rows_do_not_repeat_the_check(page, tmp_path):
    """A flat image as white as the page (the cosine checks' lit plane) still shows where it is (an
    outline) and what it holds (its size, zoom and range of values); each check's table leaves the
    name its heading gives out of every row."""
    white = val.Outcome("cosine_00", [val.Row("cosine_00", "rel MSE", 1e-6, "", None),
                                      val.Row("fresh", "pixels: max |z|", 2.0, "|z| <= 5.8", True)],
                        {"rasterizer": np.ones((48, 48, 3), np.float32), "reference": np.ones((48, 48, 3), np.float32)},
                        True)
    index = val.report([white], tmp_path)
    pg = page.context.browser.new_page()    # (the module's browser; its page stays on its report)
    pg.goto(index.as_uri())
    img = pg.locator("figure.image img[alt='rasterizer']")
    assert img.evaluate("i => getComputedStyle(i).outlineStyle") == "solid"
    assert img.evaluate("i => getComputedStyle(i).outlineColor") != "rgb(255, 255, 255)"
    caption = pg.locator("figure.image figcaption").first.inner_text()
    assert "48 x 48 px, shown 4x" in caption and "values 1 to 1 (1 = white)" in caption, caption
    rows = pg.locator("h2 + table tr").all_inner_texts()
    pg.close()
    assert rows[0].split("\t")[0] == "metric" and not any("cosine_00" in r for r in rows), rows
    assert any(r.startswith("fresh: pixels") for r in rows), rows
