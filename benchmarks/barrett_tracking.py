"""benchmarks/tracking.py's stroke, driven through the barrett backend and simulated pucks (a script, not a test).

The same hitting stroke in the same MuJoCo world, but the driver core's torques go through the WAM's CAN
protocol: the barrett backend (lockstep) asks the simulated pucks (sim_bridge/pucks.py, python-can's virtual
bus, in this process) for motor positions, gets joint angles through the transmission and 4096-count
encoders, differentiates them for velocities (180 rad/s low-pass), and sends the torques as 14-bit puck
currents; the world steps under the joint torque those currents make. So the figures include encoder and
current quantization and the differentiated velocity, which benchmarks/tracking.py (exact state, exact
torque) has not.

    MUJOCO_GL=egl .venv/bin/python -m benchmarks.barrett_tracking [--velocity-cutoff 180]
"""

from __future__ import annotations

import os
import sys
import threading

os.environ.setdefault("MUJOCO_GL", "egl")

import can  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.tracking import T_AFTER_S, T_SETTLE_S, stroke  # noqa: E402
from interfaces.messages import LockstepTick  # noqa: E402
from services.arm_model import load_arm_model  # noqa: E402
from services.wam_driver import DriverConfig, DriverCore  # noqa: E402
from services.wam_driver.backends.barrett import BarrettBackend  # noqa: E402
from services.wam_driver.config import BarrettConfig  # noqa: E402
from sim_bridge.pucks import PuckBus, PuckServer  # noqa: E402
from sim_bridge.world import Q_COMFORT, SimWorld, WorldConfig  # noqa: E402


class _Ticks:
    """What the lockstep backend needs of the node's bus: the LockstepTick subscription."""

    def subscribe(self, _key, callback):
        self.on_tick = callback

    def count(self, *_):
        pass


def run(velocity_cutoff_rad_s: float = 180.0) -> dict[str, float]:
    config = DriverConfig(backend="barrett", barrett=BarrettConfig(
        interface="virtual", channel="tracking", wake_wait_s=0.0, reply_timeout_ms=2000.0,
        velocity_cutoff_rad_s=velocity_cutoff_rad_s))
    arm = load_arm_model(config.model_path)
    core = DriverCore(config, arm)
    world = SimWorld(WorldConfig(render=False), seed=0)
    world.reset(np.array(Q_COMFORT))
    answers: dict[int, object] = {}
    answered = threading.Condition()

    def on_answer(msg) -> None:
        with answered:
            answers[msg.seq] = msg
            answered.notify_all()

    server = PuckServer(PuckBus(), on_answer, lockstep=True)
    puck_bus, host_bus = (can.Bus(interface="virtual", channel="tracking") for _ in range(2))
    thread = threading.Thread(target=server.serve, args=(puck_bus,), daemon=True)
    thread.start()
    ticks = _Ticks()
    backend = BarrettBackend(config, bus=host_bus, lockstep=True, service=ticks)
    backend.open()
    t_stroke = round(T_SETTLE_S * 1e9)
    traj, t_hit, _, _ = stroke(arm, t_stroke)
    t_end = traj.segments[-1].end_ns
    t_stop = t_end + round(T_AFTER_S * 1e9)
    log_t, err, sat, sent_err = [], [], [], []
    verdict = None
    while world.time_ns <= t_stop:
        s = world.arm_state()
        server.tick(s)
        ticks.on_tick("tick", LockstepTick(stamp_ns=s.stamp_ns, seq=s.seq, trajectory_seq=None))
        assert backend.wait_for_state(5.0), "no positions"
        r = backend.read()
        if backend.state == "open":
            backend.activate()
        if verdict is None and r.stamp_ns >= t_stroke - 100_000_000:
            verdict = core.on_trajectory(traj, r.stamp_ns)
            if not verdict.accepted:
                raise SystemExit(f"the driver refused the stroke: {verdict.reason}")
        core.on_state(r.stamp_ns, r.q, r.qd)
        cmd = core.tick(r.stamp_ns)
        if cmd.tau is None:
            raise SystemExit(f"driver stopped commanding: {cmd.reason}")
        sent = backend.write(cmd.tau)
        with answered:
            while s.seq not in answers:
                answered.wait(1.0)
            answer = answers.pop(s.seq)
        tau = None if answer.brake else np.asarray(answer.tau)
        log_t.append(s.stamp_ns)
        err.append(cmd.q_desired - s.q)  # against the world's true joint angles, not the encoder's
        sat.append(cmd.saturated)
        sent_err.append(np.abs(sent - cmd.tau))
        world.step(tau)
    backend.close()
    server.stop()
    thread.join(2.0)
    puck_bus.shutdown()
    host_bus.shutdown()
    world.close()
    t = np.array(log_t)
    e = np.array(err)
    moving = (t >= t_stroke) & (t <= t_end)
    rms = float(np.sqrt(np.mean(e[moving] ** 2)))
    print(f"stroke through the barrett backend and simulated pucks: {int(moving.sum())} ticks moving, {len(t)} in all")
    print("RMS joint error per joint [rad]: " + " ".join(f"{x:.2e}" for x in np.sqrt(np.mean(e[moving] ** 2, axis=0))))
    print(f"RMS joint tracking error over the stroke (all joints): {rms:.2e} rad   (target < 1e-2)")
    print(f"max joint tracking error over the stroke:               {np.abs(e[moving]).max():.2e} rad")
    print(f"largest torque quantization (sent - asked):             {np.max(sent_err):.4f} N m")
    print(f"saturated ticks: {int(np.array(sat).any(axis=1).sum())}; hit at {(t_hit - t_stroke) / 1e9:.2f} s")
    return {"rms_rad": rms, "max_err_rad": float(np.abs(e[moving]).max())}


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--velocity-cutoff", type=float, default=180.0,
                        help="low-pass of the differentiated velocity [rad/s] (0: none)")
    run(parser.parse_args().velocity_cutoff)
    sys.exit(0)
