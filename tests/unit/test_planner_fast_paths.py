"""The planner's fast paths compute what the plain ones do (issue 14: planning in 3 ms).

Each fast path is held to the slow form it replaces: the inlined drag RK4 and the batched Jacobian
propagation bit for bit, the coarse-step shooting and its warm start to the solver's tolerance with the
same checks, and the goal's table flight reused from the shooting equal to a fresh flight with the table.
"""

import math
from dataclasses import replace

import numpy as np
import pytest

from services.planner import ball_model as bm
from services.planner import goal_solver as gs
from services.planner.config import PlannerConfig

P = bm.BallModelParams()
CFG = PlannerConfig()


def _slow_propagate_with_jacobian(p, v, duration, params=P, spin=None):
    """The per-step form: step_jac at every step, Phi = M @ Phi."""
    fl = bm._Flight(params, spin)
    s = bm._state(p, v)
    n, rem = bm._n_steps(duration, fl.h)
    Phi = np.eye(6)
    for h in [fl.h] * n + ([rem] if rem else []):
        s, M, _ = fl.step_jac(s, h)
        Phi = M @ Phi
    return np.array(s[0:3]), np.array(s[3:6]), Phi


def test_inlined_drag_rk4_is_the_generic_rk4_bit_for_bit():
    fl = bm._Flight(P, None)
    rng = np.random.default_rng(0)
    for _ in range(200):
        s = tuple(float(x) for x in np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-12, 12, 3)]))
        h = float(rng.uniform(1e-6, 0.03))
        assert fl.rk4(s, h) == bm._Flight.rk4(fl, s, h) == fl.rk4_stages(s, h)[0]


@pytest.mark.parametrize("spin", [None, [0.0, 40.0, -20.0]])
def test_batched_jacobian_propagation_equals_the_per_step_product(spin):
    params = bm.BallModelParams(magnus_coeff=0.001) if spin is not None else P
    rng = np.random.default_rng(1)
    bounced = 0
    for _ in range(150):
        # around the table's surface and edges, so that some flights bounce inside the interval
        p0 = np.array([rng.uniform(-0.9, 0.9), rng.uniform(-1.5, 1.5), rng.uniform(-0.01, 0.3)])
        v0 = np.array([rng.uniform(-2, 2), rng.uniform(-7, 7), rng.uniform(-5, 1)])
        d = float(rng.uniform(0.0, 0.06))
        p, v, Phi, bounces = bm.propagate_with_jacobian(p0, v0, d, params, spin)
        ps, vs, Phis = _slow_propagate_with_jacobian(p0, v0, d, params, spin)
        bounced += bool(bounces)
        assert np.array_equal(p, ps) and np.array_equal(v, vs)
        np.testing.assert_allclose(Phi, Phis, rtol=1e-12, atol=1e-14)
    assert bounced >= 10  # the contact branch was exercised


def _flags(goal: gs.Goal) -> tuple:
    return goal.feasible, goal.infeasible, goal.clears_net, goal.lands_on_table, goal.clears_table_end


def _cases(n: int, seed: int):
    rng = np.random.default_rng(seed)
    for i in range(n):
        p_e = np.array([rng.uniform(-0.5, 0.6), rng.uniform(-2.0, -1.7), rng.uniform(0.0, 0.5)])
        I_W = np.array([rng.uniform(-1, 1), rng.uniform(-6, -3), rng.uniform(-1, 3)])
        if i % 5:
            target = CFG.goal.sample(rng)
        else:  # wilder targets: off the table, into the net, short
            target = gs.GoalTarget(rng.uniform(-0.9, 0.9), rng.uniform(0.05, 1.6), rng.uniform(0.1, 0.6))
        yield p_e, I_W, target


def _in_distribution(t: gs.GoalTarget) -> bool:
    g = CFG.goal
    return all(lo <= x <= hi for x, (lo, hi) in ((t.x_b, g.x_b_range), (t.y_b, g.y_b_range), (t.z_n, g.z_n_range)))


