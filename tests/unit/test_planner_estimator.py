"""Unit tests of services.planner.estimator on simulated noisy balls (truth from ball_model)."""

import numpy as np
import pytest

from services.planner import ball_model as bm
from services.planner.estimator import BallEstimator, EstimatorConfig, UpdateStatus

P = bm.BallModelParams()
FRAME = 1 / 60  # [s] camera period
NOISE = 0.002  # [m] per-axis measurement noise
DELAY = 0.030  # [s] capture-to-processing delay: the planner needs the state "now", not at capture
T0_NS = 1_700_000_000_000_000_000  # wall-clock-like stamps: large integers must not lose precision
Y_PLANE = -1.9  # [m] virtual hitting plane


def serve(rng):
    """A launcher ball from behind the opponent's end, bouncing on the robot's court."""
    p0 = np.array([rng.uniform(-0.3, 0.3), 1.57, 0.15])
    v0 = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-6.5, -5.5), rng.uniform(2.2, 2.8)])
    return p0, v0


def observations(p0, v0, rng, t_start, t_end, t_ref=0.0):
    """(stamp_ns, noisy p_WB, true t, true p, true v) at 60 Hz with a random phase, t_start..t_end [s].

    (p0, v0) is the ball's state at time t_ref [s].
    """
    out = []
    for t in t_start + rng.uniform(0, FRAME) + np.arange(0, t_end - t_start, FRAME):
        p, v, _ = bm.propagate(p0, v0, t - t_ref, P)
        out.append((T0_NS + round(t * 1e9), p + rng.normal(0, NOISE, 3), t, p, v))
    return out


def to_s(stamp_ns):
    return (stamp_ns - T0_NS) * 1e-9


def test_converges_through_the_bounce_with_capture_delay():
    pos_err, vel_err, nees = [], [], []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        p0, v0 = serve(rng)
        t_bounce = bm.find_bounce(p0, v0, params=P).t
        t_cross = bm.predict_plane_crossing(p0, v0, 0.0, Y_PLANE, params=P).t
        est = BallEstimator()
        for stamp, z, t, p, v in observations(p0, v0, rng, 0.0, t_cross):
            status = est.update(stamp, z)
            assert status in (UpdateStatus.INITIALIZING, UpdateStatus.NEW_TRACK, UpdateStatus.ACCEPTED)
            e = est.estimate()
            if e is None or e.n_updates < 10:
                continue
            # Skip frames where "now" or the capture is within a frame of the bounce instant (the
            # truth jumps there, any estimator lags by up to a frame).
            if min(abs(t - t_bounce), abs(t + DELAY - t_bounce)) < FRAME:
                continue
            now = est.predict(stamp + round(DELAY * 1e9))
            p_now, v_now, _ = bm.propagate(p0, v0, t + DELAY, P)
            pos_err.append(np.linalg.norm(now.p_WB - p_now))
            vel_err.append(np.linalg.norm(now.v_WB - v_now))
            err = np.concatenate([e.p_WB - p, e.v_WB - v])
            nees.append(err @ np.linalg.solve(e.P, err))
        c = est.counters
        assert c.tracks_started == 1 and c.rejected_outlier == 0 and c.bounces == 1
        assert est.estimate().robot_court_bounces == 1
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    assert rms(pos_err) < 0.004  # 3-D; the raw observation noise is 3.5 mm 3-D
    assert rms(vel_err) < 0.06
    assert np.percentile(pos_err, 95) < 0.008 and np.percentile(vel_err, 95) < 0.12
    assert 1.0 < np.mean(nees) < 6.0  # covariance consistent (slightly conservative: no true noise)


def test_steady_state_accuracy_before_the_bounce():
    rng = np.random.default_rng(11)
    p0, v0 = serve(rng)
    est = BallEstimator()
    obs = observations(p0, v0, rng, 0.0, 0.4)  # the bounce is at about 0.5 s
    for stamp, z, *_ in obs:
        est.update(stamp, z)
    e = est.estimate()
    _, _, t, p, v = obs[-1]
    assert e.n_updates == len(obs)
    assert np.linalg.norm(e.p_WB - p) < 0.003
    assert np.linalg.norm(e.v_WB - v) < 0.05
    assert np.all(e.p_std < 0.002) and np.all(e.v_std < 0.05)


