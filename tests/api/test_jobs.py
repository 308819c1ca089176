"""Jobs: submission checks, status, cancel, retry, the dispatch hook."""
from __future__ import annotations

import data
import pytest
from services.job_params import PipelineParams
from services.jobkinds import parse_params
from services.store.models import Job
from services.store.models import SurveyFile
from services.worker.app import queue_for

pytestmark = pytest.mark.both_databases  # the job rows' state changes

API = "/api/v1"


@pytest.fixture()
def ready_survey(client, aw, new_survey):
    """A survey with everything a pipeline/evaluate job needs and a detection set `yolo`."""
    _, sid = new_survey()
    up = lambda what, files, method="put", **kw: getattr(client, method)(  # noqa: E731
        f"{API}/surveys/{sid}/{what}", files=files, headers=aw, **kw)
    assert up("mesh", {"file": ("reef.ply", data.PLY_LABELLED)}).status_code == 200
    assert up("cameras", {"file": ("cameras.xml", data.metashape_xml())}).status_code == 200
    assert up("images", [("files", ("img_000.jpg", data.JPEG)), ("files", ("img_001.jpg", data.JPEG))],
              method="post").status_code == 201
    assert up("annotations", {"file": ("ann.json", data.coco_annotations())}).status_code == 200
    assert up("detections", {"file": ("d.json", data.coco_results())}, method="post",
              params={"name": "yolo"}).status_code == 201
    return sid


def test_submit_and_get(client, aw, ar, ready_survey, dispatched):
    r = client.post(f"{API}/surveys/{ready_survey}/jobs",
                    json={"kind": "pipeline", "params": {"method": "consensus", "tau_merge": 0.5, "detections": "yolo"}},
                    headers=aw)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["id"] > 0 and job["state"] == "queued" and job["attempts"] == 1 and job["progress"] == 0.0
    assert dispatched == [job["id"]]
    g = client.get(f"{API}/jobs/{job['id']}", headers=ar).json()
    assert {k: g[k] for k in ("state", "progress", "stage", "error")} == {"state": "queued", "progress": 0.0,
                                                                          "stage": None, "error": None}
    lst = client.get(f"{API}/jobs", params={"survey_id": ready_survey}, headers=ar).json()
    assert [j["id"] for j in lst["items"]] == [job["id"]]
    # evaluate has annotations too but no split: scoring every image would score training images, so it is
    # refused unless asked in-sample; without a set name the latest set is used
    r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "evaluate"}, headers=aw)
    assert r.status_code == 422 and "in_sample" in r.text, r.text
    r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "evaluate", "params": {"in_sample": True}},
                    headers=aw)
    assert r.status_code == 202 and r.json()["params"]["detections"] == "yolo"
    assert client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "train_detector"}, headers=aw).status_code == 202


@pytest.mark.parametrize("params,field", [
    ({"method": "magic"}, "method"), ({"tau_merge": 0}, "tau_merge"), ({"tau_merge": 1.5}, "tau_merge"),
    ({"detections": "nope"}, "detections"),
])
def test_bad_params_are_422_naming_the_field(client, aw, ready_survey, dispatched, params, field):
    r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "pipeline", "params": params}, headers=aw)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][-1] == field
    assert dispatched == []


def test_unknown_kind_is_422(client, aw, ready_survey):
    r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "paint"}, headers=aw)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "kind"


def test_survey_lacking_inputs_is_422_naming_the_gap(client, aw, new_survey, dispatched):
    _, sid = new_survey()
    r = client.post(f"{API}/surveys/{sid}/jobs", json={"kind": "pipeline"}, headers=aw)
    assert r.status_code == 422
    d = r.json()["detail"][0]
    assert d["loc"][-1] == "kind" and set(d["missing"]) == {"mesh", "cameras", "images", "detections or detector_checkpoint"}
    for kind, gap in (("train_fpointnet", "truth face_colony"), ("fpointnet", "fpointnet_checkpoint"),
                      ("detect", "detector_checkpoint"), ("evaluate", "annotations")):
        r = client.post(f"{API}/surveys/{sid}/jobs", json={"kind": kind}, headers=aw)
        assert r.status_code == 422 and gap in r.json()["detail"][0]["missing"], kind
    assert dispatched == []