def test_coarse_shooting_and_warm_start_give_the_exact_solvers_goals():
    """The same goals as shooting at the model's step from J = I, to tol. One exception, only for targets
    outside the goal distribution: where the cold start's first flight gives up (no convergence), a warm
    start may converge to a goal that meets tol at the model's step."""
    exact = gs.GoalSolverConfig(coarse_dt=0.0)
    memory = gs.ShootingMemory()
    rescued = 0
    for p_e, I_W, target in _cases(120, 2):
        ref = gs.solve_goal(p_e, I_W, target, P, exact)
        for warm, goal in enumerate((gs.solve_goal(p_e, I_W, target, P),
                                     gs.solve_goal(p_e, I_W, target, P, memory=memory))):
            if warm and ref.infeasible is gs.Infeasible.NO_CONVERGENCE and goal.feasible:
                assert goal.converged and not _in_distribution(target)
                rescued += 1
                continue
            assert _flags(goal) == _flags(ref)
            if ref.feasible:
                assert goal.converged and np.max(np.abs(goal.residual[~np.isnan(goal.residual)]),
                                                 initial=0.0) <= exact.tol
                np.testing.assert_allclose(goal.O_W, ref.O_W, atol=1e-5)  # [m/s]: 1e-6 m of miss
                assert np.array_equal(np.isnan(goal.residual), np.isnan(ref.residual))
    assert rescued <= 3


def test_the_answer_step_gives_the_goals_of_the_models_step():
    """Flying the answer on a 10 ms step (answer_dt) instead of the ball model's 2 ms: the same checks, and
    an O_W whose miss on the model's own step is within the solver's tolerance (the two flights differ
    by < 1e-8 m: benchmarks/goal_step_error.py)."""
    on_model = gs.GoalSolverConfig(answer_dt=0.0)
    assert gs.GoalSolverConfig().answer_dt == 0.01
    compared = 0
    for p_e, I_W, target in _cases(120, 7):
        ref = gs.solve_goal(p_e, I_W, target, P, on_model)
        goal = gs.solve_goal(p_e, I_W, target, P)
        assert _flags(goal) == _flags(ref)
        if not ref.feasible:
            continue
        compared += 1
        np.testing.assert_allclose(goal.O_W, ref.O_W, atol=1e-5)  # [m/s]: 1e-6 m of miss
        net, land = bm.fly_outgoing(p_e, goal.O_W, 0.0, P, on_model.t_max, table=False)  # as the shooting flies
        miss = [net.p_WB[2] - target.z_n, land.p_WB[0] - target.x_b, land.p_WB[1] - target.y_b]
        assert np.max(np.abs(miss)) <= 1.05 * on_model.tol  # flown on the model's 2 ms step
    assert compared > 60


def _assert_checks_are_a_fresh_flights(p_e: np.ndarray, target: gs.GoalTarget, goal: gs.Goal) -> None:
    """The goal's net and bounce checks, times and residual are find_net_crossing's and find_bounce's, flying
    O_W with the table afresh."""
    config = gs.GoalSolverConfig()
    answer_model = replace(P, dt=config.answer_dt)  # the goal's flights are on the answer's step
    net = bm.find_net_crossing(p_e, goal.O_W, 0.0, answer_model, config.t_max)
    bounce = bm.find_bounce(p_e, goal.O_W, 0.0, answer_model, config.t_max)
    assert goal.clears_net == bool(net is not None and net.clears_net and net.n_bounces == 0)
    assert goal.lands_on_table == bool(bounce is not None and bounce.on_opponent_court)
    assert (goal.t_net == net.t) if net is not None else math.isnan(goal.t_net)
    assert (goal.t_bounce == bounce.t) if bounce is not None else math.isnan(goal.t_bounce)
    if net is not None and bounce is not None:
        expected = [net.p_WB[2] - target.z_n, bounce.p_WB[0] - target.x_b, bounce.p_WB[1] - target.y_b]
        assert np.array_equal(goal.residual, np.array(expected))


def test_the_goals_flight_with_the_table_is_a_fresh_one():
    """solve_goal reuses the shooting's last flight for its net and bounce checks when it may: the same
    numbers as find_net_crossing and find_bounce flying O_W with the table."""
    for p_e, I_W, target in _cases(120, 3):
        goal = gs.solve_goal(p_e, I_W, target, P)
        if not goal.feasible:
            continue
        _assert_checks_are_a_fresh_flights(p_e, target, goal)


