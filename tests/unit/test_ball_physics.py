"""The ball against published numbers: ITTF bounce, C_D 0.5 drag, terminal speed, racket restitution."""

import mujoco
import numpy as np
import pytest

from sim_bridge.launcher import set_ball_aerodynamics
from sim_bridge.world import DEFAULT_SCENE

R = 0.02  # ball radius [m]
Q_FIXED = np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0])  # arm posture for the racket tests [rad]


class Ball:
    """The real scene, with helpers to place the ball and to hold the arm immovable."""

    def __init__(self) -> None:
        self.m = mujoco.MjModel.from_xml_path(str(DEFAULT_SCENE))
        set_ball_aerodynamics(self.m, magnus=False)  # as SimWorld does
        self.d = mujoco.MjData(self.m)
        j = self.m.joint("ball_free")
        self.qa, self.va = j.qposadr[0], j.dofadr[0]

    def place(self, p, v, w=(0, 0, 0)) -> None:
        mujoco.mj_resetData(self.m, self.d)
        self.d.qpos[:7] = Q_FIXED
        self.d.qpos[self.qa:self.qa + 3] = p
        self.d.qpos[self.qa + 3:self.qa + 7] = (1, 0, 0, 0)
        self.d.qvel[self.va:self.va + 3] = v
        self.d.qvel[self.va + 3:self.va + 6] = w
        mujoco.mj_forward(self.m, self.d)

    def step(self, hold_arm: bool = False) -> None:
        if hold_arm:
            self.d.qpos[:7] = Q_FIXED
            self.d.qvel[:7] = 0.0
        mujoco.mj_step(self.m, self.d)

    @property
    def p(self) -> np.ndarray:
        return self.d.qpos[self.qa:self.qa + 3].copy()

    @property
    def v(self) -> np.ndarray:
        return self.d.qvel[self.va:self.va + 3].copy()


@pytest.fixture()
def ball():
    return Ball()


@pytest.mark.parametrize("drop_height", [0.298, 0.300, 0.3013])
def test_ittf_drop_from_30_cm_rebounds_22_to_24_cm(ball, drop_height):
    ball.place([0.3, -0.5, drop_height + R], [0, 0, 0])
    bounced, apex = False, 0.0
    for _ in range(int(1.0 / ball.m.opt.timestep)):
        ball.step()
        bounced |= ball.d.ncon > 0
        if bounced and ball.d.ncon == 0:
            apex = max(apex, ball.p[2])
    assert bounced
    assert 0.22 <= apex - R <= 0.24


def test_horizontal_throw_loses_speed_as_c_d_half_predicts(ball):
    ball.place([0, 5.0, 3.0], [0, -10.0, 0])  # clear of table, net and arm for 0.5 s
    for _ in range(int(0.5 / ball.m.opt.timestep)):
        ball.step()
    decay_sim = 10.0 - np.linalg.norm(ball.v)
    # Reference: m dv/dt = m g - 0.5 rho C_D A |v| v, rho 1.2, C_D 0.5, integrated finely.
    k = 0.5 * 1.2 * 0.5 * np.pi * R**2 / 0.0027
    v, dt = np.array([0, -10.0, 0]), 1e-5
    for _ in range(int(0.5 / dt)):
        v = v + (np.array([0, 0, -9.81]) - k * np.linalg.norm(v) * v) * dt
    decay_ref = 10.0 - np.linalg.norm(v)
    assert abs(decay_sim - decay_ref) < 0.05 * decay_ref


def test_terminal_speed_between_8_and_9_5(ball):
    ball.place([0, 1.0, 300.0], [0, 0, 0])
    for _ in range(int(8.0 / ball.m.opt.timestep)):
        ball.step()
    assert ball.p[2] > 0.5  # still in the air
    assert 8.0 < -ball.v[2] < 9.5


def _fire_at_racket(ball: Ball, speed: float) -> tuple[float, float]:
    """Normal restitution and the smallest distance of the ball centre to the face plane [m]."""
    ball.place([0, 0, 0], [0, 0, 0])
    p_racket = ball.d.site("racket").xpos.copy()
    n = ball.d.site("racket").xmat.reshape(3, 3)[:, 2].copy()
    ball.place(p_racket + 0.05 * n, -speed * n)
    v_in, closest = None, np.inf
    for _ in range(2000):
        v_before = ball.v
        ball.step(hold_arm=True)
        closest = min(closest, float(np.dot(ball.p - p_racket, n)))
        if ball.d.ncon > 0 and v_in is None:
            v_in = v_before
        if v_in is not None and ball.d.ncon == 0:
            break
    assert v_in is not None, "the ball never touched the racket"
    return -float(np.dot(ball.v, n)) / float(np.dot(v_in, n)), closest


@pytest.mark.parametrize("speed", [5.0, 12.0, 15.0])
def test_racket_restitution_and_no_tunnelling(ball, speed):
    e, closest = _fire_at_racket(ball, speed)
    assert abs(e - 0.78) <= 0.05
    assert closest > 0.007  # centre never behind the face surface (7 mm half thickness)


def test_net_stops_a_ball(ball):
    ball.place([0.2, 0.5, 0.08], [0, -5.0, 0])
    touched = False
    for _ in range(int(0.3 / ball.m.opt.timestep)):
        ball.step()
        touched |= ball.d.ncon > 0
    assert touched
    assert ball.p[1] > -0.03  # did not pass the net plane


def test_table_bounce_reduces_tangential_speed_like_the_reference(ball):
    ball.place([0.3, -0.3, 0.1], [0, -4.0, -3.0])
    v_in = None
    for _ in range(4000):
        v_before = ball.v
        ball.step()
        if ball.d.ncon > 0 and v_in is None:
            v_in = v_before
        if v_in is not None and ball.d.ncon == 0:
            break
    ratio = ball.v[1] / v_in[1]
    assert 0.6 < ratio < 0.8  # reference multipliers 0.68-0.72 (docs/reference.md 2.2)
    assert 0.8 < -ball.v[2] / v_in[2] < 0.95


def test_magnus_switch_bends_a_spinning_ball(ball):
    def landing_y(magnus: bool) -> float:
        set_ball_aerodynamics(ball.m, magnus)
        ball.place([0, 1.5, 0.5], [0, -5.0, 1.0], w=(300.0, 0, 0))  # topspin for a ball flying to -y
        while ball.p[2] > 0.1:
            ball.step()
        return ball.p[1]

    plain, spun = landing_y(False), landing_y(True)
    assert spun > plain + 0.05  # topspin pushes the ball down: it lands shorter (larger y)


def test_a_spinning_ball_without_magnus_gets_no_lift(ball):
    """MuJoCo's added-mass coupling would lift a spinning ball; the world switches it off."""
    ball.place([0, 3.0, 2.0], [0, -5.0, 0], w=(80.0, 0, 0))
    a = ball.d.qacc[ball.va:ball.va + 3]
    assert abs(a[2] + 9.81) < 1e-9
    assert abs(a[0]) < 1e-12