def test_cancel_and_retry(client, aw, ar, ready_survey, session_factory, dispatched):
    job = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "pipeline"}, headers=aw).json()
    assert client.post(f"{API}/jobs/{job['id']}/retry", headers=aw).status_code == 409  # queued: not retryable
    assert client.post(f"{API}/jobs/{job['id']}/cancel", headers=ar).status_code == 403
    r = client.post(f"{API}/jobs/{job['id']}/cancel", headers=aw)
    assert r.status_code == 200 and r.json()["state"] == "cancelled" and r.json()["finished_at"]
    assert client.post(f"{API}/jobs/{job['id']}/cancel", headers=aw).status_code == 409
    r = client.post(f"{API}/jobs/{job['id']}/retry", headers=aw)
    assert r.status_code == 202 and r.json()["state"] == "queued" and r.json()["attempts"] == 2
    assert dispatched == [job["id"], job["id"]]
    # a running job only gets cancel_requested
    with session_factory() as s:
        row = s.get(Job, job["id"])
        row.state, row.stage, row.progress = "running", "lifting", 0.4
        s.commit()
    r = client.post(f"{API}/jobs/{job['id']}/cancel", headers=aw)
    assert r.status_code == 200 and r.json()["state"] == "running" and r.json()["cancel_requested"]
    with session_factory() as s:
        row = s.get(Job, job["id"])
        row.state, row.error, row.traceback = "failed", "boom", "Traceback..."
        s.commit()
    g = client.get(f"{API}/jobs/{job['id']}", headers=ar).json()
    assert g["state"] == "failed" and g["error"] == "boom" and g["stage"] == "lifting"
    r = client.post(f"{API}/jobs/{job['id']}/retry", headers=aw)
    assert r.status_code == 202
    assert r.json()["attempts"] == 3 and r.json()["error"] is None and not r.json()["cancel_requested"]


def test_other_lab_cannot_see_jobs(client, aw, bw, keys, ready_survey):
    from data import H

    job = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "pipeline"}, headers=aw).json()
    assert client.get(f"{API}/jobs/{job['id']}", headers=H(keys["b_read"])).status_code == 404
    assert client.post(f"{API}/jobs/{job['id']}/cancel", headers=bw).status_code == 404
    assert client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "pipeline"}, headers=bw).status_code == 404
    assert job["id"] not in [j["id"] for j in client.get(f"{API}/jobs", headers=bw).json()["items"]]


def _add_checkpoint(session_factory, sid: int) -> int:
    """A detector_checkpoint row (submission checks read the row only; no worker runs here)."""
    with session_factory() as s:
        f = SurveyFile(survey_id=sid, kind="detector_checkpoint", name="detector_checkpoint",
                       original_name="det.pt", sha256="0" * 64, size=1, warnings=[], meta={})
        s.add(f)
        s.commit()
        return f.id


@pytest.mark.parametrize("kind,params,field", [
    ("pipeline", {"overlap": "bogus"}, "overlap"), ("detect", {"score_threshold": -5}, "score_threshold"),
    ("evaluate", {"methods": "bogus"}, "methods"), ("train_detector", {"config": "x"}, "config"),
    ("train_detector", {"config": {"epochs": 0}}, "config"), ("train_detector", {"config": {"epoch": 3}}, "config"),
    ("pipeline", {"method": "fpointnet"}, "method"), ("pipeline", {"consensus": {"gridd": 8}}, "gridd"),
    ("pipeline", {"consensus": {"grid": "many"}}, "grid"), ("pipeline", {"consensus": {"grid": True}}, "grid"),
    ("pipeline", {"consensus": {"facet_vote": 1.5}}, "facet_vote"), ("pipeline", {"detector": 0}, "detector"),
])
def test_typed_params_refuse_unknown_and_invalid(client, aw, ready_survey, dispatched, kind, params, field):
    """Issue 12 row 7: one typed model per kind; unknown keys and bad values are 422 naming the field."""
    r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": kind, "params": params}, headers=aw)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][-1] == field, r.json()
    assert dispatched == []


