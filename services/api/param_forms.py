"""Schemas the web page builds typed forms from, beyond the job kinds' own (GET /job-kinds/{kind}/params):
the consensus method's parameters, which a pipeline job takes as a `consensus` object."""
from __future__ import annotations

from fastapi import APIRouter

from core.lifting.consensus import consensus_params_schema
from services.api.deps import ReadKey

router = APIRouter(tags=["jobs"])


@router.get("/job-kinds/pipeline/consensus-params", summary="JSON schema of the consensus method's parameters",
            description="Each field's type, default, range and meaning; sent as `params.consensus` of a pipeline job.")
def consensus_schema(key: ReadKey) -> dict:
    return consensus_params_schema()
