"""The value types of every config table, and the base of a controller's gains table.

Stated once here (below every layer that reads a config) so that a law declared outside qjax
validates its gains with the same rules and the same one-line errors as the built-in laws.
"""

from __future__ import annotations

import difflib
import math
import types
import typing
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator


def _not_nan(x: float) -> float:
    if math.isnan(x):
        raise ValueError("Input should be a number, not NaN")
    return x


Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Positive = Annotated[float, Field(strict=True, gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(strict=True, ge=0, allow_inf_nan=False)]
PositiveOrInf = Annotated[float, Field(strict=True, gt=0), AfterValidator(_not_nan)]
# an angle in degrees, within one turn either way (1e30 deg, finite, was simulated as non-finite:
# no float holds its fraction of a turn)
Degrees = Annotated[float, Field(strict=True, ge=-360, le=360, allow_inf_nan=False)]
Vec2 = tuple[Finite, Finite]
Vec3 = tuple[Finite, Finite, Finite]
PosVec3 = tuple[Positive, Positive, Positive]
NonNegVec3 = tuple[NonNegative, NonNegative, NonNegative]
StrictInt = Annotated[int, Field(strict=True)]
# a seed, and a draw's sample index: the two uint32 words of a rollout's noise key (a sweep's
# seed of 2**32 passed its check, then overflowed that word while the batch was built)
Word32 = Annotated[int, Field(strict=True, ge=0, lt=2**32)]


class Section(BaseModel):
    """A config table: values are frozen, and an unknown key is refused naming the allowed ones
    (pydantic's own refusal, "Extra inputs are not permitted", names none, and comes after a
    "Field required" of the key that was misspelt)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    UNKNOWN: typing.ClassVar[str] = "unknown key"

    @model_validator(mode="before")
    @classmethod
    def _own_keys(cls, data):
        if isinstance(data, dict):
            unknown = [k for k in data if k not in cls.model_fields]
            if unknown:
                close = difflib.get_close_matches(str(unknown[0]), cls.model_fields, 1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                raise ValueError(f"{unknown[0]}: {cls.UNKNOWN}{hint}; allowed: {', '.join(cls.model_fields)}")
        return data


def repeated(values) -> list[str]:
    """The values listed more than once (a list of cases, controllers or methods, each of
    which runs once), sorted, as text."""
    values = list(values or ())
    return sorted({str(v) for v in values if values.count(v) > 1})


def refuse_unused(model: BaseModel, rules: dict) -> None:
    """In a model validator: refuse a field set other than its default that its partner leaves
    without effect. ``rules``: field -> (whether it is without effect, why, naming the partner)."""
    for key, (inert, why) in rules.items():
        if inert and getattr(model, key) != type(model).model_fields[key].default:
            raise ValueError(f"{key}: has no effect: {why}")


def gain(default: Any, unit: str, *, tunable: bool = True, doc: str = "") -> Any:
    """A gain's declaration in a :class:`GainTable`: its default, unit and whether ``qjax tune``
    may change it (its bounds come from the field's type, e.g. ``Positive | PosVec3``)."""
    return Field(default, description=doc or None, json_schema_extra={"unit": unit, "tunable": tunable})


class GainTable(Section):
    """A controller's gains table (``[pid]``, ``[geometric]``, a plug-in's own table): a key
    that is not one of its gains is named as such, with the allowed ones.

    ``leaves()`` gives the params leaves of the table: by default each gain under its own name,
    a per-axis gain (a scalar or three values) broadcast to three. A table whose config values
    are not numbers (a choice) overrides it."""

    UNKNOWN: typing.ClassVar[str] = "not a gain of this controller"

    def leaves(self) -> dict:
        return {name: getattr(self, name) for name in type(self).model_fields}

    @classmethod
    def describe(cls) -> list[dict]:
        """Each gain's name, unit, default, bounds and whether it is tunable (for docs and the CLI)."""
        out = []
        for name, info in cls.model_fields.items():
            extra = info.json_schema_extra or {}
            out.append({"name": name, "unit": extra.get("unit", ""), "default": info.default, "tunable": bool(extra.get("tunable", False)),
                        "bounds": field_bounds(info), "doc": info.description or ""})  # fmt: skip
        return out


def annotation_bounds(annotation) -> dict:
    """``{"gt"|"ge"|"lt"|"le": value}`` that every number of an annotation must meet (the bounds
    shared by all its members: ``Positive | PosVec3`` gives gt 0)."""
    found = []

    def walk(a, acc):
        if typing.get_origin(a) is Annotated:
            acc = dict(acc)
            for m in a.__metadata__:
                for meta in getattr(m, "metadata", [m]):
                    for k in ("gt", "ge", "lt", "le"):
                        if getattr(meta, k, None) is not None:
                            acc[k] = getattr(meta, k)
            walk(typing.get_args(a)[0], acc)
        elif typing.get_origin(a) in (typing.Union, types.UnionType, tuple, list):
            for x in typing.get_args(a):
                if x is not type(None) and x is not Ellipsis:
                    walk(x, acc)
        elif a in (float, int):
            found.append(acc)

    walk(annotation, {})
    if not found:
        return {}
    return {k: v for k, v in found[0].items() if all(f.get(k) == v for f in found)}


def field_bounds(info) -> dict:
    """The bounds of a pydantic field: its annotation's, and a top-level ``Annotated``'s (which
    pydantic keeps in ``info.metadata``)."""
    top = {k: getattr(m, k) for m in info.metadata for k in ("gt", "ge", "lt", "le") if getattr(m, k, None) is not None}
    return {**annotation_bounds(info.annotation), **top}
