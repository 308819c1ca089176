"""Change over time through the service, with real processes (uvicorn API + Celery worker on PostgreSQL +
Redis): three surveys of one site (`tiny` and two `synth evolve` descendants), pipeline jobs, compare jobs,
then /changes, track ids over the three surveys, and the inventory's births and deaths."""
from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
import uuid
from collections import Counter

import httpx
import pytest

from services.client import ApiError

pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]

PIPELINE = {"detections": "oracle", "method": "consensus", "tau_merge": 0.8}
DATES = ("2024-05-01", "2026-05-01", "2027-05-01")  # the evolve steps: 2 years, then 1


@pytest.fixture(scope="module")
def stack(make_stack):
    with make_stack("pg").running(concurrency=1) as st:
        yield st


@pytest.fixture(scope="module")
def site(stack, tiny_evolved):
    c = stack.client
    site = c.create_site(f"changes-{uuid.uuid4().hex[:4]}")
    ids = []
    for k, (survey, date) in enumerate(zip(tiny_evolved, DATES)):
        sv = c.create_survey(site["id"], f"t{k}", date)
        c.upload_survey(sv["id"], survey["dir"], detections={"oracle": survey["detections"]})
        ids.append(sv["id"])
    return {"id": site["id"], "surveys": ids}


def _ok(stack, job: dict, timeout: float = 300) -> dict:
    j = stack.wait(job["id"], timeout=timeout)
    assert j["state"] == "succeeded", (j["error"] or "") + "\n" + (j["traceback"] or "") + j["log"]
    return j


def _colonies(stack, survey_id: int) -> dict[int, dict]:
    return {c["id"]: c for c in stack.client.colonies(survey_id=survey_id)}


def _truth_score(stack, dir_a, dir_b, job_a: int, job_b: int, changes: dict) -> dict:
    """core.change.compare.truth_report of the service's transitions and registration, with the stored
    colonies (facets decoded) on the original survey folders, which keep the evolve's truth."""
    import numpy as np
    from sqlalchemy import select
    from sqlalchemy.orm import undefer

    from core.change.compare import compare_colonies, truth_report
    from core.change.registration import Registration
    from core.lifting.colony import Colony
    from core.survey import load_survey
    from services.store.faces import decode_face_ids
    from services.store.models import Colony as Row

    def colonies(job):
        with stack.Session() as s:
            rows = s.scalars(select(Row).options(undefer(Row.face_ids)).where(Row.job_id == job).order_by(Row.id))
            return [Colony(id=r.id, class_id=r.class_id, class_name=r.class_name, score=r.score,
                           box=[r.xmin, r.ymin, r.zmin, r.xmax, r.ymax, r.zmax], face_ids=decode_face_ids(r.face_ids),
                           detection_indices=[], image_ids=[]) for r in rows]

    ca, cb = colonies(job_a), colonies(job_b)
    ia, ib = {c.id: k for k, c in enumerate(ca)}, {c.id: k for k, c in enumerate(cb)}
    reg = changes["registration"]
    res = {"registration": Registration(np.array(reg["transform"]), reg["residual_rms"], reg["residual_median"],
                                        reg["residual_p90"], 0, reg["scale"]),
           "transitions": [{"type": t["type"], "_ia": [ia[x] for x in t["colonies_a"]],
                            "_ib": [ib[x] for x in t["colonies_b"]]} for t in changes["transitions"]]}
    sa, sb = load_survey(dir_a), load_survey(dir_b)
    # the service's path (materialized folders, colonies rebuilt from rows) gives what core gives on the
    # original folders: the same transitions, colony for colony, under the service's registration (its ICP is
    # ~20 s of CPU on tiny; its accuracy is checked against the evolve's truth below, by truth_report)
    direct = compare_colonies(sa, ca, sb, cb, registration=res["registration"])
    assert sorted((t["type"], t["a"], t["b"]) for t in direct["transitions"]) == sorted(
        (t["type"], t["colonies_a"], t["colonies_b"]) for t in changes["transitions"])
    return truth_report(sa, ca, sb, cb, res)


