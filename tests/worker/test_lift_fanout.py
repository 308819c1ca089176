"""The lift's claims fanned out over Celery workers (services/worker/lift_fanout.py), with real worker processes:
the same colonies, facets, measurements and detection lifts as the unsplit lift of the same job on `tiny`."""
from __future__ import annotations

import signal

import pytest
from sqlalchemy import select
from sqlalchemy.orm import undefer

from services.store.models import Colony, DetectionLift

pytestmark = pytest.mark.timeout(600)

PIPELINE = {"detections": "oracle", "method": "consensus", "tau_merge": 0.6}
SKIP = {"id", "job_id", "created_at", "track_id"}


@pytest.fixture(scope="module", params=["sqlite", "pg"])
def stack(request, make_stack):
    st = make_stack(request.param)
    st.env["REEFLIFT_LIFT_CHUNK"] = "0"  # the first worker never fans out: the reference
    with st.running(concurrency=1) as st:
        yield st


def _result(stack, job_id: int) -> tuple[list[dict], list[tuple]]:
    """The job's colonies (every column but ids and times, facets included) and its detection lifts (detection
    id, colony rank), in colony order."""
    with stack.Session() as s:
        rows = list(s.scalars(select(Colony).options(undefer(Colony.face_ids)).where(Colony.job_id == job_id)
                              .order_by(Colony.id)))
        rank = {r.id: k for k, r in enumerate(rows)}
        cols = [{c.key: getattr(r, c.key) for c in Colony.__mapper__.column_attrs if c.key not in SKIP} for r in rows]
        lifts = sorted((d.detection_id, rank[d.colony_id]) for d in s.scalars(
            select(DetectionLift).where(DetectionLift.job_id == job_id)))
    return cols, lifts


def test_fanned_out_lift_equals_the_unsplit_lift(stack, tiny_survey):
    sid = stack.seed_survey(tiny_survey)["survey"]["id"]
    ref = stack.wait(stack.client.submit_job(sid, "pipeline", PIPELINE)["id"], timeout=180)
    assert ref["state"] == "succeeded", f"{ref['error']}\n{ref['log'][-3000:]}"
    assert "lift fan-out" not in ref["log"] and "stage claims" in ref["log"]

    # two single-process workers that fan the claims out in chunks of a third of the detections
    stack.kill(stack.workers.pop(), signal.SIGTERM)
    stack.env["REEFLIFT_LIFT_CHUNK"] = str(tiny_survey["n_results"] // 3)
    stack.start_worker(concurrency=1)
    stack.start_worker(concurrency=1)
    j = stack.wait(stack.client.submit_job(sid, "pipeline", PIPELINE)["id"], timeout=240)
    assert j["state"] == "succeeded", f"{j['error']}\n{j['log'][-3000:]}\n{stack.worker_logs()}"
    assert "in 3 chunk tasks" in j["log"], j["log"]
    assert all(f"lift chunk {k}/3: " in j["log"] for k in (1, 2, 3)), j["log"]
    assert "stage claims" not in j["log"] and j["progress"] == 1.0

    want, got = _result(stack, ref["id"]), _result(stack, j["id"])
    assert len(want[0]) > 0 and len(want[1]) > 0
    assert got[0] == want[0]  # colonies: class, score, box, facets, measurements, outline, review
    assert got[1] == want[1]  # which detection supports which colony
    # the scratch folder (survey, the chunks' parts) is gone with the job
    assert not list((stack.root / "store" / "scratch").glob(f"job-{j['id']}*"))
