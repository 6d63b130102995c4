"""The four-stage machine: transitions from synthetic situations, and from served-ball tracks through PlannerCore."""

import numpy as np

from interfaces.messages import JointTrajectory
from services.planner import ball_model as bm
from services.planner.config import PlannerConfig
from services.planner.core import PlannerCore, StatusReport
from services.planner.fsm import BallSituation, Command, HitRecord, Stage, StageMachine, VirtualHittingPoint
from services.planner.goal_solver import GoalTarget
from services.planner.trajectory_planner import state_at

MS = 1_000_000
T0 = 1_000_000_000_000  # [ns]
CFG = PlannerConfig()
TE = round(CFG.t_e * 1e9)  # [ns]
# A launcher serve (sim_bridge launcher, seed 0, first draw): bounces at (0.45, -0.98), crosses y = -1.85
# at about (0.6, 0.15) after the bounce, in the forehand's reach.
P0 = np.array([0.0, 1.62, 0.1])
V0 = np.array([1.2961, -7.5446, 1.9702])
Q_AWAIT = np.array(CFG.q_awaiting)


def vhp(t_ns, p=(0.6, -1.85, 0.15)):
    return VirtualHittingPoint(-1.85, np.array(p), np.array([0.6, -3.5, -0.5]), t_ns)


def coming(t_hit_ns, y=-0.5, p=(0.6, -1.85, 0.15), track=1):
    return BallSituation(True, track, np.array([0.3, y, 0.2]), np.array([0.5, -4.0, 1.0]), vhp(t_hit_ns, p), T0)


def record(t_hit_ns, track=1):
    return HitRecord(vhp(t_hit_ns), GoalTarget(0.0, 0.8, 0.3), track, np.zeros(7), np.zeros(7), t_hit_ns + 400 * MS)


# -- the machine alone ---------------------------------------------------------------------------
def test_no_ball_means_awaiting():
    m = StageMachine(CFG)
    d = m.step(T0, BallSituation.none())
    assert d.stage is Stage.AWAITING and d.command is Command.MOVE_AWAITING and "no ball" in d.reason


def test_ball_before_the_net_keeps_awaiting_after_it_prepares():
    m = StageMachine(CFG)
    d = m.step(T0, coming(T0 + TE + 500 * MS, y=0.8))
    assert d.stage is Stage.AWAITING
    d = m.step(T0, coming(T0 + TE + 400 * MS, y=-0.2))
    assert d.stage is Stage.PREPARATION and d.command is Command.MOVE_PREPARATION


def test_hitting_starts_below_t_e_and_only_with_a_feasible_plan():
    m = StageMachine(CFG)
    m.step(T0, coming(T0 + TE + 400 * MS))
    t = T0 + 500 * MS
    d = m.step(t, coming(t + TE + 10 * MS))
    assert d.command is not Command.PLAN_HIT
    d = m.step(t, coming(t + TE - 10 * MS))
    assert d.command is Command.PLAN_HIT and m.stage is Stage.PREPARATION
    d = m.hit_failed(t, coming(t + TE - 10 * MS), "IK: out of reach", replan=False)
    assert m.stage is Stage.PREPARATION and "out of reach" in d.reason
    d = m.hit_planned(record(t + TE - 10 * MS), replan=False)
    assert m.stage is Stage.HITTING


def test_replan_only_when_the_hitting_point_moves_more_than_d():
    m = StageMachine(CFG)
    t_hit = T0 + 400 * MS
    m.hit_planned(record(t_hit), replan=False)
    small = (0.6, -1.85, 0.15 + 0.8 * CFG.d)
    d = m.step(T0 + 50 * MS, coming(t_hit, p=small))
    assert d.command is Command.NONE and m.stage is Stage.HITTING
    large = (0.6, -1.85, 0.15 + 1.5 * CFG.d)
    d = m.step(T0 + 60 * MS, coming(t_hit, p=large))
    assert d.command is Command.REPLAN_HIT
    d = m.step(T0 + 60 * MS, coming(t_hit + round(2 * CFG.d_t * 1e9)))  # the time moved instead
    assert d.command is Command.REPLAN_HIT
    # too close to the hit: the plan stays
    d = m.step(t_hit - 20 * MS, coming(t_hit, p=large))
    assert d.command is Command.NONE and "plan kept" in d.reason


