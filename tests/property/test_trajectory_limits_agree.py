"""The planner's and the driver's checkers agree on joint positions and speeds for the same limits.

Both decide with the same exact extrema (interfaces.trajectory.quintic_extrema), so a plan the planner
sends is one the driver runs, and the driver refuses nothing the planner would pass. The one allowed
difference is the driver's rounding allowance LIMIT_EPS: a peak beyond a limit by at most that much.
Torque and table are left out (infinite torque limits, no table): they are sampled, with different grids.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from interfaces.messages import JointTrajectory
from interfaces.trajectory import polynomial_derivative, polynomial_extrema, quintic_segment
from services.arm_model import load_arm_model
from services.planner.trajectory_planner import TrajectoryChecks, TrajectoryPlanner
from services.wam_driver.config import DriverConfig
from services.wam_driver.safety import LIMIT_EPS, TrajectoryChecker

ARM = load_arm_model()
MARGIN = 0.02  # [rad] both sides' default
NO_TORQUE = dataclasses.replace(ARM, tau_max=np.full(7, np.inf))
ONLY_POSITIONS = dataclasses.replace(NO_TORQUE, qd_max=np.full(7, np.inf))
ONLY_SPEEDS = dataclasses.replace(NO_TORQUE, q_min=np.full(7, -np.inf), q_max=np.full(7, np.inf))
T0 = 1_000_000_000_000  # [ns]
MID, HALF = 0.5 * (ARM.q_min + ARM.q_max), 0.5 * (ARM.q_max - ARM.q_min)


def checkers(arm):
    planner = TrajectoryPlanner(arm, TrajectoryChecks(position_margin=MARGIN, velocity_factor=1.0, check_table=False))
    driver = TrajectoryChecker(arm, DriverConfig(q_margin_rad=MARGIN))
    return planner, driver


CHECKERS = {"both": checkers(NO_TORQUE), "positions": checkers(ONLY_POSITIONS), "speeds": checkers(ONLY_SPEEDS)}


def unit_vec() -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (7,), elements=st.floats(-1.0, 1.0))


@st.composite
def plans(draw) -> tuple:
    """1-3 contiguous quintics between states near the joint limits, some fast: many break a limit
    only between their ends, some only barely."""
    n = draw(st.integers(1, 3))
    reach = draw(st.sampled_from([0.9, 1.0, 1.05]))
    speed = draw(st.sampled_from([0.0, 2.0, 8.0]))
    states = [(MID + reach * HALF * draw(unit_vec()), speed * draw(unit_vec())) for _ in range(n + 1)]
    segs, t = [], T0
    for (q0, qd0), (q1, qd1) in zip(states, states[1:], strict=False):
        seg = quintic_segment(t, draw(st.floats(0.05, 1.5)), q0, qd0, np.zeros(7), q1, qd1, np.zeros(7))
        segs.append(seg)
        t = seg.end_ns
    return tuple(segs)


def excess(segs: tuple, arm) -> float:
    """Largest amount [rad or rad/s] by which the plan's exact extremes pass the limits (< 0: inside)."""
    worst = -np.inf
    for seg in segs:
        lo, _, hi, _ = polynomial_extrema(seg.coeffs, 0.0, seg.duration_s)
        dlo, _, dhi, _ = polynomial_extrema(polynomial_derivative(seg.coeffs), 0.0, seg.duration_s)
        worst = max(worst, np.max(arm.q_min + MARGIN - lo), np.max(hi - arm.q_max + MARGIN),
                    np.max(np.maximum(-dlo, dhi) - arm.qd_max))
    return float(worst)


@settings(max_examples=200, deadline=None)
@given(segs=plans(), which=st.sampled_from(sorted(CHECKERS)))
def test_planner_and_driver_give_the_same_position_and_speed_verdict(segs: tuple, which: str) -> None:
    planner, driver = CHECKERS[which]
    arm = planner.arm
    plan = planner.check(segs)
    verdict = driver.check(JointTrajectory(stamp_ns=0, seq=1, segments=segs), T0)
    assert plan.ok or plan.violation.kind in ("position", "velocity")
    assert verdict is None or verdict[0] == "limits", verdict
    e = excess(segs, arm)
    if not 0.0 < e <= LIMIT_EPS:  # outside the driver's rounding allowance both must agree
        assert plan.ok is (verdict is None), f"excess {e:.3g}: planner {plan.reason!r}, driver {verdict!r}"
    else:
        assert verdict is None and not plan.ok
    if not plan.ok:  # the same kind of limit, on the same joint, when only one kind can break
        v = plan.violation
        if which != "both" and verdict is not None:
            assert f"joint {v.joint} reaches" in verdict[1] or _several_joints_break(segs, arm)


def _several_joints_break(segs: tuple, arm) -> bool:
    """Whether more than one joint breaks a limit (the planner names the first in time, the driver the
    first in joint order within the first segment that breaks one)."""
    broken = np.zeros(7, dtype=bool)
    for seg in segs:
        lo, _, hi, _ = polynomial_extrema(seg.coeffs, 0.0, seg.duration_s)
        dlo, _, dhi, _ = polynomial_extrema(polynomial_derivative(seg.coeffs), 0.0, seg.duration_s)
        broken |= (lo < arm.q_min + MARGIN) | (hi > arm.q_max - MARGIN) | (np.maximum(-dlo, dhi) > arm.qd_max)
    return int(broken.sum()) > 1