def test_a_warm_start_takes_fewer_iterations():
    cold, warm, memory = [], [], gs.ShootingMemory()
    for p_e, _, target in _cases(40, 4):
        a = gs.shoot_outgoing_velocity(p_e, target, P)
        b = gs._shoot(p_e, target, P, gs.GoalSolverConfig(), None, memory)[0]
        if a.converged:
            cold.append(a.iterations)
            warm.append(b.iterations)
    assert np.mean(warm) < np.mean(cold)


def test_goal_solver_config_is_checked():
    with pytest.raises(ValueError, match="coarse_dt"):
        gs.GoalSolverConfig(coarse_dt=-1.0)
    with pytest.raises(ValueError, match="answer_dt"):
        gs.GoalSolverConfig(answer_dt=-0.01)


def test_the_out_of_reach_table_is_not_sampled_and_the_plans_are_the_same():
    """The real table is beyond the racket's reach from this mount, so the racket-table check cannot fail
    and its grid positions are skipped; computing them anyway gives the same plans."""
    from services.arm_model import load_arm_model
    from services.planner.trajectory_planner import JointState, TrajectoryPlanner

    arm = load_arm_model()
    fast = TrajectoryPlanner(arm)
    slow = TrajectoryPlanner(arm)
    slow.table_in_reach = True
    assert not fast.table_in_reach
    assert TrajectoryPlanner(arm, fast.checks.__class__(table_half_y=2.5)).table_in_reach  # a table under the arm
    rng = np.random.default_rng(5)
    start = JointState.at_rest(CFG.q_preparation)
    for _ in range(20):
        q_hit = np.asarray(CFG.q_preparation) + rng.uniform(-0.5, 0.5, 7)
        qd_hit = rng.uniform(-3, 3, 7)
        a = fast.hitting(0, start, q_hit, qd_hit, 380_000_000, q_hit + 0.1 * qd_hit, 0.3)
        b = slow.hitting(0, start, q_hit, qd_hit, 380_000_000, q_hit + 0.1 * qd_hit, 0.3)
        assert (a.ok, a.reason, a.peak_torque_ratio, a.peak_velocity_ratio) == \
               (b.ok, b.reason, b.peak_torque_ratio, b.peak_velocity_ratio)


# -- second round (issue 14, item 2) ------------------------------------------------------------------


def _free_flight_per_step(fl, s, t_max, want_net, watch_y):
    """ball_model._outgoing_free as one fl.rk4 call per step (its form before the compiled loop)."""
    h, r = fl.h, fl.r
    floor = fl.params.floor_z + r
    net = land = mark = None
    elapsed = 0.0
    for k in range(math.ceil(t_max / h)):
        s1 = fl.rk4(s, h)
        if net is None and s[1] < 0.0 <= s1[1]:
            tau = fl.plane_time(s, s1, h, 1, 0.0, with_contact=False)
            net = (elapsed + tau, fl.rk4(s, tau) if tau > 0.0 else s, 0)
        if land is None and s[2] >= r > s1[2]:
            tau = fl.plane_time(s, s1, h, 2, r, with_contact=False)
            sc = fl.rk4(s, tau)
            land = (elapsed + tau, bm._Contact(tau, sc, fl.bounce(sc), fl))
        if mark is None and s[1] < watch_y <= s1[1]:
            mark = (k, s, s1)
        s = s1
        elapsed += h
        if land is not None and (net is not None or not want_net):
            break
        if s1[2] < floor:
            break
    return net, land, mark


@pytest.mark.parametrize("dt", [P.dt, 0.02])
@pytest.mark.parametrize("spin", [False, True])
def test_the_compiled_free_flight_is_the_per_step_flight_bit_for_bit(dt, spin):
    """_outgoing_free (its steps in flight_kernels.free_to_event) flies the same steps and events as a call of
    fl.rk4 per step, with and without the Magnus term, and its table-end mark is that flight's step across
    y = -1.37 (the robot's table end)."""
    params = replace(SIM_BALL if spin else P, dt=dt)
    rng = np.random.default_rng(8)
    events = marks = 0
    for _ in range(300):
        s = (rng.uniform(-0.8, 0.8), rng.uniform(-2.3, -1.2), rng.uniform(-0.3, 0.4),
             rng.uniform(-2, 2), rng.uniform(3, 9), rng.uniform(-1, 4))
        w = rng.uniform(-150, 150, 3) if spin else None
        for want_net in (True, False):
            fast = bm._outgoing_free(bm._Flight(params, w, table=False), s, 3.0, want_net, -params.half_length)
            slow = _free_flight_per_step(bm._Flight(params, w, table=False), s, 3.0, want_net, -params.half_length)
            assert repr(fast) == repr(slow)
            events += fast[1] is not None
            marks += fast[2] is not None
    assert events > 300 and marks > 100


