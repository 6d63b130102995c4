"""FlatCodec (the driver's 500 Hz messages without Message objects) gives encode's bytes and decode_as's
verdicts: the same payload for the same values, the same FieldError for values the construction refuses, the
same values for every payload decode_as accepts and the same DecodeError for every one it refuses."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from interfaces.codec import DecodeError, FieldError, FlatCodec, decode_as, encode
from interfaces.messages import ArmState, JointTorque, JointTrajectory, WamState

ARM, TORQUE, STATE = FlatCodec(ArmState), FlatCodec(JointTorque), FlatCodec(WamState)
Z7 = np.zeros(7)
floats = st.floats(allow_nan=False, allow_infinity=False)
vec = st.lists(floats, min_size=7, max_size=7)
stamps = st.integers(0, 2**63 - 1)


@settings(max_examples=200, deadline=None)
@given(stamps, st.integers(0, 2**63 - 1), vec, vec, vec, stamps)
def test_arm_state_round_trips_with_the_bytes_and_values_of_encode_and_decode_as(stamp, seq, q, qd, tau, epoch):
    msg = ArmState(stamp_ns=stamp, seq=seq, q=np.array(q), qd=np.array(qd), tau_applied=np.array(tau), epoch=epoch)
    payload = encode(msg)
    assert ARM.pack(stamp, seq, q, qd, tau, epoch) == payload
    assert ARM.pack(stamp, seq, np.array(q), np.array(qd), np.array(tau), epoch) == payload
    values = ARM.unpack(payload)
    assert values == (stamp, seq, q, qd, tau, epoch)
    assert values.q == decode_as(ArmState, payload).q.tolist()


@settings(max_examples=100, deadline=None)
@given(stamps, vec, st.booleans())
def test_joint_torque_packs_as_encode_does_including_negative_zero(stamp, tau, brake):
    tau = [-0.0, *tau[1:]]
    assert TORQUE.pack(stamp, 3, tau, brake) == encode(JointTorque(stamp_ns=stamp, seq=3, tau=np.array(tau),
                                                                    brake=brake))


def test_wam_state_packs_as_encode_does():
    rng = np.random.default_rng(1)
    v = [rng.normal(size=7) for _ in range(5)]
    assert STATE.pack(12, *v) == encode(WamState(12, *v))


@pytest.mark.parametrize("values, path", [
    ((-1, 0, Z7, False), "stamp_ns"), ((0, 0, np.full(7, np.nan), False), "tau[0]"),
    ((0, 0, [0.0] * 6, False), "tau"), ((0, 0, Z7, 1), "brake"), ((0, True, Z7, False), "seq"),
])
def test_values_the_construction_refuses_are_refused_with_its_error(values, path):
    with pytest.raises(FieldError) as flat:
        TORQUE.pack(*values)
    with pytest.raises(FieldError) as full:
        JointTorque(*values)
    assert flat.value.path == full.value.path == path and str(flat.value) == str(full.value)


def test_values_the_construction_coerces_pack_to_the_same_bytes():
    ints = np.arange(7)  # an int array and a numpy bool: the construction converts them
    assert TORQUE.pack(1, 2, ints, np.bool_(True)) == encode(JointTorque(1, 2, ints, np.bool_(True)))


def _wire(**fields: Any) -> bytes:
    base: dict[str, Any] = {"v": 1, "type": "ArmState", "stamp_ns": 5, "seq": 1, "q": [0.0] * 7, "qd": [0.0] * 7,
                            "tau_applied": [0.0] * 7, "epoch": 2}
    base.update(fields)
    return msgpack.packb({k: v for k, v in base.items() if v is not ...}, use_bin_type=True)


@pytest.mark.parametrize("payload", [
    _wire(q=[0.0] * 6 + [math.nan]), _wire(q=[0.0] * 6), _wire(q=[0.0] * 6 + [True]), _wire(qd=[0.0] * 6 + ["1"]),
    _wire(stamp_ns=-1), _wire(seq=2**64 - 1), _wire(seq=1.0), _wire(epoch=True), _wire(extra=1), _wire(epoch=...),
    _wire(type="WamState"), _wire(v=2), _wire(v=True), _wire(type=...), msgpack.packb([1, 2]), b"\xc1", b"",
    _wire(q=[1e308] * 6 + [-math.inf]), b"\x00" * 5000, _wire(q={"a": 1}),
    _wire(q=[[0.0] * 7]),
])
def test_payloads_decode_as_refuses_are_refused_with_its_reason(payload):
    with pytest.raises(DecodeError) as full:
        decode_as(ArmState, payload)
    with pytest.raises(DecodeError) as flat:
        ARM.unpack(payload)
    assert flat.value.reason == full.value.reason


@pytest.mark.parametrize("payload", [
    _wire(q=[0, 1, 2, 3, 4, 5, 6]), _wire(q=[1e308] * 7), bytearray(_wire()), memoryview(_wire()),
])
def test_payloads_off_the_fast_path_that_decode_as_accepts_give_its_values(payload):
    assert ARM.unpack(payload).q == decode_as(ArmState, payload).q.tolist()


def test_only_flat_messages_without_cross_field_rules():
    with pytest.raises(TypeError):
        FlatCodec(JointTrajectory)