def test_finishing_after_the_hit_time_then_awaiting():
    m = StageMachine(CFG)
    t_hit = T0 + 400 * MS
    m.hit_planned(record(t_hit), replan=False)
    assert m.step(t_hit, coming(t_hit)).stage is Stage.FINISHING
    assert m.step(t_hit + 100 * MS, BallSituation.none()).stage is Stage.FINISHING  # the ball does not matter
    d = m.step(t_hit + 400 * MS, BallSituation.none())
    assert d.stage is Stage.AWAITING and d.command is Command.MOVE_AWAITING
    # the ball that was hit is not played again
    d = m.step(t_hit + 420 * MS, coming(t_hit + 300 * MS, track=1))
    assert d.stage is Stage.AWAITING and "already played" in d.reason
    assert m.step(t_hit + 440 * MS, coming(t_hit + 540 * MS + TE, track=2)).stage is Stage.PREPARATION


def test_ball_lost_while_hitting_falls_back_to_awaiting():
    m = StageMachine(CFG)
    m.hit_planned(record(T0 + 400 * MS), replan=False)
    lost = BallSituation(False, 1, None, None, None, T0)
    d = m.step(T0 + 300 * MS, lost)
    assert d.stage is Stage.AWAITING and d.command is Command.MOVE_AWAITING and "lost" in d.reason
    assert m.hit is None


def test_too_late_gives_the_ball_up():
    m = StageMachine(CFG)
    d = m.step(T0, coming(T0 + 50 * MS))
    assert d.stage is Stage.AWAITING and "too late" in d.reason and m.handled_track == 1


# -- through PlannerCore, with served-ball tracks ------------------------------------------------
def served_track(p0=P0, v0=V0, t_end=1.6):
    """Observations (stamp_ns, p_WB) at 60 Hz of a ball flown by the planner's own ball model."""
    tr = bm.predict_trajectory(p0, v0, 0.0, t_end, 1.0 / 60.0)
    return [(T0 + round(t * 1e9), p) for t, p in zip(tr.t, tr.p_WB, strict=True)]


def feed(core, obs):
    """Feed observations (with the clock) and collect (stamp, stage, trajectories, status) per step."""
    steps = []
    for t, p in obs:
        core.on_clock(t)
        out = core.on_observation(t, p)
        trajs = [o for o in out if isinstance(o, JointTrajectory)]
        (status,) = [o for o in out if isinstance(o, StatusReport)]
        steps.append((t, status.stage, trajs, status))
    return steps


def feed_until_hitting(core, obs):
    """Feed observations until the hitting stage starts; returns the steps and the index of the next one."""
    steps = []
    for i, ob in enumerate(obs):
        steps += feed(core, [ob])
        if steps[-1][1] == "hitting":
            return steps, i + 1
    raise AssertionError(f"never started hitting: {[st.reason for _, _, _, st in steps[-3:]]}")


def new_core(arm, config=CFG, seed=0):
    core = PlannerCore(config, arm, np.random.default_rng(seed))
    core.on_arm_state(T0 - 10 * MS, Q_AWAIT, np.zeros(7))
    return core


def test_served_ball_goes_through_the_four_stages_in_order(arm):
    core = new_core(arm)
    steps = feed(core, served_track())
    stages = [s for _, s, _, _ in steps]
    order = [stages[0]] + [b for a, b in zip(stages, stages[1:], strict=False) if a != b]
    assert order == ["awaiting", "preparation", "hitting", "finishing", "awaiting"], order
    t_prep = next(t for t, s, _, _ in steps if s == "preparation")
    p_prep = dict(served_track())[t_prep]
    assert p_prep[1] < 0.0  # preparation starts once the ball has passed the net
    hit_status = next(st for _, s, _, st in steps if s == "hitting")
    t_start = next(t for t, s, _, _ in steps if s == "hitting")
    assert 0 < hit_status.hit_time_ns - t_start < CFG.t_e * 1e9  # operational timing: started below t_e
    assert abs(hit_status.p_WH[1] - CFG.y_vhp) < 1e-9  # on the virtual hitting plane
    assert core.counters.hit_plans == 1
    t_fin = next(t for t, s, _, _ in steps if s == "finishing")
    assert t_fin >= hit_status.hit_time_ns


