"""`tt wam-check`: the first power-on of a real WAM through the barrett backend, one careful step at a time.

Run it instead of the stack (nothing else may command the arm), with the arm zeroed and the pendant in
reach. Each step says what it will do and waits for Enter (`--yes` skips the questions):

1. idle:             open the CAN bus, find and wake the pucks, check their firmware, CTS, IPNM and that the
                     WAM is zeroed; the motors stay idle.
2. read positions:   print the joint angles for `--read-s` seconds (move the arm by hand: every joint should
                     count the right way, against docs/reference.md's limits); nothing is commanded.
3. gravity comp:     Shift-activate, then only the model's gravity torque, scaled by `--gravity-scale`, for
                     `--gravity-s` seconds: the arm should float and move freely by hand. A joint faster
                     than `--max-speed` rad/s stops it.
4. one slow move:    the driver core tracks a quintic of `--move-rad` on joint `--joint` and back, over
                     `--move-s` seconds each way, with its limits and watchdogs; the worst tracking error is
                     printed.

Every step ends with the motors idle. `--simulated` rehearses the same steps against simulated pucks over
the MuJoCo arm in this process (python-can's virtual bus), which is also how CI checks the command.
The loop is paced by sleeping to the next 2 ms (not a realtime thread): enough for these slow steps, not for
play, which is the driver's job (`python -m services.wam_driver` with configs/lab.toml).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from interfaces.messages import CONTROL_PERIOD_NS, JointTrajectory
from interfaces.trajectory import quintic_segment
from runtime.deployment import build, load_deployment
from services.arm_model import load_arm_model
from services.wam_driver.backends import BackendError
from services.wam_driver.backends.barrett import BarrettBackend
from services.wam_driver.config import DriverConfig
from services.wam_driver.core import DriverCore

LAB_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "lab.toml"


class _SimulatedArm:
    """--simulated: the pucks of sim_bridge over its MuJoCo arm, stepped by this loop (no wall pacing)."""

    def __init__(self, channel: str) -> None:
        import can

        from sim_bridge.pucks import PuckBus, PuckServer
        from sim_bridge.world import Q_COMFORT, SimWorld, WorldConfig

        self.world = SimWorld(WorldConfig(render=False), seed=0)
        self.world.reset(np.array(Q_COMFORT))
        self.pucks = PuckBus()
        self.server = PuckServer(self.pucks, lambda _msg: None, lockstep=False)
        self.puck_bus = can.Bus(interface="virtual", channel=channel)
        self.host_bus = can.Bus(interface="virtual", channel=channel)
        self._thread = threading.Thread(target=self.server.serve, args=(self.puck_bus,), daemon=True)
        self._thread.start()
        self.server.tick(self.world.arm_state())

    def step(self) -> None:
        time.sleep(0.0005)  # the puck thread takes in the torque packets just sent
        self.world.step(self.pucks.joint_torque())
        self.server.tick(self.world.arm_state())

    def close(self) -> None:
        self.server.stop()
        self._thread.join(2.0)
        self.puck_bus.shutdown()
        self.host_bus.shutdown()
        self.world.close()


def _ask(text: str, yes: bool) -> None:
    print(f"\n{text}")
    if not yes:
        input("  Enter to go on, Ctrl-C to stop: ")


def _loop(backend: BarrettBackend, seconds: float, body: Callable[[Any], np.ndarray | None],
          step: Callable[[], None] | None) -> None:
    """Run `body(reading) -> tau or None` every control period for `seconds`; idle the motors at the end.
    The pucks must answer within the backend's reply_timeout_ms (simulated ones: within 2 s)."""
    period_s = CONTROL_PERIOD_NS / 1e9
    next_s = time.monotonic()
    try:
        for _ in range(round(seconds / period_s)):
            if not backend.wait_for_state(0.05 if step is None else 2.0):
                raise BackendError("no positions from the pucks")
            tau = body(backend.read())
            if tau is None:
                backend.brake()
            else:
                backend.write(tau)
            if step is not None:
                step()
            else:
                next_s += period_s
                time.sleep(max(0.0, next_s - time.monotonic()))
    finally:
        if backend.state == "active":
            backend.brake()


