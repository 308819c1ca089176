"""The colony crops with outlines, the 3D view (the survey's up, legend, frusta toggle, a colony zoomed to and
highlighted, facet picking) and the review view, in a real browser (Debian's chromium driven by Playwright) against
the real API and a real worker on a `tiny` survey. Screenshots go to $REEFLIFT_SCREENSHOTS (default var/screenshots);
the review view's, at 1280 and 800 px, also to docs/img when REEFLIFT_DOC_SCREENSHOTS=1."""
from __future__ import annotations

import os
import re
import shutil
import time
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
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True, timeout=120_000)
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


def test_colony_crops_show_the_outline_and_the_3d_view_zooms_to_it(browser, stack, result, tiny_survey, tmp_path):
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
    # zoomed in: the highlighted facets cover a good part of the canvas, in a colour no frustum has (polled: on a
    # loaded machine the first frame after the zoom can take a while)
    deadline = time.monotonic() + 30
    while (fraction := _canvas_colour_fraction(page, [255, 43, 214], tol=90)) <= 0.02 and time.monotonic() < deadline:
        page.wait_for_timeout(250)
    assert fraction > 0.02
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
    assert viewer.get_attribute("data-eye-side") == "1"

    # a chunk whose cameras look along +z (the tiny survey turned over): seen from the cameras' side, not from under
    flipped = _flipped_survey(stack, tiny_survey, tmp_path)
    page.goto(f"{stack.url}/#/surveys/{flipped}/3d")
    page.locator("#viewer[data-ready='1']").wait_for(timeout=60_000)
    up = [float(x) for x in page.locator("#viewer").get_attribute("data-up").split(",")]
    assert up[2] < -0.99 and page.locator("#viewer").get_attribute("data-eye-side") == "1"
    page.wait_for_timeout(300)
    _shot(page, "11-reef3d-flipped")
    assert errors == [], errors
    ctx.close()


def _flipped_survey(stack, tiny_survey, tmp_path) -> int:
    """The tiny survey's mesh and cameras turned 180 degrees about x: its cameras look along +z."""
    import json

    import numpy as np

    from core.io.camjson import cameras_to_json
    from core.io.cameras import load_cameras
    from core.io.mesh import load_mesh
    from core.io.ply import write_ply

    turn = np.diag([1.0, -1.0, -1.0, 1.0])
    d = Path(tiny_survey["dir"])
    mesh = load_mesh(d / "mesh.ply")
    write_ply(tmp_path / "mesh.ply", mesh.vertices @ turn[:3, :3].T, mesh.faces)
    cams = load_cameras(d / "cameras.xml")
    assert cams.up is None  # the up comes from the cameras' directions, as for an unreferenced chunk
    (tmp_path / "cameras.json").write_text(json.dumps(cameras_to_json([k.with_pose(turn @ k.pose) for k in cams.values()])))
    c = stack.client
    sv = c.create_survey(c.create_site("flipped")["id"], "flipped", "2024-05-01")
    c.upload_mesh(sv["id"], tmp_path / "mesh.ply")
    c.upload_cameras(sv["id"], tmp_path / "cameras.json")
    return sv["id"]


def _neighbours(c, cols):
    """The review view's neighbours of c (boxes within a quarter of its size), nearest first."""
    def gap(a, b):
        return sum(max(0.0, a[f"{k}min"] - b[f"{k}max"], b[f"{k}min"] - a[f"{k}max"]) for k in "xyz")
    lim = 0.25 * max(c["max_diameter"] or 0, c["xmax"] - c["xmin"], c["ymax"] - c["ymin"])
    return sorted((k for k in cols if k["id"] != c["id"] and gap(c, k) <= lim), key=lambda k: (gap(c, k), k["id"]))


def _centroid(c):
    import numpy as np

    rings = c["outline"]["coordinates"] if c["outline"]["type"] == "Polygon" else [r for p in c["outline"]["coordinates"] for r in p]
    return np.concatenate([np.array(r) for r in rings[:1]]).mean(axis=0)


def _edits(page, n: int, kind: str) -> None:
    page.locator(f"[data-testid=history] li[data-edit]").nth(n - 1).wait_for(timeout=60_000)
    assert page.locator("[data-testid=history] li[data-edit]").first.get_attribute("data-kind") == kind, \
        page.get_by_test_id("review-msg").inner_text()


