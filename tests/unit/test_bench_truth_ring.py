"""`tt bench`'s listener keeps the ball truth's batches (tt/sim/ball/truth_batch, from sim_bridge's
TruthBatcher) in a Zenoh ring and takes them in before every other message: the records get every tick of the
ball in play, in order, and a bad payload is dropped and counted. Real Zenoh sessions on a loopback port, no
router."""

from __future__ import annotations

import numpy as np

from interfaces import keys
from interfaces.codec import encode
from interfaces.messages import Outcome
from sim_bridge.node import TruthBatcher
from tests.unit.test_service_publisher import _session, _wait, pair  # noqa: F401 (the fixture)
from tt.bench import Collector

MS = 1_000_000


def _tick(t_ms: int, ball_id: int, in_play: bool) -> tuple:
    """A tick's ball truth values, as sim_bridge's world gives them."""
    return (t_ms * MS, ball_id, np.array([0.0, 1.0 - 0.01 * t_ms, 0.3]), np.array([0.0, -5.0, 0.0]), np.zeros(3),
            in_play)


def test_the_ball_truth_comes_in_from_its_ring_before_the_next_message_and_bad_payloads_are_counted(pair):  # noqa: F811
    world, listener = pair
    collector = Collector(realtime=True)
    records, probes = collector.attach(listener)
    truth = world.declare_publisher(keys.SIM_BALL_TRUTH_BATCH)
    outcome = world.declare_publisher(keys.SIM_OUTCOME)
    assert _wait(lambda: bool(truth.matching_status.matching) and bool(outcome.matching_status.matching))
    batcher = TruthBatcher(2 * MS)
    ticks = [_tick(t_ms, 4, False) for t_ms in range(0, 10, 2)]  # between serves: only the clock moves
    ticks += [_tick(t_ms, 5, True) for t_ms in range(10, 200, 2)]
    for t in ticks:
        for batch in batcher.add(*t):
            truth.put(encode(batch))
    for batch in batcher.flush():
        truth.put(encode(batch))
    truth.put(b"\x00 not a ball truth batch")
    truth.put(encode(batch)[:-2])
    # the referee's verdict after them, from the same session: once it is in, so is every tick before it
    outcome.put(encode(Outcome(stamp_ns=200 * MS, ball_id=5, outcome="missed", p_WL=None, contact_time_ns=None,
                               detail="never touched")))
    assert _wait(lambda: collector.decided == [5])
    with collector.lock:  # the outcome's handler took the truth in first: nothing has waited for the loop
        rec = collector.records[5]
        assert [t for t, _ in rec.truth] == [t_ms * MS for t_ms in range(10, 200, 2)]
        assert rec.truth[0][1] == [0.0, 0.9, 0.3] and rec.outcome == "missed"
        assert collector.sim0_ns == 0 and collector.sim_ns == 198 * MS and 4 not in collector.records
        assert collector.drops.counts[keys.SIM_BALL_TRUTH_BATCH] == 2
        for batch in TruthBatcher(2 * MS).add(*_tick(202, 6, in_play=True)):  # a serve's first tick, alone
            truth.put(encode(batch))

    def progress_loop_take() -> bool:
        with collector.lock:
            collector.take_truth()
            return collector.sim_ns == 202 * MS

    assert _wait(progress_loop_take)
    assert collector.records[6].serve_W["p_WB"] == [0.0, 1.0 - 0.01 * 202, 0.3]
    for sub in records + probes:
        sub.undeclare()