def test_the_table_end_check_from_the_shootings_flight_is_a_fresh_one():
    """solve_goal's clears_table_end, read from the shooting's last flight, equals flying O_W again."""
    seen = 0
    for p_e, I_W, target in _cases(120, 6):
        goal = gs.solve_goal(p_e, I_W, target, P)
        if goal.feasible:
            seen += 1
            assert goal.clears_table_end == gs._clears_table_end(p_e, goal.O_W, P, None)
    assert seen > 60


def test_the_goals_flight_with_the_table_is_a_fresh_one_from_low_hitting_points():
    """Hitting points below the table's height (behind its end) also reuse the shooting's flight: the same
    numbers as find_net_crossing and find_bounce."""
    rng = np.random.default_rng(9)
    low = 0
    for i in range(150):
        p_e = np.array([rng.uniform(-0.5, 0.6), rng.uniform(-2.0, -1.7), rng.uniform(-0.35, 0.03)])
        I_W = np.array([rng.uniform(-1, 1), rng.uniform(-6, -3), rng.uniform(-1, 3)])
        target = CFG.goal.sample(rng) if i % 5 else gs.GoalTarget(rng.uniform(-0.9, 0.9), rng.uniform(0.05, 1.6),
                                                                   rng.uniform(0.1, 0.6))
        goal = gs.solve_goal(p_e, I_W, target, P)
        if not goal.feasible:
            continue
        low += p_e[2] < P.ball_radius
        _assert_checks_are_a_fresh_flights(p_e, target, goal)
    assert low > 100


def test_one_grid_pass_for_all_segments_gives_the_per_segment_numbers():
    """check() evaluates the grids of all segments in one Horner pass: the same states as per segment."""
    from interfaces.trajectory import eval_quintic, quintic_segment, sample_times_s

    rng = np.random.default_rng(10)
    for _ in range(30):
        segs = [quintic_segment(0, float(rng.uniform(0.05, 0.6)), *rng.normal(size=(6, 7))) for _ in range(2)]
        grids = [sample_times_s(0.0, s.duration_s, 0.002) for s in segs]
        rows = np.repeat(np.stack([s.coeffs for s in segs], axis=1), [g.size for g in grids], axis=1)
        together = eval_quintic(rows, np.concatenate(grids)[:, None])
        apart = [eval_quintic(s.coeffs, g[:, None]) for s, g in zip(segs, grids, strict=True)]
        for k in range(3):
            assert np.array_equal(together[k], np.concatenate([a[k] for a in apart]))


def test_a_near_hitting_point_starts_the_ik_from_the_last_posture():
    """The next attempt at (nearly) the same hitting point is warm-started from the last IK solution: fewer
    iterations, a posture as comfortable (to 1e-4 rad), and ik_warm_radius = 0 turns it off."""
    from dataclasses import replace

    from services.arm_model import load_arm_model
    from services.planner.core import PlannerCore
    from services.planner.fsm import VirtualHittingPoint
    from services.planner.trajectory_planner import JointState

    arm = load_arm_model()
    start = JointState.at_rest(CFG.q_preparation)
    rng = np.random.default_rng(0)
    p_launch = np.array([0.0, 1.62, 0.10])
    results = {}
    for radius in (0.05, 0.0):
        core = PlannerCore(replace(CFG, ik_warm_radius=radius), arm, np.random.default_rng(1))
        rng = np.random.default_rng(12)
        out = []
        while len(out) < 24:
            v0 = np.array([rng.uniform(0.3, 1.6), rng.uniform(-7.8, -6.4), rng.uniform(1.7, 2.6)])
            c = bm.predict_plane_crossing(p_launch, v0, 0.0, CFG.y_vhp)
            if c is None:
                continue
            vhp = VirtualHittingPoint(CFG.y_vhp, c.p_WB, c.v_WB, round(0.38e9))
            for _ in range(3):
                a = core.attempt_hit(0, start, vhp, CFG.goal.sample(rng))
                if a.ik is not None:
                    out.append(a.ik)
        results[radius] = out
    warm, cold = results[0.05], results[0.0]
    assert all(r.seed != "warm" for r in cold)
    assert sum(r.seed == "warm" for r in warm) >= 8
    both = [(w, c) for w, c in zip(warm, cold, strict=True) if w.success and c.success]
    assert len(both) >= 15
    assert np.mean([w.iterations for w, _ in both]) < np.mean([c.iterations for _, c in both])
    assert all(w.comfort_distance <= c.comfort_distance + 1e-4 for w, c in both)
    with pytest.raises(ValueError, match="ik_warm_radius"):
        PlannerConfig(ik_warm_radius=-0.1)


