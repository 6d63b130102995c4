"""The paper's launcher protocol in the real world model: seeded serves land where they should and pass the
virtual plane (sim_bridge/launcher.py), checked by stepping the whole world, not the launcher's copy."""

import numpy as np

from sim_bridge.world import SimWorld, WorldConfig

N_SERVES = 300
NET_CLEARANCE_Z = 0.1525 + 0.02  # net top plus ball radius [m]
PLANE_Y = -1.85  # the protocol's virtual plane [m]


def test_seeded_serves_bounce_in_the_forehand_area_clear_the_net_and_pass_the_plane():
    world = SimWorld(WorldConfig(render=False), seed=2009)
    inside, net_touches, low_crossings, passed, speeds, rejected = 0, 0, 0, 0, [], []
    for _ in range(N_SERVES):
        world.reset()
        tau_hold = world.data.qfrc_bias[:7].copy()  # gravity compensation at rest
        _, aim = world.serve()
        rejected.append(aim.rejected_before)
        speeds.append(np.linalg.norm(world.ball_truth().v_WB))
        p_prev = world.ball_truth().p_WB
        bounces, touching = 0, False
        for _ in range(1500):
            world.step(tau_hold)
            p = world.ball_truth().p_WB
            if p_prev[1] > 0.0 >= p[1]:
                z_net = p_prev[2] + (p[2] - p_prev[2]) * p_prev[1] / (p_prev[1] - p[1])
                low_crossings += z_net < NET_CLEARANCE_Z
            if p_prev[1] > PLANE_Y >= p[1]:
                s = (p_prev[1] - PLANE_Y) / (p_prev[1] - p[1])
                x_pass, z_pass = p_prev[[0, 2]] + s * (p[[0, 2]] - p_prev[[0, 2]])
                # the launcher's copy and the world agree to the mm; allow that at the window's edges
                passed += bounces == 1 and -0.005 <= x_pass <= 0.705 and z_pass >= -0.005
                break
            contacts = world.ball_contacts()
            if "net" in contacts:
                net_touches += 1
                break
            on_table = "table_top" in contacts
            if on_table and not touching:
                bounces += 1
                if bounces == 1:
                    # touchdown: where the centre came down to z = r, between the last two 2 ms samples
                    s = (p_prev[2] - 0.02) / (p_prev[2] - p[2]) if p_prev[2] > 0.02 else 0.0
                    x_b, y_b = p_prev[:2] + s * (p[:2] - p_prev[:2])
                    inside += (0.0 <= x_b <= 0.7) and (-1.31 <= y_b <= -0.07)
            touching = on_table
            p_prev = p
    print(f"inside {inside}/{N_SERVES}, passed the plane {passed}, net touches {net_touches}, speeds median "
          f"{np.median(speeds):.2f} range {np.min(speeds):.2f}-{np.max(speeds):.2f} m/s, draws rejected per serve "
          f"{np.mean(rejected):.2f}")
    assert net_touches == 0
    assert low_crossings == 0
    assert inside >= 0.99 * N_SERVES
    assert passed >= 0.99 * N_SERVES
    assert sum(rejected) == world.launcher.rejected > 0  # the protocol does reject short and wide draws
