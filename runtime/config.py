"""The one loader from a TOML table to a typed config dataclass, for every process and tool.

Each config is a frozen dataclass whose fields all have defaults and type hints; `load_config(cls, table,
"planner")` checks the table against those hints and builds it. It refuses, with a ValueError that names
the key (`planner.ik.max_iters: expected an integer, got 'x'`):
- keys the dataclass does not have,
- values of the wrong type (a string for a number, a float for an integer, a bool for a number),
- numbers that are not finite (nan and inf are never a sensible setting),
- lists of the wrong length for fixed-size tuples,
- values outside a field's declared range (`sim_bridge.camera_width = 0: must be >= 16`).
It converts lists to tuples, integers to floats where a float is asked for, strings to Paths, and builds
nested dataclass fields (sub-tables such as `[planner.ik]`) the same way.

Ranges: one mechanism for every config. A field declares its range in its metadata,
`camera_width: int = field(default=640, metadata=bounds(ge=16, le=8192))`, and the loader checks it (every
element, for a tuple); a dataclass whose fields are declared elsewhere checks the same `Range`s from its
`__post_init__` with `check_ranges(self, "sim_bridge", camera_width=Range(ge=16))`. Checks that relate
fields belong to `__post_init__` too; its ValueError gets the table's name in front.

Pure: no I/O, no Zenoh; the services' config modules import it.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Range:
    """The values a number may take: bounds that are None do not apply. NaN is outside every range."""

    ge: float | None = None  #: value >= ge
    gt: float | None = None  #: value > gt
    le: float | None = None  #: value <= le
    lt: float | None = None  #: value < lt
    zero_ok: bool = False  #: 0 is allowed besides the range (0 meaning "off")

    def problem(self, value: float) -> str | None:
        """Why `value` is outside the range, or None when it is inside."""
        if self.zero_ok and value == 0:
            return None
        if isinstance(value, float) and math.isnan(value):
            return "must be a number, not nan"
        tests = (("ge", lambda b: value >= b, ">="), ("gt", lambda b: value > b, ">"),
                 ("le", lambda b: value <= b, "<="), ("lt", lambda b: value < b, "<"))
        for attr, inside, sign in tests:
            bound = getattr(self, attr)
            if bound is not None and not inside(bound):
                return f"must be {sign} {bound:g}" + (" or 0 (off)" if self.zero_ok else "")
        return None


def bounds(ge: float | None = None, gt: float | None = None, le: float | None = None, lt: float | None = None,
           zero_ok: bool = False) -> dict[str, Range]:
    """Field metadata declaring a range: `field(default=..., metadata=bounds(gt=0))`."""
    return {"range": Range(ge=ge, gt=gt, le=le, lt=lt, zero_ok=zero_ok)}


def _range_problem(rng: Range, value: Any, name: str) -> str | None:
    """The first element of `value` (a number or a tuple of them) outside `rng`, as an error message."""
    if isinstance(value, tuple):
        for i, v in enumerate(value):
            problem = _range_problem(rng, v, f"{name}[{i}]")
            if problem:
                return problem
        return None
    if value is None or isinstance(value, bool) or not isinstance(value, int | float):
        return None
    problem = rng.problem(value)
    return f"{name} = {value!r}: {problem}" if problem else None


def check_ranges(obj: Any, where: str, **ranges: Range) -> None:
    """From a `__post_init__`: raise ValueError naming `where.field` for the first field outside its Range."""
    for name, rng in ranges.items():
        problem = _range_problem(rng, getattr(obj, name), f"{where}.{name}")
        if problem:
            raise ValueError(problem)


def load_config(cls: type[T], table: Any, where: str) -> T:
    """Build dataclass `cls` from the TOML table `table` (its keys a subset of the fields), named `where`
    in errors."""
    if not isinstance(table, Mapping):
        raise ValueError(f"[{where}] must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    declared = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(declared))
    if unknown:
        raise ValueError(f"{', '.join(f'{where}.{k}' for k in unknown)}: unknown key(s); known: {sorted(declared)}")
    kwargs = {key: _convert(hints[key], value, f"{where}.{key}") for key, value in table.items()}
    for key, value in kwargs.items():
        rng = declared[key].metadata.get("range")
        problem = _range_problem(rng, value, f"{where}.{key}") if rng is not None else None
        if problem:
            raise ValueError(problem)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from exc


def _convert(hint: Any, value: Any, name: str) -> Any:
    """Check one TOML value against a field's type hint and convert it."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        errors = []
        for option in options:
            try:
                return _convert(option, value, name)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0])
    if dataclasses.is_dataclass(hint):
        return load_config(hint, value, name)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{name}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{name}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{name}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{name}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
            raise ValueError(f"{name}: expected a table of name = value, got {value!r}")
        args = typing.get_args(hint)
        convert = (lambda v, k: _convert(args[1], v, f"{name}.{k}")) if len(args) == 2 else (lambda v, _k: v)
        return {k: convert(v, k) for k, v in value.items()}
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{name}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{name}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{name}: must be finite, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{name}: expected a string, got {value!r}")
        return value
    if hint is Path:
        if not isinstance(value, str | Path):
            raise ValueError(f"{name}: expected a path, got {value!r}")
        return Path(value)
    raise TypeError(f"{name}: the loader has no rule for fields of type {hint!r}")  # a field type we do not use