# -- third round (issue 14, item 2, with issue 15's planner: spin, the flight's candidates) ----------------------------

SIM_BALL = bm.BallModelParams(table_friction=0.201, table_rolling_ratio=0.598, table_rolling_slope=0.0005,
                              table_restitution=0.846, spin_lever=1.047, spin_lever_slope=0.039,
                              magnus_coeff=0.00372, spin_decay=0.0134)  # configs/sim.toml's [planner.ball]


def _acc_stages(fl, s, h):
    """rk4_stages from acc() calls (its form before the inlining)."""
    px, py, pz, vx, vy, vz = s
    a1 = fl.acc(vx, vy, vz)
    v2 = (vx + 0.5 * h * a1[0], vy + 0.5 * h * a1[1], vz + 0.5 * h * a1[2])
    a2 = fl.acc(*v2)
    v3 = (vx + 0.5 * h * a2[0], vy + 0.5 * h * a2[1], vz + 0.5 * h * a2[2])
    a3 = fl.acc(*v3)
    v4 = (vx + h * a3[0], vy + h * a3[1], vz + h * a3[2])
    a4 = fl.acc(*v4)
    h6 = h / 6.0
    v1 = (vx, vy, vz)
    s1 = tuple(s[i] + h6 * (v1[i] + 2.0 * (v2[i] + v3[i]) + v4[i]) for i in range(3)) + tuple(
        v1[i] + h6 * (a1[i] + 2.0 * (a2[i] + a3[i]) + a4[i]) for i in range(3))
    return s1, (*v1, *v2, *v3, *v4)


def _random_states(rng, n):
    """Balls over and around the table, some about to touch it, with spin or without."""
    for i in range(n):
        s = (float(rng.uniform(-0.9, 0.9)), float(rng.uniform(-1.6, 1.6)), float(rng.uniform(-0.01, 0.4)),
             float(rng.uniform(-2, 2)), float(rng.uniform(-8, -2)), float(rng.uniform(-4, 2)))
        yield s, (None if i % 5 == 0 else rng.uniform(-120, 120, 3))


@pytest.mark.parametrize("params", [P, SIM_BALL])
def test_inlined_stage_velocities_are_the_acc_form_bit_for_bit(params):
    rng = np.random.default_rng(20)
    for s, w in _random_states(rng, 300):
        fl = bm._Flight(params, w)
        h = float(rng.uniform(1e-5, 0.02))
        assert fl.rk4_stages(s, h) == _acc_stages(fl, s, h)
        assert fl.rk4_stages(s, h)[0] == fl.rk4(s, h)


def _per_step(fl, s, n, stop_y=-math.inf, floor_z=-math.inf):
    """_Flight.steps' loop as step() + advance() per step."""
    states, spins, contacts = [], [], []
    for _ in range(n):
        s1, c = fl.step(s, fl.h)
        if s[1] > stop_y >= s1[1]:
            return states, spins, contacts, fl, True
        if c is not None:
            contacts.append(c)
        fl = fl.advance(c, fl.h)
        states.append(s1)
        spins.append(fl.w)
        s = s1
        if s1[2] < floor_z:
            break
    return states, spins, contacts, fl, False


