"""Open-loop check of the planner chain (goal, IK, timing) in the real world, without driver or dynamics.

SimWorld serves launcher balls; PlannerCore gets the ball's ground truth at the 60 Hz frame times while the
ball is in view (optionally with Gaussian noise, like a triangulated ball) and the arm's desired state
every 2 ms tick; the arm is
driven kinematically along the planned trajectory (qpos and qvel set from the trajectory every 2 ms, so the
racket has the planned velocity at contact), and the referee judges every ball. No dynamics, no driver,
no vision: this tells whether the hitting point, the goal and the timing are right.

    python benchmarks/planner_open_loop.py [--balls 30] [--seed 0] [--noise 0.0] [--config planner.toml]

Prints each ball's outcome, the outcome counts, the planner's counters and update times (median, p99, max).
"""

from __future__ import annotations

import argparse
import statistics
import time
import tomllib
from collections import Counter

import numpy as np

from interfaces.messages import JointTrajectory
from services.arm_model import load_arm_model
from services.planner.config import PlannerConfig
from services.planner.core import PlannerCore, StatusReport
from services.planner.trajectory_planner import state_at
from sim_bridge.world import SimWorld, WorldConfig

FRAME_NS = 1_000_000_000 // 60
SERVE_PERIOD_NS = 2_500_000_000


def in_view(p_WB: np.ndarray) -> bool:
    """Whether the cameras would see the ball: above the floor, between the launcher and the robot."""
    return bool(p_WB[2] > -0.7 and -3.5 < p_WB[1] < 2.0 and abs(p_WB[0]) < 2.0)


def run(balls: int, seed: int, noise: float, config: PlannerConfig, verbose: bool = True) -> dict:
    world = SimWorld(WorldConfig(render=False), seed=seed)
    arm = load_arm_model()
    core = PlannerCore(config, arm, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1000)
    d = world.data
    qadr, dadr = world._arm_qpos, world._arm_dof
    traj: JointTrajectory | None = None
    outcomes: Counter = Counter()
    update_s: list[float] = []
    frame = 0
    stages: list[tuple[int, str, str]] = []
    for _ in range(balls):
        ball_id, aim = world.serve()
        end = world.time_ns + SERVE_PERIOD_NS
        while world.time_ns < end:
            t = world.time_ns
            if traj is not None:
                s = state_at(traj, t)
                d.qpos[qadr], d.qvel[dadr] = s.q, s.qd
            core.on_arm_state(t, d.qpos[qadr].copy(), d.qvel[dadr].copy())
            if t >= -(-frame * 1_000_000_000 // 60):
                frame += 1
                truth = world.ball_truth()
                p = None
                if in_view(truth.p_WB):  # seen until it is collected, also after the referee's decision
                    p = truth.p_WB + (rng.normal(0.0, noise, 3) if noise > 0 else 0.0)
                t1 = time.perf_counter()
                out = core.on_observation(t, p)
                update_s.append(time.perf_counter() - t1)
                for o in out:
                    if isinstance(o, JointTrajectory):
                        traj = o
                    elif isinstance(o, StatusReport) and (not stages or stages[-1][1] != o.stage):
                        stages.append((t, o.stage, o.reason))
            for oc in world.step(np.zeros(7)).outcomes:
                outcomes[oc.outcome] += 1
                if verbose:
                    land = oc.p_WL
                    where = "-" if land is None else f"({land[0]:+.2f}, {land[1]:+.2f})"
                    bounce = aim.bounce_target_W if aim else (np.nan, np.nan)
                    print(f"ball {oc.ball_id:3d} served to ({bounce[0]:+.2f}, {bounce[1]:+.2f}): "
                          f"{oc.outcome:10s} landing {where} {oc.detail}", flush=True)
    world.close()
    ms = [u * 1e3 for u in update_s]
    return {
        "outcomes": outcomes,
        "counters": core.counters,
        "update_ms": (statistics.median(ms), float(np.percentile(ms, 99)), max(ms)),
        "stages": stages,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--balls", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=0.0, help="observation noise std per axis [m]")
    parser.add_argument("--config", type=str, default=None, help="TOML file with a [planner] table")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args()
    config = PlannerConfig()
    if args.config:
        with open(args.config, "rb") as f:
            config = PlannerConfig.from_toml(tomllib.load(f).get("planner", {}))
    res = run(args.balls, args.seed, args.noise, config, verbose=not args.quiet)
    oc = res["outcomes"]
    n = sum(oc.values())
    print(f"\n{n} balls: " + ", ".join(f"{k} {v}" for k, v in oc.most_common()))
    print(f"returned {oc['returned'] / max(n, 1):.0%}")
    print(f"counters: {res['counters']}")
    med, p99, mx = res["update_ms"]
    print(f"update per observation: median {med:.2f} ms, p99 {p99:.2f} ms, max {mx:.2f} ms")


if __name__ == "__main__":
    main()