def test_compare_needs_results_then_finds_changes_and_tracks(stack, site, tiny_evolved):
    c = stack.client
    s0, s1, s2 = site["surveys"]
    # no result yet: refused at submission, naming the survey
    with pytest.raises(ApiError) as err:
        c.compare(s0, s1)
    assert err.value.status == 422 and f"survey {s0} has no result yet" in str(err.value.detail)
    pipes = {sid: c.submit_job(sid, "pipeline", PIPELINE) for sid in (s0, s1, s2)}
    jobs = {sid: _ok(stack, j)["id"] for sid, j in pipes.items()}

    # no compare yet: 404 saying what to do; the inventory says "not compared", never zero births
    with pytest.raises(ApiError) as err:
        c.changes(site["id"], s0, s1)
    assert err.value.status == 404 and "compare" in str(err.value.detail)
    inv = c.inventory(site["id"])
    assert [(st["from_survey"], st["to_survey"]) for st in inv["changes"]] == [(s0, s1), (s1, s2)]
    assert all(st["compared"] is False and st["births"] is None and st["deaths"] is None
               and any("not compared" in n for n in st["notes"]) for st in inv["changes"]), str(inv["changes"])

    # the earlier survey must be the one named, the job runs on the later
    with pytest.raises(ApiError) as err:
        c.compare(s1, s0)
    assert err.value.status == 422 and "not earlier" in str(err.value.detail)

    record: list = []
    first = c.compare(s0, s1)
    assert first["params"]["from_job"] == jobs[s0] and first["params"]["to_job"] == jobs[s1]
    j = stack.wait(first["id"], timeout=300, record=record)
    assert j["state"] == "succeeded", (j["error"] or "") + (j["traceback"] or "") + j["log"]
    progress = [p for _, _, p, _ in record]
    assert all(b >= a for a, b in zip(progress, progress[1:])) and progress[-1] == 1.0
    assert "stage materialize" in j["log"] and "stage compare" in j["log"] and "track ids:" in j["log"]
    second = _ok(stack, c.compare(s1, s2))

    cols = [_colonies(stack, s) for s in (s0, s1, s2)]
    ch = [c.changes(site["id"], s0, s1), c.changes(site["id"], s1, s2)]
    for k, (changes, job) in enumerate(zip(ch, (first, second))):
        assert changes["job_id"] == job["id"] and changes["current"] is True and changes["warnings"] == []
        # every colony of both results is on exactly one side of one transition (fragments included)
        side_a = Counter(x for t in changes["transitions"] for x in t["colonies_a"] + t["detail"].get("fragments_a", []))
        side_b = Counter(x for t in changes["transitions"] for x in t["colonies_b"] + t["detail"].get("fragments_b", []))
        assert side_a == Counter(cols[k].keys()) and side_b == Counter(cols[k + 1].keys())
        assert changes["counts"] == dict(Counter(t["type"] for t in changes["transitions"]))
        # registration: the evolve misregistration (10 cm / 2 deg / 1 %) undone to under a centimetre
        mpu = c.survey_summary(changes["from_survey"]).get("metres_per_unit")
        assert changes["units"] == ("m" if mpu else "model")
        assert 0 < changes["registration"]["residual_rms"] < 0.01  # m, or the synthetic mesh's metre units
        # synthetic camera files carry no markers: registered by ICP, saying why
        assert changes["registration"]["method"] == "icp" and "marker" in changes["registration"]["note"]
        for t in changes["transitions"]:
            assert abs(t["area_change"] - (t["area_b"] - t["area_a"])) < 1e-9
            assert (t["area_a"] > 0) == bool(t["colonies_a"]) and (t["area_b"] > 0) == bool(t["colonies_b"])
    assert {"born", "dead"} <= {t["type"] for t in ch[0]["transitions"]}  # 2 years of tiny: recruits and deaths
    score = _truth_score(stack, tiny_evolved[0]["dir"], tiny_evolved[1]["dir"], jobs[s0], jobs[s1], ch[0])
    # scored against the evolve's true transitions like `reeflift compare` (tiny: no benchmark, docs/change.md)
    assert score["transition_precision"] > 0.5 and score["transition_recall"] > 0.5, score
    assert score["registration_error_rms_m"] < 0.01 < score["misregistration_before_rms_m"], score

    # track ids: one per colony, shared along every link, persistent over the three surveys
    track = [{i: col["track_id"] for i, col in m.items()} for m in cols]
    assert all(t is not None for m in track for t in m.values())
    for k, changes in enumerate(ch):
        for t in changes["transitions"]:
            ids = {track[k][x] for x in t["colonies_a"]} | {track[k + 1][x] for x in t["colonies_b"]}
            assert len(ids) == 1, t  # a fission's or fusion's colonies too: one genet
            # (a later fusion or an earlier fission can join a recruit or a dead colony to an older track,
            # so these hold at the ends of the chain)
            if t["type"] == "born" and k == len(ch) - 1:
                assert not ids & set(track[k].values())
            if t["type"] == "dead" and k == 0:
                assert not ids & set(track[k + 1].values())
    through = set(track[0].values()) & set(track[1].values()) & set(track[2].values())
    assert len(through) >= 3, (track, ch)  # colonies followed from the first survey to the third

    # the inventory: births and deaths from the compare jobs, net change from the totals
    inv = c.inventory(site["id"])
    for st, changes, (a, b) in zip(inv["changes"], ch, zip(inv["surveys"], inv["surveys"][1:])):
        assert st["compared"] is True and st["compare_job_id"] == changes["job_id"]
        assert st["births"] == sum(len(t["colonies_b"]) for t in changes["transitions"] if t["type"] == "born")
        assert st["deaths"] == sum(len(t["colonies_a"]) for t in changes["transitions"] if t["type"] == "dead")
        assert st["births"] > 0 or st["deaths"] > 0
        assert st["count_change"] == b["count"] - a["count"]
        assert abs(st["surface_area_change"] - (b["surface_area"] - a["surface_area"])) < 1e-9

    # the CSV export carries the track id
    r = httpx.get(f"{stack.url}/api/v1/exports/colonies.csv", params={"survey_id": s1},
                  headers={"Authorization": f"Bearer {stack.key}"}, timeout=60)
    assert r.status_code == 200, r.text
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert {int(row["id"]): int(row["track_id"]) for row in rows} == track[1]

    # a new result on the middle survey: its pairs no longer count (tracks and births say so) until recompared
    again = _ok(stack, c.submit_job(s1, "pipeline", PIPELINE))
    inv = c.inventory(site["id"])
    assert [st["compared"] for st in inv["changes"]] == [False, False]
    assert "no longer" in c.changes(site["id"], s0, s1)["warnings"][0]
    # recompared from the client CLI, as a user would
    cli = [sys.executable, "-m", "reeflift", "client", "--url", stack.url, "--key", stack.key]
    r = subprocess.run(cli + ["compare", str(s0), str(s1), "--wait"], capture_output=True, text=True, timeout=300,
                       env=stack.env)
    assert r.returncode == 0, r.stdout + r.stderr
    third = c.job(json.loads(r.stdout)["id"])
    assert third["state"] == "succeeded" and third["params"]["to_job"] == again["id"]
    r = subprocess.run(cli + ["changes", str(site["id"]), "--from", str(s0), "--to", str(s1), "--json"],
                       capture_output=True, text=True, timeout=60, env=stack.env)
    assert r.returncode == 0 and json.loads(r.stdout)["job_id"] == third["id"], r.stderr
    # without --json a person's table: the pair, the compare job, the registration and a row per transition
    r = subprocess.run(cli + ["changes", str(site["id"]), "--from", str(s0), "--to", str(s1)], capture_output=True,
                       text=True, timeout=60, env=stack.env)
    assert r.returncode == 0 and f"survey {s0} -> {s1} (compare job {third['id']}" in r.stdout, r.stderr
    assert "registration: " in r.stdout and len(r.stdout.splitlines()) > 4
    assert [st["compared"] for st in c.inventory(site["id"])["changes"]] == [True, False]
    assert all(col["track_id"] is None for col in _colonies(stack, s2).values())  # s2 compared with no current s1
