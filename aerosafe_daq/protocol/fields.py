"""Field types shared by the protocol, testbed and device-profile models.

Each type reads what a person writes in YAML (``"15 min"``, ``[1, 2]``, ``N``, ``off``) into a
typed value with one clear error message when it cannot.
"""

from __future__ import annotations

import difflib
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    PlainSerializer,
    PlainValidator,
    ValidationInfo,
    model_validator,
)

from .. import units

ORIENTATIONS = ("N", "E", "S", "W")
_ORIENTATION_NAMES = {"n": "N", "north": "N", "e": "E", "east": "E",
                      "s": "S", "south": "S", "w": "W", "west": "W"}


class Model(BaseModel):
    """Base of every YAML-facing model: unknown keys are errors, with a "did you mean"."""

    model_config = ConfigDict(extra="forbid", validate_default=True)

    @model_validator(mode="before")
    @classmethod
    def _note_unknown_keys(cls, data: Any, info: ValidationInfo) -> Any:
        # pydantic reports an unknown key as "extra_forbidden" without saying what was allowed;
        # remember the close matches here so the error formatter can suggest one.
        notes = info.context.get("suggestions") if isinstance(info.context, dict) else None
        if notes is not None and isinstance(data, dict):
            allowed = list(cls.model_fields)
            for key in data:
                if isinstance(key, str) and key not in cls.model_fields:
                    close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
                    notes[(id(data), key)] = (close[0] if close else None, allowed)
        return data


def _unit_type(kind: str, *, positive: bool = False) -> Any:
    def read(value: Any) -> float:
        number = units.parse(value, kind)
        if positive and number <= 0:
            raise ValueError(f"{value!r} must be more than zero")
        return number

    return Annotated[float, PlainValidator(read)]


Duration = _unit_type("duration")
PositiveDuration = _unit_type("duration", positive=True)
Flow = _unit_type("flow")
Volume = _unit_type("volume", positive=True)
Concentration = _unit_type("concentration")
Speed = _unit_type("speed", positive=True)
Rate = _unit_type("rate")


def _read_int(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{what} must be a whole number, got {value!r}")
    return value


def read_cell(value: Any) -> tuple[int, int]:
    """``[row, col]`` -> ``(row, col)``; anything else is an error saying what a cell is."""
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"a cell is written [row, col], got {value!r}")
    row, col = (_read_int(v, "a cell's row and column") for v in value)
    return (row, col)


def _read_cell_or(*words: str):
    def read(value: Any) -> tuple[int, int] | str:
        if isinstance(value, str) and value in words:
            return value
        try:
            return read_cell(value)
        except ValueError as exc:
            if words:
                raise ValueError(f"{exc}, or one of: {', '.join(words)}") from None
            raise

    return read


def _serialize_cell(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


Cell = Annotated[tuple[int, int], PlainValidator(read_cell), PlainSerializer(_serialize_cell)]
CellOrAll = Annotated[
    tuple[int, int] | Literal["all"],
    PlainValidator(_read_cell_or("all")), PlainSerializer(_serialize_cell),
]
PurifierCell = Annotated[
    tuple[int, int] | Literal["policy", "all"],
    PlainValidator(_read_cell_or("policy", "all")), PlainSerializer(_serialize_cell),
]


def read_orientation(value: Any) -> str:
    """``N``/``E``/``S``/``W`` (or the full word, any case) -> the letter."""
    if isinstance(value, str) and value.strip().lower() in _ORIENTATION_NAMES:
        return _ORIENTATION_NAMES[value.strip().lower()]
    raise ValueError(f"orientation {value!r} is not one of N, E, S, W")


Orientation = Annotated[str, PlainValidator(read_orientation)]


def _read_power(value: Any) -> str:
    if value is True or (isinstance(value, str) and value.lower() == "on"):
        return "on"
    if value is False or (isinstance(value, str) and value.lower() == "off"):
        return "off"
    raise ValueError(f"power is 'on' or 'off', got {value!r}")


Power = Annotated[Literal["on", "off"], PlainValidator(_read_power)]


def _as_list(value: Any) -> Any:
    return value if isinstance(value, list) else [value]


def _as_cell_list(value: Any) -> Any:
    # [1, 2] is one cell; [[1, 2], [0, 0]] is a list of cells; "all" stands alone.
    if isinstance(value, list) and len(value) == 2 and all(
            isinstance(v, int) and not isinstance(v, bool) for v in value):
        return [value]
    return _as_list(value)


def _as_orientation_list(value: Any) -> Any:
    if value == "all":
        return list(ORIENTATIONS)
    return _as_list(value)


def factor(item: Any) -> Any:
    """A sweep factor: one value or a list of values of ``item``, always read as a list."""
    return Annotated[list[item], BeforeValidator(_as_list)]


CellFactor = Annotated[list[CellOrAll], BeforeValidator(_as_cell_list)]
OrientationFactor = Annotated[list[Orientation], BeforeValidator(_as_orientation_list)]