@pytest.mark.parametrize(("time_to_go", "tol_m", "tol_s"), [(0.15, 0.012, 0.005), (0.3, 0.06, 0.02)])
def test_plane_crossing_prediction(time_to_go, tol_m, tol_s):
    """About 1 cm when the hitting stage would start (0.15 s to go, 0.1 s after the bounce).

    Earlier, just after the bounce, the bounce's velocity noise (bounce_vel_std) still dominates.
    """
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        p0, v0 = serve(rng)
        truth = bm.predict_plane_crossing(p0, v0, 0.0, Y_PLANE, params=P)
        est = BallEstimator()
        for stamp, z, *_ in observations(p0, v0, rng, 0.0, truth.t - time_to_go):
            est.update(stamp, z)
        pred = est.predict_plane_crossing(Y_PLANE)
        assert pred is not None
        assert np.linalg.norm(pred.crossing.p_WB - truth.p_WB) < tol_m
        assert abs(to_s(pred.stamp_ns) - truth.t) < tol_s
        assert pred.stamp_ns == est.estimate().stamp_ns + round(pred.crossing.t * 1e9)


def test_refuses_nan_and_out_of_order():
    rng = np.random.default_rng(2)
    p0, v0 = serve(rng)
    obs = observations(p0, v0, rng, 0.0, 0.3)
    est = BallEstimator()
    for stamp, z, *_ in obs[:6]:
        est.update(stamp, z)
    before = est.estimate()
    assert est.update(obs[6][0], [np.nan, 0.0, 0.0]) is UpdateStatus.REJECTED_INVALID
    assert est.update(obs[6][0], [0.0, np.inf, 0.0]) is UpdateStatus.REJECTED_INVALID
    assert est.update(obs[4][0], obs[4][1]) is UpdateStatus.REJECTED_OUT_OF_ORDER
    assert est.update(obs[5][0], obs[5][1]) is UpdateStatus.REJECTED_OUT_OF_ORDER  # duplicate stamp
    after = est.estimate()
    assert after.stamp_ns == before.stamp_ns and np.array_equal(after.p_WB, before.p_WB)
    c = est.counters
    assert (c.rejected_invalid, c.rejected_out_of_order) == (2, 2)
    assert est.update(obs[6][0], obs[6][1]) is UpdateStatus.ACCEPTED
    with pytest.raises(TypeError):
        est.update(1.5e9, obs[7][1])  # stamps are integer ns
    with pytest.raises(ValueError):
        est.update(obs[7][0], [0.0, 1.0])


def test_rejects_outliers_by_the_gate():
    rng = np.random.default_rng(3)
    p0, v0 = serve(rng)
    est = BallEstimator()
    outliers = 0
    obs = observations(p0, v0, rng, 0.0, 0.45)
    for i, (stamp, z, *_) in enumerate(obs):
        if i > 5 and i % 5 == 0:
            z = z + rng.choice([-1, 1], 3) * 0.05  # a 5 cm misdetection, alone
            assert est.update(stamp, z) is UpdateStatus.REJECTED_OUTLIER
            outliers += 1
        else:
            est.update(stamp, z)
    c = est.counters
    assert c.rejected_outlier == outliers and c.tracks_started == 1
    assert np.linalg.norm(est.estimate().p_WB - obs[-1][3]) < 0.005


def test_new_ball_after_a_gap():
    rng = np.random.default_rng(4)
    est = BallEstimator()
    p0, v0 = serve(rng)
    for stamp, z, *_ in observations(p0, v0, rng, 0.0, 0.3):
        est.update(stamp, z)
    first_id = est.estimate().ball_id
    p1, v1 = serve(rng)
    obs = observations(p1, v1, rng, 1.0, 1.3, t_ref=1.0)  # same clock, 0.7 s later
    assert est.update(obs[0][0], obs[0][1]) is UpdateStatus.INITIALIZING
    assert not est.tracking
    statuses = [est.update(stamp, z) for stamp, z, *_ in obs[1:]]
    assert statuses[1] is UpdateStatus.NEW_TRACK
    e = est.estimate()
    assert e.ball_id == first_id + 1 and est.counters.resets_gap == 1
    assert np.linalg.norm(e.v_WB - obs[-1][4]) < 0.1