def test_replans_when_the_track_changes_by_more_than_d(arm):
    core = new_core(arm)
    obs = served_track()
    steps, i = feed_until_hitting(core, obs)
    t_hit_before = steps[-1][3].hit_time_ns
    p_hit_before = steps[-1][3].p_WH
    # From the next frame on the ball is a slightly faster one (as if it had been misjudged): the
    # virtual hitting point moves by several cm.
    t_switch, p_now = obs[i]
    t_s = (t_switch - T0) / 1e9
    v_now = bm.propagate(P0, V0, t_s)[1] * np.array([1.0, 1.03, 1.0]) + np.array([0.0, 0.0, 0.1])
    tail = bm.predict_trajectory(p_now, v_now, t_s, 1.6, 1.0 / 60.0)
    obs2 = [(T0 + round(t * 1e9), p) for t, p in zip(tail.t, tail.p_WB, strict=True)]
    steps2 = feed(core, obs2)
    assert core.counters.replans >= 1
    replanned = [st for _, s, tr, st in steps2 if tr and s == "hitting"]
    assert replanned, [st.reason for _, _, _, st in steps2[:10]]
    assert "re-plan" in replanned[0].reason
    moved = np.linalg.norm(replanned[0].p_WH - p_hit_before)
    assert moved > CFG.d or abs(replanned[0].hit_time_ns - t_hit_before) > CFG.d_t * 1e9
    # after the last re-plan the estimate stays within d of the plan: no more re-plans at the end
    assert steps2[-1][1] == "awaiting"


def test_lost_ball_falls_back_to_awaiting_with_a_smooth_trajectory(arm):
    core = new_core(arm)
    obs = served_track()
    steps, i = feed_until_hitting(core, obs)
    t_hit = steps[-1][3].hit_time_ns
    last_traj = core.last_trajectory
    # the ball disappears: vision answers "not seen" every frame
    t_last = obs[i - 1][0]
    assert t_hit - t_last > CFG.lost_timeout_ns  # so the loss is noticed before the hit
    steps2 = feed(core, [(t_last + k * 16_666_667, None) for k in range(1, 30)])
    t_back, _, trajs, status = next(x for x in steps2 if x[1] == "awaiting")
    assert t_back - t_last > CFG.lost_timeout_ns
    assert t_back - t_last <= CFG.lost_timeout_ns + 16_666_667
    assert "lost" in status.reason and core.counters.lost_balls == 1
    assert status.p_WH is None and status.hit_time_ns is None
    (back,) = trajs
    assert back.segments[0].t0_ns == t_back + CFG.latency_ns
    # the splice: the new trajectory starts where the old one was at its start time
    s_old = state_at(last_traj, back.segments[0].t0_ns)
    s_new = state_at(back, back.segments[0].t0_ns)
    for a, b in ((s_old.q, s_new.q), (s_old.qd, s_new.qd), (s_old.qdd, s_new.qdd)):
        assert np.allclose(a, b, atol=1e-9)
    assert np.abs(s_old.qd).max() > 0.1  # it was moving: the way back starts from a moving state
    end = state_at(back, back.segments[-1].end_ns)
    assert np.allclose(end.q, Q_AWAIT, atol=1e-9)
    assert [s for _, s, _, _ in steps2[-3:]] == ["awaiting"] * 3


def test_ball_away_from_the_robot_is_awaiting(arm):
    core = new_core(arm)
    away = bm.predict_trajectory([0.2, -1.5, 0.3], [0.0, 5.0, 2.0], 0.0, 0.5, 1.0 / 60.0)
    steps = feed(core, [(T0 + round(t * 1e9), p) for t, p in zip(away.t, away.p_WB, strict=True)])
    assert {s for _, s, _, _ in steps} == {"awaiting"}
    assert "toward the opponent" in steps[-1][3].reason
