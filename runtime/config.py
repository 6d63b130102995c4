"""The one loader from a TOML table to a typed config dataclass, for every process and tool.

Each config is a frozen dataclass whose fields all have defaults and type hints; `load_config(cls, table,
"planner")` checks the table against those hints and builds it. It refuses, with a ValueError that names
the key (`planner.ik.max_iters: expected an integer, got 'x'`):
- keys the dataclass does not have,
- values of the wrong type (a string for a number, a float for an integer, a bool for a number),
- numbers that are not finite (nan and inf are never a sensible setting),
- lists of the wrong length for fixed-size tuples.
It converts lists to tuples, integers to floats where a float is asked for, strings to Paths, and builds
nested dataclass fields (sub-tables such as `[planner.ik]`) the same way. Range checks belong to each
dataclass's `__post_init__`, whose ValueError gets the table's name in front.

Pure: no I/O, no Zenoh; the services' config modules import it.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def load_config(cls: type[T], table: Any, where: str) -> T:
    """Build dataclass `cls` from the TOML table `table` (its keys a subset of the fields), named `where`
    in errors."""
    if not isinstance(table, Mapping):
        raise ValueError(f"[{where}] must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - fields)
    if unknown:
        raise ValueError(f"{', '.join(f'{where}.{k}' for k in unknown)}: unknown key(s); known: {sorted(fields)}")
    kwargs = {key: _convert(hints[key], value, f"{where}.{key}") for key, value in table.items()}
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
