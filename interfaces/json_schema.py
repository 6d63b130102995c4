"""JSON Schema (draft 2020-12) of every message, generated from the codec's field specs.

Recordings of the bus (tt/recording.py) name each MCAP channel's schema with the message type and carry
this schema (`encoding = "jsonschema"`), so that a tool that has never seen this repository (a viewer,
a script in another language) knows the fields, their kinds, limits, units and frames. It describes
the msgpack map *after* unpacking, as `interfaces.codec` checks it:

- `v` and `type` are constants; every field is required (optional ones may be null); no other keys.
- An `int` is an integer within its bounds, a `float` a number (the codec also refuses NaN and inf,
  which JSON cannot spell), `name` a string matching `NAME_RE`, a `str` limit is given in characters
  (the codec counts UTF-8 bytes, which is stricter), a `float[r x c]` nested arrays of fixed lengths.
- `bytes` travel as msgpack bin; in JSON they are a base64 string (`contentEncoding`), as in Foxglove's
  JSON Schema convention.
- The unit and frame of each field are in its `description` ("[m] (W) ball centre position").

`python -m interfaces.json_schema ArmState` prints one schema.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from interfaces.codec import INT64_MAX, NAME_RE, FieldSpec, Message, Struct
from interfaces.messages import MESSAGES

DIALECT = "https://json-schema.org/draft/2020-12/schema"
NAME_PATTERN = f"^{NAME_RE.pattern}$"


def _describe(f: FieldSpec) -> str:
    unit = f" [{f.unit}]" if f.unit else ""
    frame = f" ({f.frame})" if f.frame else ""
    return f"{unit}{frame} {f.doc}".strip()


def _number(kind: str, lo: float | None, hi: float | None) -> dict[str, Any]:
    if kind == "int":
        return {"type": "integer", "minimum": 0 if lo is None else lo, "maximum": INT64_MAX if hi is None else hi}
    out: dict[str, Any] = {"type": "number"}
    if lo is not None:
        out["minimum"] = lo
    if hi is not None:
        out["maximum"] = hi
    return out


def _array(shape: tuple[int, ...]) -> dict[str, Any]:
    if not shape:
        return {"type": "number"}
    return {"type": "array", "items": _array(shape[1:]), "minItems": shape[0], "maxItems": shape[0]}


def field_schema(f: FieldSpec) -> dict[str, Any]:
    """The schema of one field's wire value."""
    match f.kind:
        case "int" | "float":
            out = _number(f.kind, f.lo, f.hi)
        case "bool":
            out = {"type": "boolean"}
        case "str":
            out = {"type": "string", "maxLength": f.max_len}
            if f.choices:
                out["enum"] = list(f.choices)
        case "name":
            out = {"type": "string", "pattern": NAME_PATTERN}
        case "bytes":
            out = {"type": "string", "contentEncoding": "base64"}
        case "array":
            out = _array(f.shape)
        case "map":
            out = {"type": "object", "propertyNames": {"pattern": NAME_PATTERN}, "maxProperties": f.max_len,
                   "additionalProperties": _number(f.item, f.lo, f.hi)}
        case "list":
            out = {"type": "array", "items": struct_schema(f.item), "minItems": f.min_len, "maxItems": f.max_len}
        case _:
            raise AssertionError(f"unknown kind {f.kind}")
    if f.optional:
        out = {"anyOf": [out, {"type": "null"}]}
    return {"description": _describe(f), **out}


def struct_schema(cls: type[Struct]) -> dict[str, Any]:
    """The schema of a Struct's map: exactly its fields."""
    return {"title": cls.__name__, "description": " ".join((cls.__doc__ or "").split()), "type": "object",
            "properties": {f.name: field_schema(f) for f in cls.FIELDS},
            "required": [f.name for f in cls.FIELDS], "additionalProperties": False}


def message_schema(cls: type[Message]) -> dict[str, Any]:
    """The schema of a message's payload, `v` and `type` included."""
    inner = struct_schema(cls)
    properties = {"v": {"description": "schema version of this message type", "const": cls.VERSION},
                  "type": {"description": "the message type", "const": cls.TYPE}, **inner["properties"]}
    return {"$schema": DIALECT, **inner, "properties": properties, "required": ["v", "type", *inner["required"]]}


def schema_bytes(cls: type[Message]) -> bytes:
    """`message_schema` as compact UTF-8 JSON, the same bytes for the same specs (an MCAP schema's data)."""
    return json.dumps(message_schema(cls), separators=(",", ":"), sort_keys=True).encode()


def main(argv: list[str]) -> int:
    by_name = {cls.TYPE: cls for cls in MESSAGES}
    if len(argv) != 1 or argv[0] not in by_name:
        sys.stderr.write(f"usage: python -m interfaces.json_schema TYPE (one of {', '.join(by_name)})\n")
        return 2
    print(json.dumps(message_schema(by_name[argv[0]]), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
