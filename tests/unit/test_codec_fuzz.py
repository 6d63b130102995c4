"""Any payload on any key decodes to a valid message or raises DecodeError, nothing else: deep nesting, huge
integers, wrong types, NaN where it is not allowed, truncated or random msgpack, mutated valid messages. And
the runtime counts every such drop and logs a few lines a second, not one per message."""

from __future__ import annotations

import logging
import math
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from interfaces import keys
from interfaces.codec import DecodeError, Message, encode
from interfaces.messages import ArmState, JointTorque, JointTrajectory, LockstepTick, WamStatus
from interfaces.trajectory import quintic_segment
from runtime.service import LOG_BURST, LOG_PER_S, Service, counter_name

CONCRETE_KEYS = [t.key.replace("*", "cam_left") for t in keys.TOPICS]
Z7 = np.zeros(7)
VALID: list[tuple[str, Message]] = [
    (keys.SIM_WAM_STATE, ArmState(stamp_ns=2_000_000, seq=1, q=Z7, qd=Z7, tau_applied=Z7, epoch=7)),
    (keys.SIM_WAM_TORQUE, JointTorque(stamp_ns=0, seq=0, tau=Z7, brake=True)),
    (keys.SIM_LOCKSTEP_TICK, LockstepTick(stamp_ns=0, seq=3, trajectory_seq=None)),
    (keys.PLANNER_TRAJECTORY, JointTrajectory(stamp_ns=0, seq=1, segments=(
        quintic_segment(0, 0.3, Z7, Z7, Z7, Z7 + 0.1, Z7, Z7), quintic_segment(300_000_000, 0.2, Z7 + 0.1, Z7, Z7, Z7,
                                                                               Z7, Z7)))),
    (keys.WAM_STATUS, WamStatus(stamp_ns=0, state="braked", reason="x", counters={"a": 1})),
]
COUNT = {"payloads": 0}


def check(key: str, payload: Any) -> None:
    """decode() either returns a Message or raises DecodeError; anything else fails the test."""
    COUNT["payloads"] += 1
    try:
        msg = keys.decode(key, payload)
    except DecodeError as e:
        assert isinstance(e.reason, str) and e.reason
        return
    assert isinstance(msg, Message)


leaves = (st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
          | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20) | st.binary(max_size=20))
values = st.recursive(leaves, lambda inner: st.lists(inner, max_size=8)
                      | st.dictionaries(st.text(max_size=8), inner, max_size=6), max_leaves=20)
field_names = st.sampled_from(sorted({f.name for _, m in VALID for f in m.FIELDS}
                                     | {"v", "type", "stamp_ns", "segments", "coeffs", "t0_ns", "duration_s"}))


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(CONCRETE_KEYS), fields=st.dictionaries(field_names, values, max_size=8),
       type_name=st.sampled_from([t.message.TYPE for t in keys.TOPICS]) | values, version=values | st.just(1))
def test_random_maps_with_the_right_field_names(key, fields, type_name, version):
    check(key, pack({"v": version, "type": type_name, **fields}))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), which=st.integers(0, len(VALID) - 1), value=values)
def test_valid_messages_with_one_field_replaced_or_cut(data, which, value):
    key, msg = VALID[which]
    wire = {"v": msg.VERSION, "type": msg.TYPE, **msg.to_wire()}
    name = data.draw(st.sampled_from(sorted(wire)))
    mutated = dict(wire)
    if data.draw(st.booleans()):
        mutated[name] = value
    else:
        del mutated[name]
    check(key, pack(mutated))
    payload = encode(msg)
    cut = data.draw(st.integers(0, len(payload) - 1))
    check(key, payload[:cut])  # truncated msgpack
    flip = data.draw(st.integers(0, len(payload) - 1))
    check(key, payload[:flip] + bytes([payload[flip] ^ 0xFF]) + payload[flip + 1:])


@settings(max_examples=1000, deadline=None)
@given(key=st.sampled_from(CONCRETE_KEYS), payload=st.binary(max_size=300))
def test_random_bytes(key, payload):
    check(key, payload)