def _cut_clicks(page, a, b):
    """Client points of the perpendicular bisector of a-b (outline coordinates) inside the top view."""
    import numpy as np

    svg = page.locator("svg.topview")
    d = {k: float(svg.get_attribute(f"data-{k}")) for k in ("x0", "y1", "scale", "width")}
    vb = [float(v) for v in svg.get_attribute("viewBox").split()]
    W, H = vb[2], vb[3]
    lo = np.array([d["x0"], d["y1"] - H / d["scale"]])
    hi = np.array([d["x0"] + W / d["scale"], d["y1"]])
    mid, v = (a + b) / 2, b - a
    perp = np.array([-v[1], v[0]]) / np.linalg.norm(v)
    t = min(min(hi[i] - mid[i], mid[i] - lo[i]) / abs(perp[i]) for i in range(2) if abs(perp[i]) > 1e-12)
    ends = [mid - 0.9 * t * perp, mid + 0.9 * t * perp]
    box = svg.bounding_box()
    return [(box["x"] + (p[0] - d["x0"]) * d["scale"] * box["width"] / W,
             box["y"] + (d["y1"] - p[1]) * d["scale"] * box["height"] / H) for p in ends]


def test_a_reviewer_rejects_merges_splits_adds_and_undoes(browser, stack, result, tmp_path):
    import zipfile

    from core.exchange.taglab import read_taglab_project

    c, sid = stack.client, result["survey"]
    total = c.get(f"/surveys/{sid}/review", status="all")["progress"]["total"]
    ctx = browser.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    _sign_in(page, stack.url, stack.key)
    page.goto(f"{stack.url}/#/surveys/{sid}")
    page.get_by_role("link", name="Review its colonies").click()
    page.get_by_test_id("queue").locator("button").first.wait_for(timeout=60_000)
    page.locator("[data-testid=crops][data-ready]").wait_for(timeout=60_000)
    page.locator("#viewer[data-ready='1']").wait_for(timeout=60_000)
    assert page.get_by_test_id("progress").inner_text() == f"0 of {total} reviewed"
    page.wait_for_timeout(500)
    _no_overflow(page)
    _shot(page, "review-1280", doc=True)
    page.set_viewport_size({"width": 800, "height": 900})
    page.wait_for_timeout(500)
    _no_overflow(page)
    _shot(page, "review-800", doc=True)
    page.set_viewport_size({"width": 1280, "height": 900})

    def reviewed():
        return {k["id"]: k for k in c.colonies(survey_id=sid)}

    # reject the colony the queue puts first (the page selects it): key x
    first = int(page.get_by_test_id("queue").locator("button").first.get_attribute("data-colony"))
    page.locator("h2[data-testid=current]", has_text=f"Colony #{first}:").wait_for()
    page.keyboard.press("x")
    _edits(page, 1, "reject")
    cols = reviewed()
    assert first not in cols and len(cols) == total - 1
    prog = c.get(f"/surveys/{sid}/review")["progress"]
    assert prog["reviewed"] == 1  # a rejected colony counts as reviewed
    page.get_by_test_id("progress").filter(has_text=f"{prog['reviewed']} of {prog['total']} reviewed").wait_for()

    # merge a colony with its nearest neighbour: key m
    a = next(k for k in sorted(cols.values(), key=lambda k: -k["planar_area"]) if _neighbours(k, cols.values()))
    b = _neighbours(a, cols.values())[0]
    page.locator(f"button.queue-item[data-colony='{a['id']}']").click()
    page.locator("h2[data-testid=current]", has_text=f"Colony #{a['id']}:").wait_for()
    page.locator("select[name=merge_with]").select_option(str(b["id"]))
    page.keyboard.press("m")
    _edits(page, 2, "merge")
    cols = reviewed()
    merged = [k for k in cols.values() if sorted(k["parent_ids"] or []) == sorted([a["id"], b["id"]])]
    assert a["id"] not in cols and b["id"] not in cols and len(merged) == 1 and len(cols) == total - 2
    m = merged[0]
    assert m["origin"] == "edited"

    # split it again along the line between the two: clicks in the top view, Enter, key s
    page.locator("h2[data-testid=current]", has_text=f"Colony #{m['id']}:").wait_for()
    page.locator("svg.topview").wait_for()
    p, q = _cut_clicks(page, _centroid(a), _centroid(b))
    page.mouse.click(*p)
    page.mouse.click(*q)
    page.keyboard.press("Enter")
    page.keyboard.press("s")
    _edits(page, 3, "split")
    cols = reviewed()
    pieces = [k for k in cols.values() if (k["parent_ids"] or []) == [m["id"]]]
    assert m["id"] not in cols and len(pieces) == 2 and len(cols) == total - 1
    _shot(page, "12-review-split")

    # reshape the selected piece: pick facets in 3D (Shift+click removes its own under the brush), apply
    cur = int(re.search(r"Colony #(\d+)", page.get_by_test_id("current").inner_text()).group(1))
    before = c.get(f"/colonies/{cur}/faces")["face_ids"]
    page.get_by_role("button", name="Pick facets in 3D").click()
    canvas = page.locator("#viewer canvas")
    cb = canvas.bounding_box()
    page.keyboard.down("Shift")
    page.mouse.click(cb["x"] + cb["width"] / 2, cb["y"] + cb["height"] / 2)
    page.keyboard.up("Shift")
    page.locator("[data-testid=pick-info][data-picks='1']").wait_for()
    # "N facets to add, M to remove" (a regex: "190 to remove" holds "0 to remove")
    if re.search(r"\b0 to remove", page.get_by_test_id("pick-info").inner_text()):  # the centre was not on it: add there
        page.mouse.click(cb["x"] + cb["width"] / 2, cb["y"] + cb["height"] / 2)
        page.locator("[data-testid=pick-info][data-picks='2']").wait_for()
        assert not page.get_by_test_id("pick-info").inner_text().startswith("0 facets to add")
    picked = int(page.locator("#viewer").get_attribute("data-picked-face"))
    assert 0 <= picked < c.get(f"/surveys/{sid}/view/pick", x=0, y=0, z=0)["n_faces"]
    page.get_by_role("button", name="Apply reshape").click()
    _edits(page, 4, "reshape")
    after = c.get(f"/colonies/{cur}/faces")["face_ids"]
    assert after != before and c.get(f"/colonies/{cur}")["version"] == 2

    # add the rejected colony back from a box drawn on one of its crops (opened from the history)
    page.locator(f"[data-testid=history] li[data-kind=reject] button[data-open='{first}']").click()
    page.locator("h2[data-testid=current]", has_text=f"Colony #{first}:").wait_for()
    page.locator("[data-testid=crops][data-ready]").wait_for(timeout=60_000)
    views = c.get(f"/colonies/{first}/views")["views"]
    v = next(x for x in views if x["detection_box"])
    frame = page.locator(f".crop-frame[data-image='{v['image']}'] svg")
    frame.scroll_into_view_if_needed()
    box = frame.bounding_box()
    w, h = v["crop"][2] - v["crop"][0], v["crop"][3] - v["crop"][1]
    x0, y0, x1, y1 = v["detection_box"]
    page.keyboard.press("a")
    frame.scroll_into_view_if_needed()
    box = frame.bounding_box()
    page.mouse.move(box["x"] + x0 * box["width"] / w, box["y"] + y0 * box["height"] / h)
    page.mouse.down()
    page.mouse.move(box["x"] + x1 * box["width"] / w, box["y"] + y1 * box["height"] / h, steps=5)
    page.mouse.up()
    _edits(page, 5, "add")
    cols = reviewed()
    added = [k for k in cols.values() if k["origin"] == "added"]
    assert len(added) == 1 and len(cols) == total
    edit = c.get(f"/surveys/{sid}/edits")["items"][0]
    bx, by, bw, bh = edit["params"]["box"]["bbox"]
    assert edit["params"]["box"]["image"] == v["image"]
    assert abs(bx - (v["crop"][0] + x0)) < 3 and abs(by - (v["crop"][1] + y0)) < 3 and abs(bw - (x1 - x0)) < 4

    # undo the add: key u
    page.keyboard.press("u")
    page.locator("[data-testid=history] li.undone[data-kind=add]").wait_for(timeout=60_000)
    cols = reviewed()
    assert len(cols) == total - 1 and not any(k["origin"] == "added" for k in cols.values())
    _shot(page, "13-review-history")

    # the colony table, the inventory and the TagLab export show the reviewed result
    page.goto(f"{stack.url}/#/colonies?survey_id={sid}")
    table = page.get_by_test_id("colonies")
    table.locator("tbody tr").first.wait_for()
    shown = {int(t.lstrip("#")) for t in table.locator("tbody tr td:first-child a").all_inner_texts()}
    assert shown == set(cols)
    page.goto(f"{stack.url}/#/sites/{result['site']}")
    page.get_by_role("heading", name="Inventory over time").wait_for()
    assert f" {len(cols)}" in page.locator("canvas[role=img]").first.get_attribute("aria-label")
    counts = page.locator("table").nth(1).locator("tbody td.num").all_inner_texts()
    assert sum(int(t.split(" / ")[0]) for t in counts) == len(cols)
    taglab = page.locator("div.taglab")
    taglab.get_by_role("checkbox").uncheck()
    with page.expect_download(timeout=180_000) as dl:
        taglab.get_by_role("button", name=re.compile("Download TagLab project")).click()
    path = tmp_path / "project.zip"
    dl.value.save_as(path)
    with zipfile.ZipFile(path):
        pass
    project = read_taglab_project(path)
    (only,) = project["maps"].values()
    assert set(only["colonies"]) == {i for i, k in cols.items() if k["outline"]}
    assert first not in only["colonies"] and m["id"] not in only["colonies"]
    assert errors == [], errors
    ctx.close()
