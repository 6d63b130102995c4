"""PlannerCore: observation refusal, splicing of consecutive trajectories, hit-time consistency, status,
determinism, and the configuration's TOML loading."""

import math

import numpy as np
import pytest

from interfaces.messages import JointTrajectory, PlannerStatus
from services.planner import ball_model as bm
from services.planner import goal_solver as gs
from services.planner.config import PlannerConfig
from services.planner.core import PlannerCore, StatusReport
from services.planner.fsm import Stage
from services.planner.trajectory_planner import state_at

MS = 1_000_000
T0 = 1_700_000_000_000_000_000  # wall-clock-like stamps [ns]
CFG = PlannerConfig()
P0 = np.array([0.0, 1.62, 0.1])  # launcher serve, seed 0, first draw (see test_planner_fsm.py)
V0 = np.array([1.2961, -7.5446, 1.9702])
Q_AWAIT = np.array(CFG.q_awaiting)


def served(p0=P0, v0=V0, t_end=1.5):
    tr = bm.predict_trajectory(p0, v0, 0.0, t_end, 1.0 / 60.0)
    return [(T0 + round(t * 1e9), p) for t, p in zip(tr.t, tr.p_WB, strict=True)]


def new_core(arm, config=CFG, seed=0):
    core = PlannerCore(config, arm, np.random.default_rng(seed))
    assert core.on_arm_state(T0 - 20 * MS, Q_AWAIT, np.zeros(7))
    return core


def run(core, obs):
    """Feed observations with the clock; returns [(stamp, trajectories, status)]."""
    out = []
    for t, p in obs:
        core.on_clock(t)
        res = core.on_observation(t, p)
        assert isinstance(res[-1], StatusReport)
        out.append((t, [o for o in res if isinstance(o, JointTrajectory)], res[-1]))
    return out


# -- refusals -------------------------------------------------------------------------------------
def test_nan_future_and_out_of_order_observations_are_refused_and_counted(arm):
    core = new_core(arm)
    core.on_clock(T0)
    ok = core.on_observation(T0, np.array([0.0, 1.0, 0.3]))
    assert ok[-1].reason and not ok[-1].reason.startswith("refused")
    for bad in ([np.nan, 1.0, 0.3], [0.0, np.inf, 0.3], [0.0, 1.0]):
        res = core.on_observation(T0 + 5 * MS, bad)
        assert len(res) == 1 and res[0].reason.startswith("refused")
    assert core.counters.refused_nan == 3
    res = core.on_observation(T0, [0.0, 0.9, 0.3])  # same stamp again
    res2 = core.on_observation(T0 - 16 * MS, [0.0, 0.9, 0.3])  # older
    assert res[0].reason.startswith("refused") and res2[0].reason.startswith("refused")
    assert core.counters.refused_out_of_order == 2
    future = T0 + CFG.future_tolerance_ns + 1
    res = core.on_observation(future, [0.0, 0.9, 0.3])
    assert res[0].reason.startswith("refused") and "latest known time" in res[0].reason
    assert core.counters.refused_future == 1
    # a refused observation changes nothing: the next good one is accepted
    res = core.on_observation(T0 + 17 * MS, [0.0, 0.9, 0.29])
    assert not res[-1].reason.startswith("refused")
    assert core.counters.accepted == 2 and core.counters.observations == 8


def test_bad_arm_states_are_refused(arm):
    core = PlannerCore(CFG, arm, np.random.default_rng(0))
    assert not core.on_arm_state(T0, np.full(7, np.nan), np.zeros(7))
    assert not core.on_arm_state(T0, np.zeros(6), np.zeros(7))
    assert core.on_arm_state(T0, Q_AWAIT, np.zeros(7))
    assert not core.on_arm_state(T0 - 1, Q_AWAIT, np.zeros(7))
    assert core.counters.arm_states_refused == 3 and core.counters.arm_states == 1
    with pytest.raises(TypeError):
        core.on_observation(1.5e9, None)


def test_nothing_is_planned_before_the_arm_state_is_known(arm):
    core = PlannerCore(CFG, arm, np.random.default_rng(0))
    res = core.on_observation(T0, None)
    assert len(res) == 1 and "no arm state" in res[0].reason


# -- trajectories ---------------------------------------------------------------------------------
def test_consecutive_trajectories_splice_continuously_and_start_after_the_latency(arm):
    core = new_core(arm)
    steps = run(core, served())
    sent = [(t, tr) for t, trs, _ in steps for tr in trs]
    assert len(sent) >= 4  # awaiting (first plan), preparation, hit (+ re-plans), back to awaiting
    assert [tr.seq for _, tr in sent] == list(range(1, len(sent) + 1))
    for (_, prev), (t, new) in zip(sent, sent[1:], strict=False):
        t0 = new.segments[0].t0_ns
        assert t0 >= t + CFG.latency_ns and new.stamp_ns == t
        a, b = state_at(prev, t0), state_at(new, t0)
        assert np.allclose(a.q, b.q, atol=1e-9)
        assert np.allclose(a.qd, b.qd, atol=1e-9)
        assert np.allclose(a.qdd, b.qdd, atol=1e-6)
    # the first plan starts from the measured arm state
    first = sent[0][1]
    assert np.allclose(state_at(first, first.segments[0].t0_ns).q, Q_AWAIT)
    # every trajectory ends at rest, and the status names the latest one
    for _, tr in sent:
        end = state_at(tr, tr.segments[-1].end_ns)
        assert np.allclose(end.qd, 0.0, atol=1e-9)
    assert steps[-1][2].trajectory_seq == sent[-1][1].seq


