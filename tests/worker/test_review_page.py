"""The colony crops with outlines, the 3D view (the survey's up, legend, frusta toggle, a colony zoomed to and
highlighted, facet picking) and the review view, in a real browser (Debian's chromium driven by Playwright) against
the real API and a real worker on a `tiny` survey. Screenshots go to $REEFLIFT_SCREENSHOTS (default var/screenshots);
the review view's, at 1280 and 800 px, also to docs/img when REEFLIFT_DOC_SCREENSHOTS=1."""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import pytest

from test_web_page import CHROMIUM, ROOT, SHOTS, _sign_in  # noqa: F401  (one browser set-up for the page tests)

pytestmark = pytest.mark.slow
DOC_IMG = ROOT / "docs" / "img"


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        (pytest.fail if os.environ.get("CI") else pytest.skip)("Debian's chromium is not installed (scripts/system-deps.sh)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
        yield b
        b.close()


@pytest.fixture(scope="module")
def stack(make_stack):
    st = make_stack("sqlite")
    st.start_api()
    st.start_worker()
    yield st
    st.stop()


@pytest.fixture(scope="module")
def result(stack, tiny_survey):
    seeded = stack.seed_survey(tiny_survey, name="review")
    sid = seeded["survey"]["id"]
    job = stack.client.submit_job(sid, "pipeline", {"detections": "oracle"})
    assert stack.wait(job["id"], timeout=240)["state"] == "succeeded"
    return {"survey": sid, "site": seeded["site"]["id"], "job": job["id"]}


def _shot(page, name: str, doc: bool = False) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)
    if doc and os.environ.get("REEFLIFT_DOC_SCREENSHOTS"):
        DOC_IMG.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(SHOTS / f"{name}.png", DOC_IMG / f"{name}.png")


def _no_overflow(page) -> None:
    w = page.evaluate("() => [document.documentElement.scrollWidth, window.innerWidth]")
    assert w[0] <= w[1], f"the page is {w[0]} px wide in a {w[1]} px window"


def _canvas_colour_fraction(page, rgb, tol=40) -> float:
    return page.evaluate("""([rgb, tol]) => {
        const c = document.querySelector('#viewer canvas');
        const t = document.createElement('canvas'); t.width = c.width; t.height = c.height;
        const g = t.getContext('2d'); g.drawImage(c, 0, 0);
        const px = g.getImageData(0, 0, t.width, t.height).data;
        let n = 0;
        for (let i = 0; i < px.length; i += 4 * 3)
            if (Math.abs(px[i] - rgb[0]) + Math.abs(px[i + 1] - rgb[1]) + Math.abs(px[i + 2] - rgb[2]) < tol) n++;
        return n / (px.length / 12);
    }""", [rgb, tol])


def test_colony_crops_show_the_outline_and_the_3d_view_zooms_to_it(browser, stack, result):
    c = stack.client
    biggest = next(iter(c.colonies(survey_id=result["survey"], sort="planar_area", order="desc")))
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    _sign_in(page, stack.url, stack.key)

    page.goto(f"{stack.url}/#/colonies/{biggest['id']}")
    page.locator("[data-testid=crops][data-ready]").wait_for(timeout=60_000)
    page.wait_for_function("() => [...document.querySelectorAll('.crops img')].some(i => i.naturalWidth > 0)")
    views = c.get(f"/colonies/{biggest['id']}/views")["views"]
    assert page.locator(".crops figure").count() == len(views) > 0
    assert page.locator("[data-testid=crop-outline]").count() == sum(bool(v["outline"]) for v in views) > 0
    _no_overflow(page)
    _shot(page, "10-colony-outlines")

    page.get_by_role("link", name="see it in 3D").click()
    viewer = page.locator("#viewer[data-ready='1']")
    viewer.wait_for(timeout=60_000)
    page.locator(f"#viewer[data-selected='{biggest['id']}']").wait_for()
    assert int(viewer.get_attribute("data-highlighted")) > 0
    up = [float(x) for x in viewer.get_attribute("data-up").split(",")]
    assert up == pytest.approx(c.get(f"/surveys/{result['survey']}/view/cameras")["up"], abs=1e-3)
    page.wait_for_timeout(300)
    # zoomed in: the highlighted facets cover a good part of the canvas, in a colour no frustum has
    assert _canvas_colour_fraction(page, [255, 43, 214], tol=90) > 0.02
    help_text = page.get_by_test_id("help3d").inner_text()
    assert "arrow keys pan" in help_text and "Shift+arrow keys orbit" in help_text
    legend = page.locator(".overlay-legend").inner_text()
    assert "selected colony" in legend and biggest["class_name"] in legend
    white_before = _canvas_colour_fraction(page, [255, 255, 255], tol=60)
    page.get_by_label(re.compile("camera frusta")).check()
    page.keyboard.press("0")
    page.locator("#viewer canvas").focus()
    page.keyboard.press("0")  # fit the whole reef: the frusta above it come into view
    page.wait_for_timeout(300)
    assert _canvas_colour_fraction(page, [255, 255, 255], tol=160) > white_before
    _shot(page, "11-reef3d-colony")
    assert errors == [], errors
    ctx.close()