@pytest.mark.parametrize("dt", [0.002, 0.01])
def test_steps_are_the_per_step_flight_bit_for_bit(dt):
    """_Flight.steps (a spinning ball's free steps inlined) = step() and advance() per step: states, spins, the
    contacts, the flight after, and where it stops (before the step across stop_y, after the one below floor_z)."""
    from dataclasses import replace

    params = replace(SIM_BALL, dt=dt)
    rng = np.random.default_rng(21)
    contacts = stops = 0
    for s, w in _random_states(rng, 200):
        stop_y, floor_z = (float(rng.uniform(-2.2, 0.5)), -0.74) if rng.uniform() < 0.5 else (-math.inf, -math.inf)
        fast = bm._Flight(params, w).steps(s, 150, stop_y, floor_z)
        slow = _per_step(bm._Flight(params, w), s, 150, stop_y, floor_z)
        assert fast[0] == slow[0] and fast[1] == slow[1] and fast[4] == slow[4]
        assert [c.s_in for c in fast[2]] == [c.s_in for c in slow[2]]
        assert (fast[3].w, fast[3].wn, fast[3].mw) == (slow[3].w, slow[3].wn, slow[3].mw)
        contacts += bool(fast[2])
        stops += fast[4]
    assert contacts > 50 and stops > 30


def _plane_crossing_per_step(p_WB, v_WB, y_plane, after_bounce, params, spin_W, t_max=2.0):
    """predict_plane_crossing as one step() per step (its form before _Flight.steps)."""
    fl = bm._Flight(params, spin_W)
    s = bm._state(p_WB, v_WB)
    floor = params.floor_z + params.ball_radius
    need_bounce, bounces, elapsed, h = after_bounce, 0, 0.0, fl.h
    for _ in range(math.ceil(t_max / h)):
        s1, c = fl.step(s, h)
        if s[1] > y_plane >= s1[1]:
            tau = fl.plane_time(s, s1, h, 1, y_plane, with_contact=True)
            sc, cb = fl.step(s, tau)
            if sc[4] < 0.0 and (not need_bounce or (cb is not None and cb.s_in[1] < 0.0)):
                w = (cb.after if cb is not None else fl).w
                return (elapsed + tau, sc, bounces + (cb is not None), w)
        if c is not None:
            bounces += 1
            need_bounce = need_bounce and not c.s_in[1] < 0.0
        s = s1
        fl = fl.advance(c, h)
        elapsed += h
        if s[2] < floor:
            return None
        if not fl.mag and s[1] < y_plane and s[4] <= 0.0 and not need_bounce:
            return None
    return None


@pytest.mark.parametrize("dt", [0.002, 0.01])
def test_plane_crossings_with_spin_are_the_per_step_search(dt):
    from dataclasses import replace

    params = replace(SIM_BALL, dt=dt)
    rng = np.random.default_rng(22)
    found = 0
    for s, w in _random_states(rng, 150):
        for y in (-1.55, -1.85, -2.2):
            for after in (True, False):
                fast = bm.predict_plane_crossing(s[0:3], s[3:6], 0.0, y, after, params, spin_W=w)
                slow = _plane_crossing_per_step(s[0:3], s[3:6], y, after, params, w)
                assert (fast is None) == (slow is None)
                if fast is not None:
                    t, sc, nb, w_c = slow
                    assert fast.t == t and fast.n_bounces == nb
                    assert tuple(fast.p_WB) + tuple(fast.v_WB) == sc and tuple(fast.w_WB) == w_c
                    found += 1
    assert found > 300


def test_the_candidate_flight_until_fallen_is_the_full_flights_start():
    """predict_trajectory(until_fallen=True) ends at the first sample below the floor (the ball cannot rise back)
    and is the start of the full flight; the grid path equals the general one (samples between grid points)."""
    rng = np.random.default_rng(23)
    params = bm.BallModelParams(**{**SIM_BALL.__dict__, "dt": 0.01})
    cut = 0
    for s, w in _random_states(rng, 100):
        full = bm.predict_trajectory(s[0:3], s[3:6], 0.0, 2.0, 0.01, params, spin_W=w)
        short = bm.predict_trajectory(s[0:3], s[3:6], 0.0, 2.0, 0.01, params, spin_W=w, until_fallen=True)
        n = len(short.t)
        for a, b in ((short.t, full.t), (short.p_WB, full.p_WB), (short.v_WB, full.v_WB), (short.w_WB, full.w_WB)):
            assert np.array_equal(a, b[:n])
        if n < len(full.t):
            cut += 1
            floor = params.floor_z + params.ball_radius
            assert short.p_WB[-1, 2] < floor and np.all(short.p_WB[:-1, 2] >= floor)
            assert np.all(full.p_WB[n:, 2] < short.p_WB[-1, 2])  # all later samples lower still
        # the generic loop (a sample every other grid point: no fast path) has the same grid points
        half = bm.predict_trajectory(s[0:3], s[3:6], 0.0, 2.0, 0.02, params, spin_W=w)
        assert np.array_equal(half.p_WB, full.p_WB[::2]) and np.array_equal(half.w_WB, full.w_WB[::2])
    assert cut > 50


