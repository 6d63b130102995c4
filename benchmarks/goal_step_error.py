"""How much the goal solver's RK4 step changes a return: net height and bounce point against a 0.5 ms flight.

    python benchmarks/goal_step_error.py [--config configs/sim.toml] [--returns 200] [--seed 5]

Returns flown from random hitting points in front of the robot's table end (x +-0.5 m, y -1.9..-1.5 m,
z 0..0.4 m above the surface) with random outgoing velocities (v_y 4-9 m/s, v_z 0.5-3 m/s) and spins
(each axis N(0, 60 rad/s)), table-free as the shooting flies them, with the deployment's ball model (drag,
Magnus). For each step the largest of |net height| and |bounce x, y| against the 0.5 ms flight, in um:
what choosing goal_solver.coarse_dt and answer_dt costs, against its tol (1 um).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from runtime.deployment import load_deployment, section
from services.planner import ball_model as bm
from services.planner.config import split_config

STEPS_S = (0.002, 0.005, 0.01, 0.02, 0.04)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=Path("configs/sim.toml"), help="deployment file ([planner])")
    parser.add_argument("--returns", type=int, default=200)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    params = split_config(section(load_deployment(args.config), "planner"))[1].ball
    rng = np.random.default_rng(args.seed)
    errors_m: dict[float, list[float]] = {h: [] for h in STEPS_S}
    fine = replace(params, dt=0.0005)
    flown = 0
    while flown < args.returns:
        p = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-1.9, -1.5), rng.uniform(0.0, 0.4)])
        v = np.array([rng.uniform(-1.0, 1.0), rng.uniform(4.0, 9.0), rng.uniform(0.5, 3.0)])
        w = rng.normal(0.0, 60.0, 3)
        net_ref, land_ref = bm.fly_outgoing(p, v, 0.0, fine, 3.0, w, table=False)
        if net_ref is None or land_ref is None:
            continue
        flown += 1
        for h in STEPS_S:
            net, land = bm.fly_outgoing(p, v, 0.0, replace(params, dt=h), 3.0, w, table=False)
            assert net is not None and land is not None
            errors_m[h].append(max(abs(net.p_WB[2] - net_ref.p_WB[2]),
                                   float(np.abs(land.p_WB[:2] - land_ref.p_WB[:2]).max())))
    print(f"{args.returns} returns, ball model of {args.config} (Magnus k_M {params.magnus_coeff:.4g}), "
          "against a 0.5 ms RK4 step")
    for h, e in errors_m.items():
        um = np.array(e) * 1e6
        print(f"  step {h * 1e3:4.0f} ms: net height / bounce point error median {np.median(um):9.4f} um, "
              f"p99 {np.percentile(um, 99):9.4f} um, max {um.max():9.4f} um")


if __name__ == "__main__":
    main()
