"""The web page in a real browser (Debian's chromium driven by Playwright), against the real API and a real worker:
sign in, create a site and a survey, upload the tiny synthetic survey by the page's file inputs, run a pipeline job
to the end, open the colony table and a colony, draw the reef in WebGL, and check that a read key cannot submit.
Screenshots of each page go to $REEFLIFT_SCREENSHOTS (default var/screenshots)."""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
SHOTS = Path(os.environ.get("REEFLIFT_SCREENSHOTS", ROOT / "var" / "screenshots"))
STATIC = ROOT / "services" / "web" / "static"

pytestmark = pytest.mark.slow


def test_static_assets_name_no_outside_url_and_stay_small():
    text = {p.name: p.read_text() for p in STATIC.iterdir() if p.suffix in (".js", ".css", ".html")}
    for name, body in text.items():
        urls = [u for u in re.findall(r"https?://[^\s\"'`)]+", body) if u != "http://www.w3.org/2000/svg"]
        assert urls == [], f"{name} names outside URLs: {urls}"
    assert sum(len(b.encode()) for b in text.values()) < 300_000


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


def _shot(page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def _sign_in(page, url: str, key: str) -> None:
    page.goto(url + "/")
    page.wait_for_url(re.compile(r"#/signin$"))
    page.get_by_label("API key").fill(key)
    page.get_by_role("button", name="Sign in").click()
    page.get_by_role("heading", name="Sites").wait_for()


def test_a_lab_member_runs_a_survey_through_the_page(browser, stack, tiny_survey):
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    url = stack.url

    page.goto(url + "/")
    page.wait_for_url(re.compile(r"#/signin$"))
    _shot(page, "01-signin")
    _sign_in(page, url, stack.key)

    page.get_by_label("Name").fill("Looe Key")
    page.get_by_label("Region").fill("Florida Keys")
    page.get_by_role("button", name="Create site").click()
    page.get_by_role("heading", name=re.compile("Looe Key")).wait_for()
    page.get_by_label("Name").last.fill("2024 spring")
    page.get_by_label("Date").last.fill("2024-05-01")
    page.get_by_role("button", name="Create survey").click()
    page.get_by_role("heading", name=re.compile("2024 spring")).wait_for()
    survey_url = page.url
    survey_id = int(re.search(r"#/surveys/(\d+)", survey_url).group(1))

    d = Path(tiny_survey["dir"])
    page.on("dialog", lambda dialog: dialog.accept("oracle"))
    uploads = {"mesh": [d / "mesh.ply"], "cameras": [d / "cameras.xml"],
               "images": sorted((d / "images").iterdir()), "annotations": [d / "annotations.json"],
               "split": [d / "split.json"], "detections": [tiny_survey["detections"]]}
    for kind, files in uploads.items():
        zone = page.locator(f"label.drop[data-kind={kind}]")
        zone.locator("input[type=file]").set_input_files([str(f) for f in files])
        zone.locator(".ok, .error").first.wait_for(timeout=60_000)
        assert zone.locator(".error").count() == 0, zone.inner_text()
    # a bad upload shows the API's 4xx message as it came, and loses nothing stored
    bad = d.parent / "broken-mesh.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n0 0\n")
    zone = page.locator("label.drop[data-kind=mesh]")
    zone.locator("input[type=file]").set_input_files(str(bad))
    zone.locator(".error").wait_for()
    assert re.search(r"^4\d\d: ", zone.locator(".error").inner_text())
    # "What is uploaded" follows every upload with no reload: the pipeline is ready, nothing is missing
    page.get_by_text("pipeline: ").filter(has_text="ready").wait_for(timeout=10_000)
    assert page.get_by_test_id("uploaded").get_by_text("not uploaded").count() == 0
    assert "labels 0" not in page.locator("main").inner_text() and "truth_face_colony" not in page.locator("main").inner_text()
    page.reload()
    page.get_by_text("pipeline: ").wait_for()
    assert "ready" in page.get_by_text("pipeline: ").inner_text()
    # the form shows what the chosen method uses: consensus has no merge threshold, base has no consensus knobs
    form = page.get_by_test_id("job-form")
    assert form.locator("input[name=tau_merge]").is_hidden() and form.get_by_test_id("consensus-params").is_visible()
    assert form.locator("input[name=score_threshold]").is_hidden()  # detector-only: a detection set is chosen
    form.locator("select[name=method]").select_option("base")
    assert form.locator("input[name=tau_merge]").is_visible() and form.get_by_test_id("consensus-params").is_hidden()
    assert "exclusive" not in form.inner_text() and "range > 0 and ≤ 1" in form.inner_text()
    form.locator("select[name=method]").select_option("consensus")
    _shot(page, "02-survey")

    form = page.get_by_test_id("job-form")
    form.locator("select[name=detections]").select_option("oracle")
    form.get_by_role("button", name="Submit").click()
    page.wait_for_url(re.compile(r"#/jobs/\d+$"))
    page.get_by_test_id("job-state").filter(has_text=re.compile("succeeded|failed")).wait_for(timeout=180_000)
    assert page.get_by_test_id("job-state").inner_text() == "succeeded", page.locator("pre.log").inner_text()
    _shot(page, "03-job")

    page.get_by_role("link", name="Colonies").last.click()
    table = page.get_by_test_id("colonies")
    table.locator("tbody tr").first.wait_for()
    n_rows = table.locator("tbody tr").count()
    assert n_rows == min(50, len(list(stack.client.colonies(survey_id=survey_id)))) > 0
    # every figure says its unit: metres when the survey's camera file carries a scale, model units if not
    units = next(iter(stack.client.colonies(survey_id=survey_id)))["units"]
    assert ("Planar area (m²)" if units == "m" else "Planar area (model units²)") in table.locator("thead").inner_text()
    _shot(page, "04-colonies")
    # sorting by planar area, descending on the second press, is the API's order
    page.get_by_role("button", name=re.compile("^Planar area")).click()
    page.get_by_role("button", name=re.compile("^Planar area")).click()
    page.wait_for_url(re.compile("order=desc"))
    page.locator("th[aria-sort=descending]").wait_for()
    table.locator("tbody tr").first.wait_for()
    top = next(iter(stack.client.colonies(survey_id=survey_id, sort="planar_area", order="desc")))["id"]
    assert table.locator("tbody tr").first.locator("a").inner_text() == f"#{top}"

    table.locator("tbody tr a").first.click()
    page.get_by_role("heading", name=re.compile(r"Colony #\d+")).wait_for()
    crops = page.locator(".crops img")
    crops.first.wait_for()
    page.wait_for_function("() => [...document.querySelectorAll('.crops img')].some(i => i.naturalWidth > 0)")
    _shot(page, "05-colony")
    page.go_back()
    page.get_by_test_id("colonies").wait_for()

    page.goto(survey_url + "/3d")
    page.wait_for_selector("#viewer[data-ready='1']", timeout=60_000)
    page.wait_for_timeout(300)
    drawn = page.evaluate("""() => {
        const c = document.querySelector('#viewer canvas');
        const t = document.createElement('canvas'); t.width = c.width; t.height = c.height;
        const g = t.getContext('2d'); g.drawImage(c, 0, 0);
        const px = g.getImageData(0, 0, t.width, t.height).data;
        let other = 0, colours = new Set();
        for (let i = 0; i < px.length; i += 4 * 7) {
            if (Math.abs(px[i] - 11) + Math.abs(px[i + 1] - 37) + Math.abs(px[i + 2] - 48) > 30) other++;
            colours.add((px[i] >> 4) << 8 | (px[i + 1] >> 4) << 4 | (px[i + 2] >> 4));
        }
        return {fraction: other / (px.length / 28), colours: colours.size};
    }""")
    assert drawn["fraction"] > 0.05 and drawn["colours"] > 10, drawn
    _shot(page, "06-reef3d")
    # the colonies come after the first frame, all of them
    page.wait_for_selector("#viewer[data-colonies]")
    assert int(page.get_attribute("#viewer", "data-colonies")) == len(list(stack.client.colonies(survey_id=survey_id)))
    page.evaluate("() => { window.__reefCanvas = document.querySelector('#viewer canvas'); }")

    page.go_back()  # the browser's back button returns to the colony table
    page.get_by_test_id("colonies").wait_for()
    # leaving the view loses its WebGL context at once (a live one makes the next view's renderer wait seconds)
    assert page.evaluate("() => window.__reefCanvas.getContext('webgl2').isContextLost()")
    assert errors == [], errors
    outside = [u for u in requests if not (u.startswith(url) or u.startswith("blob:") or u.startswith("data:"))]
    assert outside == []
    api_like = [u[len(url):] for u in requests if u.startswith(url)]
    assert all(p == "/" or p.startswith(("/api/v1/", "/static/", "/vendor/three/")) for p in api_like), api_like
    ctx.close()


