"""World demo: serve balls at the arm holding its comfort posture, print the referee's outcomes, and write
a short video from the spectator camera. `tt demo` runs it: the world alone, without the services."""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from interfaces.messages import OUTCOMES
from sim_bridge.video import VideoWriter
from sim_bridge.world import SimWorld, WorldConfig

#: RL joint PD gains (docs/reference.md 1.3): Kp [N m/rad], Kd [N m s/rad].
KP = np.array([200.0, 300.0, 100.0, 50.0, 10.0, 10.0, 2.5])
KD = np.array([7.0, 15.0, 5.0, 2.5, 0.3, 0.3, 0.075])
SERVE_PERIOD_NS = 2_500_000_000  # a new ball every 2.5 s of simulated time


def hold_posture_torque(world: SimWorld, q_hold: np.ndarray) -> np.ndarray:
    """Gravity and Coriolis compensation from MuJoCo's own model, plus PD on the held posture [N m]."""
    state = world.arm_state()
    return world.data.qfrc_bias[:7] + KP * (q_hold - state.q) - KD * state.qd


def run(balls: int, seed: int, video: Path | None, fps: int = 30) -> Counter:
    world = SimWorld(WorldConfig(render=False), seed=seed)
    q_hold = np.array(world.config.q_initial)
    writer = VideoWriter(video, fps, 640, 360) if video is not None else None
    counts: Counter = Counter()
    frame_period_ns = 1_000_000_000 // fps
    next_frame_ns = 0
    started = time.monotonic()
    for n in range(balls):
        ball_id, aim = world.serve()
        bounce = aim.bounce_target_W if aim else None
        end_ns = world.time_ns + SERVE_PERIOD_NS
        while world.time_ns < end_ns:
            for outcome in world.step(hold_posture_torque(world, q_hold)).outcomes:
                counts[outcome.outcome] += 1
                land = outcome.p_WL
                where = f"landing ({land[0]:+.2f}, {land[1]:+.2f}) m" if land else "no landing point"
                print(f"ball {outcome.ball_id:3d} ({n + 1}/{balls}) aimed at ({bounce[0]:+.2f}, {bounce[1]:+.2f}) m: "
                      f"{outcome.outcome:10s} {where}", flush=True)
            if writer is not None and world.time_ns >= next_frame_ns:
                writer.write(world.render("spectator", 640, 360))
                next_frame_ns += frame_period_ns
    if writer is not None:
        writer.close()
    world.close()
    wall = time.monotonic() - started
    print(f"\n{balls} balls in {world.time_ns / 1e9:.1f} s simulated, {wall:.1f} s wall time")
    print("outcomes: " + ", ".join(f"{k} {counts[k]}" for k in OUTCOMES if counts[k]))
    if writer is not None:
        print(f"video: {video} ({writer.frames} frames)")
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tt demo", description=__doc__)
    parser.add_argument("--balls", type=int, default=5, help="number of balls to serve (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="launcher seed (default 0)")
    parser.add_argument("--video", type=Path, default=Path("out/demo.mp4"),
                        help="video from the spectator camera (default out/demo.mp4); '' for none")
    args = parser.parse_args(argv)
    if args.balls < 1:
        parser.error("--balls must be at least 1")
    run(args.balls, args.seed, args.video if str(args.video) else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
