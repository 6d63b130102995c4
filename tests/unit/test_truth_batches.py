"""sim_bridge's ball truth in batches (TruthBatcher -> BallTruthBatch on tt/sim/ball/truth_batch): every tick
once, in order, bit for bit; a batch ends at ten ticks, before another ball or in_play state or a gap in
time, and right after the first tick of a ball in play; the message refuses rows past its count."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces import keys
from interfaces.codec import FieldError, encode
from interfaces.messages import TRUTH_BATCH_TICKS, BallTruth, BallTruthBatch
from sim_bridge.node import TruthBatcher

P = 2_000_000  # the control period [ns]


def tick(k: int, ball_id: int, in_play: bool) -> tuple:
    rng = np.random.default_rng(k)
    return (k * P, ball_id, rng.normal(size=3), rng.normal(size=3), rng.normal(size=3), in_play)


def test_every_tick_comes_out_once_in_order_with_its_exact_values():
    ticks = ([tick(k, 1, False) for k in range(0, 7)] + [tick(k, 2, True) for k in range(7, 40)]
             + [tick(k, 2, False) for k in range(40, 45)] + [tick(k, 3, True) for k in range(45, 52)])
    batcher, batches = TruthBatcher(P), []
    for t in ticks:
        batches += batcher.add(*t)
    batches += batcher.flush()
    assert batcher.flush() == []
    out = [t for b in batches for t in b.ticks()]
    assert [(t.stamp_ns, t.ball_id, t.in_play) for t in out] == [(t[0], t[1], t[5]) for t in ticks]
    for got, sent in zip(out, ticks, strict=True):
        assert got.p_WB.tobytes() + got.v_WB.tobytes() + got.w_WB.tobytes() == b"".join(x.tobytes() for x in sent[2:5])
    # the cuts: 7 out of play; ball 2's first tick alone, then 10, 10, 10, 2; 5 out of play; ball 3: 1, then 6
    assert [(b.ball_id, b.in_play, b.count) for b in batches] == [
        (1, False, 7), (2, True, 1), (2, True, 10), (2, True, 10), (2, True, 10), (2, True, 2), (2, False, 5),
        (3, True, 1), (3, True, 6)]
    assert all(b.period_ns == P for b in batches)


def test_a_batch_ends_at_a_gap_in_sim_time_and_at_a_full_one():
    batcher, batches = TruthBatcher(P), []
    for k in (*range(0, 3), *range(10, 10 + 2 * TRUTH_BATCH_TICKS)):  # ticks 3-9 never came
        batches += batcher.add(*tick(k, 4, False))
    assert [(b.stamp_ns, b.count) for b in batches] == [(0, 3), (10 * P, 10), (20 * P, 10)]
    assert batcher.flush() == []


def test_the_message_round_trips_and_refuses_rows_past_its_count():
    batcher = TruthBatcher(P)
    for k in range(3):
        batcher.add(*tick(k, 7, False))
    (batch,) = batcher.flush()
    again = keys.decode(keys.SIM_BALL_TRUTH_BATCH, encode(batch))
    assert isinstance(again, BallTruthBatch) and again.ticks() == batch.ticks()
    assert again.ticks()[2] == BallTruth(4_000_000, 7, *tick(2, 7, False)[2:5], False)
    p = batch.p_WB.copy()
    p[5, 0] = 1.0
    with pytest.raises(FieldError, match="p_WB: rows 3.. must be zero"):
        BallTruthBatch(stamp_ns=0, period_ns=P, count=3, ball_id=7, in_play=False, p_WB=p, v_WB=batch.v_WB,
                       w_WB=batch.w_WB)
    with pytest.raises(FieldError, match="count"):
        BallTruthBatch(stamp_ns=0, period_ns=P, count=TRUTH_BATCH_TICKS + 1, ball_id=7, in_play=False,
                       p_WB=batch.p_WB, v_WB=batch.v_WB, w_WB=batch.w_WB)
