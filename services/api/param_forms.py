"""Schemas the web page builds typed forms from, beyond the job kinds' own (GET /job-kinds/{kind}/params):
the consensus method's parameters, which a pipeline job takes as a `consensus` object. A flat view of the one
declaration (core/lifting/consensus_params.py), with each field's real default where the job's model has
null ("not given")."""
from __future__ import annotations

from fastapi import APIRouter

from core.lifting.consensus_params import ConsensusParams
from core.params import param_specs
from services.api.deps import ReadKey

router = APIRouter(tags=["jobs"])

_JSON_TYPES = {int: "integer", float: "number", bool: "boolean", str: "string"}
_BOUNDS = (("ge", "minimum"), ("gt", "exclusiveMinimum"), ("le", "maximum"), ("lt", "exclusiveMaximum"))


def consensus_params_schema() -> dict:
    props = {}
    for spec in param_specs(ConsensusParams):
        p = {"type": _JSON_TYPES[spec.kind], "default": spec.default,
             "title": spec.name.replace("_", " ").capitalize(), "description": spec.description}
        for c in spec.constraints:
            for attr, key in _BOUNDS:
                if getattr(c, attr, None) is not None:
                    p[key] = getattr(c, attr)
        props[spec.name] = p
    return {"title": "ConsensusParams", "type": "object", "additionalProperties": False, "properties": props}


@router.get("/job-kinds/pipeline/consensus-params", summary="JSON schema of the consensus method's parameters",
            description="Each field's type, default, range and meaning; sent as `params.consensus` of a pipeline job.")
def consensus_schema(key: ReadKey) -> dict:
    return consensus_params_schema()
