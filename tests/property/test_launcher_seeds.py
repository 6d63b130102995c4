"""No launcher seed stops the world: a draw whose launch cannot be solved is drawn again (issue 13).

A target just behind the net at a net height the flight cannot make has no launch (`LaunchSolveError: no
launch reaches (0.63, -0.072) in 1.370 s`, seen at ball 21 of a launcher seed); it used to kill sim_bridge
and the benchmark. The launcher now redraws it from the same seeded generator and counts it.

- The draw loop over 300 seeds x 30 draws: the real `Launcher.draw` and generator, with a drag-free solve
  (the launcher's own first guess) that fails where the simulator's solve fails (the band found below), so
  that 9000 draws take seconds instead of the half hour real rollouts would (0.19 s a playable draw).
- The simulator's own solve on that band: it does fail there, and `draw` redraws, reproducibly.
- A few real playable draws per seed on the default protocol.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.launcher import (
    Aim,
    BallState,
    Launcher,
    LauncherConfig,
    LaunchSolveError,
    _drag_free_launch,
)
from sim_bridge.world import DEFAULT_SCENE

SEEDS, DRAWS = 300, 30
#: Where the simulator's solve fails (a scan of x 0.55-0.7, y -0.08 to -0.07, net height 0.25-0.40: 30 of
#: 192 targets, all with y > -0.078 and a net height above 0.37 m).
FAIL_Y, FAIL_NET_HEIGHT = -0.078, 0.37


class DragFreeLauncher(Launcher):
    """Launcher.draw's loop as it is, on the drag-free solve: no rollouts, no scene."""

    def __init__(self, config: LauncherConfig, rng: np.random.Generator) -> None:  # no scene to compile
        self.config = config
        self._rng = rng
        self.rejected = 0
        self.solve_failures = 0

    def solve(self, bounce_target_W: tuple[float, float], net_height: float) -> tuple[BallState, Aim]:
        if bounce_target_W[1] > FAIL_Y and net_height > FAIL_NET_HEIGHT:
            raise LaunchSolveError(f"no launch reaches {bounce_target_W} (drag-free stand-in)")
        p0 = np.array(self.config.p_mouth_W)
        v, t_b = _drag_free_launch(p0, np.array([*bounce_target_W, net_height]))
        state = BallState(tuple(p0.tolist()), tuple(v.tolist()))
        return state, Aim(bounce_target_W, net_height, bounce_target_W, net_height, t_b)

    def _surely_rejected(self, bounce_target_W: tuple[float, float], net_height: float) -> bool:
        return False  # no look-ahead: every draw goes to the stand-in solve and plane_pass

    def plane_pass(self, state: BallState, flight_time: float) -> tuple[float, float] | None:
        """A stand-in rule of the same shape: deep bounces pass the plane, near the net they do not."""
        x, y = state.v_WB[0] * flight_time + state.p_WB[0], state.v_WB[1] * flight_time + state.p_WB[1]
        return (x, 0.1) if y < -0.4 else None


def draws(launcher: Launcher, n: int) -> list[tuple[BallState, Aim]]:
    return [launcher.draw() for _ in range(n)]


@pytest.mark.parametrize("protocol", ["playable", "whole_court"])
def test_no_seed_raises_over_300_seeds_x_30_draws_and_redraws_are_reproducible(protocol):
    config = LauncherConfig(protocol=protocol)
    failures = 0
    for seed in range(SEEDS):
        launcher = DragFreeLauncher(config, np.random.default_rng(seed))
        got = draws(launcher, DRAWS)  # raises if any draw of any seed does
        failures += launcher.solve_failures
        assert launcher.rejected >= launcher.solve_failures
        for _state, aim in got:  # never a target the solve refused
            assert not (aim.bounce_target_W[1] > FAIL_Y and aim.net_height > FAIL_NET_HEIGHT)
        if seed % 50 == 0:  # the same seed, the same serves and the same redraws
            again = DragFreeLauncher(config, np.random.default_rng(seed))
            assert draws(again, DRAWS) == got
            assert again.solve_failures == launcher.solve_failures
    # the band is 0.6 % of the bounce area times 20 % of the heights: ~0.1 % of draws, so some seeds hit it
    assert failures > 0
    print(f"{protocol}: {SEEDS} seeds x {DRAWS} draws, {failures} redraws after a failed solve")


def test_the_simulators_solve_fails_behind_the_net_and_draw_redraws_it():
    launcher = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(0))
    with pytest.raises(LaunchSolveError, match="no launch reaches"):
        launcher.solve((0.64, -0.07), 0.40)  # a target of the failing band
    band = LauncherConfig(bounce_x=(0.55, 0.7), bounce_y=(-0.078, -0.07), net_height=(0.385, 0.40),
                          protocol="whole_court")
    total = 0
    for seed in range(3):
        first = Launcher(DEFAULT_SCENE, band, np.random.default_rng(seed))
        got = draws(first, 2)
        total += first.solve_failures
        again = Launcher(DEFAULT_SCENE, band, np.random.default_rng(seed))
        assert draws(again, 2) == got  # bit for bit, redraws included
        assert again.solve_failures == first.solve_failures
    assert total > 0  # the band does make the solve fail, and draw went on


@pytest.mark.parametrize("seed", [0, 7, 21])
def test_real_playable_draws_of_a_few_seeds(seed):
    launcher = Launcher(DEFAULT_SCENE, LauncherConfig(), np.random.default_rng(seed))
    for state, aim in draws(launcher, 3):
        assert aim.pass_xz is not None
        assert np.all(np.isfinite(state.v_WB))