def run(args: argparse.Namespace) -> int:
    doc = load_deployment(args.config)
    config: DriverConfig = build(doc, "wam_driver", DriverConfig.from_toml)
    arm = load_arm_model(config.model_path)
    sim = None
    options: dict[str, Any] = {}
    if args.simulated:
        from services.wam_driver.config import BarrettConfig

        sim = _SimulatedArm(f"wam-check-{time.monotonic_ns()}")
        config = DriverConfig(**{**{f: getattr(config, f) for f in config.__dataclass_fields__},
                                 "barrett": BarrettConfig(interface="virtual", channel="wam-check", wake_wait_s=0.0,
                                                          reply_timeout_ms=2000.0, activate_wait_s=5.0)})
        options.update(bus=sim.host_bus, clock=lambda: sim.world.time_ns)
    step = sim.step if sim is not None else None
    backend = BarrettBackend(config, **options)
    data = arm.model.createData()
    try:
        _ask("1/4 idle: open the CAN bus, find and wake the pucks; the motors stay idle.", args.yes)
        backend.open()
        t = backend.transmission
        print(f"  pucks 1-7: CTS {t.cts}, IPNM {t.ipnm}; safety module found, WAM zeroed")
        q0 = backend.read().q
        print("  joint angles [rad]: " + " ".join(f"{x:+.3f}" for x in q0))

        _ask(f"2/4 read positions for {args.read_s:g} s (move the arm by hand; nothing is commanded).", args.yes)
        seen: list[np.ndarray] = []

        def watch(reading: Any) -> None:
            seen.append(reading.q)
            if len(seen) % 100 == 1:
                print("  q = " + " ".join(f"{x:+.3f}" for x in reading.q))
            return None

        for _ in range(round(args.read_s / (CONTROL_PERIOD_NS / 1e9))):
            if not backend.wait_for_state(0.05 if step is None else 2.0):
                raise BackendError("no positions from the pucks")
            watch(backend.read())
            if step is not None:
                step()
            else:
                time.sleep(CONTROL_PERIOD_NS / 1e9)
        span = np.ptp(np.array(seen), axis=0)
        print("  range seen per joint [rad]: " + " ".join(f"{x:.3f}" for x in span))

        _ask(f"3/4 gravity compensation x {args.gravity_scale:g} for {args.gravity_s:g} s: Shift-activate on the "
             "pendant; the arm should float.", args.yes)
        backend.activate()
        fastest = [0.0]

        def gravity(reading: Any) -> np.ndarray:
            speed = float(np.abs(reading.qd).max())
            fastest[0] = max(fastest[0], speed)
            if speed > args.max_speed:
                raise BackendError(f"a joint moved at {speed:.2f} rad/s (> --max-speed {args.max_speed:g}): stopped")
            return args.gravity_scale * pin.computeGeneralizedGravity(arm.model, data, reading.q)

        _loop(backend, args.gravity_s, gravity, step)
        drift = backend.read().q - q0
        print(f"  fastest joint {fastest[0]:.3f} rad/s; drift " + " ".join(f"{x:+.3f}" for x in drift))

        j = args.joint - 1
        _ask(f"4/4 one slow move: joint {args.joint} by {args.move_rad:+g} rad over {args.move_s:g} s and back, "
             "tracked by the driver core.", args.yes)
        core = DriverCore(config, arm)
        worst = [0.0]
        last: list[Any] = [None]

        def track(reading: Any) -> np.ndarray | None:
            core.on_state(reading.stamp_ns, reading.q, reading.qd)
            cmd = core.tick(reading.stamp_ns)
            if cmd.tau is None:
                raise BackendError(f"the driver stopped commanding: {cmd.reason}")
            worst[0] = max(worst[0], float(np.abs(cmd.q_desired - reading.q).max()))
            last[0] = cmd
            return cmd.tau

        _loop(backend, 0.5, track, step)  # the core's hold brings the arm to rest where it is
        start = backend.read()
        hold_q = last[0].q_desired
        target = hold_q.copy()
        target[j] += args.move_rad
        t0 = last[0].stamp_ns + 50_000_000
        zero = np.zeros(7)
        there = quintic_segment(t0, args.move_s, hold_q, zero, zero, target, zero, zero)
        back = quintic_segment(there.end_ns, args.move_s, target, zero, zero, hold_q, zero, zero)
        verdict = core.on_trajectory(JointTrajectory(stamp_ns=start.stamp_ns, seq=1, segments=(there, back)),
                                     last[0].stamp_ns)
        if not verdict.accepted:
            raise BackendError(f"the driver refused the move: {verdict.reason}")
        worst[0] = 0.0
        _loop(backend, 2 * args.move_s + 0.5, track, step)
        print(f"  worst tracking error {worst[0]:.4f} rad; joint {args.joint} now at {backend.read().q[j]:+.3f} rad "
              f"(started at {start.q[j]:+.3f})")
        print("\nwam-check: every step passed; the motors are idle.")
        return 0
    except BackendError as exc:
        print(f"\nwam-check: {exc}")
        return 1
    finally:
        backend.close()
        if sim is not None:
            sim.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt wam-check", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=LAB_CONFIG, help="deployment TOML ([wam_driver] and its "
                        "[wam_driver.barrett] table: the CAN interface)")
    parser.add_argument("--simulated", action="store_true", help="rehearse against simulated pucks in this process")
    parser.add_argument("--yes", action="store_true", help="do not ask before each step")
    parser.add_argument("--read-s", type=float, default=5.0, help="step 2: seconds of reading [s]")
    parser.add_argument("--gravity-s", type=float, default=10.0, help="step 3: seconds of gravity compensation [s]")
    parser.add_argument("--gravity-scale", type=float, default=1.0, help="step 3: fraction of the model's gravity")
    parser.add_argument("--max-speed", type=float, default=1.0, help="steps 3-4: stop above this joint speed [rad/s]")
    parser.add_argument("--joint", type=int, default=4, choices=range(1, 8), help="step 4: the joint that moves")
    parser.add_argument("--move-rad", type=float, default=0.2, help="step 4: how far [rad]")
    parser.add_argument("--move-s", type=float, default=4.0, help="step 4: seconds each way [s]")
    return run(parser.parse_args(argv))
