"""Planner timing: IK, one hit-plan attempt (goal + IK + trajectories + checks), and whole updates.

    python benchmarks/planner_timing.py [--n 200] [--balls 20] [--clock wall|cpu] [--config configs/sim.toml]

IK targets are forward kinematics of random postures around the comfort posture (a solution exists);
hit attempts and updates use launcher-like serves flown by the planner's ball model, observed at 60 Hz.
Medians, 99th percentiles and maxima in ms (shared machines are noisy: trust the medians). --clock cpu
times the same calls by this thread's CPU time instead of the wall clock: on a machine shared with other
work, time the thread spent preempted is not the planner's. --config takes the planner of a deployment file
(configs/sim.toml: the hitting point along the flight, spin in the estimator and the goal solver) instead of
PlannerConfig's defaults (the paper's fixed planes, no spin); the serves are then flown by its ball model,
and with its goal_spin the goals and hit attempts get the ball's spin (0 for these serves, as the stack's
estimate of a launcher ball is near 0) and take the goal solver's spin path, as in the stack.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from interfaces.messages import JointTrajectory
from runtime.deployment import load_deployment, section
from runtime.service import freeze_heap
from services.arm_model import load_arm_model
from services.planner import ball_model as bm
from services.planner import goal_solver as gs
from services.planner.config import PlannerConfig, split_config
from services.planner.core import PlannerCore
from services.planner.fsm import VirtualHittingPoint
from services.planner.ik import IKSolver
from services.planner.trajectory_planner import JointState

P_LAUNCH = np.array([0.0, 1.62, 0.10])  # the launcher's mouth (sim_bridge LauncherConfig)
CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.thread_time}


def stats(xs: list[float]) -> str:
    ms = np.array(xs) * 1e3
    return f"median {np.median(ms):6.2f} ms, p99 {np.percentile(ms, 99):6.2f} ms, max {ms.max():6.2f} ms (n={ms.size})"


def serves(n: int, rng: np.random.Generator, params: bm.BallModelParams) -> list[np.ndarray]:
    """Launch velocities of serves to the forehand (like the launcher's, without its exact solve)."""
    out = []
    while len(out) < n:
        v = np.array([rng.uniform(0.3, 1.6), rng.uniform(-7.8, -6.4), rng.uniform(1.7, 2.6)])
        if bm.predict_plane_crossing(P_LAUNCH, v, 0.0, -1.85, params=params) is not None:
            out.append(v)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=200, help="IK targets and hit attempts")
    parser.add_argument("--balls", type=int, default=20, help="served balls for the update timing")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="wall: time.perf_counter (default); cpu: this thread's CPU time")
    parser.add_argument("--config", type=Path, help="take the [planner] of this deployment file (default: "
                                                    "PlannerConfig's defaults)")
    args = parser.parse_args()
    clock = CLOCKS[args.clock]
    arm = load_arm_model()
    cfg = PlannerConfig() if args.config is None else split_config(section(load_deployment(args.config), "planner"))[1]
    rng = np.random.default_rng(0)

    ik = IKSolver(arm, cfg.ik)
    t_ik, fails = [], 0
    for _ in range(args.n):
        q = np.clip(ik.q_c + rng.uniform(-0.6, 0.6, 7), ik.lo, ik.hi)
        p, n = ik.fk(q)
        t = clock()
        res = ik.solve(p, n)
        t_ik.append(clock() - t)
        fails += not res.success
    print(f"IK (random reachable targets):   {stats(t_ik)}; failures {fails}")

    core = PlannerCore(cfg, arm, np.random.default_rng(1))
    freeze_heap()  # as every service does once started: no full collection of the imports' heap mid-plan
    start = JointState.at_rest(cfg.q_preparation)
    t_goal, t_att, ok = [], [], 0
    for v0 in serves(args.n // 4, rng, cfg.ball):
        c = bm.predict_plane_crossing(P_LAUNCH, v0, 0.0, cfg.y_vhp, params=cfg.ball)
        assert c is not None
        # goal_spin (configs/sim.toml): the deployed planner gives the goal the ball's spin from its estimate,
        # which a launcher ball has too (near 0, never None), and the goal solver then takes its spin path
        # (the racket's friction, the outgoing spin's fixed point): time that path, as the stack runs it
        w_WB = np.zeros(3) if cfg.goal_spin else None
        vhp = VirtualHittingPoint(cfg.y_vhp, c.p_WB, c.v_WB, round(0.38e9), w_WB)
        for _ in range(4):
            target = cfg.goal.sample(rng)
            t = clock()
            gs.solve_goal(c.p_WB, c.v_WB, target, cfg.ball, cfg.goal_solver, w_in_W=w_WB)
            t_goal.append(clock() - t)
            t = clock()
            ok += core.attempt_hit(0, start, vhp, target).ok
            t_att.append(clock() - t)
    print(f"goal solver ({'with the spin' if cfg.goal_spin else 'drag shooting'}):"
          f"{' ' * (4 if cfg.goal_spin else 5)}{stats(t_goal)}")
    print(f"hit attempt (goal+IK+traj+check): {stats(t_att)}; feasible {ok}/{len(t_att)}")

    t_upd, t_plan = [], []
    for k, v0 in enumerate(serves(args.balls, rng, cfg.ball)):
        core = PlannerCore(cfg, arm, np.random.default_rng(k))
        core.on_arm_state(0, np.array(cfg.q_awaiting), np.zeros(7))
        tr = bm.predict_trajectory(P_LAUNCH, v0, 0.0, 1.6, 1.0 / 60.0, cfg.ball)
        for t_s, p in zip(tr.t, tr.p_WB, strict=True):
            stamp = round(t_s * 1e9)
            core.on_clock(stamp)
            t = clock()
            out = core.on_observation(stamp, p + rng.normal(0.0, 0.002, 3))
            dt = clock() - t
            (t_plan if any(isinstance(o, JointTrajectory) for o in out) else t_upd).append(dt)
    print(f"update, no new trajectory:       {stats(t_upd)}")
    print(f"update that sent a trajectory:   {stats(t_plan)}")


if __name__ == "__main__":
    main()
