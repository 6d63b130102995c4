"""SimWorld: serving, stepping, torque clamping, cameras and their OpenCV calibration."""

import numpy as np
import pytest

from sim_bridge.launcher import BallState
from sim_bridge.world import CameraConfig, SimWorld, WorldConfig


@pytest.fixture(scope="module")
def world():
    w = SimWorld(WorldConfig(cameras=CameraConfig(width=320, height=240)), seed=0)
    yield w
    w.close()


def hold(world: SimWorld) -> np.ndarray:
    """Gravity compensation plus PD on the initial posture (MuJoCo's own bias forces)."""
    d = world.data
    q, qd = world.arm_state().q, world.arm_state().qd
    kp, kd = np.array([200, 300, 100, 50, 10, 10, 2.5]), np.array([7, 15, 5, 2.5, 0.3, 0.3, 0.075])
    return d.qfrc_bias[:7] + kp * (np.array(world.config.q_initial) - q) - kd * qd


def test_step_refuses_bad_torques_and_clamps_to_limits(world):
    world.reset()
    with pytest.raises(ValueError, match="7 finite torques"):
        world.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="7 finite torques"):
        world.step(np.zeros(6))
    world.step(np.full(7, 1e3))
    np.testing.assert_array_equal(world.arm_state().tau_applied, world.tau_max)
    assert world.time_ns == world.config.control_period_ns


def test_frames_at_60_hz_of_simulated_time_with_capture_stamps(world):
    world.reset()
    frames = []
    for _ in range(500):  # 1 s
        frames += world.step(hold(world)).frames
    names = world.config.cameras.names
    assert len(frames) == 60 * len(names) + len(names)  # frames 0..60 inclusive
    stamps = sorted({f.stamp_ns for f in frames})
    for k, stamp in enumerate(stamps):
        assert 0 <= stamp - k * 1_000_000_000 / 60 <= 500_000  # within one physics step after k/60 s
    assert frames[0].image().shape == (240, 320, 3)


def test_serve_from_a_state_is_judged(world):
    world.reset()
    ball_id, aim = world.serve(BallState((0.3, 1.62, 0.1), (0.0, -4.0, 2.0)))
    assert aim is None
    outcomes = []
    for _ in range(1500):
        outcomes += world.step(hold(world)).outcomes
    assert [o.ball_id for o in outcomes] == [ball_id]
    assert outcomes[0].outcome in ("missed", "bad_serve")


def _ball_pixel(image: np.ndarray) -> np.ndarray | None:
    """Centroid of orange pixels [px], OpenCV convention (pixel centres on integers)."""
    r, g, b = (image[..., k].astype(int) for k in range(3))
    mask = (r > 200) & (g > 60) & (g < 170) & (b < 50) & (r - g > 80)  # the racket handle is browner
    if mask.sum() < 3:
        return None
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


@pytest.mark.parametrize("p_WB", [(0.3, -0.6, 0.25), (-0.4, 0.8, 0.4), (0.5, -1.9, 0.1)])
def test_calibration_projects_the_ball_onto_its_rendered_pixels(p_WB):
    w = SimWorld(WorldConfig(), seed=0)  # 640 x 480
    w.serve(BallState(p_WB, (0.0, 0.0, 0.0)))
    for cam in w.config.cameras.names:
        c = w.calibration(cam)
        x = c.K @ (c.R_CW @ np.array(p_WB) + c.t_CW)
        projected = x[:2] / x[2]
        seen = _ball_pixel(w.render(cam))
        assert seen is not None, cam
        # under a pixel: the mask of a 4-6 px disc lit from above is biased upward by about half a pixel
        assert np.linalg.norm(seen - projected) < 1.0, (cam, seen, projected)
    w.close()


def test_each_camera_sees_the_launcher_and_the_hitting_region(world):
    points = [world.config.launcher.p_mouth_W, (0.0, 1.37, 0.6), (0.0, -0.7, 0.9),
              (0.8, -2.0, 0.0), (-0.1, -2.2, 0.6), (0.9, -1.4, 0.5), (0.0, -1.6, -0.2)]
    for cam in world.config.cameras.names:
        c = world.calibration(cam)
        for p in points:
            x = c.R_CW @ np.array(p) + c.t_CW
            u, v, _ = c.K @ x / x[2]
            assert x[2] > 0 and 10 <= u <= c.width - 10 and 10 <= v <= c.height - 10, (cam, p, u, v)
