"""The review loop through the service, with real processes (uvicorn API + Celery worker on PostgreSQL + Redis):
two surveys of one site (`tiny` and its `synth evolve` descendant), pipeline jobs, a reviewer's reject and merge;
then a compare job and the track ids use the reviewed colonies; a rerun of the pipeline is refused (409, the edit
count) until it says `carry_edits`, and with true the worker re-applies the edits to the new result."""
from __future__ import annotations

import uuid

import pytest

from services.client import ApiError

pytestmark = pytest.mark.timeout(900)

PIPELINE = {"detections": "oracle", "method": "consensus", "tau_merge": 0.8}


@pytest.fixture(scope="module")
def stack(make_stack):
    with make_stack("pg").running(concurrency=1) as st:
        yield st


def _ok(stack, job: dict, timeout: float = 400) -> dict:
    j = stack.wait(job["id"], timeout=timeout)
    assert j["state"] == "succeeded", (j["error"] or "") + "\n" + (j["traceback"] or "") + j["log"]
    return j


def _neighbours(cols: list[dict]) -> tuple[dict, dict]:
    """Two colonies whose world boxes are closest (the reviewer merges fragments of one colony)."""
    best = None
    for i, a in enumerate(cols):
        for b in cols[i + 1:]:
            d = (a["cx"] - b["cx"]) ** 2 + (a["cy"] - b["cy"]) ** 2
            if best is None or d < best[0]:
                best = (d, a, b)
    return best[1], best[2]


def test_reviewed_result_flows_into_compare_tracks_and_carry_over(stack, tiny_evolved):
    c = stack.client
    site = c.create_site(f"review-{uuid.uuid4().hex[:4]}")
    sids = []
    for k, (survey, date) in enumerate(zip(tiny_evolved[:2], ("2024-05-01", "2026-05-01"))):
        sv = c.create_survey(site["id"], f"t{k}", date)
        c.upload_survey(sv["id"], survey["dir"], detections={"oracle": survey["detections"]})
        sids.append(sv["id"])
    s0, s1 = sids
    jobs = {sid: _ok(stack, c.submit_job(sid, "pipeline", PIPELINE))["id"] for sid in sids}
    cols0 = list(c.colonies(survey_id=s0))
    # pipeline results carry a confidence per colony (core/review/confidence.py), the queue orders by it
    assert cols0 and all(col["origin"] == "lifted" and col["version"] == 1 for col in cols0)
    assert all(0 <= col["confidence"] <= 1 and isinstance(col["doubts"], list) for col in cols0)
    queue = c.review_queue(s0, limit=500)
    assert [q["confidence"] for q in queue["items"]] == sorted(col["confidence"] for col in cols0)
    assert queue["progress"] == {"reviewed": 0, "total": len(cols0)}
    rejected = min(cols0, key=lambda col: col["planar_area"])
    a, b = _neighbours([col for col in cols0 if col["id"] != rejected["id"]])
    c.edit(s0, "reject", c.refs([rejected["id"]]))
    merged = c.edit(s0, "merge", c.refs([a["id"], b["id"]]))["after"][0]
    live0 = {col["id"] for col in c.colonies(survey_id=s0)}
    assert live0 == {col["id"] for col in cols0} - {rejected["id"], a["id"], b["id"]} | {merged["id"]}
    assert c.inventory(site["id"])["surveys"][0]["count"] == len(live0)

    # a compare of the reviewed survey uses its reviewed colonies; so do the track ids
    _ok(stack, c.compare(s0, s1))
    ch = c.changes(site["id"], s0, s1)
    side_a = {x for t in ch["transitions"] for x in t["colonies_a"] + t["detail"].get("fragments_a", [])}
    assert side_a == live0
    tracks = {col["id"]: col["track_id"] for col in c.colonies(survey_id=s0)}
    assert tracks[merged["id"]] is not None and all(t is not None for t in tracks.values())
    from services.store.models import Colony

    with stack.Session() as s:
        assert all(s.get(Colony, cid).track_id is None for cid in (rejected["id"], a["id"], b["id"]))

    # every export counts the reviewed colonies
    csv_text = c.request("GET", "/exports/colonies.csv", params={"survey_id": s0})
    assert len(csv_text.strip().splitlines()) - 1 == len(live0)

    # a rerun must say what becomes of the two edits
    with pytest.raises(ApiError) as err:
        c.submit_job(s0, "pipeline", PIPELINE)
    assert err.value.status == 409 and err.value.extra["edits"] == 2, str(err.value)
    rerun = _ok(stack, c.submit_job(s0, "pipeline", PIPELINE, carry_edits=True))
    assert "2 carried over" in rerun["log"], rerun["log"]
    assert c.current_result(s0)["job_id"] == rerun["id"]
    new = list(c.colonies(survey_id=s0))
    assert len(new) == len(live0)  # the same oracle result, with the reject and the merge re-applied
    carried = [e for e in c.edits(survey_id=s0) if e["carried_from_id"]]
    assert sorted(e["kind"] for e in carried) == ["merge", "reject"] and all(e["job_id"] == rerun["id"] for e in carried)
    assert any(col["origin"] == "edited" and len(col["parent_ids"]) == 2 for col in new)
    # the old result keeps its own edits and stays selectable
    r = c.set_current_result(s0, jobs[s0], carry_edits=False)
    assert r["job_id"] == jobs[s0] and r["edits"] == 2