def test_a_read_key_sees_everything_and_cannot_submit(browser, stack, tiny_survey):
    from services.store.keys import create_key

    seeded = stack.seed_survey(tiny_survey, name="ro")
    with stack.Session() as s:
        read_key, _ = create_key(s, "testlab", "read")
        s.commit()
    ctx = browser.new_context()
    page = ctx.new_page()
    page.on("dialog", lambda dialog: dialog.dismiss())
    _sign_in(page, stack.url, read_key)
    assert page.locator("#who").inner_text().endswith("read key")
    page.goto(f"{stack.url}/#/surveys/{seeded['survey']['id']}")
    form = page.get_by_test_id("job-form")
    form.wait_for()
    assert form.get_by_role("button", name="Submit").is_disabled()
    assert page.get_by_role("button", name="Create survey").count() == 0
    assert page.locator("label.drop input[type=file]").first.is_disabled()
    # the API refuses the read key whatever the page shows
    status = page.evaluate("""async (sid) => (await fetch(`/api/v1/surveys/${sid}/jobs`, {method: 'POST',
        headers: {'Authorization': `Bearer ${sessionStorage.getItem('reeflift.key')}`, 'Content-Type': 'application/json'},
        body: JSON.stringify({kind: 'pipeline', params: {detections: 'oracle'}})})).status""", seeded["survey"]["id"])
    assert status == 403
    ctx.close()


