"""core/params.py: one declaration of a parameter set, read by core's checker and by the API's pydantic model;
the two must agree on every value (a second implementation of the same rules)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import pytest
from annotated_types import Ge, Le
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from core.errors import InputError
from core.lifting.consensus_params import ConsensusParams, consensus_params_from_dict
from core.params import Doc, OneOf, check_fields, param_specs, params_from_assignments
from services.job_params import ConsensusOptions

SPECS = {s.name: s for s in param_specs(ConsensusParams)}


def test_specs_carry_range_and_description():
    assert SPECS["facet_vote"].range_text() == ">= 0.0 and <= 1.0"
    assert SPECS["ellipse_scale"].range_text() == "> 0.0"
    assert SPECS["one_per_view"].kind is bool and SPECS["one_per_view"].default is True
    assert all(s.description for s in SPECS.values())


@pytest.mark.parametrize("values,name,problem", [
    ({"gridd": 8}, "gridd", "unknown consensus parameter"), ({"grid": True}, "grid", "expected an integer"),
    ({"grid": 8.5}, "grid", "expected an integer"), ({"grid": 0}, "grid", "must be >= 1"),
    ({"facet_vote": float("nan")}, "facet_vote", "finite"), ({"same_view_iou": 0}, "same_view_iou", "> 0.0"),
    ({"keep_single_view": "maybe"}, "keep_single_view", "true or false"),
])
def test_bad_values_name_the_field(values, name, problem):
    with pytest.raises(InputError) as exc:
        consensus_params_from_dict(values)
    assert exc.value.element == name and problem in exc.value.problem


def test_command_line_assignments():
    p = params_from_assignments(ConsensusParams, ["grid=8", "keep_single_view=yes", "facet_vote=0.5"], "--param")
    assert (p.grid, p.keep_single_view, p.facet_vote) == (8, True, 0.5)
    with pytest.raises(InputError, match="NAME=VALUE"):
        params_from_assignments(ConsensusParams, ["grid"], "--param")


values = st.one_of(st.booleans(), st.integers(-10, 300), st.floats(-2, 300), st.sampled_from([float("nan"), float("inf"), 16.0, 0.5, 1.0]),
                   st.none(), st.text(max_size=3))


@settings(max_examples=300, deadline=None)
@given(name=st.sampled_from(sorted(SPECS)), value=values)
def test_core_and_api_agree(name, value):
    """A value is accepted by the API's model exactly when core accepts it (None aside: the API's 'not
    given'), and both read the same value."""
    if value is None:
        return
    try:
        core_value = getattr(consensus_params_from_dict({name: value}), name)
    except InputError:
        core_value = InputError
    try:
        api_value = getattr(ConsensusOptions(**{name: value}), name)
    except ValidationError:
        api_value = InputError
    assert api_value == core_value, (name, value)


@dataclass
class _Config:
    kind: Annotated[str, OneOf(("a", "b"), "kind")] = "a"
    size: Annotated[int | None, Ge(1), Le(8), Doc("may be None: chosen by the code")] = None
    free: float = -5.0  # unannotated: not checked


@pytest.mark.parametrize("kw,name,problem", [
    ({"kind": "c"}, "kind", "unknown kind 'c'; choose one of a, b"), ({"size": 0}, "size", "must be >= 1 and <= 8, got 0"),
    ({"size": 9}, "size", "must be >= 1 and <= 8, got 9")])
def test_check_fields_names_the_field(kw, name, problem):
    with pytest.raises(InputError) as err:
        check_fields(_Config(**kw), "arguments")
    assert (err.value.source, err.value.element, err.value.problem) == ("arguments", name, problem)


def test_check_fields_lets_none_and_unannotated_fields_pass():
    check_fields(_Config(size=None, free=-1e9), "arguments")
    check_fields(_Config(kind="b", size=8), "arguments")
