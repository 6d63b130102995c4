"""`tt bench --workers`: the chunk plan does not depend on the number of workers, the merge numbers the
balls of the run in chunk order whatever order the chunks finished in, and two benches never share a port."""

from __future__ import annotations

import argparse
import contextlib
import os

import numpy as np
import pytest

from tt.bench import _ephemeral_ports, reserved_port
from tt.inprocess import BallRecord
from tt.workers import ChunkResult, chunk_seed, merge, plan_chunks, plan_jobs


def bench_args(**changes) -> argparse.Namespace:
    args = dict(balls=25, chunk_balls=10, seed=7, workers=1, config="configs/sim.toml", inprocess=True,
                ball_source="truth", mode="lockstep", serve_protocol=None, out="out/bench")
    return argparse.Namespace(**{**args, **changes})


def test_chunks_cover_the_balls_in_order_with_seeds_from_the_run_seed_and_the_chunk():
    chunks = plan_chunks(25, 10, seed=7)
    assert [(c.index, c.first_ball, c.balls) for c in chunks] == [(0, 0, 10), (1, 10, 10), (2, 20, 5)]
    assert [c.seed for c in chunks] == [chunk_seed(7, c) for c in range(3)]
    assert all(c.serves is None for c in chunks)
    # the documented derivation: the c-th SeedSequence child of the run's seed, a 32-bit launcher seed
    children = np.random.SeedSequence(7).spawn(3)
    assert [c.seed for c in chunks] == [int(s.generate_state(1)[0]) for s in children]
    assert len({c.seed for c in plan_chunks(200, 1, seed=0)}) == 200
    assert chunk_seed(7, 0) != chunk_seed(8, 0)


def test_the_plan_is_the_same_for_any_number_of_workers():
    jobs = {n: plan_jobs(bench_args(workers=n), None) for n in (1, 2, 8)}
    assert jobs[1] == jobs[2] == jobs[8]
    serves = [{"p_WB": [0.0, 1.62, 0.1], "v_WB": [0.1 * i, -4.6, 2.8], "w_WB": [0.0, 0.0, 0.0]} for i in range(12)]
    sliced = {n: plan_jobs(bench_args(workers=n, balls=30, chunk_balls=5), serves) for n in (1, 3)}
    assert sliced[1] == sliced[3]


def test_a_serve_file_is_replayed_in_slices_of_the_chunk_size_and_never_past_its_end():
    serves = [{"p_WB": [0.0, 1.62, 0.1], "v_WB": [0.1 * i, -4.6, 2.8], "w_WB": [0.0, 0.0, 0.0]} for i in range(12)]
    jobs = plan_jobs(bench_args(balls=30, chunk_balls=5), serves)
    assert [j.chunk.serves for j in jobs] == [(0, 5), (5, 10), (10, 12)]
    assert [s["v_WB"][0] for j in jobs for s in j.serves] == [0.1 * i for i in range(12)]
    assert [j.out_dir.rsplit("/", 2)[1:] for j in jobs] == [["chunks", "000"], ["chunks", "001"], ["chunks", "002"]]


@pytest.mark.parametrize("bad", [dict(balls=0), dict(chunk_balls=0)])
def test_an_empty_plan_is_refused(bad):
    with pytest.raises(ValueError):
        plan_chunks(**{"balls": 5, "chunk_balls": 2, "seed": 0, **bad})


def chunk_result(index: int, outcomes: list[str], seed: int | None = None) -> ChunkResult:
    chunk = plan_chunks(100, 10, 0)[index]
    records = [BallRecord(i + 1, {}, None, outcome=o, racket_contact_ns=1_000 * (i + 1) if o == "returned" else None)
               for i, o in enumerate(outcomes)]
    meta = {"sim_time_s": 10.0, "timing_samples_ms": {"planner_ms": [float(index)] * 3},
            "counters": {"planner": {"trajectories": 2, "note": "x"}}, "stroke": ([(index, [0.0] * 7)], [])}
    return ChunkResult(chunk, records, meta, wall_s=5.0, host="h", pid=100 + index)


def test_the_merge_numbers_balls_in_chunk_order_and_keeps_their_chunk_seed_and_id():
    finished = [chunk_result(2, ["returned"]), chunk_result(0, ["missed", "bad_serve", "returned"]),
                chunk_result(1, ["net"])]  # in the order they finished
    records, meta = merge(finished)
    assert [r.ball_id for r in records] == [1, 2, 3, 4, 5]
    assert [(r.chunk, r.chunk_ball_id, r.outcome) for r in records] == [
        (0, 1, "missed"), (0, 2, "bad_serve"), (0, 3, "returned"), (1, 1, "net"), (2, 1, "returned")]
    assert [r.chunk_seed for r in records] == [chunk_seed(0, c) for c in (0, 0, 0, 1, 2)]
    assert [c["first_ball_id"] for c in meta["chunks"]] == [1, 4, 5]
    assert meta["sim_time_s"] == 30.0 and meta["chunk_wall_s_sum"] == 15.0
    assert meta["counters"] == {"planner": {"trajectories": 6, "note": "x"}}
    assert meta["timings_ms"]["planner_ms"]["median"] == 1.0  # over every chunk's samples
    assert meta["stroke"][0][0][0] == 0  # the stroke of the chunk whose return comes first


def test_two_benches_never_get_the_same_router_port():
    with contextlib.ExitStack() as held:
        ports = [held.enter_context(reserved_port()) for _ in range(20)]
    assert len(set(ports)) == 20
    assert not any(p in _ephemeral_ports() for p in ports)  # where the peers' port-0 listeners are


def test_port_locks_work_for_every_user(tmp_path, monkeypatch):
    """The lock folder is shared by all users (mode 1777, like /tmp), and a lock file another user left, which
    this user may only read, still locks: a second user's bench must not fail on the first one's files."""
    import stat

    import tt.bench as bench

    monkeypatch.setattr(bench, "PORT_LOCK_DIR", tmp_path / "ports")
    with reserved_port() as port:
        assert stat.S_IMODE((tmp_path / "ports").stat().st_mode) == 0o1777
        lock = tmp_path / "ports" / f"{port}.lock"
        lock.chmod(0o444)  # as if another user's
    fd = bench._open_lock(lock)
    assert fd is not None
    os.close(fd)
    with contextlib.ExitStack() as held:  # the read-only file is no obstacle to taking ports
        assert len({held.enter_context(reserved_port()) for _ in range(5)}) == 5
