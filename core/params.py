"""Parameter sets declared once: a dataclass whose fields carry their own constraints and description.

A field is annotated `Annotated[float, Ge(0), Le(1), Doc("...")]` with annotated-types' constraints, which
pydantic honours as they are (the API's models are built from the same annotations: services/job_params.py),
and `Doc`, this module's marker for the field's description. `params_from_dict` checks values against the
same annotations without pydantic, for the CLI's `--param NAME=VALUE` strings and for core's own callers, so
the ranges are written in one place. `check_fields` checks a whole config instance (fields that may be None,
choices given by `OneOf`) against its annotations, for configs richer than a flat parameter set.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Mapping

import annotated_types as at

from core.errors import InputError

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


@dataclass(frozen=True)
class Doc:
    """The description of a parameter (shown by `--help`, the API's schema and the web page's forms)."""

    text: str


@dataclass(frozen=True)
class OneOf:
    """The values a text field may take; `what` names them in the refusal ("unknown architecture 'x'")."""

    choices: tuple[str, ...]
    what: str

    def problem(self, value: object) -> str:
        return f"unknown {self.what} {value!r}; choose one of {', '.join(self.choices)}"


def _range_text(constraints) -> str:
    words = []
    for c in constraints:
        for attr, op in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
            if getattr(c, attr, None) is not None:
                words.append(f"{op} {getattr(c, attr)}")
    return " and ".join(words)


@dataclass(frozen=True)
class ParamSpec:
    """One field of a parameter set: its name, base type (int, float, bool or str), default, constraints
    (annotated-types objects) and description."""

    name: str
    kind: type
    default: Any
    constraints: tuple
    description: str

    def range_text(self) -> str:
        """The constraints in words, e.g. '>= 0 and <= 1' ('' when unconstrained)."""
        return _range_text(self.constraints)


def param_specs(cls: type) -> list[ParamSpec]:
    """The fields of parameter dataclass `cls`, in declaration order."""
    hints = typing.get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        base, extras = hint, ()
        if typing.get_origin(hint) is Annotated:
            base, *rest = typing.get_args(hint)
            extras = tuple(rest)
        if base not in (int, float, bool, str):
            raise TypeError(f"{cls.__name__}.{f.name}: parameter sets hold int, float, bool or str, not {base!r}")
        constraints = tuple(e for e in extras if isinstance(e, at.BaseMetadata))
        description = next((e.text for e in extras if isinstance(e, Doc)), "")
        out.append(ParamSpec(f.name, base, f.default, constraints, description))
    return out


def _satisfies(value: float, c) -> bool:
    checks = (("ge", lambda b: value >= b), ("gt", lambda b: value > b), ("le", lambda b: value <= b),
              ("lt", lambda b: value < b))
    return all(test(getattr(c, attr)) for attr, test in checks if getattr(c, attr, None) is not None)


_EXPECTED = {int: "an integer", float: "a number", bool: "true or false", str: "text"}


def parse_value(spec: ParamSpec, raw: object, source: str):
    """`raw` (a JSON value, or a string as typed on a command line) as `spec`'s type, checked against its
    constraints; InputError(source, spec.name, problem) otherwise. Booleans are never numbers."""
    bad = InputError(source, spec.name, f"expected {_EXPECTED[spec.kind]}, got {raw!r}")
    if spec.kind is bool:
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.strip().lower() in _TRUE + _FALSE:
            return raw.strip().lower() in _TRUE
        raise bad
    if spec.kind is str:
        if not isinstance(raw, str):
            raise bad
        return raw
    if isinstance(raw, bool) or not isinstance(raw, (int, float, str)):
        raise bad
    try:
        value = spec.kind(raw.strip() if isinstance(raw, str) else raw)
    except (TypeError, ValueError, OverflowError):
        raise bad from None
    if spec.kind is int and isinstance(raw, float) and raw != value:
        raise bad
    if not math.isfinite(value):
        raise InputError(source, spec.name, f"must be finite, got {raw!r}")
    if not all(_satisfies(value, c) for c in spec.constraints):
        raise InputError(source, spec.name, f"must be {spec.range_text()}, got {raw!r}")
    return value


def params_from_dict(cls: type, values: Mapping[str, object], source: str, what: str = "parameter"):
    """An instance of parameter dataclass `cls` from {field name: value}, every field optional; an unknown
    name, a value of the wrong type or out of range raises InputError(source, name, problem). `what` names
    the set in the unknown-name message ("consensus parameter")."""
    specs = {s.name: s for s in param_specs(cls)}
    out = {}
    for name, raw in values.items():
        spec = specs.get(name)
        if spec is None:
            raise InputError(source, str(name), f"unknown {what} (known: {', '.join(specs)})")
        out[name] = parse_value(spec, raw, source)
    return cls(**out)


def params_from_assignments(cls: type, items: list[str], source: str, what: str = "parameter"):
    """`params_from_dict` of command-line `NAME=VALUE` strings."""
    values = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise InputError(source, item, "expected NAME=VALUE")
        values[name.strip()] = value
    return params_from_dict(cls, values, source, what)


def check_fields(obj, source: str) -> None:
    """Every field of dataclass instance `obj` against its annotation: annotated-types bounds and `OneOf`
    choices. None passes (a field that may be None leaves the choice to the code); unannotated fields are not
    checked. InputError(source, field name, problem) at the first field that fails."""
    hints = typing.get_type_hints(type(obj), include_extras=True)
    for f in dataclasses.fields(obj):
        hint, value = hints[f.name], getattr(obj, f.name)
        if value is None or typing.get_origin(hint) is not Annotated:
            continue
        extras = typing.get_args(hint)[1:]
        for choice in (e for e in extras if isinstance(e, OneOf)):
            if value not in choice.choices:
                raise InputError(source, f.name, choice.problem(value))
        bounds = [e for e in extras if isinstance(e, at.BaseMetadata)]
        if not all(_satisfies(value, c) for c in bounds):
            raise InputError(source, f.name, f"must be {_range_text(bounds)}, got {value!r}")
