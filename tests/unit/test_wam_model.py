"""The arm model: it steps cleanly, its kinematics is the DH chain, and Pinocchio agrees with MuJoCo."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from services.arm_model import load_arm_model
from sim_bridge.world import DEFAULT_SCENE

# Standard DH table of the 7-DoF WAM (a [m], alpha [rad], d [m]), Barrett manual Table 5, d7 = 0.06.
DH = [(0, -np.pi / 2, 0), (0, np.pi / 2, 0), (0.045, -np.pi / 2, 0.55), (-0.045, np.pi / 2, 0),
      (0, -np.pi / 2, 0.3), (0, np.pi / 2, 0), (0, 0, 0.06)]
# DH frame 0 in W: shoulder 0.346 m below the plate at (0, -2.52, 0.91); x0 = +y_W, y0 = +x_W, z0 = -z_W.
X_W_DH0 = np.array([[0, 1, 0, 0], [1, 0, 0, -2.52], [0, 0, -1, 0.91 - 0.346], [0, 0, 0, 1.0]])
RACKET_OFFSET_Z7 = 0.24  # [m] beyond the flange


def dh_chain(q: np.ndarray) -> np.ndarray:
    """Flange pose in W from the DH table, written independently of the model files."""
    T = X_W_DH0.copy()
    for qi, (a, alpha, d) in zip(q, DH, strict=True):
        ct, st, ca, sa = np.cos(qi), np.sin(qi), np.cos(alpha), np.sin(alpha)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                          [0, sa, ca, d], [0, 0, 0, 1]])
    return T


@pytest.fixture(scope="module")
def mj():
    m = mujoco.MjModel.from_xml_path(str(DEFAULT_SCENE))
    return m, mujoco.MjData(m)


def random_q(arm, rng):
    return rng.uniform(arm.q_min + 0.05, arm.q_max - 0.05)


def test_names_that_other_programs_rely_on(mj):
    m, _ = mj
    for obj, names in [(mujoco.mjtObj.mjOBJ_BODY, ["wam_base", "ball"]),
                       (mujoco.mjtObj.mjOBJ_JOINT, [f"wam_j{i}" for i in range(1, 8)]),
                       (mujoco.mjtObj.mjOBJ_SITE, ["flange", "racket"]),
                       (mujoco.mjtObj.mjOBJ_CAMERA, ["cam_left", "cam_right"])]:
        for name in names:
            assert mujoco.mj_name2id(m, obj, name) >= 0, name
    assert m.joint("ball_free").type == mujoco.mjtJoint.mjJNT_FREE
    assert m.opt.timestep <= 1e-3


def _run_random_torques(seed: int) -> tuple[np.ndarray, np.ndarray]:
    m = mujoco.MjModel.from_xml_path(str(DEFAULT_SCENE))
    d = mujoco.MjData(m)
    d.qpos[:7] = (1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3)
    rng = np.random.default_rng(seed)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    for _ in range(int(2.0 / m.opt.timestep)):
        d.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(m, d)
    return d.qpos.copy(), np.array([w.number for w in d.warning])


def test_steps_two_seconds_of_random_torques_without_warnings_and_reproducibly():
    q1, warnings1 = _run_random_torques(7)
    q2, _ = _run_random_torques(7)
    assert warnings1.sum() == 0, warnings1
    assert np.all(np.isfinite(q1))
    np.testing.assert_array_equal(q1, q2)
    q3, _ = _run_random_torques(8)
    assert not np.array_equal(q1, q3)


def test_flange_and_racket_follow_the_dh_chain(mj, arm):
    m, d = mj
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = random_q(arm, rng)
        d.qpos[:7] = q
        mujoco.mj_forward(m, d)
        T = dh_chain(q)
        np.testing.assert_allclose(d.site("flange").xpos, T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(d.site("flange").xmat.reshape(3, 3), T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(d.site("racket").xpos, T[:3, 3] + RACKET_OFFSET_Z7 * T[:3, 2], atol=1e-12)
        # racket site z axis = face normal = DH x7
        np.testing.assert_allclose(d.site("racket").xmat.reshape(3, 3)[:, 2], T[:3, 0], atol=1e-12)


def test_rl_right_posture_puts_the_racket_where_the_reference_says(mj):
    m, d = mj
    d.qpos[:7] = (1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3)
    mujoco.mj_forward(m, d)
    # docs/reference.md 1.6: (-0.394, -0.364, -0.920) in the RL frame, moved into W.
    np.testing.assert_allclose(d.site("racket").xpos, [0.394, -2.156, -0.010], atol=1e-3)


def test_pinocchio_and_mujoco_agree_on_poses_and_inverse_dynamics(mj, arm):
    m, d = mj
    pm, pd = arm.model, arm.new_data()
    rng = np.random.default_rng(1)
    worst_pose, worst_tau = 0.0, 0.0
    for _ in range(200):
        q, qd, qdd = random_q(arm, rng), rng.uniform(-3, 3, 7), rng.uniform(-30, 30, 7)
        d.qpos[:7], d.qvel[:] = q, 0.0
        d.qvel[:7], d.qacc[:] = qd, 0.0
        d.qacc[:7] = qdd
        mujoco.mj_inverse(m, d)
        pin.framesForwardKinematics(pm, pd, q)
        for frame, site in ((arm.racket_frame, "racket"), (arm.flange_frame, "flange")):
            worst_pose = max(worst_pose, np.abs(pd.oMf[frame].translation - d.site(site).xpos).max(),
                             np.abs(pd.oMf[frame].rotation - d.site(site).xmat.reshape(3, 3)).max())
        # Pinocchio's RNEA includes the armature; the joint damping is a separate, known term.
        tau = pin.rnea(pm, pd, q, qd, qdd) + pm.damping * qd
        worst_tau = max(worst_tau, np.abs(tau - d.qfrc_inverse[:7]).max())
    assert worst_pose < 1e-9
    assert worst_tau < 1e-6


def test_arm_model_limits_come_from_the_mjcf(mj, arm):
    m, _ = mj
    np.testing.assert_array_equal(arm.tau_max, m.actuator_ctrlrange[:7, 1])
    np.testing.assert_array_equal(arm.q_min, m.jnt_range[:7, 0])
    np.testing.assert_array_equal(arm.q_max, m.jnt_range[:7, 1])


def test_arm_model_refuses_a_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="arm model file not found"):
        load_arm_model(tmp_path / "nope.xml")
