"""The driver core under bad input and lost peers: the bounded queue and the per-tick check budget (a flood
cannot stall the loop), brakes while a required peer is missing, new epochs of the world, and arm states
whose stamp goes back (dropped, a fault only when it persists)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from interfaces.messages import WAM_STATES, JointTrajectory, WamStatus
from interfaces.trajectory import quintic_segment
from services.wam_driver import DriverConfig, DriverCore
from services.wam_driver import safety as safety_module
from services.wam_driver.backends.fake import Q_REST_RIGHT
from services.wam_driver.core import COUNTER_NAMES

PERIOD = 2_000_000
Q0 = np.array(Q_REST_RIGHT)
ZERO = np.zeros(7)


def holding(arm, t_ns: int = 0, **config) -> DriverCore:
    core = DriverCore(DriverConfig(**config), arm)
    core.on_state(t_ns, Q0, ZERO)
    assert core.tick(t_ns).state == "holding"
    return core


def move(t0_ns: int, q1, T: float = 0.5, seq: int = 1) -> JointTrajectory:
    return JointTrajectory(stamp_ns=0, seq=seq, segments=(quintic_segment(t0_ns, T, Q0, ZERO, ZERO, q1, ZERO, ZERO),))


def slow_then_violent(t0_ns: int, seq: int, slow_s: float = 28.0) -> JointTrajectory:
    """A slow move within every limit for slow_s, then 0.1 s that needs ~100 N m on joint 2 (limit 84.2):
    refused only by the torque check, and only near its end (about slow_s / 2 ms inverse dynamics)."""
    q1 = Q0.copy()
    q1[0] += 0.05
    q2 = q1.copy()
    q2[1] += 0.3
    a = quintic_segment(t0_ns, slow_s, Q0, ZERO, ZERO, q1, ZERO, ZERO)
    b = quintic_segment(a.end_ns, 0.1, q1, ZERO, ZERO, q2, ZERO, ZERO)
    return JointTrajectory(stamp_ns=0, seq=seq, segments=(a, b))


class RowCounter:
    """Counts the inverse dynamics rows the checker evaluates (wraps safety.feedforward_torque)."""

    def __init__(self, monkeypatch) -> None:
        self.rows = 0
        real = safety_module.feedforward_torque

        def counting(arm, q, qd, qdd, pool=None):
            self.rows += q.shape[0]
            return real(arm, q, qd, qdd, pool)

        monkeypatch.setattr(safety_module, "feedforward_torque", counting)


# ---- queue and budget ------------------------------------------------------------------------------
def test_a_flood_of_expensive_refusals_costs_each_tick_at_most_the_budget(arm, monkeypatch):
    """5000 trajectories that each take ~14 000 inverse dynamics to refuse (~20 ms in one go): the queue keeps
    the newest 4, each tick checks at most check_budget_per_tick rows, and the tick itself always runs."""
    core = holding(arm)
    cfg = core.config
    counter = RowCounter(monkeypatch)
    one = slow_then_violent(PERIOD, 0)
    started = time.perf_counter()
    verdict = core.on_trajectory(one, PERIOD)
    alone_s = time.perf_counter() - started
    assert not verdict.accepted and "joint 2 needs" in verdict.reason and counter.rows > 13_000
    per_tick_rows, tick_s, t = [], [], PERIOD
    for k in range(5000):
        core.submit(slow_then_violent(t + PERIOD, k + 1))
        assert core.queued <= cfg.queue_length + 1  # the newest 4 and the one under check
        if k % 10 == 9:  # 10 arrive per tick (5000 in 1 s)
            t += PERIOD
            counter.rows = 0
            started = time.perf_counter()
            core.take_in(t)
            core.on_state(t, Q0, ZERO)
            cmd = core.tick(t)
            tick_s.append(time.perf_counter() - started)
            per_tick_rows.append(counter.rows)
            assert cmd.tau is not None and cmd.state == "holding"
    assert max(per_tick_rows) <= cfg.check_budget_per_tick
    c = core.counters
    assert c["dropped_superseded"] >= 5000 - 10 * 500 // 14 - cfg.queue_length - 1
    assert c["accepted"] == 0 and c["refused_torque"] >= 1
    print(f"\none refusal in one go: {alone_s * 1e3:.1f} ms; flood of 5000: max tick {max(tick_s) * 1e3:.2f} ms, "
          f"p99 {np.percentile(tick_s, 99) * 1e3:.2f} ms, median {np.median(tick_s) * 1e3:.2f} ms over "
          f"{len(tick_s)} ticks, max rows/tick {max(per_tick_rows)}, "
          f"ticks over 2 ms {sum(x > 2e-3 for x in tick_s)}, dropped {c['dropped_superseded']}, "
          f"refused {c['refused_torque']}")


def test_a_check_spread_over_ticks_accepts_and_joins_at_the_tick_it_ends(arm):
    core = holding(arm, check_budget_per_tick=60, check_base_cost=10)
    q1 = Q0.copy()
    q1[0] += 0.2
    traj = move(0, q1, T=0.5)  # 251 ticks: 5 ticks of checking at 60 rows
    core.submit(traj)
    t, verdicts = 0, []
    while not verdicts:
        t += PERIOD
        core.on_state(t, Q0, ZERO)
        verdicts = core.take_in(t)
        assert core.tick(t).state == "holding" or verdicts
    assert verdicts[0].accepted and f"from t = {t} ns" in verdicts[0].reason
    assert t == 5 * PERIOD
    assert core.counters["checks_deferred"] == 4
    # the same trajectory checked at once gives the same answer
    assert holding(arm).on_trajectory(traj, PERIOD).accepted


def test_a_splice_that_no_longer_fits_when_the_check_ends_is_refused(arm):
    core = holding(arm, check_budget_per_tick=10, check_base_cost=0)
    q1 = Q0.copy()
    q1[6] += 0.04
    # It started at t = 0: at 2 ms its speed is 5e-3 rad/s (within the 1e-2 tolerance), at 10 ms, when its
    # check at 10 rows a tick ends, 0.11 rad/s: it no longer joins the hold.
    core.submit(move(0, q1, T=0.1))
    verdicts, t = [], 0
    while not verdicts:
        t += PERIOD
        core.on_state(t, Q0, ZERO)
        verdicts = core.take_in(t)
    assert not verdicts[0].accepted and "jump at its start" in verdicts[0].reason, verdicts[0].reason
    assert t == 5 * PERIOD
    assert holding(arm).on_trajectory(move(0, q1, T=0.1), PERIOD).accepted  # at once, it would have fitted


def test_barrier_takes_in_only_up_to_its_seq_unlimited_and_reports_the_last_accepted(arm):
    core = holding(arm)
    q1 = Q0.copy()
    q1[0] += 0.2
    later = JointTrajectory(stamp_ns=0, seq=2, segments=(quintic_segment(
        10 * PERIOD + 500_000_000, 0.5, q1, ZERO, ZERO, Q0, ZERO, ZERO),))
    core.submit(later)  # arrives first, names a later tick
    core.submit(move(10 * PERIOD, q1, seq=1))
    verdicts = core.take_in(PERIOD, up_to_seq=1, limited=False)
    assert [v.seq for v in verdicts] == [1] and verdicts[0].accepted
    assert core.last_accepted_seq == 1 and core.queued == 1
    verdicts = core.take_in(2 * PERIOD, up_to_seq=2, limited=False)
    assert [v.seq for v in verdicts] == [2] and verdicts[0].accepted and core.last_accepted_seq == 2


def test_bounds_are_refused_with_their_reason(arm):
    core = holding(arm)
    long = JointTrajectory(stamp_ns=0, seq=7, segments=(quintic_segment(PERIOD, 31.0, Q0, ZERO, ZERO, Q0, ZERO, ZERO),))
    v = core.on_trajectory(long, PERIOD)
    assert not v.accepted and "more than max_trajectory_s = 30 s" in v.reason
    assert core.counters["refused_bounds"] == 1


# ---- peers -----------------------------------------------------------------------------------------
def test_brakes_while_a_peer_is_missing_then_holds_at_the_measured_position(arm):
    core = holding(arm)
    q1 = Q0.copy()
    q1[0] += 0.3
    assert core.on_trajectory(move(PERIOD, q1, T=1.0), PERIOD).accepted
    core.on_state(50 * PERIOD, Q0 + 0.01, ZERO)
    assert core.tick(50 * PERIOD).state == "active"
    core.set_missing_peers(["planner", "vision"])
    core.on_state(51 * PERIOD, Q0 + 0.01, ZERO)
    cmd = core.tick(51 * PERIOD)  # the first tick after the loss: brakes
    assert (cmd.state, cmd.tau) == ("braked", None)
    assert "planner, vision not on the bus" in cmd.reason
    assert cmd.wam_state() is not None and np.all(cmd.wam_state().tau == 0.0)
    # the desired posture on the brakes is where the arm is, so that a planner plans its next stroke from it
    np.testing.assert_array_equal(cmd.wam_state().q_desired, Q0 + 0.01)
    assert cmd.counters["peer_losses"] == 1 and cmd.counters["braked_ticks"] == 1
    v = core.on_trajectory(move(60 * PERIOD, Q0 + 0.01), 52 * PERIOD)
    assert not v.accepted and "brakes on" in v.reason
    assert core.status(52 * PERIOD).state == "braked"
    core.set_missing_peers([])
    q_here = Q0 + 0.02
    core.on_state(53 * PERIOD, q_here, ZERO)
    cmd = core.tick(53 * PERIOD)
    assert cmd.state == "holding" and cmd.tau is not None
    np.testing.assert_allclose(cmd.q_desired, q_here)  # holds where the brakes left the arm
    core.set_missing_peers(["vision"])
    assert core.counters["peer_losses"] == 2


# ---- epochs and time -------------------------------------------------------------------------------
def test_a_new_epoch_restarts_the_time_base_brakes_then_holds(arm):
    core = DriverCore(DriverConfig(), arm)
    t = 500 * PERIOD
    core.on_state(t, Q0, ZERO, epoch=111)
    core.tick(t)
    q1 = Q0.copy()
    q1[0] += 0.2
    assert core.on_trajectory(move(t + PERIOD, q1), t).accepted
    core.submit(move(t + 5 * PERIOD, q1, seq=2))
    # the world restarts: t = 0 again, a new epoch
    q_new = Q0 + 0.05
    assert core.on_state(0, q_new, ZERO, epoch=222)
    cmd = core.tick(0)
    assert cmd.state == "braked" and "new epoch 222" in cmd.reason and cmd.tau is None
    assert core.counters["epochs"] == 1 and core.counters["dropped_epoch"] == 1
    assert core.counters["fault_time"] == 0
    for k in range(1, 5):
        core.on_state(k * PERIOD, q_new, ZERO, epoch=222)
        assert core.tick(k * PERIOD).state == "braked"
    core.on_state(5 * PERIOD, q_new, ZERO, epoch=222)
    cmd = core.tick(5 * PERIOD)  # epoch_brake_ns = 10 ms later
    assert cmd.state == "holding"
    np.testing.assert_allclose(cmd.q_desired, q_new)
    assert core.on_trajectory(move(6 * PERIOD, q_new + 0.0, T=0.5, seq=1), 5 * PERIOD).reason.startswith("refused")
    ok = JointTrajectory(stamp_ns=0, seq=1, segments=(quintic_segment(6 * PERIOD, 0.5, q_new, ZERO, ZERO, q1, ZERO,
                                                                      ZERO),))
    assert core.on_trajectory(ok, 5 * PERIOD).accepted


def test_a_new_epoch_clears_a_time_fault(arm):
    core = holding(arm, t_ns=10 * PERIOD)
    core.tick(9 * PERIOD)
    assert core.fault_kind == "fault_time"
    assert core.on_state(11 * PERIOD, Q0, ZERO, epoch=5)  # the first state with an epoch: this is epoch 5
    assert core.fault_kind == "fault_time"  # not a change of epoch: the fault stays
    assert core.on_state(0, Q0, ZERO, epoch=6)
    assert core.fault_kind is None


def test_one_forged_state_with_an_old_stamp_is_dropped_and_counted(arm):
    core = holding(arm, t_ns=100 * PERIOD)
    assert core.on_state(101 * PERIOD, Q0, ZERO, epoch=0)
    assert not core.on_state(0, Q0 + 1.0, ZERO, epoch=0)  # seq 2^62, stamp 0 in the issue
    assert core.counters["states_backwards"] == 1 and core.fault_kind is None
    assert core.on_state(102 * PERIOD, Q0, ZERO, epoch=0)
    cmd = core.tick(102 * PERIOD)
    assert cmd.state == "holding" and cmd.tau is not None
    np.testing.assert_allclose(cmd.q, Q0)


def test_time_going_backwards_that_persists_is_a_fault(arm):
    core = holding(arm, t_ns=100 * PERIOD)
    n = core.config.backwards_states_fault
    for k in range(n - 1):
        assert not core.on_state(k * PERIOD, Q0, ZERO)
    assert core.fault_kind is None
    core.on_state((n - 1) * PERIOD, Q0, ZERO)
    assert core.fault_kind == "fault_time"
    cmd = core.tick(101 * PERIOD)
    assert cmd.state == "fault" and f"{n} arm states in a row" in cmd.reason


# ---- status ----------------------------------------------------------------------------------------
def test_status_with_every_counter_and_the_nodes_decode_errors_is_a_valid_message(arm):
    core = holding(arm)
    core.set_missing_peers(["planner"])
    cmd = core.tick(PERIOD)
    extra = {"tt_planner_trajectory_decode_errors": 5001, "tt_sim_wam_state_decode_errors": 0,
             "tt_sim_lockstep_tick_decode_errors": 0}
    status = cmd.wam_status(extra)
    assert isinstance(status, WamStatus) and status.state == "braked" and "braked" in WAM_STATES
    assert status.counters["tt_planner_trajectory_decode_errors"] == 5001
    assert len(COUNTER_NAMES) + len(extra) <= 64


@pytest.mark.parametrize("epoch", [True, 1.5, "1"])
def test_a_state_with_a_bad_epoch_is_refused(arm, epoch):
    core = holding(arm)
    assert not core.on_state(PERIOD, Q0, ZERO, epoch=epoch)