def test_the_kalman_update_is_filterpys_bit_for_bit():
    from filterpy.kalman import KalmanFilter

    from services.planner.estimator import _kalman_update

    rng = np.random.default_rng(24)
    for n in (6, 9):
        for _ in range(50):
            A = rng.normal(size=(n, n))
            P0, x0, z = A @ A.T + 1e-3 * np.eye(n), rng.normal(size=(n, 1)), rng.normal(size=3)
            kfs = []
            for _ in range(2):
                kf = KalmanFilter(dim_x=n, dim_z=3)
                kf.x, kf.P = x0.copy(), P0.copy()
                kf.H = np.hstack([np.eye(3), np.zeros((3, n - 3))])
                kf.R = 4e-6 * np.eye(3)
                kfs.append(kf)
            kfs[0].update(z)
            _kalman_update(kfs[1], z)
            assert np.array_equal(kfs[0].x, kfs[1].x) and np.array_equal(kfs[0].P, kfs[1].P)


def test_the_estimators_prior_is_its_eye_matrix_form():
    """_predict's Q (written on the diagonals) and the 9-D transition (its decay on the diagonal): the sums of the
    eye-matrix form they replace, bit for bit, through a served ball (bounce included)."""
    from services.planner.estimator import BallEstimator, EstimatorConfig

    cfg = EstimatorConfig(spin_std=30.0, bounce_pos_std=0.003)
    est = BallEstimator(cfg, SIM_BALL)
    tr = bm.predict_trajectory([0.1, 1.5, 0.2], [0.6, -7.0, 1.0], 0.0, 0.9, 1 / 60, SIM_BALL)
    rng = np.random.default_rng(25)
    checked = 0
    for t, p in zip(tr.t, tr.p_WB, strict=True):
        track = est._track
        if track is not None:
            stamp = round(t * 1e9)
            x_pred, P_pred, bounces, _ = est._predict(track, stamp)
            dt, eye, q, nb = (stamp - track.stamp_ns) * 1e-9, np.eye(3), cfg.accel_psd, len(bounces)
            Q = np.zeros((9, 9))
            Q[0:3, 0:3] = q * dt**3 / 3.0 * eye
            Q[0:3, 3:6] = Q[3:6, 0:3] = q * dt**2 / 2.0 * eye
            Q[0:3, 0:3] += nb * cfg.bounce_pos_std**2 * eye
            Q[3:6, 3:6] = (q * dt + nb * cfg.bounce_vel_std**2) * eye
            Q[6:9, 6:9] = (cfg.spin_psd * dt + nb * cfg.bounce_spin_std**2) * eye
            x = track.kf.x.reshape(-1)
            _, _, _, Phi6, _ = bm.propagate_spin_with_jacobian(x[0:3], x[3:6], dt, SIM_BALL, x[6:9])
            Phi = est._spin_jacobian(x, dt, Phi6, x_pred[3:6], x_pred[6:9], bool(bounces))
            if not bounces:
                decay = np.eye(9)
                decay[6:9, 6:9] *= 1.0 / (1.0 + SIM_BALL.spin_decay * float(np.linalg.norm(x[6:9])) * dt)
                assert np.array_equal(Phi[6:9, 6:9], decay[6:9, 6:9])
            P = Phi @ track.kf.P @ Phi.T + Q
            assert np.array_equal(P_pred, 0.5 * (P + P.T))
            checked += 1
        est.update(round(t * 1e9), p + rng.normal(0.0, 0.002, 3))
    assert checked > 40 and est.counters.bounces >= 1


