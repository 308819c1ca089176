"""GET /jobs/{id}/result: a job's colonies by class with areas in the survey's current units, views per colony
and the warnings a lab checks (same-class overlaps, colonies seen once, unknown scale), for surveys without
annotations too."""
from __future__ import annotations

import random

import pytest

from test_colonies import colony, result_job

API = "/api/v1"


def test_result_of_a_job_without_annotations(client, aw, keys, new_survey, session_factory):
    site, sid = new_survey()
    rng = random.Random(3)
    with session_factory() as s:
        job = result_job(s, sid)
        s.add_all([colony(sid, site, i, rng, job_id=job, xmin=10.0 * i, xmax=10.0 * i + 1, ymin=0.0, ymax=1.0,
                          planar_area=1.0, surface_area=2.0) for i in range(6)])
        # one colony seen once, and a same-class colony lying inside colony 0's box
        s.add(colony(sid, site, 0, rng, job_id=job, xmin=0.2, xmax=0.8, ymin=0.2, ymax=0.8, planar_area=0.25,
                     surface_area=0.5, n_views=1))
        s.commit()
    r = client.get(f"{API}/jobs/{job}/result", headers=aw)
    assert r.status_code == 200, r.text
    res = r.json()
    assert res["n_colonies"] == 7 and res["units"] == "model" and res["scale"].startswith("unknown")
    assert sum(c["count"] for c in res["classes"]) == 7
    assert res["planar_area"] == pytest.approx(6.25) and res["surface_area"] == pytest.approx(12.5)
    assert res["views"] == {"1": 1, "3": 6}
    assert res["n_few_views"] == 1 and res["few_views"][0]["n_views"] == 1
    assert res["n_overlaps"] == 1 and res["overlaps"][0]["overlap"] == pytest.approx(1.0)
    assert res["has_report"] is False and res["tau_merge"] is None
    assert len(res["warnings"]) == 3  # scale unknown, one view, overlap
    # the scale set afterwards converts every area at once (s^2), no rerun
    assert client.patch(f"{API}/surveys/{sid}", json={"metres_per_unit": 0.5}, headers=aw).status_code == 200
    res = client.get(f"{API}/jobs/{job}/result", headers=aw).json()
    assert res["units"] == "m" and res["planar_area"] == pytest.approx(6.25 * 0.25)
    assert res["scale"] == "0.5 m per model unit, set by the user" and len(res["warnings"]) == 2
    # another lab's key sees nothing of it
    assert client.get(f"{API}/jobs/{job}/result", headers={"Authorization": f"Bearer {keys['b_read']}"}).status_code == 404


def test_consensus_params_schema_is_typed_and_accepted(client, aw, db_url):
    if not db_url.startswith("sqlite"):
        pytest.skip("no database involved: run once")
    from core.lifting.consensus import ConsensusParams, consensus_params_from_dict

    s = client.get(f"{API}/job-kinds/pipeline/consensus-params", headers=aw).json()
    assert set(s["properties"]) == set(ConsensusParams.__dataclass_fields__)
    assert s["properties"]["grid"] == {"type": "integer", "default": 16, "title": "Grid", "minimum": 1, "maximum": 256,
                                       "description": "claim rays per box side"}
    # every default the form would send is one the job accepts
    defaults = {k: p["default"] for k, p in s["properties"].items()}
    assert consensus_params_from_dict(defaults) == ConsensusParams()
