"""sim_bridge's realtime loop: the launcher draws in a process of their own, and the driver's answer window
when the world loop runs late."""

from __future__ import annotations

import multiprocessing
import os
import sys

import pytest

from sim_bridge.node import (
    MIN_ANSWER_WINDOW_NS,
    SLIP_AFTER_NS,
    STEP_LEAD_NS,
    WINDOW_WHILE_LATE_NS,
    DrawProcessError,
    _NextDraw,
    _start_draw_process,
    realtime_step_at,
)
from sim_bridge.world import WorldConfig, make_launcher

PERIOD_NS = 2_000_000


def test_on_time_a_tick_is_stepped_at_the_end_of_its_window():
    t_k = 10 * PERIOD_NS
    assert realtime_step_at(t_k, t_k + 200_000, PERIOD_NS) == t_k + PERIOD_NS - STEP_LEAD_NS


def test_late_the_driver_still_gets_its_minimum_window_after_the_state_went_out():
    t_k = 10 * PERIOD_NS
    sent = t_k + 3_000_000  # the loop woke 3 ms late: the tick's whole window has passed
    step = realtime_step_at(t_k, sent, PERIOD_NS)
    assert step == sent + MIN_ANSWER_WINDOW_NS
    # ... and it still catches up: each late tick gains the period less the window on the wall clock
    assert MIN_ANSWER_WINDOW_NS < PERIOD_NS - STEP_LEAD_NS


def test_far_behind_the_loop_catches_up_at_full_speed_rather_than_drift_into_a_slip():
    t_k = 10 * PERIOD_NS
    far = t_k + WINDOW_WHILE_LATE_NS + 1
    assert realtime_step_at(t_k, far, PERIOD_NS) == t_k + PERIOD_NS - STEP_LEAD_NS  # already past: at once
    assert WINDOW_WHILE_LATE_NS < SLIP_AFTER_NS


def test_the_draw_process_draws_what_the_worlds_launcher_draws_in_another_process():
    config = WorldConfig()
    in_world = make_launcher(config, seed=11)
    expected = [in_world.draw() for _ in range(_NextDraw.AHEAD + 2)]
    draws = _NextDraw(config, seed=11)
    try:
        got = [draws.take() for _ in range(len(expected))]
        assert draws._pool.submit(os.getpid).result(timeout=30) != os.getpid()
    finally:
        draws.close()
    assert got == expected  # bit for bit: the same states and aims, in the same order


def test_a_dead_draw_process_is_named_when_a_serve_is_taken():
    draws = _NextDraw(WorldConfig(), seed=3)
    try:
        draws.take()  # the process is up
        for process in list(draws._pool._processes.values()):
            process.kill()
            process.join(10)
        with pytest.raises(DrawProcessError, match="draw process"):
            for _ in range(_NextDraw.AHEAD + 1):
                draws.take()
    finally:
        draws.close()


def _start_then_exit_3(bridge_pid: int) -> None:
    """A draw process's start-up, in a process of its own: exit code 3 if it went on to draw."""
    _start_draw_process(WorldConfig(), 0, bridge_pid)
    sys.exit(3)


@pytest.mark.parametrize("bridge", ["alive", "died before prctl"])
def test_a_draw_process_whose_bridge_died_while_it_started_ends_itself(bridge):
    """PR_SET_PDEATHSIG only fires for a parent that dies after it is set: a bridge killed in the draw
    process's first second (its imports) left it waiting on the pool's queue for good (seen as a process
    left behind by tests/integration/test_tt_up.py, which kills sim_bridge as soon as the stack is up)."""
    parent = os.getpid() if bridge == "alive" else 1  # init: not this test's process, as for an orphan
    process = multiprocessing.get_context("spawn").Process(target=_start_then_exit_3, args=(parent,))
    process.start()
    process.join(60)
    assert process.exitcode == (3 if bridge == "alive" else 0)


def test_the_ticks_messages_packed_from_values_are_the_messages_bytes():
    """sim_bridge packs ArmState and BallTruth from the world's values every tick: the payloads must be
    exactly those of the messages (the lockstep runs stay the same bit for bit)."""
    from interfaces.codec import encode
    from sim_bridge.launcher import BallState
    from sim_bridge.node import ARM_STATE, BALL_TRUTH
    from sim_bridge.world import SimWorld

    world = SimWorld(WorldConfig(), seed=5)
    world.serve(BallState((0.1, 1.5, 0.3), (-0.2, -6.0, 1.5), (0.0, 0.0, 40.0)))
    for _ in range(40):
        world.step(None)
    assert ARM_STATE.pack(*world.arm_state_values(epoch=17)) == encode(world.arm_state(epoch=17))
    assert BALL_TRUTH.pack(*world.ball_truth_values()) == encode(world.ball_truth())
    assert world.ball_truth().in_play and world.ball_truth().stamp_ns == world.time_ns
