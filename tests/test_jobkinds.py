"""The job-kind registry (services/jobkinds.py): the jobs table's values, the API's schemas, the readiness checks,
the worker's routing, time limits and handlers, and the CLI's choices all come from its declarations."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import get_args

import pytest
from pydantic import BaseModel

from services.jobkinds import KINDS, PUBLIC_KINDS, Need, job_kind
from reeflift.cli import build_parser
from services.api.app import create_app
from services.api.requirements import CHECKS, SurveyContents, all_missing
from services.api.schemas import JobOut
from services.jobkinds import parse_params
from services.settings import Settings
from services.store.current import RESULT_KINDS
from services.store.models import Job
from services.worker.app import queue_for
from services.worker.app import time_limits
from services.worker.handlers import HANDLERS
from services.worker.kind_handlers import handles

# The kinds the API accepted (and wrote to jobs.kind) before the registry; the column has no check constraint
# (migrations/), so the registry keeping exactly these values needs no migration.
KINDS_BEFORE_THE_REGISTRY = ("pipeline", "detect", "train_detector", "train_fpointnet", "fpointnet", "evaluate",
                             "compare")


def test_the_public_kinds_are_todays_values_and_fit_the_column():
    assert sorted(PUBLIC_KINDS) == sorted(KINDS_BEFORE_THE_REGISTRY)
    assert set(KINDS) - set(PUBLIC_KINDS) == {"probe"}
    width = Job.__table__.c.kind.type.length
    assert all(len(k) <= width for k in KINDS), width
    assert not [c for c in Job.__table__.constraints if type(c).__name__ == "CheckConstraint"]


@pytest.fixture(scope="module")
def openapi(tmp_path_factory):
    d = tmp_path_factory.mktemp("openapi")
    app = create_app(Settings(database_url=f"sqlite:///{d}/api.db", storage_dir=d / "store",
                              broker_url=f"sqla+sqlite:///{d}/broker.db"))
    yield app.openapi()
    app.state.engine.dispose()
    app.state.read_engine.dispose()


def test_openapi_has_one_submission_model_per_public_kind(openapi):
    body = openapi["paths"]["/api/v1/surveys/{survey_id}/jobs"]["post"]["requestBody"]["content"]
    refs = [r["$ref"].rsplit("/", 1)[-1] for r in body["application/json"]["schema"]["oneOf"]]
    schemas = openapi["components"]["schemas"]
    assert refs[-1] == "_UnknownKind" and schemas["_UnknownKind"]["properties"]["kind"]["enum"] == list(PUBLIC_KINDS)
    assert [schemas[r]["properties"]["kind"]["const"] for r in refs[:-1]] == list(PUBLIC_KINDS)
    for ref, kind in zip(refs, PUBLIC_KINDS):
        props = schemas[ref]["properties"]
        assert props["params"]["$ref"].rsplit("/", 1)[-1] == KINDS[kind].params.__name__
        assert ("carry_edits" in props) == KINDS[kind].result, ref
    listed = next(p for p in openapi["paths"]["/api/v1/jobs"]["get"]["parameters"] if p["name"] == "kind")
    assert listed["schema"]["anyOf"][0]["enum"] == list(PUBLIC_KINDS)


def test_every_need_has_a_check_and_the_summary_covers_the_public_kinds():
    assert set(CHECKS) == set(get_args(Need))
    assert list(all_missing(SurveyContents())) == list(PUBLIC_KINDS)


def test_result_kinds_are_the_declared_ones():
    assert RESULT_KINDS == ("pipeline", "fpointnet")


def test_every_kind_has_exactly_one_handler_and_its_time_limits():
    assert set(HANDLERS) == set(KINDS)
    assert set(time_limits()) == set(KINDS)
    assert time_limits()["pipeline"] == (6 * 3600, 6 * 3600 + 300) and time_limits()["probe"] == (600, 660)
    with pytest.raises(LookupError, match="two handlers"):
        handles("probe")(lambda ctx, job, params, scratch: None)
    with pytest.raises(LookupError, match="no job kind 'bogus'"):
        handles("bogus")


def test_the_cli_offers_the_public_kinds():
    def actions(parser):
        for a in parser._actions:
            yield a
            if isinstance(a, argparse._SubParsersAction):
                for sub in a.choices.values():
                    yield from actions(sub)

    submit = [a for a in actions(build_parser()) if "--kind" in a.option_strings and a.required]
    assert len(submit) == 1
    assert list(submit[0].choices) == list(PUBLIC_KINDS) and "probe" not in submit[0].choices
    assert all(k in submit[0].choices for k in PUBLIC_KINDS)


@pytest.mark.parametrize("kind,params,queue", [
    ("pipeline", None, "cpu"),
    ("pipeline", {"detections": "yolo"}, "cpu"),
    ("pipeline", {"detector": 3}, "gpu"),  # detects first: the detector runs in the job (one chunk) or its chunks
    ("pipeline", {"detector": 3, "split": "test", "name": "new"}, "gpu"),
    ("pipeline", {"detector": 3, "detections": "yolo"}, "cpu"),  # lifts the named set; the detector is not run
    ("evaluate", {"detector": 3}, "gpu"),
    ("evaluate", {"detections": "yolo"}, "cpu"),
    ("pipeline", {"detector": "three"}, "cpu"),  # params that do not parse: the cpu worker fails the job
    ("detect", None, "gpu"), ("train_detector", None, "gpu"), ("train_fpointnet", None, "gpu"),
    ("fpointnet", {"detections": "yolo"}, "gpu"), ("compare", {"from_survey": 1}, "cpu"), ("probe", None, "cpu"),
    ("bogus", None, "cpu"),
])
def test_queue_rule(kind, params, queue):
    assert queue_for(kind, params) == queue


def test_a_pipeline_detects_exactly_when_it_is_routed_to_the_gpu():
    """The queue rule and the handler's branch (services/worker/handlers/pipeline.py) read the same property."""
    for params in ({"detector": 3}, {"detector": 3, "detections": "yolo"}, {"detections": "yolo"}, {}):
        p = parse_params("pipeline", params)
        assert p.runs_detector == (job_kind("pipeline").queue_for(params) == "gpu")
    assert parse_params("detect", {}).runs_detector


def test_parse_params_locates_the_field_and_refuses_an_unknown_kind():
    from pydantic import ValidationError

    assert isinstance(parse_params("probe", None), BaseModel)
    with pytest.raises(ValidationError) as exc:
        parse_params("probe", {"steps": "many"})
    assert exc.value.errors()[0]["loc"] == ("steps",)
    with pytest.raises(LookupError, match="no job kind 'bogus'"):
        parse_params("bogus", {})


def test_job_out_says_which_kinds_store_colonies():
    """The web page links a job's result and colonies by `has_colonies`, derived from the registry, not a list
    of kinds of its own."""
    import datetime as dt

    base = dict(id=1, survey_id=1, params={}, state="succeeded", stage=None, progress=1.0, error=None, attempts=1,
                cancel_requested=False, created_at=dt.datetime(2024, 5, 1), started_at=None, finished_at=None)
    stores = {k for k in PUBLIC_KINDS if JobOut(kind=k, **base).has_colonies}
    assert stores == {"pipeline", "evaluate", "fpointnet"}
    assert "has_colonies" in JobOut(kind="compare", **base).model_dump()
    app_js = (Path(__file__).parents[1] / "services/web/static/app.js").read_text()
    assert '["pipeline", "evaluate", "fpointnet"]' not in app_js