@pytest.mark.parametrize("offset", [0.0, CFG.racket_contact_offset])
def test_racket_is_on_the_hitting_point_with_the_required_velocity_at_the_hit_time(arm, ik, offset):
    config = PlannerConfig(racket_contact_offset=offset)
    core = new_core(arm, config)
    steps = run(core, served())
    hitting = [(t, trs, st) for t, trs, st in steps if st.stage == "hitting" and trs]
    assert hitting, [st.reason for _, _, st in steps]
    hit = core.fsm.hit
    assert hit is not None
    t, trs, status = hitting[-1]
    traj = trs[-1]
    s = state_at(traj, status.hit_time_ns)
    p_racket, n_racket = ik.fk(s.q)
    # the racket centre is on the hitting point, moved back along the normal by the contact offset
    assert np.linalg.norm(p_racket + offset * hit.n_W - status.p_WH) < 1e-3
    assert math.degrees(math.acos(min(1.0, float(n_racket @ hit.n_W)))) < 1.0
    v_racket = ik.jacobian(s.q)[0:3] @ s.qd
    assert np.linalg.norm(v_racket - hit.v_racket_W) < 0.03 * np.linalg.norm(hit.v_racket_W)
    # and the racket returns the ball as the goal solver wants (mirror law with the racket state)
    O_W = gs.mirror_law(hit.vhp.v_WB, n_racket, v_racket, CFG.goal_solver.racket_restitution)
    assert np.linalg.norm(O_W - hit.O_W) < 0.03 * np.linalg.norm(hit.O_W)
    # the ball is on the plane at the hit time
    assert abs(status.p_WH[1] - CFG.y_vhp) < 1e-9 or status.p_WH[1] in CFG.planes


def test_status_fields_and_bus_message(arm):
    core = new_core(arm)
    steps = run(core, served())
    during = [st for _, _, st in steps if st.stage == "hitting"][-1]
    assert during.p_WH is not None and during.hit_time_ns is not None
    assert during.goal_bounce_xy_W is not None and during.goal_net_z_W is not None
    assert during.goal_bounce_xy_W[1] > 0.0 and during.track_id == 1
    msg = during.to_message(obs_seq=42)
    assert isinstance(msg, PlannerStatus) and msg.obs_seq == 42 and msg.stage == "hitting"
    idle = steps[0][2]
    assert idle.p_WH is None and idle.hit_time_ns is None and idle.goal_bounce_xy_W is None
    assert idle.to_message(None).stage == "awaiting"
    long = StatusReport(T0, "awaiting", None, None, None, None, None, None, "x" * 1000).to_message(None)
    assert len(long.reason.encode()) <= 256


def test_same_seed_same_plans(arm):
    a = [tr for _, trs, _ in run(new_core(arm, seed=7), served()) for tr in trs]
    b = [tr for _, trs, _ in run(new_core(arm, seed=7), served()) for tr in trs]
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.seq == y.seq and len(x.segments) == len(y.segments)
        for s, u in zip(x.segments, y.segments, strict=True):
            assert s.t0_ns == u.t0_ns and s.duration_s == u.duration_s and np.array_equal(s.coeffs, u.coeffs)


def test_unreachable_ball_is_not_hit_and_says_why(arm):
    # a short serve that dies before the hitting planes, and one far out to the side
    core = new_core(arm)
    far = run(core, served(v0=np.array([2.6, -7.6, 1.9]), t_end=2.0))
    reasons = " | ".join(st.reason for _, _, st in far)
    assert core.counters.hit_plans == 0
    assert "out of reach" in reasons or "does not cross" in reasons or "no hitting point" in reasons
    assert far[-1][2].stage == "awaiting"


# -- configuration --------------------------------------------------------------------------------
def test_config_from_toml_accepts_known_keys_and_converts():
    c = PlannerConfig.from_toml({"y_vhp": -1.9, "t_e": 0.35, "latency_ns": 4_000_000,
                                 "q_finishing": [0, 0, 0, 1.5, 0, 0, 0], "y_vhp_alternatives": [-2.0],
                                 "ik": {"limit_margin": 0.04, "weights": [1, 1, 1, 1, 1, 1, 2]},
                                 "goal": {"x_b_range": [-0.3, 0.3]}, "goal_solver": {"racket_restitution": 0.8},
                                 "checks": {"torque_factor": 0.85}, "estimator": {"meas_std": 0.003},
                                 "ball": {"table_restitution": 0.85}})
    assert c.y_vhp == -1.9 and c.t_e == 0.35 and c.latency_ns == 4_000_000
    assert c.q_finishing == (0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0) and c.planes == (-1.9, -2.0)
    assert c.ik.limit_margin == 0.04 and c.ik.weights[6] == 2.0 and c.goal.x_b_range == (-0.3, 0.3)
    assert c.goal_solver.racket_restitution == 0.8 and c.checks.torque_factor == 0.85
    assert c.estimator.meas_std == 0.003 and c.ball.table_restitution == 0.85
    assert PlannerConfig.from_toml({}) == PlannerConfig()