def test_the_estimate_is_one_object_until_the_next_update():
    from services.planner.estimator import BallEstimator

    est = BallEstimator()
    for k, p in enumerate(([0.0, 1.0, 0.3], [0.0, 0.9, 0.3], [0.0, 0.8, 0.29], [0.0, 0.7, 0.28])):
        est.update(k * 16_666_667, p)
    a = est.estimate()
    assert a is est.estimate()
    est.update(4 * 16_666_667, [0.0, 0.6, 0.27])
    b = est.estimate()
    assert b is not a and b.stamp_ns > a.stamp_ns
    est.reset()
    assert est.estimate() is None


def test_the_hitting_point_is_predicted_only_when_the_machine_reads_it():
    """A core that skips the prediction when StageMachine.reads_hitting_point is False (finishing, the ball already
    played) answers every observation as one that always predicts it: the same statuses and trajectories, with
    configs/sim.toml's planner, over served balls in the open loop (the ball flies on past the hit)."""
    from pathlib import Path

    from interfaces.messages import JointTrajectory
    from runtime.deployment import load_deployment, section
    from services.arm_model import load_arm_model
    from services.planner import fsm
    from services.planner.config import split_config
    from services.planner.core import PlannerCore

    cfg = split_config(section(load_deployment(Path(__file__).parents[2] / "configs" / "sim.toml"), "planner"))[1]
    arm = load_arm_model()
    p_launch = np.array([0.0, 1.62, 0.10])
    rng = np.random.default_rng(26)
    skipped = 0
    for k in range(4):
        v0 = np.array([rng.uniform(0.3, 1.6), rng.uniform(-7.8, -6.4), rng.uniform(1.7, 2.6)])
        tr = bm.predict_trajectory(p_launch, v0, 0.0, 1.6, 1 / 60, cfg.ball)
        noise = rng.normal(0.0, 0.002, tr.p_WB.shape)
        answers = []
        for always in (False, True):
            core = PlannerCore(cfg, arm, np.random.default_rng(k))
            if always:
                core.fsm.reads_hitting_point = lambda t_ns, track_id: True
            core.on_arm_state(0, np.array(cfg.q_awaiting), np.zeros(7))
            out = []
            for t, p, e in zip(tr.t, tr.p_WB, noise, strict=True):
                stamp = round(t * 1e9)
                core.on_clock(stamp)
                if not always and not core.fsm.reads_hitting_point(stamp, None if core.estimator.estimate() is None
                                                                   else core.estimator.estimate().ball_id):
                    skipped += core.stage is fsm.Stage.FINISHING or core.fsm.handled_track is not None
                for o in core.on_observation(stamp, p + e):
                    if isinstance(o, JointTrajectory):
                        out.append((o.seq, [(g.t0_ns, g.duration_s, g.coeffs.tobytes()) for g in o.segments]))
                    else:
                        out.append((o.stage, o.reason, o.hit_time_ns, None if o.p_WH is None else o.p_WH.tobytes()))
            answers.append(out)
        assert answers[0] == answers[1]
    assert skipped > 40


def test_the_compiled_loops_compile_without_a_cache_where_none_can_be_kept(tmp_path):
    """A read-only install with no writable cache folder: numba refuses cache=True ("no locator available");
    the loops are then compiled for the process instead of failing the planner's import."""
    import subprocess
    import sys
    from pathlib import Path

    source = Path(bm.__file__).with_name("flight_kernels.py")
    (tmp_path / "fk_copy.py").write_text(source.read_text())
    script = (
        "import numba.core.caching as c\n"
        "def refuse(self, *a, **k):\n"
        "    raise RuntimeError('cannot cache function: no locator available')\n"
        "c.FunctionCache.__init__ = refuse\n"
        "import numpy as np, fk_copy as fk\n"
        "s = np.array([0.0, -1.0, 0.3, 0.0, 5.0, 1.0])\n"
        "print(fk.free_to_event(s, np.zeros(3), False, np.array([0.002, 0.1, 9.81, 0.0, 0.02, 0.76, 1.37]), 10, 0.0,"
        " True, True, -np.inf, -1.0, np.empty(6)))\n")
    out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(10, 2, 0.020000000000000004)"
    assert not list(tmp_path.glob("**/*.nbi"))  # nothing cached
