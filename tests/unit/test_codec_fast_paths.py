"""The codec's fast paths (a sum for finiteness, type sets for the wire's lists, a map's plain values, the
inline encoder) take the same decisions as the full checks, at their edges."""

from __future__ import annotations

import math
import re

import msgpack
import numpy as np
import pytest

from interfaces import keys
from interfaces.codec import DecodeError, FieldError, encode
from interfaces.messages import ArmState, BallObservation, JointTrajectory, WamStatus
from interfaces.trajectory import quintic_segment

Z7 = np.zeros(7)
BIG = [1e308] * 7  # finite, but their sum is inf: the fast test says "not sure", the exact one accepts


def arm(**fields):
    base = {"stamp_ns": 2, "seq": 1, "q": Z7, "qd": Z7, "tau_applied": Z7, "epoch": 3}
    return ArmState(**{**base, **fields})


def wire(msg, **fields):
    return msgpack.packb({"v": msg.VERSION, "type": msg.TYPE, **msg.to_wire(), **fields}, use_bin_type=True)


def test_finite_values_whose_sum_overflows_are_accepted_both_ways():
    assert arm(q=np.array(BIG)).q.tolist() == BIG
    assert keys.decode(keys.SIM_WAM_STATE, wire(arm(), q=BIG)).q.tolist() == BIG
    assert keys.decode(keys.SIM_WAM_STATE, wire(arm(), q=[1e308, -1e308, 1e308, 0.0, 0.0, 0.0, 0.0])).q[0] == 1e308


@pytest.mark.parametrize("bad, where", [(math.nan, "q[2]: not finite (nan)"), (math.inf, "q[2]: not finite (inf)"),
                                        (-math.inf, "q[2]: not finite (-inf)")])
def test_a_non_finite_entry_is_named_on_construction_and_on_the_wire(bad, where):
    q = [0.0] * 7
    q[2] = bad
    with pytest.raises(FieldError, match="^" + re.escape(where)):
        arm(q=np.array(q))
    with pytest.raises(DecodeError, match=re.escape("ArmState." + where)):
        keys.decode(keys.SIM_WAM_STATE, wire(arm(), q=q))


def test_wire_lists_of_other_types_take_the_full_check():
    for q, reason in (([True] + [0.0] * 6, "q[0]: expected a number, got bool"),
                      (["1.5"] + [0.0] * 6, "q[0]: expected a number, got str"),
                      ([2**62] + [0.0] * 6, None),  # an int (not a float): the full check, then numpy, as before
                      ([1] * 7, None)):
        if reason is None:
            assert keys.decode(keys.SIM_WAM_STATE, wire(arm(), q=q)).q[0] == float(q[0])
        else:
            with pytest.raises(DecodeError, match=re.escape("ArmState." + reason)):
                keys.decode(keys.SIM_WAM_STATE, wire(arm(), q=q))


def test_map_values_at_their_bounds():
    obs = {"stamp_ns": 0, "seq": 0, "p_WB": [0.0, 0.0, 0.1], "n_cameras": 1}
    for value, ok in ((0.0, True), (3.5, True), (2, True), (-0.5, False), (math.inf, False), (math.nan, False),
                      (True, False), (1.7976931348623157e308, True)):
        if ok:
            assert BallObservation(**obs, residuals_px={"cam": value}).residuals_px == {"cam": float(value)}
        else:
            with pytest.raises(FieldError, match=r"^residuals_px\['cam'\]"):
                BallObservation(**obs, residuals_px={"cam": value})
    for value, ok in ((0, True), (2**63 - 1, True), (2**63, False), (-1, False), (1.0, False), (False, False)):
        if ok:
            assert WamStatus(stamp_ns=0, state="idle", reason="", counters={"n": value}).counters == {"n": value}
        else:
            with pytest.raises(FieldError, match=r"^counters\['n'\]"):
                WamStatus(stamp_ns=0, state="idle", reason="", counters={"n": value})
    with pytest.raises(FieldError, match="is not a name"):  # a key is checked whether or not it was seen before
        WamStatus(stamp_ns=0, state="idle", reason="", counters={"n": 1, "bad key": 2})


def test_encode_is_the_old_encoding_byte_for_byte():
    traj = JointTrajectory(stamp_ns=5, seq=2, segments=(quintic_segment(0, 0.3, Z7, Z7, Z7, Z7 + 0.1, Z7, Z7),))
    for msg in (arm(q=np.arange(7.0)), traj, WamStatus(stamp_ns=1, state="active", reason="r", counters={"a": 1}),
                WamStatus(stamp_ns=1, state="active", reason="r", counters={}, trajectory_seq=4,
                          trajectory_latency_ns=-3)):
        old = msgpack.packb({"v": msg.VERSION, "type": msg.TYPE, **msg.to_wire()}, use_bin_type=True)
        assert encode(msg) == old
        key = (keys.WAM_STATUS if isinstance(msg, WamStatus) else keys.PLANNER_TRAJECTORY
               if isinstance(msg, JointTrajectory) else keys.SIM_WAM_STATE)
        assert keys.decode(key, old) == msg


def test_wam_status_latency_comes_with_its_trajectory():
    with pytest.raises(FieldError, match="trajectory_latency_ns: must be nil exactly when trajectory_seq is nil"):
        WamStatus(stamp_ns=0, state="active", reason="", counters={}, trajectory_seq=3)