def test_new_ball_while_the_old_one_flies_away():
    """The returned ball leaves toward the opponent; the next serve appears at the launcher."""
    rng = np.random.default_rng(5)
    est = BallEstimator()
    leaving_p, leaving_v = np.array([0.2, -1.5, 0.3]), np.array([-0.5, 6.0, 1.5])
    for stamp, z, *_ in observations(leaving_p, leaving_v, rng, 0.0, 0.2):
        est.update(stamp, z)
    assert est.estimate().v_WB[1] > 0
    p1, v1 = serve(rng)
    # the launcher fires before the old ball is out of view: no gap in time
    obs = observations(p1, v1, rng, 0.2, 0.5, t_ref=0.2)
    assert est.update(obs[0][0], obs[0][1]) is UpdateStatus.INITIALIZING
    for stamp, z, *_ in obs[1:]:
        est.update(stamp, z)
    c = est.counters
    assert c.resets_new_ball == 1 and c.tracks_started == 2 and c.rejected_outlier == 0
    assert est.estimate().v_WB[1] < 0


def test_big_jump_to_a_consistent_new_ball():
    rng = np.random.default_rng(6)
    est = BallEstimator()
    p0, v0 = serve(rng)
    for stamp, z, *_ in observations(p0, v0, rng, 0.0, 0.25):
        est.update(stamp, z)
    first_id = est.estimate().ball_id
    p_old, v_old, _ = bm.propagate(p0, v0, 0.25, P)
    p1, v1 = p_old + [0.5, 0.0, 0.3], v_old + [0.3, 0.0, 0.0]  # another ball, 0.6 m away, incoming too
    obs = observations(p1, v1, rng, 0.25, 0.5, t_ref=0.25)
    n = EstimatorConfig().n_reject_reset
    statuses = [est.update(stamp, z) for stamp, z, *_ in obs]
    assert statuses[: n - 1] == [UpdateStatus.REJECTED_OUTLIER] * (n - 1)
    assert statuses[n - 1] is UpdateStatus.NEW_TRACK
    c = est.counters
    assert c.resets_jump == 1 and c.reacquired == 0
    e = est.estimate()
    assert e.ball_id == first_id + 1
    assert np.linalg.norm(e.p_WB - obs[-1][3]) < 0.005


@pytest.mark.parametrize("n_reject_reset", [2, 3])
def test_racket_hit_reacquires_the_same_ball(n_reject_reset):
    """A hit the model does not know about: gate failures near the prediction, same ball id."""
    rng = np.random.default_rng(7)
    p0, v0 = serve(rng)
    truth = bm.predict_plane_crossing(p0, v0, 0.0, Y_PLANE, params=P)
    est = BallEstimator(EstimatorConfig(n_reject_reset=n_reject_reset))
    for stamp, z, *_ in observations(p0, v0, rng, 0.0, truth.t):
        est.update(stamp, z)
    before = est.estimate()
    assert before.robot_court_bounces == 1
    O_W = np.array([-0.3, 6.0, 1.5])
    obs = observations(truth.p_WB, O_W, rng, truth.t, truth.t + 0.2, t_ref=truth.t)
    for stamp, z, *_ in obs:
        est.update(stamp, z)
    c = est.counters
    assert c.reacquired == 1 and c.resets_jump == 0
    e = est.estimate()
    assert e.ball_id == before.ball_id and e.v_WB[1] > 5.0 and e.robot_court_bounces == 1


def test_track_started_after_the_bounce_knows_it_bounced():
    rng = np.random.default_rng(9)
    p0, v0 = serve(rng)
    t_bounce = bm.find_bounce(p0, v0, params=P).t
    truth = bm.predict_plane_crossing(p0, v0, 0.0, Y_PLANE, params=P)
    est = BallEstimator()
    for stamp, z, *_ in observations(p0, v0, rng, t_bounce + 0.01, truth.t - 0.1):
        est.update(stamp, z)
    assert est.estimate().robot_court_bounces == 1  # rising on the robot's court, coming in
    pred = est.predict_plane_crossing(Y_PLANE)
    assert pred is not None and np.linalg.norm(pred.crossing.p_WB - truth.p_WB) < 0.02


def test_predict_is_pure():
    rng = np.random.default_rng(8)
    p0, v0 = serve(rng)
    est = BallEstimator()
    assert est.predict(T0_NS) is None and est.predict_plane_crossing(Y_PLANE) is None
    for stamp, z, *_ in observations(p0, v0, rng, 0.0, 0.2):
        est.update(stamp, z)
    e = est.estimate()
    later = est.predict(e.stamp_ns + 100_000_000)
    assert later.stamp_ns == e.stamp_ns + 100_000_000
    assert np.all(np.diag(later.P) > np.diag(e.P))  # uncertainty grows with the horizon
    e2 = est.estimate()
    assert np.array_equal(e.p_WB, e2.p_WB) and np.array_equal(e.P, e2.P)
    with pytest.raises(ValueError):
        est.predict(e.stamp_ns - 1)
