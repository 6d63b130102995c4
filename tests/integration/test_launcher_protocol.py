"""The paper's launcher protocol in the real world model: 1000 seeded serves land where they should."""

import numpy as np

from sim_bridge.world import SimWorld, WorldConfig

N_SERVES = 1000
NET_CLEARANCE_Z = 0.1525 + 0.02  # net top plus ball radius [m]


def test_1000_seeded_serves_bounce_in_the_forehand_area_and_clear_the_net():
    world = SimWorld(WorldConfig(render=False), seed=2009)
    inside, net_touches, low_crossings, speeds = 0, 0, 0, []
    tau_hold = np.zeros(7)
    for _ in range(N_SERVES):
        world.reset()
        tau_hold = world.data.qfrc_bias[:7].copy()  # gravity compensation at rest
        _, aim = world.serve()
        speeds.append(np.linalg.norm(world.ball_truth().v_WB))
        p_prev = world.ball_truth().p_WB
        for _ in range(1500):
            world.step(tau_hold)
            p = world.ball_truth().p_WB
            if p_prev[1] > 0.0 >= p[1]:
                z_net = p_prev[2] + (p[2] - p_prev[2]) * p_prev[1] / (p_prev[1] - p[1])
                low_crossings += z_net < NET_CLEARANCE_Z
            contacts = world.ball_contacts()
            if "net" in contacts:
                net_touches += 1
                break
            if "table_top" in contacts:
                # touchdown: where the centre came down to z = r, between the last two 2 ms samples
                s = (p_prev[2] - 0.02) / (p_prev[2] - p[2]) if p_prev[2] > 0.02 else 0.0
                x_b, y_b = p_prev[:2] + s * (p[:2] - p_prev[:2])
                inside += (0.0 <= x_b <= 0.7) and (-1.31 <= y_b <= -0.07)
                break
            p_prev = p
    print(f"inside {inside}/{N_SERVES}, net touches {net_touches}, speeds median {np.median(speeds):.2f} "
          f"range {np.min(speeds):.2f}-{np.max(speeds):.2f} m/s")
    assert net_touches == 0
    assert low_crossings == 0
    assert inside >= 0.99 * N_SERVES
