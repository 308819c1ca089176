"""/docs and /redoc work offline: the pages name no outside URL, and every script, style and icon they
reference is served by the API itself."""
from __future__ import annotations

import re

import pytest


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_everything_from_the_api(client, page, db_url):
    if not db_url.startswith("sqlite"):
        pytest.skip("no database involved: run once")
    r = client.get(page)
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    html = r.text
    outside = re.findall(r"""(?:src|href|url)\s*[=:(]\s*['"]?((?:https?:)?//[^'")\s]+)""", html)
    assert not outside, outside
    assert "cdn" not in html.lower() and "fonts.googleapis" not in html
    if page == "/docs":
        assert '"validatorUrl": null' in html  # Swagger UI would otherwise fetch a badge from swagger.io
    assets = re.findall(r"""(?:src|href)\s*=\s*['"](/[^'"]+)['"]""", html)
    assets += re.findall(r"""url:\s*['"](/[^'"]+)['"]""", html)
    scripts = [a for a in assets if a.endswith(".js")]
    assert scripts, html[:500]
    for asset in assets:
        got = client.get(asset)
        assert got.status_code == 200 and got.content, asset
    for js in scripts:
        assert len(client.get(js).content) > 100_000  # the real bundle, not a stub
    assert client.get("/openapi.json").json()["openapi"].startswith("3.")
