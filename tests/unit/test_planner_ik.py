"""IK of the hitting posture: racket centre and normal on target, comfort redundancy, limits, hit velocity."""

import math

import numpy as np
import pytest

from services.planner.ik import IKConfig, IKSolver, hit_joint_velocity, normal_basis

Q_COMFORT = np.array((1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3))


def angle(a, b):
    return math.acos(max(-1.0, min(1.0, float(np.dot(a, b)))))


def test_comfort_pose_gives_the_comfort_posture(ik):
    p, n = ik.fk(Q_COMFORT)
    res = ik.solve(p, n)
    assert res.success, res.reason
    assert res.comfort_distance < 1e-3
    assert np.allclose(res.q, Q_COMFORT, atol=1e-3)


def test_hitting_region_targets_are_reached_within_limits(ik, arm):
    rng = np.random.default_rng(3)
    for _ in range(25):
        q = np.clip(Q_COMFORT + rng.normal(0.0, 0.4, 7), ik.lo, ik.hi)
        p, n = ik.fk(q)
        res = ik.solve(p, n)
        assert res.success, res.reason
        p_got, n_got = ik.fk(res.q)
        assert np.linalg.norm(p_got - p) < 1e-3
        assert angle(n_got, n) < math.radians(1.0)
        assert np.all(res.q >= arm.q_min + ik.config.limit_margin - 1e-12)
        assert np.all(res.q <= arm.q_max - ik.config.limit_margin + 1e-12)
        # the redundancy goes to the comfort posture: never farther from it than the posture we came from
        assert res.comfort_distance <= ik.comfort_distance(q) + 1e-3


def test_far_target_is_out_of_reach_with_a_reason(ik):
    res = ik.solve(ik.p_shoulder_W + np.array([0.0, 3.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    assert not res.success
    assert "out of reach" in res.reason
    assert ik.reach_check(ik.p_shoulder_W + np.array([0.0, 3.0, 0.0])) is not None
    assert ik.reach_check(ik.fk(Q_COMFORT)[0]) is None


def test_reachable_point_with_impossible_normal_fails_with_a_reason(ik):
    # Right at the edge of the reach, the racket can only point one way (along the stretched arm).
    p_far = ik.p_shoulder_W + np.array([0.0, 1.14, 0.0])
    res = ik.solve(p_far, np.array([0.0, 1.0, 0.0]))
    assert not res.success
    assert res.reason and "no posture found" in res.reason
    assert res.pos_error > ik.config.tol_p or res.normal_error > ik.config.tol_n


def test_bad_input_is_refused_not_raised(ik):
    res = ik.solve([np.nan, 0.0, 0.0], [0.0, 1.0, 0.0])
    assert not res.success and "not finite" in res.reason
    res = ik.solve([0.3, -2.0, 0.0], [0.0, 0.0, 0.0])
    assert not res.success


def test_deterministic_and_warm_start_keeps_the_branch(ik):
    q = np.clip(Q_COMFORT + np.array([-0.3, 0.5, 0.0, -0.6, 0.1, -0.6, -0.1]), ik.lo, ik.hi)
    p, n = ik.fk(q)
    a, b = ik.solve(p, n), ik.solve(p, n)
    assert np.array_equal(a.q, b.q)
    # a nearby target from the previous solution stays near it (continuity of re-plans)
    c = ik.solve(p + np.array([0.01, 0.0, 0.01]), n, q_warm=a.q)
    assert c.success and c.seed == "warm"
    assert np.max(np.abs(c.q - a.q)) < 0.1


def test_two_sided_racket_takes_the_more_comfortable_face(arm):
    solver = IKSolver(arm, IKConfig(two_sided=True))
    p, n = solver.fk(Q_COMFORT)
    front = solver.solve(p, n)
    assert front.success and not front.back_face
    back = solver.solve(p, -n)  # the back face's normal is -n: the comfort posture again
    assert back.success and back.back_face
    assert np.allclose(back.q, Q_COMFORT, atol=1e-3)


def test_hit_joint_velocity_gives_the_racket_velocity_and_no_tilt(ik):
    q = Q_COMFORT + np.array([-0.2, 0.4, 0.0, -0.5, 0.1, -0.5, -0.1])
    _, n = ik.fk(q)
    v = 2.5 * n
    hv = hit_joint_velocity(ik, q, v, n)
    assert hv.ok, hv.reason
    J = ik.jacobian(q)
    assert np.allclose(J[0:3] @ hv.qd, v, atol=1e-6)
    assert np.allclose(hv.v_W, v, atol=1e-6)
    a, b = normal_basis(n)
    omega = J[3:6] @ hv.qd
    assert abs(a @ omega) < 1e-6 and abs(b @ omega) < 1e-6  # the normal does not turn at the hit
    # position rows only: the minimum-norm solution, which does turn the normal in general
    hv_p = hit_joint_velocity(ik, q, v)
    assert np.allclose(J[0:3] @ hv_p.qd, v, atol=1e-6)
    assert np.linalg.norm(hv_p.qd) <= np.linalg.norm(hv.qd) + 1e-9


def test_hit_joint_velocity_over_the_speed_limit_names_the_joint(ik):
    _, n = ik.fk(Q_COMFORT)
    hv = hit_joint_velocity(ik, Q_COMFORT, 40.0 * n, n)
    assert not hv.ok
    assert "joint" in hv.reason and "rad/s" in hv.reason


def test_config_is_validated():
    with pytest.raises(ValueError):
        IKConfig(weights=(1.0,) * 6)
    with pytest.raises(ValueError):
        IKConfig(weights=(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0))
    with pytest.raises(ValueError):
        IKConfig(tol_p=0.0)