def nested(depth: int, leaf: Any = 1, as_map: bool = False) -> Any:
    out = leaf
    for _ in range(depth):
        out = {"type": out} if as_map else [out]
    return out


def test_deep_nesting_anywhere_is_a_decode_error_not_a_recursion_error():
    for depth in (100, 1000, 5000, 20000):
        for as_map in (False, True):
            deep = nested(depth, as_map=as_map)
            for key, msg in VALID:
                wire = {"v": 1, "type": msg.TYPE, **msg.to_wire()}
                for name in ("type", "v", "stamp_ns", *(f.name for f in msg.FIELDS)):
                    try:
                        payload = pack({**wire, name: deep})
                    except ValueError:  # msgpack's own depth limit: the sender cannot even build it
                        continue
                    check(key, payload)
    # the case: a 1 KB payload with a `type` nested 1000 deep
    payload = pack({"v": 1, "type": nested(1000), "stamp_ns": 0})
    assert len(payload) < 1100
    for key in CONCRETE_KEYS:
        check(key, payload)


def test_huge_numbers_nan_and_wrong_types_in_every_field():
    bad = [2**64 - 1, -(2**63), math.nan, math.inf, -math.inf, "1.5", b"\x00", True, None, [], {}, [math.nan] * 7,
           [[0.0] * 7] * 6, [2**64 - 1] * 7, 1e308, -0.0]
    for key, msg in VALID:
        wire = {"v": 1, "type": msg.TYPE, **msg.to_wire()}
        for name in wire:
            for value in bad:
                check(key, pack({**wire, name: value}))
        check(key, pack([wire]))  # not a map
        check(key, pack({**wire, "extra": 1}))


# ---- the runtime: counted, and logged a few lines a second -----------------------------------------
class _Declaration:
    def __init__(self, handler=None) -> None:
        self.handler = handler

    def undeclare(self) -> None:
        pass


class _Session:
    """What Service calls on a session, enough to hand its subscriber samples."""

    def __init__(self) -> None:
        self.handlers: dict[str, Any] = {}

    def declare_queryable(self, key, handler, **_):
        return _Declaration(handler)

    def declare_subscriber(self, key, handler, **_):
        self.handlers[key] = handler
        return _Declaration(handler)

    def close(self) -> None:
        pass


class _Sample:
    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self._data = data

    @property
    def payload(self):
        data = self._data

        class _P:
            def to_bytes(self) -> bytes:
                return data

        return _P()


def test_5000_bad_messages_are_all_counted_and_logged_in_a_few_lines():
    session = _Session()
    service = Service("fuzz_driver", None, session=session)  # type: ignore[arg-type]
    got: list[Any] = []
    service.subscribe(keys.PLANNER_TRAJECTORY, lambda _k, m: got.append(m))
    lines: list[logging.LogRecord] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            lines.append(record)

    handler = Collect()
    service.log.addHandler(handler)
    try:
        on_sample = session.handlers[keys.PLANNER_TRAJECTORY]
        deep = pack({"v": 1, "type": nested(1000), "stamp_ns": 0})
        for i in range(5000):
            on_sample(_Sample(keys.PLANNER_TRAJECTORY, deep if i % 2 else b"\xc1garbage"))
        on_sample(_Sample(keys.PLANNER_TRAJECTORY, encode(VALID[3][1])))
    finally:
        service.log.removeHandler(handler)
    counters = service.counters()
    assert counters[counter_name(keys.PLANNER_TRAJECTORY, "decode_errors")] == 5000
    assert counters[counter_name(keys.PLANNER_TRAJECTORY, "in")] == 1 and len(got) == 1
    dropped = [r for r in lines if r.getMessage() == "dropped a malformed message"]
    assert LOG_BURST <= len(dropped) <= LOG_BURST + 2 + LOG_PER_S * 5  # the loop above takes well under 5 s
    print(f"\n5000 bad messages: {counters[counter_name(keys.PLANNER_TRAJECTORY, 'decode_errors')]} counted, "
          f"{len(dropped)} log lines; fuzzed payloads so far: {COUNT['payloads']}")
