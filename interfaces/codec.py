"""Field specs, validation and the msgpack codec: the rules every message on the bus follows.

A message is a frozen dataclass whose fields are declared with `spec(...)` (kind, shape, unit, frame,
doc). The same specs drive validation on construction, encoding, decoding and the generated docs, so
the contract is written down once.

Wire format: a msgpack map ``{"v": VERSION, "type": TYPE, "stamp_ns": int, <field>: <value>, ...}``.
Arrays are nested lists of float64 (row-major), images are msgpack bin, optional values are nil.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import re
import sys
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Self, TypeVar

import msgpack
import numpy as np

INT64_MAX = 2**63 - 1
NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""Camera and service names: they become Zenoh key chunks, so no '/', '*', '$' or '?'."""

Kind = Literal["int", "float", "bool", "str", "name", "bytes", "array", "map", "list"]

#: Map keys already found to be names (counter names, camera names: a few dozen in practice), so that a
#: map's keys are not matched against NAME_RE on every decode; bounded against a flood of new ones.
_GOOD_NAMES: set[str] = set()
_GOOD_NAMES_KEPT = 4096
#: The element types that an array field accepts from the wire without a per-element check (bool is not one).
_PLAIN_NUMBERS = frozenset((float, int))
_FLOATS = frozenset((float,))
_F64 = np.dtype(np.float64)

_WIRE_NAMES = {dict: "map", list: "list", tuple: "list", str: "str", bytes: "bytes", int: "int",
               float: "float", bool: "bool", type(None): "nil"}


