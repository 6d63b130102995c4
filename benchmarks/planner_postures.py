"""Where the default preparation posture comes from: the hitting postures of launcher serves.

    python benchmarks/planner_postures.py [--balls 60] [--seed 0]

For launcher serves (sim_bridge's launcher, seeded) whose virtual hitting point (the ball-model crossing of
y_vhp after the bounce) the forehand reaches, solve goal, IK and hitting joint velocity as the planner does,
then print the mean hitting posture, the mean hitting joint velocity, and the posture a quarter second
of that velocity before the hit (mean_q - 0.25 mean_qd): the preparation posture from which a typical
stroke accelerates in one direction only. Also prints the racket position of the candidate postures.
"""

from __future__ import annotations

import argparse

import numpy as np

from services.arm_model import load_arm_model
from services.planner import ball_model as bm
from services.planner import goal_solver as gs
from services.planner.config import PlannerConfig
from services.planner.ik import IKSolver, hit_joint_velocity
from sim_bridge.launcher import Launcher, LauncherConfig
from sim_bridge.world import DEFAULT_SCENE


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--balls", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cfg = PlannerConfig()
    arm = load_arm_model()
    ik = IKSolver(arm, cfg.ik)
    launcher = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(args.seed))
    rng = np.random.default_rng(args.seed + 1)
    qs, qds = [], []
    for _ in range(args.balls):
        state, _ = launcher.draw()
        c = bm.predict_plane_crossing(state.p_WB, state.v_WB, 0.0, cfg.y_vhp, params=cfg.ball)
        if c is None or ik.reach_check(c.p_WB) is not None:
            continue
        goal = gs.solve_goal(c.p_WB, c.v_WB, cfg.goal.sample(rng), cfg.ball, cfg.goal_solver)
        if not goal.feasible:
            continue
        res = ik.solve(c.p_WB - cfg.racket_contact_offset * goal.n_W, goal.n_W)
        if not res.success:
            continue
        hv = hit_joint_velocity(ik, res.q, goal.v_racket_W, goal.n_W)
        if not hv.ok:
            continue
        qs.append(res.q)
        qds.append(hv.qd)
    Q, QD = np.array(qs), np.array(qds)
    np.set_printoptions(precision=2, suppress=True)
    print(f"{len(qs)} of {args.balls} serves reachable at y = {cfg.y_vhp} m")
    print("mean hitting posture  ", Q.mean(0), " std", Q.std(0))
    print("mean hitting velocity ", QD.mean(0), " max |qd|", np.abs(QD).max(0))
    backswing = Q.mean(0) - 0.25 * QD.mean(0)
    print("mean_q - 0.25 mean_qd ", backswing)
    for name, q in (("awaiting", cfg.q_awaiting), ("preparation", cfg.q_preparation), ("backswing", backswing)):
        p, n = ik.fk(q)
        print(f"{name:12s} racket centre {p}  normal {n}")


if __name__ == "__main__":
    main()