@pytest.mark.parametrize(("table", "key"), [
    ({"y_vhpp": -1.9}, "planner.y_vhpp"),
    ({"t_e": "fast"}, "planner.t_e"),
    ({"t_e": -0.1}, "planner.t_e"),
    ({"t_e": float("nan")}, "planner.t_e"),
    ({"y_vhp": 0.5}, "planner.y_vhp"),
    ({"latency_ns": 1.5}, "planner.latency_ns"),
    ({"zero_tilt_rate": 1}, "planner.zero_tilt_rate"),
    ({"q_awaiting": [0, 0, 0]}, "planner.q_awaiting"),
    ({"q_preparation": [0, 0, 0, 0, 0, 0, "a"]}, "planner.q_preparation[6]"),
    ({"ik": {"dampin": 0.1}}, "planner.ik.dampin"),
    ({"ik": 3}, "planner.ik"),
    ({"goal": {"y_b_range": [-1.0, 0.5]}}, "planner.goal"),
    ({"checks": {"torque_factor": 1.5}}, "planner.checks"),
    ({"y_vhp_alternatives": [-2.0, 0.0]}, "planner.y_vhp_alternatives[1]"),
    ({"ik_warm_radius": -0.01}, "planner.ik_warm_radius"),
    ({"ik_warm_radius": 2.0}, "planner.ik_warm_radius"),
])
def test_config_from_toml_refuses_unknown_keys_and_bad_values(table, key):
    with pytest.raises(ValueError, match=key.replace("[", r"\[").replace("]", r"\]")):
        PlannerConfig.from_toml(table)


def test_stage_names_are_the_bus_names():
    from interfaces.messages import STAGES

    assert tuple(str(s) for s in Stage) == STAGES


def test_a_plan_the_driver_dropped_is_not_spliced_onto(arm):
    """The driver reports what it commands; when that is off the sent trajectory (refused, or a hold after a
    fault), the next plan starts from the driver's posture, at rest, instead of from the dropped plan."""
    core = new_core(arm)
    obs = served()
    sent, k = [], 0
    while not sent:  # up to the first trajectory
        t, p = obs[k]
        core.on_clock(t)
        sent = [o for o in core.on_observation(t, p) if isinstance(o, JointTrajectory)]
        k += 1
    first = sent[0]
    t_follow = first.segments[0].t0_ns + 40 * MS
    # the driver follows it: nothing changes
    assert core.on_arm_state(t_follow, state_at(first, t_follow).q, np.zeros(7))
    assert core.counters.rebased == 0
    # the driver dropped it and holds 0.05 rad away
    q_hold = state_at(first, t_follow).q + 0.05
    assert core.on_arm_state(t_follow + 2 * MS, q_hold, np.zeros(7))
    assert core.counters.rebased == 1
    later = []
    for t, p in obs[k:]:
        if t <= t_follow:
            continue
        core.on_clock(t)
        later += [o for o in core.on_observation(t, p) if isinstance(o, JointTrajectory)]
        if later:
            break
    assert later, "the planner planned nothing after the re-base"
    start = state_at(later[0], later[0].segments[0].t0_ns)
    assert np.allclose(start.q, q_hold, atol=1e-9) and np.allclose(start.qd, 0.0, atol=1e-9)


def test_a_late_observation_starts_its_plan_the_lead_after_the_clock(arm):
    """min_lead_ns (realtime): an observation that reaches the planner 40 ms after its capture gets a plan
    starting 30 ms after the clock, not latency_ns after the capture; one on time keeps latency_ns."""
    from dataclasses import replace

    config = replace(CFG, latency_ns=24 * MS, min_lead_ns=30 * MS)
    late, on_time = new_core(arm, config), new_core(arm, config)
    t, p = served()[0]
    late.on_clock(t + 40 * MS)
    first = [o for o in late.on_observation(t, p) if isinstance(o, JointTrajectory)][0]
    assert first.segments[0].t0_ns == t + 70 * MS
    on_time.on_clock(t)
    first = [o for o in on_time.on_observation(t, p) if isinstance(o, JointTrajectory)][0]
    assert first.segments[0].t0_ns == t + 30 * MS  # the clock at the capture + 30 ms beats t + 24 ms
    assert new_core(arm, replace(config, min_lead_ns=0)).on_observation(t, p)[0].segments[0].t0_ns == t + 24 * MS