class DecodeError(ValueError):
    """A payload that is not a valid message. `reason` names the field and what is wrong with it."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class FieldError(ValueError):
    """A field value that breaks its spec. Raised on construction; decoding turns it into DecodeError."""

    def __init__(self, path: str, what: str) -> None:
        super().__init__(f"{path}: {what}")
        self.path = path
        self.what = what


def _tn(value: object) -> str:
    """Type name of a value in msgpack terms, for error reasons (never the value: it may be huge)."""
    return _WIRE_NAMES.get(type(value), type(value).__name__)


def _short(value: object) -> str:
    """A short repr for error reasons; containers only by type and size (their repr may nest without end)."""
    if isinstance(value, dict | list | tuple | set):
        return f"a {_tn(value)} of {len(value)}"
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"an integer of {value.bit_length()} bits"
    try:
        text = repr(value)
    except Exception:  # a repr that fails is not worth an error of its own
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 40 else text[:37] + "..."


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)


@dataclass(frozen=True)
class FieldSpec:
    """What one field is: its kind and limits (checked), its unit, frame and meaning (documented).

    kind: int (bounded, default [0, 2^63-1]), float (finite), bool, str (UTF-8, max_len bytes, optional
    choices), name (NAME_RE), bytes (max_len), array (float64 of fixed shape), map (name -> `item`
    kind, at most max_len entries), list (of the Struct class `item`, min_len..max_len entries).
    lo, hi: inclusive bounds of an int or float, or of a map's values. unit, frame, doc: for people and
    for the generated docs; `name` is filled in from the dataclass field.
    """

    kind: Kind
    doc: str
    unit: str = ""
    frame: str = ""
    shape: tuple[int, ...] = ()
    optional: bool = False
    choices: tuple[str, ...] = ()
    max_len: int = 64
    min_len: int = 0
    lo: float | None = None
    hi: float | None = None
    item: Any = None
    name: str = ""

    def coerce(self, value: Any) -> Any:
        """Check `value` against the spec and return it in canonical form (int, float, read-only array)."""
        path = self.name
        if value is None:
            if self.optional:
                return None
            raise FieldError(path, "is nil, but the field is required")
        match self.kind:
            case "int":
                return _int(value, path, self.lo, self.hi)
            case "float":
                return _float(value, path, self.lo, self.hi)
            case "bool":
                if not isinstance(value, bool | np.bool_):
                    raise FieldError(path, f"expected a bool, got {_tn(value)}")
                return bool(value)
            case "str" | "name":
                return self._str(value, path)
            case "bytes":
                if isinstance(value, bytearray | memoryview):
                    value = bytes(value)
                if not isinstance(value, bytes):
                    raise FieldError(path, f"expected bytes (msgpack bin), got {_tn(value)}")
                if len(value) > self.max_len:
                    raise FieldError(path, f"{len(value)} bytes, more than the limit of {self.max_len}")
                return value
            case "array":
                return _array(value, self.shape, path)
            case "map":
                return self._map(value, path)
            case "list":
                if not isinstance(value, list | tuple):
                    raise FieldError(path, f"expected a list, got {_tn(value)}")
                self._check_len(len(value), path)
                for i, item in enumerate(value):
                    if not isinstance(item, self.item):
                        raise FieldError(f"{path}[{i}]", f"expected {self.item.__name__}, got {_tn(item)}")
                return tuple(value)
        raise AssertionError(f"unknown kind {self.kind}")

    def _str(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise FieldError(path, f"expected a str, got {_tn(value)}")
        if self.kind == "name":
            if not NAME_RE.fullmatch(value):
                raise FieldError(path, f"{_short(value)} is not a name (1-64 of A-Z a-z 0-9 _ -)")
            return value
        try:
            n = len(value.encode("utf-8"))
        except UnicodeEncodeError:
            raise FieldError(path, "is not valid UTF-8") from None
        if n > self.max_len:
            raise FieldError(path, f"{n} bytes of UTF-8, more than the limit of {self.max_len}")
        if self.choices and value not in self.choices:
            raise FieldError(path, f"{_short(value)} is not one of {', '.join(self.choices)}")
        return value

    def _map(self, value: Any, path: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise FieldError(path, f"expected a map, got {_tn(value)}")
        self._check_len(len(value), path)
        out: dict[str, Any] = {}
        ints = self.item == "int"
        check = _int if ints else _float
        big = INT64_MAX if ints else sys.float_info.max  # finite: inf and NaN never pass the bounds below
        lo = (0 if ints else -big) if self.lo is None else self.lo
        hi = big if self.hi is None else self.hi
        plain = int if ints else float
        for key, item in value.items():
            if key not in _GOOD_NAMES:
                if not isinstance(key, str) or not NAME_RE.fullmatch(key):
                    raise FieldError(path, f"key {_short(key)} is not a name (1-64 of A-Z a-z 0-9 _ -)")
                if len(_GOOD_NAMES) < _GOOD_NAMES_KEPT:
                    _GOOD_NAMES.add(key)
            if type(item) is plain and lo <= item <= hi:  # the common case; a float here is finite by the bounds
                out[key] = item
            else:  # everything else, and every error, as before (the path is built only here)
                out[key] = check(item, f"{path}[{key!r}]", self.lo, self.hi)
        return out

    def _check_len(self, n: int, path: str) -> None:
        if not self.min_len <= n <= self.max_len:
            raise FieldError(path, f"{n} entries, expected {self.min_len} to {self.max_len}")

    def to_wire(self, value: Any) -> Any:
        """The msgpack-ready form of a coerced value."""
        if value is None:
            return None
        if self.kind == "array":
            return value.tolist()
        if self.kind == "list":
            return [item.to_wire() for item in value]
        if self.kind == "map":
            return dict(value)
        return value

    def from_wire(self, raw: Any) -> Any:
        """Turn nested maps into Structs; every other kind is checked by `coerce` on construction."""
        if self.kind != "list" or not isinstance(raw, list):
            return raw
        self._check_len(len(raw), self.name)
        items = []
        for i, item in enumerate(raw):
            if not isinstance(item, dict):
                raise FieldError(f"{self.name}[{i}]", f"expected a map, got {_tn(item)}")
            try:
                items.append(self.item.from_wire(item))
            except FieldError as e:
                raise FieldError(f"{self.name}[{i}].{e.path}", e.what) from None
        return items


def _int(value: Any, path: str, lo: float | None, hi: float | None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise FieldError(path, f"expected an integer, got {_tn(value)}")
    value = int(value)
    lo = 0 if lo is None else lo
    hi = INT64_MAX if hi is None else hi
    if not lo <= value <= hi:
        raise FieldError(path, f"{_short(value)} is outside [{lo}, {hi}]")
    return value


def _float(value: Any, path: str, lo: float | None, hi: float | None) -> float:
    if not _is_number(value):
        raise FieldError(path, f"expected a number, got {_tn(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise FieldError(path, "number too large for a float64") from None
    if not math.isfinite(x):
        raise FieldError(path, f"not finite ({x})")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise FieldError(path, f"{x} is outside [{lo}, {hi}]")
    return x


def _check_nested(value: Any, shape: tuple[int, ...], path: str, top: bool = True) -> None:
    """Strict structure check for nested lists: numpy would happily turn '1.5' or True into a float."""
    if not shape:
        if not _is_number(value):
            raise FieldError(path, f"expected a number, got {_tn(value)}")
        return
    of_shape = f" (shape {shape})" if top and len(shape) > 1 else ""
    if not isinstance(value, list | tuple):
        raise FieldError(path, f"expected a list of {shape[0]}{of_shape}, got {_tn(value)}")
    if len(value) != shape[0]:
        raise FieldError(path, f"expected {shape[0]} entries{of_shape}, got {len(value)}")
    if len(shape) == 1 and _PLAIN_NUMBERS.issuperset(map(type, value)):
        return  # the common case, what msgpack gives: no per-element calls
    for i, item in enumerate(value):
        _check_nested(item, shape[1:], f"{path}[{i}]", top=False)


def _sum_is_finite(values: list[Any]) -> bool:
    """A cheap test that a flat list of floats holds no NaN or inf: a NaN or inf makes the sum NaN or inf.
    False also when finite values overflow the sum (1e308 + 1e308); the caller then checks exactly."""
    try:
        return math.isfinite(sum(values))
    except (OverflowError, TypeError):  # ints too large for a float: numpy's conversion decides
        return False


def _array(value: Any, shape: tuple[int, ...], path: str) -> np.ndarray:
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise FieldError(path, f"expected numbers, got an array of {value.dtype}")
        if value.shape != shape:
            raise FieldError(path, f"expected shape {shape}, got {value.shape}")
        arr = value.astype(np.float64)  # a copy: the message must not change when the caller's array does
        finite = _sum_is_finite(arr.tolist() if arr.ndim == 1 else arr.ravel().tolist())  # ~5x cheaper than
        # np.isfinite for a few numbers
    else:
        if len(shape) == 1 and type(value) is list and len(value) == shape[0] and _FLOATS.issuperset(map(type, value)):
            finite = _sum_is_finite(value)  # the wire's common case: what _check_nested accepts, at C speed
        else:
            _check_nested(value, shape, path)
            finite = False
        try:
            arr = np.array(value, dtype=np.float64)
        except (OverflowError, ValueError, TypeError):
            raise FieldError(path, "numbers out of float64 range") from None
    if not finite and not np.isfinite(arr).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise FieldError(path + "".join(f"[{i}]" for i in index), f"not finite ({arr[index]})")
    arr.setflags(write=False)
    return arr


def spec(kind: Kind, doc: str, *, default: Any = dataclasses.MISSING, **limits: Any) -> Any:
    """Declare a message field: `x: np.ndarray = spec("array", "ball position", unit="m", shape=(3,))`.

    `default` (immutable values only) lets Python code build the message without the field; on the wire
    every field is still required."""
    return dataclasses.field(default=default, repr=kind != "bytes", metadata={"spec": FieldSpec(kind, doc, **limits)})


class Struct:
    """A frozen group of spec'd fields, validated on construction. Messages and nested items are Structs."""

    FIELDS: ClassVar[tuple[FieldSpec, ...]] = ()
    _NAMES: ClassVar[frozenset[str]] = frozenset()  #: the names of FIELDS (schema sets both)

    def __post_init__(self) -> None:
        values = self.__dict__  # frozen: the fields are written in place (what object.__setattr__ does)
        for f in self.FIELDS:
            values[f.name] = f.coerce(values[f.name])
        self._check()

    def _check(self) -> None:
        """Rules across fields (a frame's size, a trajectory's continuity); raise FieldError."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_equal(getattr(self, f.name), getattr(other, f.name)) for f in self.FIELDS)

    def to_wire(self) -> dict[str, Any]:
        values = self.__dict__
        return {f.name: f.to_wire(values[f.name]) for f in self.FIELDS}

    @classmethod
    def from_wire(cls, raw: dict[Any, Any]) -> Self:
        """Build from a decoded msgpack map; exactly the declared fields must be present.

        Each field is checked as on construction (`coerce`, in field order, then `_check`), without the
        dataclass __init__ and its keyword dict: the same message, the same errors, less work per decode."""
        if raw.keys() != cls._NAMES:
            for f in cls.FIELDS:
                if f.name not in raw:
                    raise FieldError(f.name, "missing")
            for key in raw:
                if key not in cls._NAMES:
                    raise FieldError(key if isinstance(key, str) else _short(key), "unknown field")
        obj = cls.__new__(cls)
        values = obj.__dict__
        for f in cls.FIELDS:
            values[f.name] = f.coerce(f.from_wire(raw[f.name]))
        obj._check()
        return obj


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    return a == b


class Message(Struct):
    """A top-level message: a Struct whose first field is stamp_ns, with a type name and a version."""

    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 4096
    """Largest payload accepted; checked before unpacking so a huge payload costs nothing."""


S = TypeVar("S", bound=type[Struct])
M = TypeVar("M", bound=Message)


def schema(cls: S) -> S:
    """Class decorator: make `cls` a frozen dataclass and collect its field specs into `cls.FIELDS`."""
    cls = dataclass(frozen=True, eq=False)(cls)
    specs = []
    for f in dataclasses.fields(cls):
        if "spec" not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name}: declare the field with spec(...)")
        specs.append(dataclasses.replace(f.metadata["spec"], name=f.name))
    cls.FIELDS = tuple(specs)
    cls._NAMES = frozenset(f.name for f in specs)
    if issubclass(cls, Message):
        if specs[0].name != "stamp_ns":
            raise TypeError(f"{cls.__name__}: the first field must be stamp_ns")
        if {"v", "type"} & {f.name for f in specs}:
            raise TypeError(f"{cls.__name__}: 'v' and 'type' are reserved")
        cls.TYPE = cls.__name__
    return cls


def encode(msg: Message) -> bytes:
    """The msgpack payload of `msg` (already valid: it was checked when it was built)."""
    wire: dict[str, Any] = {"v": msg.VERSION, "type": msg.TYPE}
    values = msg.__dict__
    for f in msg.FIELDS:  # what FieldSpec.to_wire does, inline: maps go out as they are (msgpack copies)
        value = values[f.name]
        if type(value) is np.ndarray:
            value = value.tolist()
        elif f.kind == "list" and value is not None:
            value = [item.to_wire() for item in value]
        wire[f.name] = value
    payload = msgpack.packb(wire, use_bin_type=True)
    if len(payload) > msg.MAX_BYTES:
        raise ValueError(f"{msg.TYPE}: {len(payload)} bytes encoded, more than MAX_BYTES = {msg.MAX_BYTES}")
    return payload


_MISSING = object()


def decode_as(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
    """Decode and validate a payload of a known message type; any problem raises DecodeError, and nothing else
    (deep nesting, huge integers, wrong types, NaN, truncated msgpack: tests/unit/test_codec_fuzz.py)."""
    try:
        return _decode_as(cls, payload)
    except DecodeError:
        raise
    except Exception as e:  # noqa: BLE001 -- untrusted input: whatever breaks (a RecursionError, ...) is a bad payload
        raise DecodeError(f"{cls.TYPE}: payload: not a valid {cls.TYPE} ({type(e).__name__})") from None


def _decode_as(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
    name = cls.TYPE
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError(f"{name}: payload: expected bytes, got {_tn(payload)}")
    size = memoryview(payload).nbytes
    if size > cls.MAX_BYTES:
        raise DecodeError(f"{name}: payload: {size} bytes, more than the limit of {cls.MAX_BYTES}")
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # the C unpacker raises a zoo of types; all of them mean "not msgpack"
        raise DecodeError(f"{name}: payload: not valid msgpack ({type(e).__name__}: {str(e)[:60]})") from None
    if not isinstance(raw, dict):
        raise DecodeError(f"{name}: payload: expected a msgpack map, got {_tn(raw)}")
    type_name = raw.pop("type", _MISSING)
    if type_name is _MISSING:
        raise DecodeError(f"{name}.type: missing")
    if type_name != name:
        raise DecodeError(f"{name}.type: expected {name!r}, got {_short(type_name)}")
    version = raw.pop("v", _MISSING)
    if version is _MISSING:
        raise DecodeError(f"{name}.v: missing")
    if isinstance(version, bool) or not isinstance(version, int):
        raise DecodeError(f"{name}.v: expected an integer schema version, got {_tn(version)}")
    if version != cls.VERSION:
        raise DecodeError(f"{name}.v: schema version {_short(version)} is not supported "
                          f"(expected {cls.VERSION})")
    try:
        return cls.from_wire(raw)
    except FieldError as e:
        raise DecodeError(f"{name}.{e.path}: {e.what}") from None


class FlatCodec:
    """Encode and decode one flat message type (int, bool and 1-D array fields, no rules across fields) with
    the least Python work per message, for the driver's 500 Hz traffic (ArmState in, JointTorque and WamState
    out): in the common case no Message object, no numpy array, no per-field dispatch and one msgpack call.

    The contract stays that of `encode` and `decode_as`: `pack` gives exactly the bytes of
    `encode(cls(...))` and refuses what the construction refuses (with its FieldError), `unpack` accepts
    exactly what `decode_as(cls, ...)` accepts, with its DecodeError. Anything off the common path (an int
    array, a numpy scalar, a NaN, a missing field, bad msgpack) goes through those functions themselves, so
    the checks and the errors are theirs (tests/unit/test_codec_flat.py compares both ways).
    """

    def __init__(self, cls: type[Message]) -> None:
        if cls._check is not Struct._check:
            raise TypeError(f"{cls.__name__}: FlatCodec is for messages without rules across fields")
        for f in cls.FIELDS:
            if f.kind not in ("int", "bool") and not (f.kind == "array" and len(f.shape) == 1):
                raise TypeError(f"{cls.__name__}.{f.name}: FlatCodec takes int, bool and 1-D array fields only")
            if f.optional:
                raise TypeError(f"{cls.__name__}.{f.name}: FlatCodec takes required fields only")
        self.cls = cls
        self.names = tuple(f.name for f in cls.FIELDS)
        #: the values of a message, arrays as lists of float [their units], in field order
        self.Values: type[tuple] = collections.namedtuple(f"{cls.__name__}Values", self.names)  # type: ignore[misc]
        self._n = len(self.names)
        self._wire_names = ("v", "type", *self.names)  # encode's order
        self._wire_keys = frozenset(self._wire_names)
        fields = list(enumerate(cls.FIELDS))
        #: (index, name, lo, hi) of the int fields, (index, name) of the bools, (index, name, shape, n) of the arrays
        self._ints = tuple((i, f.name, 0 if f.lo is None else f.lo, INT64_MAX if f.hi is None else f.hi)
                           for i, f in fields if f.kind == "int")
        self._bools = tuple((i, f.name) for i, f in fields if f.kind == "bool")
        self._arrays = tuple((i, f.name, f.shape, f.shape[0]) for i, f in fields if f.kind == "array")

    def pack(self, *values: Any) -> bytes:
        """The payload of the message with these field values (in field order; arrays as float64 arrays or
        lists of float): `encode(cls(*values))`, byte for byte."""
        if len(values) != self._n:
            return self._slow_pack(values)
        for i, _, lo, hi in self._ints:
            value = values[i]
            if type(value) is not int or not lo <= value <= hi:
                return self._slow_pack(values)
        for i, _ in self._bools:
            if type(values[i]) is not bool:
                return self._slow_pack(values)
        wire = [self.cls.VERSION, self.cls.TYPE, *values]
        total = 0.0
        for i, _, shape, n in self._arrays:
            value = values[i]
            if type(value) is np.ndarray:
                if value.dtype != _F64 or value.shape != shape:
                    return self._slow_pack(values)
                value = value.tolist()  # float64 elements: Python floats
            elif type(value) is not list or len(value) != n or not _FLOATS.issuperset(map(type, value)):
                return self._slow_pack(values)
            wire[i + 2] = value
            total += sum(value)
        if not math.isfinite(total):  # a NaN or inf among them, or finite values whose sum overflowed
            return self._slow_pack(values)
        payload = msgpack.packb(dict(zip(self._wire_names, wire, strict=True)), use_bin_type=True)
        if len(payload) > self.cls.MAX_BYTES:
            return self._slow_pack(values)
        return payload

    def _slow_pack(self, values: tuple[Any, ...]) -> bytes:
        """Build the message (its checks, its FieldError) and encode it."""
        return encode(self.cls(*values))

    def unpack(self, payload: bytes | bytearray | memoryview) -> tuple:
        """The field values (`Values`) of a payload that `decode_as(cls, payload)` accepts, arrays as lists of
        float; DecodeError otherwise, that of decode_as."""
        cls = self.cls
        if type(payload) is not bytes or len(payload) > cls.MAX_BYTES:
            return self._slow_unpack(payload)
        try:
            raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception:  # noqa: BLE001 -- decode_as says what is wrong with it
            return self._slow_unpack(payload)
        if type(raw) is not dict or raw.keys() != self._wire_keys or raw["type"] != cls.TYPE:
            return self._slow_unpack(payload)
        version = raw["v"]
        if type(version) is not int or version != cls.VERSION:
            return self._slow_unpack(payload)
        for _, name, lo, hi in self._ints:
            value = raw[name]
            if type(value) is not int or not lo <= value <= hi:
                return self._slow_unpack(payload)
        for _, name in self._bools:
            if type(raw[name]) is not bool:
                return self._slow_unpack(payload)
        total = 0.0
        for _, name, _, n in self._arrays:
            value = raw[name]
            if type(value) is not list or len(value) != n or not _FLOATS.issuperset(map(type, value)):
                return self._slow_unpack(payload)
            total += sum(value)
        if not math.isfinite(total):
            return self._slow_unpack(payload)
        return self.Values(*map(raw.__getitem__, self.names))

    def _slow_unpack(self, payload: Any) -> tuple:
        msg = decode_as(self.cls, payload)  # raises its DecodeError
        values = msg.__dict__
        return self.Values(*(values[name].tolist() if type(values[name]) is np.ndarray else values[name]
                             for name in self.names))