def test_change_over_time_on_the_site_page(browser, stack, tiny_evolved, tmp_path):
    """Two surveys of a site with results: the site's change table says "not compared", its Compare button runs
    the compare job, then the table gives births and deaths, the changes view the transitions with their units,
    and the site's TagLab download is a zip (a bad pixel size shows the API's 422)."""
    import zipfile

    c = stack.client
    site = c.create_site("change-web")
    sids = []
    for k, (tiny, date) in enumerate(zip(tiny_evolved[:2], ("2024-05-01", "2026-05-01"))):
        sv = c.create_survey(site["id"], f"t{k}", date)
        c.upload_survey(sv["id"], tiny["dir"], detections={"oracle": tiny["detections"]})
        sids.append(sv["id"])
    pipes = [c.submit_job(sid, "pipeline", {"detections": "oracle"}) for sid in sids]
    for j in pipes:
        assert stack.wait(j["id"], timeout=240)["state"] == "succeeded"

    ctx = browser.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    _sign_in(page, stack.url, stack.key)
    page.goto(f"{stack.url}/#/sites/{site['id']}")
    row = page.get_by_test_id("change-steps").locator(f"tbody tr[data-from='{sids[0]}'][data-to='{sids[1]}']")
    row.wait_for()
    assert "not compared: submit a compare job" in row.inner_text()
    _shot(page, "07-site-not-compared")
    row.get_by_role("button", name="Compare").click()
    page.wait_for_url(re.compile(r"#/jobs/\d+$"))
    page.get_by_test_id("job-state").filter(has_text=re.compile("succeeded|failed")).wait_for(timeout=240_000)
    assert page.get_by_test_id("job-state").inner_text() == "succeeded", page.locator("pre.log").inner_text()

    page.get_by_role("link", name="Changes found").click()
    page.get_by_test_id("transitions").wait_for()
    ch = c.changes(site["id"], sids[0], sids[1])
    assert ch["units"] == "m"
    counts = page.get_by_test_id("change-counts")
    for t, n in ch["counts"].items():
        assert counts.locator("tr", has=page.locator(f"th:text-is('{t}')")).locator("td").inner_text() == str(n)
    reg = page.get_by_test_id("registration").inner_text()
    assert re.search(r"substrate residual RMS\s+[\d.e+-]+ mm\b", reg), reg
    head = page.get_by_test_id("transitions").locator("thead").inner_text()
    assert "Area change (m²)" in head and "Colonies in t0" in head
    assert page.get_by_test_id("transitions").locator("tbody tr").count() == len(ch["transitions"]) > 0
    first = ch["transitions"][0]
    cells = page.get_by_test_id("transitions").locator("tbody tr").first.locator("td")
    assert cells.nth(0).inner_text() == first["type"]
    assert cells.nth(2).inner_text() == (", ".join(f"#{i}" for i in first["colonies_a"]) or "—")
    _shot(page, "08-changes")
    # a colony of the later survey: its track id (set by the compare) and its facets as PLY
    later = next(t["colonies_b"][0] for t in ch["transitions"] if t["colonies_b"])
    page.get_by_test_id("transitions").get_by_role("link", name=f"#{later}", exact=True).click()
    page.get_by_role("heading", name=re.compile(rf"Colony #{later}")).wait_for()
    track = c.get(f"/colonies/{later}")["track_id"]
    assert track is not None and page.locator("tr", has=page.locator("th:text-is('track')")).locator("td").inner_text() == str(track)
    with page.expect_download() as dl:
        page.get_by_role("button", name="PLY", exact=True).click()
    assert dl.value.suggested_filename == f"colony-{later}.ply" and Path(dl.value.path()).read_bytes().startswith(b"ply\n")

    page.goto(f"{stack.url}/#/sites/{site['id']}")
    row.wait_for()
    step = c.inventory(site["id"])["changes"][0]
    assert step["compared"] is True
    cells = row.locator("td")
    assert cells.nth(1).inner_text() == str(step["births"]) and cells.nth(2).inner_text() == str(step["deaths"])
    assert f"{step['transitions'].get('same', 0)} same" in cells.nth(3).inner_text()
    assert cells.nth(5).inner_text().endswith(" m²")
    assert row.get_by_role("link", name="Changes of this pair").count() == 1
    _shot(page, "09-site-changes")

    # a bad pixel size shows the API's 422, then the project downloads as a zip
    taglab = page.locator("div.taglab")
    taglab.get_by_label("Pixel size (mm per px)").fill("0")
    taglab.get_by_role("button", name="Download TagLab project (all surveys)").click()
    taglab.locator(".error").wait_for()
    assert taglab.locator(".error").inner_text().startswith("422: ")
    taglab.get_by_label("Pixel size (mm per px)").fill("10")
    taglab.get_by_role("checkbox").uncheck()
    with page.expect_download(timeout=180_000) as dl:
        taglab.get_by_role("button", name="Download TagLab project (all surveys)").click()
    path = tmp_path / dl.value.suggested_filename
    dl.value.save_as(path)
    assert path.name == f"site-{site['id']}-taglab.zip"
    with zipfile.ZipFile(path) as z:
        assert {"project.json", "README.txt"} <= set(z.namelist())
        summary = json.loads(z.read("reeflift_export.json"))
    assert summary["maps"] == 2 and summary["rows"] > 0, summary  # both surveys, the compare's correspondences
    assert errors == [], errors
    ctx.close()


