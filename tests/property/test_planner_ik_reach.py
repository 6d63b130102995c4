"""Property tests of the IK: reachable targets are reached, unreachable ones are said to be unreachable.

Reachable targets are made by forward kinematics of random in-limit postures around the hitting region
(the comfort posture plus a random offset), with the racket normal of that posture, so a solution exists.
"""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.arm_model import load_arm_model
from services.planner.ik import IKSolver

ARM = load_arm_model()
IK = IKSolver(ARM)
Q_COMFORT = np.array((1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3))

offsets = st.lists(st.floats(-0.6, 0.6), min_size=7, max_size=7).map(np.array)
directions = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 0.1).map(lambda v: np.array(v) / np.linalg.norm(v))


@settings(max_examples=80, deadline=None)
@given(dq=offsets)
def test_reachable_targets_are_reached_within_1mm_and_1deg(dq):
    q_src = np.clip(Q_COMFORT + dq, IK.lo, IK.hi)
    p, n = IK.fk(q_src)
    res = IK.solve(p, n)
    assert res.success, res.reason
    p_got, n_got = IK.fk(res.q)
    assert np.linalg.norm(p_got - p) < 1e-3
    assert math.degrees(math.acos(min(1.0, float(n_got @ n)))) < 1.0
    assert np.all(res.q >= IK.lo - 1e-12) and np.all(res.q <= IK.hi + 1e-12)


@settings(max_examples=40, deadline=None)
@given(direction=directions, normal=directions, extra=st.floats(0.05, 3.0))
def test_targets_beyond_the_reach_are_unreachable(direction, normal, extra):
    p = IK.p_shoulder_W + (IK.max_reach + extra) * direction
    res = IK.solve(p, normal)
    assert not res.success
    assert "out of reach" in res.reason


@settings(max_examples=20, deadline=None)
@given(direction=directions, normal=directions)
def test_targets_3m_away_are_unreachable(direction, normal):
    res = IK.solve(IK.p_shoulder_W + 3.0 * direction, normal)
    assert not res.success and res.reason
