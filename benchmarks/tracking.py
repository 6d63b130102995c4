"""Tracking benchmark of the WAM driver core in the simulated world (a script, not a test).

A hitting-like stroke in the real MuJoCo world, in process and in lockstep (state at t_k -> core.tick(t_k)
-> world.step(tau)): a quintic from the comfort posture Q_COMFORT to a hitting posture reached with the
racket moving faster than 3 m/s (the joint velocity at the hit is chosen through the racket's frame
Jacobian), then a quintic back to rest at Q_COMFORT. The trajectory goes through the driver's own checks
(limits, speed, feed-forward torque) like any planner's.

Reports RMS and max joint tracking error over the stroke, the racket position error and speed at the hit,
torque saturations per joint, and the core's compute time per tick (on_state + tick; median and p99).

    MUJOCO_GL=egl .venv/bin/python benchmarks/tracking.py [--gains default|ff-only] [--plot out/tracking.png]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

from interfaces.messages import JointTrajectory  # noqa: E402
from interfaces.trajectory import quintic_segment  # noqa: E402
from services.arm_model import ArmModel, load_arm_model  # noqa: E402
from services.wam_driver import DriverConfig, DriverCore  # noqa: E402
from sim_bridge.world import Q_COMFORT, SimWorld, WorldConfig  # noqa: E402

#: Racket velocity at the hit [m/s] in W: 3.5 m/s along the racket normal at the comfort posture, about
#: "forward and to the left" (towards the opponent's court, y > 0).
RACKET_SPEED_HIT = 3.5
T_SETTLE_S = 0.2  #: hold before the stroke starts [s]
T_SWING_S = 0.40  #: comfort -> hit [s]
T_RETURN_S = 0.70  #: hit -> rest at the comfort posture [s]
T_AFTER_S = 0.3  #: measured after the return [s]
#: Joint-velocity weights of the hit's inverse: use the shoulder and elbow, spare the weak wrist.
W_QD = np.array([1.0, 1.0, 1.0, 1.0, 0.3, 0.3, 0.05])


def hit_state(arm: ArmModel, q_start: np.ndarray, speed: float, T_swing: float) -> tuple[np.ndarray, np.ndarray]:
    """(q_hit, qd_hit): the racket moves at `speed` along its normal at the hit, q_hit = q_start + qd_hit T/2.

    A fixed point: the joint velocity comes from a weighted pseudo-inverse of the racket's linear Jacobian
    at q_hit, and q_hit is where a quintic from rest with that end velocity (and no end acceleration)
    naturally arrives.
    """
    model, data = arm.model, arm.model.createData()
    pin.framesForwardKinematics(model, data, q_start)
    direction = data.oMf[arm.racket_frame].rotation[:, 2]  # face normal at the start posture
    q_hit = q_start.copy()
    for _ in range(20):
        J = pin.computeFrameJacobian(model, data, q_hit, arm.racket_frame, pin.LOCAL_WORLD_ALIGNED)[:3]
        W = np.diag(W_QD)
        qd_hit = W @ J.T @ np.linalg.solve(J @ W @ J.T, speed * direction)
        q_hit = q_start + qd_hit * T_swing / 2
    return q_hit, qd_hit


def racket_pv(arm: ArmModel, data: pin.Data, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Racket centre position [m] and linear velocity [m/s] in W."""
    J = pin.computeFrameJacobian(arm.model, data, q, arm.racket_frame, pin.LOCAL_WORLD_ALIGNED)[:3]
    pin.framesForwardKinematics(arm.model, data, q)
    return data.oMf[arm.racket_frame].translation.copy(), J @ qd


def stroke(arm: ArmModel, t0_ns: int) -> tuple[JointTrajectory, int, np.ndarray, np.ndarray]:
    """The stroke trajectory, the hit time [ns], q_hit [rad], qd_hit [rad/s]."""
    q0 = np.array(Q_COMFORT)
    q_hit, qd_hit = hit_state(arm, q0, RACKET_SPEED_HIT, T_SWING_S)
    zero = np.zeros(7)
    swing = quintic_segment(t0_ns, T_SWING_S, q0, zero, zero, q_hit, qd_hit, zero)
    back = quintic_segment(swing.end_ns, T_RETURN_S, q_hit, qd_hit, zero, q0, zero, zero)
    return JointTrajectory(stamp_ns=0, seq=1, segments=(swing, back)), swing.end_ns, q_hit, qd_hit


