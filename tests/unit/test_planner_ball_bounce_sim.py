"""The planner's friction bounce: its law, its Jacobian, and its match with the simulator's table bounce."""

from __future__ import annotations

import dataclasses
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from services.planner import ball_model as bm

ROOT = Path(__file__).parents[2]
FRICTION = bm.BallModelParams(table_friction=0.2, table_rolling_ratio=0.69, table_rolling_slope=0.037,
                              table_restitution=0.857)


def _fd_jacobian(x: np.ndarray, duration: float, params: bm.BallModelParams, eps: float = 1e-6) -> np.ndarray:
    J = np.zeros((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        pp, vp, _ = bm.propagate(x[:3] + d[:3], x[3:] + d[3:], duration, params)
        pm, vm, _ = bm.propagate(x[:3] - d[:3], x[3:] - d[3:], duration, params)
        J[:, j] = (np.concatenate([pp, vp]) - np.concatenate([pm, vm])) / (2 * eps)
    return J


def test_friction_law_slides_then_rolls():
    e, mu = FRICTION.table_restitution, FRICTION.table_friction
    # Shallow ball: slides through the contact, v_T loses mu (1 + e) |v_z|.
    v_in = np.array([1.0, -5.0, -2.0])
    v_out = bm.bounce_velocity(v_in, FRICTION)
    vt = np.hypot(1.0, 5.0)
    assert np.hypot(*v_out[:2]) == pytest.approx(vt - mu * (1 + e) * 2.0, rel=1e-12)
    assert v_out[2] == pytest.approx(2.0 * e)
    assert v_out[0] / v_out[1] == pytest.approx(v_in[0] / v_in[1])  # no sideways deflection without spin
    # Steep ball: reaches rolling, the ratio is the rolling limit.
    v_in = np.array([0.0, -1.2, -4.8])
    assert bm.bounce_velocity(v_in, FRICTION)[1] == pytest.approx(-1.2 * (0.69 - 0.037 * 4.8), rel=1e-12)
    # The vectorised form and table_friction = 0 (the fixed multipliers) still hold.
    many = np.array([[1.0, -5.0, -2.0], [0.0, -1.2, -4.8]])
    assert np.allclose(bm.bounce_velocity(many, FRICTION)[1], bm.bounce_velocity(many[1], FRICTION))
    assert np.allclose(bm.bounce_velocity(many[0]), many[0] * [0.7, 0.7, -0.88])
    with pytest.raises(ValueError):
        bm.BallModelParams(table_friction=-0.1)


@pytest.mark.parametrize("v0", [(0.6, -5.5, -1.4), (0.1, -2.4, -2.7)])  # sliding, rolling
def test_friction_jacobian_matches_finite_differences(v0):
    x = np.array([0.3, -0.2, 0.25, *v0])
    _, _, Phi, bounces = bm.propagate_with_jacobian(x[:3], x[3:], 0.3, FRICTION)
    assert len(bounces) == 1
    assert np.allclose(Phi, _fd_jacobian(x, 0.3, FRICTION), rtol=1e-5, atol=1e-5)


def _clips_the_end_edge(smp) -> bool:
    p = np.array(smp.p)
    i = int(np.argmin(np.abs(p[:, 1] + 1.37)))
    return p[i, 2] < 0.02 + 0.01


def test_sim_bounce_matches_the_simulator():
    """configs/sim.toml [planner.ball] against SimWorld's ground truth on 8 seeded launcher balls.

    From a free-flight state 30 ms before the first contact on the robot's court: the state 0.1 s after the
    contact within 25 mm and 0.5 m/s, and the crossing of the virtual hitting plane y = -1.85 within 20 ms
    (the fixed 0.7 / 0.88 model is off by up to 135 ms there), and 0.15 m. A ball that passes the table's
    end line with its centre less than 1 cm above a touching ball's (it clips the edge of the table, which
    the model, a plane, does not have) is left out: one of the 8 does.
    """
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import planner_bounce_fit as fit
    finally:
        sys.path.pop(0)
    ball = tomllib.loads((ROOT / "configs/sim.toml").read_text())["planner"]["ball"]
    params = dataclasses.replace(bm.BallModelParams(), **ball)
    samples = [smp for smp in fit.collect(8, 0, 0.03) if not _clips_the_end_edge(smp)]
    assert len(samples) >= 6
    for smp in samples:  # post state 0.1 s after the contact
        smp.i_post = smp.i_post + round(0.07 / 0.0005)
    err = fit.model_errors(samples, params)
    assert np.max(err["post_dp"]) < 0.025
    assert np.max(err["post_dv"]) < 0.5
    assert len(err["plane_dt"]) >= 3
    assert np.max(err["plane_dt"]) < 0.020
    assert np.max(err["plane_dp"]) < 0.15
    old = fit.model_errors(samples, bm.BallModelParams())
    assert np.median(err["plane_dt"]) < np.median(old["plane_dt"])
