"""Issue 26 row 7: the 3D view's mesh cache. `faces` is snapped to a few budget levels (a read key could make a
cache file per integer: 50 requests, 50 files) and the cache folder is bounded in bytes, least recently used out."""
from __future__ import annotations

import data
from stack import Api

LEVELS = (50_000, 200_000, 1_000_000, 2_000_000)


def _view_files(stack) -> list:
    return sorted((stack.root / "store").rglob("view-*.bin"))


def test_view_cache_snaps_budgets_and_stays_within_its_bytes(make_stack):
    stack = make_stack("sqlite")
    stack.env["REEFLIFT_VIEW_CACHE_BYTES"] = "1"  # smaller than any file: only the one just built stays
    try:
        stack.start_api()
        api = Api(stack)
        sid = api.survey()
        r = api.http.put(f"/surveys/{sid}/mesh", files={"file": ("reef.ply", data.PLY_LABELLED)})
        assert r.status_code in (200, 201), r.text
        for faces in range(1000, 1050):
            r = api.http.get(f"/surveys/{sid}/view/mesh", params={"faces": faces})
            assert r.status_code == 200 and r.headers["x-reeflift-view-faces"] == str(LEVELS[0])
        assert len(_view_files(stack)) == 1  # one level, one file (main: 50)
        first = r.content
        for faces, level in ((150_000, 200_000), (2_000_000, 2_000_000), (999_999, 1_000_000)):
            r = api.http.get(f"/surveys/{sid}/view/mesh", params={"faces": faces})
            assert r.status_code == 200 and r.headers["x-reeflift-view-faces"] == str(level)
            files = _view_files(stack)
            assert len(files) == 1 and files[0].name.endswith(f"-{level}.bin")  # the older levels evicted
        again = api.http.get(f"/surveys/{sid}/view/mesh", params={"faces": 1000})
        assert again.status_code == 200 and again.content == first  # rebuilt after eviction, the same bytes
    finally:
        stack.stop()