def run(config: DriverConfig, plot: Path | None) -> dict[str, float]:
    arm = load_arm_model(config.model_path)
    core = DriverCore(config, arm)
    world = SimWorld(WorldConfig(render=False), seed=0)
    world.reset(np.array(Q_COMFORT))
    period = config.control_period_ns
    t_stroke = round(T_SETTLE_S * 1e9)
    traj, t_hit, q_hit, qd_hit = stroke(arm, t_stroke)
    t_end = traj.segments[-1].end_ns
    t_stop = t_end + round(T_AFTER_S * 1e9)
    data = arm.model.createData()
    _, v_hit_desired = racket_pv(arm, data, q_hit, qd_hit)

    log_t, log_q, log_qd_des, log_q_des, log_tau, log_sat, compute_ns = [], [], [], [], [], [], []
    verdict = None
    hit = None
    while world.time_ns <= t_stop:
        s = world.arm_state()
        t = s.stamp_ns
        if verdict is None and t >= t_stroke - 100_000_000:  # the plan arrives 0.1 s ahead, as a planner's would
            verdict = core.on_trajectory(traj, t)
            print(verdict.reason)
            if not verdict.accepted:
                raise SystemExit(f"the driver refused the stroke: {verdict.reason}")
        c0 = time.perf_counter_ns()
        core.on_state(t, s.q, s.qd)
        cmd = core.tick(t)
        compute_ns.append(time.perf_counter_ns() - c0)
        if cmd.tau is None:
            raise SystemExit(f"driver stopped commanding: {cmd.reason}")
        if t == t_hit:
            hit = (s.q.copy(), s.qd.copy())
        log_t.append(t)
        log_q.append(s.q)
        log_q_des.append(cmd.q_desired)
        log_qd_des.append(cmd.qd_desired)
        log_tau.append(cmd.tau)
        log_sat.append(cmd.saturated)
        world.step(cmd.tau)
    world.close()

    t_arr = np.array(log_t)
    q, q_des = np.array(log_q), np.array(log_q_des)
    err = q_des - q
    moving = (t_arr >= t_stroke) & (t_arr <= t_end)
    rms_joint = np.sqrt(np.mean(err[moving] ** 2, axis=0))
    rms_all = float(np.sqrt(np.mean(err[moving] ** 2)))
    max_err = np.abs(err[moving]).max(axis=0)
    q_m, qd_m = hit
    p_des, _ = racket_pv(arm, data, q_hit, qd_hit)
    p_meas, v_meas = racket_pv(arm, data, q_m, qd_m)
    racket_err = float(np.linalg.norm(p_meas - p_des))
    sat = np.array(log_sat)
    compute_us = np.array(compute_ns) / 1e3
    tau = np.array(log_tau)

    print(f"\nstroke: {T_SWING_S} s swing to the hit, {T_RETURN_S} s back to rest; control period {period / 1e6:g} ms")
    print(f"gains Kp {config.kp}\n      Kd {config.kd}")
    print(f"racket speed at the hit: desired {np.linalg.norm(v_hit_desired):.2f} m/s, measured "
          f"{np.linalg.norm(v_meas):.2f} m/s (max joint speed {np.abs(qd_hit).max():.2f} rad/s)")
    print(f"\n{'joint':>6} {'RMS err [rad]':>14} {'max err [rad]':>14} {'max |tau| [N m]':>16} {'tau_max':>8} "
          f"{'saturated':>10} {'fraction':>9}")
    for j in range(7):
        print(f"{j + 1:>6} {rms_joint[j]:>14.2e} {max_err[j]:>14.2e} {np.abs(tau[:, j]).max():>16.2f} "
              f"{arm.tau_max[j]:>8.2f} {int(sat[:, j].sum()):>10d} {sat[:, j].mean():>9.4f}")
    print(f"\nRMS joint tracking error over the stroke (all joints): {rms_all:.2e} rad   (target < 1e-2)")
    print(f"max joint tracking error over the stroke:               {np.abs(err[moving]).max():.2e} rad")
    print(f"racket position error at the hit:                       {racket_err * 1e3:.3f} mm   (target < 10 mm)")
    print(f"ticks: {len(t_arr)}, saturated ticks: {int(sat.any(axis=1).sum())}")
    print(f"core compute per tick (on_state + tick): median {np.median(compute_us):.1f} us, "
          f"p99 {np.percentile(compute_us, 99):.1f} us, max {compute_us.max():.1f} us")
    if plot is not None:
        _plot(plot, t_arr, q, q_des, tau, arm.tau_max, t_stroke, t_hit, t_end)
    return {"rms_rad": rms_all, "racket_err_m": racket_err, "max_err_rad": float(np.abs(err[moving]).max()),
            "median_us": float(np.median(compute_us)), "p99_us": float(np.percentile(compute_us, 99))}


def _plot(path: Path, t_ns, q, q_des, tau, tau_max, t_stroke, t_hit, t_end) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = (t_ns - t_stroke) / 1e9
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    for j in range(7):
        axes[0].plot(t, q_des[:, j], label=f"j{j + 1}")
        axes[1].plot(t, (q_des[:, j] - q[:, j]) * 1e3)
        axes[2].plot(t, tau[:, j] / tau_max[j])
    for ax in axes:
        ax.axvline((t_hit - t_stroke) / 1e9, color="k", ls="--", lw=0.8)
        ax.axvline((t_end - t_stroke) / 1e9, color="gray", ls=":", lw=0.8)
    axes[0].set_ylabel("q desired [rad]")
    axes[0].legend(ncol=7, fontsize=7)
    axes[1].set_ylabel("q_d - q [mrad]")
    axes[2].set_ylabel("tau / tau_max")
    axes[2].set_xlabel("time after the stroke start [s] (dashed: hit)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"plot: {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gains", choices=("default", "ff-only"), default="default",
                        help="'default': DriverConfig's gains (the RL group's, reference 1.3); 'ff-only': Kp = Kd "
                             "= 0, to see how much the inverse-dynamics feed-forward does alone")
    parser.add_argument("--plot", type=Path, default=None, help="write a PNG plot here (matplotlib)")
    args = parser.parse_args(argv)
    config = DriverConfig() if args.gains == "default" else DriverConfig(kp=(0.0,) * 7, kd=(0.0,) * 7)
    run(config, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
