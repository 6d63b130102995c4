"""Ceiling of the launcher protocol: how many serves come within the arm's reach at all after the bounce.

For each launcher serve (SimWorld, seeded, the same draws as `tt bench --seed S`), the ball's ground truth
is logged every 0.5 ms with the arm braked at rest, from its first table contact on the robot's court
until the first of: a second table contact (the robot could no longer return it), the centre below
z = -0.3 m, y < -2.4 m, or a contact with anything else (arm, net, floor). Every 5 ms of that window is a
candidate hitting point p; per serve the levels are:

- `reach`: the racket centre p - 27 mm n can be within the links' stretched reach of the shoulder
  (IKSolver.reach_check);
- `ik`: for the goal of the middle target (x_b 0, y_b 0.775, z_n 0.325), the goal solver is feasible, the
  IK places the racket centre on p - 27 mm n with the goal's normal, and the hitting joint velocity is
  within the limits.

    python benchmarks/planner_reach_ceiling.py [--balls 100] [--seed 0] [--serve-protocol playable|whole_court]

Prints, per serve, the bounce point and the levels, then the counts and why the rest are out.
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

from services.arm_model import load_arm_model
from services.planner import goal_solver as gs
from services.planner.config import PlannerConfig
from services.planner.ik import IKSolver, hit_joint_velocity
from sim_bridge.launcher import PROTOCOLS, LauncherConfig
from sim_bridge.world import SimWorld, WorldConfig

MIDDLE = gs.GoalTarget(0.0, 0.775, 0.325)


def window(world: SimWorld) -> tuple[np.ndarray, np.ndarray, np.ndarray, str] | None:
    """Post-bounce ground truth (t, p, v) of the ball just served, and why the window ends."""
    m, d = world.model, world.data
    qa, da = world._ball_qpos, world._ball_dof
    table, ball = m.geom("table_top").id, m.geom("ball").id
    h = m.opt.timestep
    ts, ps, vs = [], [], []
    bounces, touching, why = 0, False, "timeout"
    for k in range(int(2.5 / h)):
        mujoco.mj_step(m, d)
        geoms = {d.contact[i].geom2 if d.contact[i].geom1 == ball else d.contact[i].geom1
                 for i in range(d.ncon) if ball in (d.contact[i].geom1, d.contact[i].geom2)}
        p = d.qpos[qa:qa + 3].copy()
        on_table = table in geoms
        if on_table and not touching:
            bounces += 1
            if p[1] >= 0.0:
                return None  # hit the opponent's court first: not a serve to the robot
            if bounces == 2:
                why = "second bounce"
                break
        touching = on_table
        if geoms - {table}:
            why = "contact " + ",".join(m.geom(g).name for g in geoms - {table})
            break
        if p[2] < -0.3:
            why = "below z -0.3"
            break
        if p[1] < -2.4:
            why = "past y -2.4"
            break
        if bounces == 1 and not touching and k % 10 == 0:
            ts.append(k * h)
            ps.append(p)
            vs.append(d.qvel[da:da + 3].copy())
    if not ps:
        return None
    return np.array(ts), np.array(ps), np.array(vs), why


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--balls", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--serve-protocol", choices=PROTOCOLS, default="playable")
    args = ap.parse_args()
    cfg = PlannerConfig()
    ik = IKSolver(load_arm_model(), cfg.ik)
    world = SimWorld(WorldConfig(render=False, launcher=LauncherConfig(protocol=args.serve_protocol)), seed=args.seed)
    off = cfg.racket_contact_offset
    n_reach = n_ik = 0
    reasons: dict[str, int] = {}
    for i in range(args.balls):
        world.serve()
        aim_bounce = None
        w = window(world)
        if w is None:
            print(f"{i + 1:3d} no bounce on the robot's court")
            reasons["no bounce"] = reasons.get("no bounce", 0) + 1
            continue
        t, p, v, why = w
        reach = [ik.reach_check(pk - off * np.array([0.0, 1.0, 0.0])) is None for pk in p]
        ok_ik = False
        ys = []
        for pk, vk, rk in zip(p, v, reach, strict=True):
            if not rk or vk[1] >= 0.0:
                continue
            goal = gs.solve_goal(pk, vk, MIDDLE, cfg.ball, cfg.goal_solver)
            if not goal.feasible:
                continue
            res = ik.solve(pk - off * goal.n_W, goal.n_W)
            if res.success and hit_joint_velocity(ik, res.q, goal.v_racket_W, goal.n_W).ok:
                ok_ik = True
                ys.append(pk[1])
        n_reach += any(reach)
        n_ik += ok_ik
        first = p[0]
        if not any(reach):
            dmin = min(np.linalg.norm(pk - np.array([0.0, -2.52, 0.564])) for pk in p)
            key = f"out of reach ({why})"
            reasons[key] = reasons.get(key, 0) + 1
            note = f"closest {dmin:.2f} m from the shoulder"
        elif not ok_ik:
            reasons["in reach, no posture with the goal normal"] = reasons.get(
                "in reach, no posture with the goal normal", 0) + 1
            note = ""
        else:
            note = f"hittable y {min(ys):+.2f}..{max(ys):+.2f}"
        del aim_bounce
        print(f"{i + 1:3d} after bounce at ({first[0]:+.2f}, {first[1]:+.2f}): reach {any(reach)!s:5s} "
              f"ik {ok_ik!s:5s} end: {why:14s} {note}")
    print(f"\n{args.balls} serves ({args.serve_protocol}), seed {args.seed}: {n_reach} come within reach, "
          f"{n_ik} hittable (IK with the goal normal and joint speeds)")
    for k, n in sorted(reasons.items(), key=lambda kv: -kv[1]):
        print(f"  {n:3d}  {k}")


if __name__ == "__main__":
    main()
