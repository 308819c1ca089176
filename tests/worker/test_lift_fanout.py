"""The lift's claims fanned out over Celery workers (services/worker/lift_fanout.py), with real worker processes:
the same colonies, facets, measurements and detection lifts as the unsplit lift of the same job on `tiny`."""
from __future__ import annotations

import datetime as dt
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import undefer

from services.store.models import Colony, DetectionLift, Job, utcnow

pytestmark = pytest.mark.timeout(600)

PIPELINE = {"detections": "oracle", "method": "consensus", "tau_merge": 0.6}
SKIP = {"id", "job_id", "created_at", "track_id"}
ROOT = Path(__file__).resolve().parents[2]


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
    # SIGKILL: the reference worker is idle; a warm shutdown of a worker that just finished a job sometimes waits
    # past stack.kill's 30 s on a loaded machine (the pool child exits at once, the main process lingers)
    stack.kill(stack.workers.pop(), signal.SIGKILL)
    stack.env["REEFLIFT_LIFT_CHUNK"] = str(tiny_survey["n_results"] // 3)
    stack.start_worker(concurrency=1)
    stack.start_worker(concurrency=1)
    record: list = []
    j = stack.wait(stack.client.submit_job(sid, "pipeline", PIPELINE)["id"], timeout=240, record=record, poll=0.1)
    assert j["state"] == "succeeded", f"{j['error']}\n{j['log'][-3000:]}\n{stack.worker_logs()}"
    progress = [p for _, _, p, _ in record]
    assert all(b >= a for a, b in zip(progress, progress[1:])), record
    assert "in 3 chunk tasks" in j["log"], j["log"]
    assert all(f"lift chunk {k}/3: " in j["log"] for k in (1, 2, 3)), j["log"]
    assert "stage claims" not in j["log"] and j["progress"] == 1.0

    want, got = _result(stack, ref["id"]), _result(stack, j["id"])
    assert len(want[0]) > 0 and len(want[1]) > 0
    assert got[0] == want[0]  # colonies: class, score, box, facets, measurements, outline, review
    assert got[1] == want[1]  # which detection supports which colony
    # the scratch folder (survey, the chunks' parts) is gone with the job; the other worker's survey folder, kept
    # with its survey for a next task of the execution, at the reaper's next pass (every stale/3 s)
    scratch, t0 = stack.root / "store" / "scratch", time.monotonic()
    while (left := list(scratch.glob(f"job-{j['id']}*"))) and time.monotonic() - t0 < 20:
        time.sleep(0.5)
    assert not left


def test_a_chunk_adds_its_share_up_to_the_cap_and_never_lowers_progress(stack, tiny_survey):
    """services.worker.progress.add_chunk_progress in a worker's environment, on the stack's database: from 0.15
    the lift chunks' shares add up to 0.4 and stop there; a pipeline that detected first (0.5) stays at 0.5; a
    write of another execution's token changes nothing."""
    sid = stack.seed_survey(tiny_survey, name="progress")["survey"]["id"]
    with stack.Session() as s:
        ahead = utcnow() + dt.timedelta(minutes=10)  # not for the workers' reaper (stale after 4 s) while the test runs
        jobs = [Job(survey_id=sid, kind="pipeline", params=PIPELINE, state="running", worker_id="exec-a",
                    progress=p, updated_at=ahead) for p in (0.15, 0.5)]
        s.add_all(jobs)
        s.commit()
        ids = [j.id for j in jobs]
    code = ("from services.worker.progress import add_chunk_progress as add\n"
            f"for job_id in {ids}:\n"
            "    for k in range(3):\n"
            "        add(job_id, 'exec-a', 0.1, 0.4, f'lift chunk {k + 1}/3')\n"
            "    add(job_id, 'exec-b', 0.1, 0.9, 'a superseded execution')\n")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=stack.env, check=True, timeout=60)
    with stack.Session() as s:
        rows = list(s.scalars(select(Job).where(Job.id.in_(ids))))
        got = {j.id: (j.progress, j.log) for j in rows}
        for j in rows:  # not for the reaper to re-queue
            j.state = "failed"
        s.commit()
    assert got[ids[0]][0] == pytest.approx(0.4) and got[ids[1]][0] == 0.5
    for p, log in got.values():
        assert log.count("lift chunk ") == 3 and "superseded" not in log


def test_the_done_task_runs_once_per_execution_and_names_a_missing_part(stack, tiny_survey):
    """reeflift.lift_done's body (services.worker.lifting.run_lift_done) in a worker's environment: a second
    delivery, once the first took the job over from `claim_chunks`, does nothing; a done task whose chunks left
    no parts fails the job naming the chunk and the shared scratch folder."""
    sid = stack.seed_survey(tiny_survey, name="fanin")["survey"]["id"]
    with stack.Session() as s:
        # a heartbeat 10 min ahead: the workers' reaper leaves these rows to the test (stale after 4 s otherwise)
        ahead = utcnow() + dt.timedelta(minutes=10)
        jobs = [Job(survey_id=sid, kind="pipeline", params=PIPELINE, state="running", worker_id="exec-a",
                    stage=stage, progress=0.4, updated_at=ahead) for stage in ("fan_in", "claim_chunks")]
        s.add_all(jobs)
        s.commit()
        ids = [j.id for j in jobs]
    code = ("from services.worker.lifting import run_lift_done\n"
            f"print([run_lift_done(i, 'exec-a', 'oracle', 2) for i in {ids}])\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=stack.env, check=True, timeout=120,
                         capture_output=True, text=True).stdout
    assert "['noop', 'failed']" in out, out
    with stack.Session() as s:
        again, missing = (s.get(Job, i) for i in ids)
        assert (again.state, again.stage, again.log) == ("running", "fan_in", "")
        assert missing.state == "failed" and "lift chunk 1/2 left no claims" in missing.error, missing.error
        assert "REEFLIFT_SCRATCH_DIR" in missing.error and "/" + "tmp" not in missing.error  # no server path
        again.state = "failed"  # not for the reaper to re-queue
        s.commit()