def test_stored_params_are_the_typed_models(client, aw, ready_survey, dispatched):
    r = client.post(f"{API}/surveys/{ready_survey}/jobs",
                    json={"kind": "pipeline", "params": {"consensus": {"grid": 8}}}, headers=aw)
    assert r.status_code == 202, r.text
    p = r.json()["params"]
    assert p["method"] == "consensus" and p["tau_merge"] == 0.6 and p["consensus"] == {"grid": 8}
    assert p["detections"] == "yolo"
    assert isinstance(parse_params("pipeline", p), PipelineParams)


def test_pipeline_without_detections_is_422_even_with_a_checkpoint(client, aw, new_survey, session_factory, dispatched):
    """Issue 12 row 5: a pipeline job that cannot run is refused at submission, not failed later."""
    _, sid = new_survey()
    put = lambda what, files: client.put(f"{API}/surveys/{sid}/{what}", files=files, headers=aw)  # noqa: E731
    assert put("mesh", {"file": ("reef.ply", data.PLY_LABELLED)}).status_code == 200
    assert put("cameras", {"file": ("cameras.xml", data.metashape_xml())}).status_code == 200
    assert client.post(f"{API}/surveys/{sid}/images", files=[("files", ("img_000.jpg", data.JPEG))],
                       headers=aw).status_code == 201
    ckpt = _add_checkpoint(session_factory, sid)
    r = client.post(f"{API}/surveys/{sid}/jobs", json={"kind": "pipeline"}, headers=aw)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][-1] == "detections" and "detector" in r.json()["detail"][0]["msg"]
    r = client.post(f"{API}/surveys/{sid}/jobs", json={"kind": "pipeline", "params": {"detector": ckpt + 1000}},
                    headers=aw)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "detector"
    assert dispatched == []
    r = client.post(f"{API}/surveys/{sid}/jobs", json={"kind": "pipeline", "params": {"detector": ckpt}}, headers=aw)
    assert r.status_code == 202, r.text
    assert r.json()["params"]["name"] == f"job{r.json()['id']}-detector"


def test_detect_job_writes_a_new_set_and_refuses_an_existing_one(client, aw, ready_survey, session_factory, dispatched):
    """Issue 12 row 4: job outputs never overwrite inputs."""
    _add_checkpoint(session_factory, ready_survey)
    r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "detect", "params": {"name": "yolo"}},
                    headers=aw)
    assert r.status_code == 409 and "yolo" in r.json()["detail"]
    assert dispatched == []
    r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "detect"}, headers=aw)
    assert r.status_code == 202, r.text
    assert r.json()["params"]["name"] == f"job{r.json()['id']}-detector"
    r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "detect", "params": {"name": "fresh"}},
                    headers=aw)
    assert r.status_code == 202 and r.json()["params"]["name"] == "fresh"


def test_a_pipeline_that_detects_first_goes_to_the_gpu_queue(client, aw, ready_survey, session_factory, dispatched):
    """The queue rule reads the params the API stored: a detector named and no set to lift is GPU work."""
    ckpt = _add_checkpoint(session_factory, ready_survey)
    queues = {}
    for label, params in (("detects", {"detector": ckpt}), ("lifts", {"detections": "yolo"}), ("default", {})):
        r = client.post(f"{API}/surveys/{ready_survey}/jobs", json={"kind": "pipeline", "params": params}, headers=aw)
        assert r.status_code == 202, r.text
        queues[label] = queue_for("pipeline", r.json()["params"])
    assert queues == {"detects": "gpu", "lifts": "cpu", "default": "cpu"}


def test_consensus_parameters_are_typed_in_openapi(client):
    """Issue 23: params.consensus is the core declaration's own model: each field with its range and meaning."""
    schema = client.get("/openapi.json").json()["components"]["schemas"]["ConsensusOptions"]
    facet_vote = schema["properties"]["facet_vote"]["anyOf"][0]
    assert (facet_vote["type"], facet_vote["minimum"], facet_vote["maximum"]) == ("number", 0.0, 1.0)
    assert "best facet's votes" in schema["properties"]["facet_vote"]["description"]
    assert schema["additionalProperties"] is False