PAGE_READY = {"result": "[data-testid=result-total]", "scored": "[data-testid=report-rows]",
              "colonies": "[data-testid=colonies] tbody tr", "survey": "[data-testid=job-form]"}


def test_every_page_fits_at_1280_and_800_px(browser, stack, tiny_survey, tmp_path):
    """Each page at 1280 and 800 px: no horizontal overflow, a screenshot; the result page of a survey without
    annotations (what every real survey is) shows what it holds and no scoring, a scored one labels each row's
    scope."""
    c = stack.client
    scored = stack.seed_survey(tiny_survey, name="scored")
    sid, site = scored["survey"]["id"], scored["site"]["id"]
    job = stack.wait(c.submit_job(sid, "pipeline", {"detections": "oracle"})["id"], timeout=240)
    assert job["state"] == "succeeded", job["log"]
    # a survey as a lab has one: mesh, cameras, images and detections by file name; no annotations, split or truth
    d = Path(tiny_survey["dir"])
    ann = json.loads((d / "annotations.json").read_text())
    names = {im["id"]: im["file_name"] for im in ann["images"]}
    dets = tmp_path / "by-name.json"
    dets.write_text(json.dumps([{"file_name": names[a["image_id"]], "category_id": a["category_id"], "bbox": a["bbox"],
                                 "score": 0.9} for a in ann["annotations"]]))
    real = c.create_survey(site, "unannotated", "2025-05-01")["id"]
    c.upload_mesh(real, d / "mesh.ply")
    c.upload_cameras(real, d / "cameras.xml")
    c.upload_images(real, d / "images")
    c.upload_detections(real, "lab", dets)
    job2 = stack.wait(c.submit_job(real, "pipeline", {"detections": "lab"})["id"], timeout=240)
    assert job2["state"] == "succeeded", job2["log"]
    colony = next(iter(c.colonies(survey_id=sid)))["id"]
    pages = [("sites", "#/", None), ("site", f"#/sites/{site}", None), ("survey", f"#/surveys/{sid}", "survey"),
             ("survey-unannotated", f"#/surveys/{real}", "survey"), ("jobs", "#/jobs", None),
             ("job", f"#/jobs/{job['id']}", None), ("result-scored", f"#/results/{job['id']}", "scored"),
             ("result-unannotated", f"#/results/{job2['id']}", "result"),
             ("colonies", f"#/colonies?survey_id={sid}", "colonies"), ("colony", f"#/colonies/{colony}", None)]
    for width in (1280, 800):
        ctx = browser.new_context(viewport={"width": width, "height": 900})
        page = ctx.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        _sign_in(page, stack.url, stack.key)
        for name, route, ready in pages:
            # the same hash again fires no hashchange: the page is rendered anew by hand then
            page.evaluate("""h => { document.getElementById('main').replaceChildren();
                if (location.hash === h) window.dispatchEvent(new HashChangeEvent('hashchange')); else location.hash = h; }""",
                          route)
            page.locator("main h1").first.wait_for()
            if ready:
                page.locator(PAGE_READY[ready]).first.wait_for(timeout=30_000)
            page.wait_for_load_state("networkidle")
            page.wait_for_timeout(150)
            # what the page says itself: the job's log is the worker's text, shown as it came
            text = page.evaluate("""() => { const m = document.getElementById('main').cloneNode(true);
                m.querySelectorAll('pre.log').forEach((p) => p.remove()); document.body.append(m);
                const t = m.innerText; m.remove(); return t; }""")
            assert page.locator("main .error[role=alert]").count() == 0, (name, text[:500])
            for raw in ("None", "undefined", "NaN", "[object Object]", "{\""):
                assert raw not in text, f"{name} at {width} px shows {raw!r}"
            wide = page.evaluate("() => document.documentElement.scrollWidth")
            assert wide <= width, f"{name} is {wide} px wide in a {width} px window"
            _shot(page, f"{width}-{name}")
            if name == "job":
                assert page.get_by_role("link", name="Result").get_attribute("href") == f"#/results/{job['id']}"
                assert page.locator("pre.log").evaluate("e => e.scrollWidth <= e.clientWidth")  # lines wrap
            if name == "result-unannotated":
                assert "Not scored" in text and page.get_by_test_id("report-rows").count() == 0
                assert re.search(r"Planar area \((m²|model units²)\)", page.get_by_test_id("result-classes").inner_text())
                assert page.get_by_test_id("result-classes").locator("tbody tr").count() >= 2
                assert page.get_by_role("link", name="the reef in 3D").count() == 1
            if name == "result-scored":
                rows = page.get_by_test_id("report-rows").inner_text()
                assert "test split:" in rows and "whole survey:" in rows and "tau_merge" not in rows
            if name == "survey-unannotated":
                assert "Annotations" not in page.get_by_test_id("uploaded").inner_text()  # nothing said twice or raw
        assert errors == [], errors
        ctx.close()
