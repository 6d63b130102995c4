"""`tt bench --workers N`: the balls cut into chunks that fresh stacks serve, N chunks at a time, in this
process (N = 1) or on a Dask cluster (a LocalCluster of worker processes, or `--scheduler tcp://HOST:8786`).

Why chunks: a stack's state carries over from ball to ball (the world and its launcher's generator, the
planner's filter, the driver), so in one stack ball i depends on every ball before it. Here the work is
defined without N: chunk c serves balls [c K, (c + 1) K) of the run (K = `--chunk-balls`,
DEFAULT_CHUNK_BALLS) with a fresh stack whose launcher seed is derived from (--seed, c) by numpy's
SeedSequence (`chunk_seed`); with `--serves FILE` chunk c replays serves [c K, (c + 1) K) of the file
instead. A chunk's balls come out the same whichever worker runs it and whatever runs beside it (lockstep
is deterministic), so `--workers 1` and `--workers N` give the same outcome for every ball. Plain
`tt bench` (one stack for all balls) is a different run and stays as it was.

The merged records number the balls of the run in chunk order (`ball_id`) and keep where each came from
(`chunk`, `chunk_seed`, `chunk_ball_id`: tt/inprocess.py ChunkBallRecord); tt/report.py summarizes them as
it does one stack's.

This module is the plan and the engine; it knows no stack. tt/bench.py hands it `run_one`, the function
that serves one chunk to a fresh stack (tt.bench.run_chunk), which Dask sends to the workers by reference.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tt.inprocess import ChunkBallRecord
from tt.report import timing_summary

#: Balls per chunk. Ten balls (about 27 s of sim time) keep a fresh stack's start-up (the first serve
#: comes 0.5 s of sim time in; a multi-process stack takes a few seconds to start) small against the
#: chunk's work, and still give a 60-ball run six chunks to share out.
DEFAULT_CHUNK_BALLS = 10
#: How each chunk's launcher seed is derived from --seed (results.json says it again).
SEED_DERIVATION = "int(numpy.random.SeedSequence(entropy=seed, spawn_key=(chunk,)).generate_state(1)[0])"
#: Set in every local worker process before it starts (so before it imports numpy or mujoco): offscreen
#: rendering, and one core per process (the BLAS and OpenMP pools, Mesa's llvmpipe rasterizer threads).
ONE_CORE_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                "LP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
#: The Dask event topic on which workers report each decided ball.
BALL_TOPIC = "tt-bench-ball"


class EngineError(RuntimeError):
    """The Dask cluster cannot be reached or used, or a chunk failed on it."""


@dataclass(frozen=True)
class Chunk:
    """One fresh stack's share of the run."""

    index: int
    seed: int  #: launcher seed of the chunk's stack (`chunk_seed`)
    first_ball: int  #: the run's index of the chunk's first ball (0-based)
    balls: int  #: balls to score (bad serves not counted), or serves to replay with a serve file
    serves: tuple[int, int] | None = None  #: [start, stop) of the serve file, or None: launcher draws


def chunk_seed(seed: int, chunk: int) -> int:
    """The launcher seed of chunk `chunk`: the c-th SeedSequence child of --seed (the same stream as
    `SeedSequence(seed).spawn(c + 1)[c]`, named by (seed, c) alone so that it does not depend on N)."""
    return int(np.random.SeedSequence(entropy=seed, spawn_key=(chunk,)).generate_state(1)[0])


def plan_chunks(balls: int, chunk_balls: int, seed: int, serve_count: int | None = None) -> list[Chunk]:
    """Cut `balls` balls into chunks of `chunk_balls` (the last may be shorter). With a serve file of
    `serve_count` serves, chunk c replays its slice of the file (at most the file's serves)."""
    if balls < 1 or chunk_balls < 1:
        raise ValueError("balls and chunk size must be at least 1")
    if serve_count is not None:
        balls = min(balls, serve_count)
    chunks = []
    for c, start in enumerate(range(0, balls, chunk_balls)):
        stop = min(start + chunk_balls, balls)
        chunks.append(Chunk(c, chunk_seed(seed, c), start, stop - start,
                            None if serve_count is None else (start, stop)))
    return chunks


@dataclass(frozen=True)
class ChunkJob:
    """What a worker needs to run one chunk: plain data that pickles (paths as strings, serves as JSON)."""

    chunk: Chunk
    config: str  #: the deployment file; on a cluster every host needs it at this path
    inprocess: bool
    ball_source: str
    mode: str
    serve_protocol: str | None
    out_dir: str  #: where the chunk's files go (stack.log, its serve slice); a temporary folder if not writable
    serves: tuple[dict[str, list[float]], ...] | None = None  #: the chunk's serves (docs/serves.md records)


@dataclass
class ChunkResult:
    """A chunk's records and what it cost."""

    chunk: Chunk
    records: list[Any]  #: tt.inprocess.BallRecord, in the chunk's ball order
    meta: dict[str, Any]  #: run_inprocess / run_multiprocess meta; the stroke only around its first return
    wall_s: float  #: the whole task on the worker, imports and stack start included [s]
    host: str
    pid: int
    out_dir: str = ""
    #: CPU time of the process that ran the chunk [s] (an in-process stack's whole cost; set against
    #: wall_s it shows how much of a core the chunk got on a shared machine)
    cpu_s: float = 0.0


#: Serves one chunk to a fresh stack and returns its result; `on_ball(ball_id, outcome)` per decided ball.
RunOne = Callable[[ChunkJob, Callable[[int, str], None] | None], ChunkResult]


def _dask_chunk(run_one: RunOne, job: ChunkJob) -> ChunkResult:
    """The Dask task: `run_one`, each decided ball reported on BALL_TOPIC for the main process's progress."""
    from distributed import get_worker

    worker = get_worker()

    def report(ball_id: int, outcome: str) -> None:
        worker.log_event(BALL_TOPIC, {"chunk": job.chunk.index, "ball_id": int(ball_id), "outcome": outcome})

    if job.inprocess and job.ball_source == "vision" and not os.environ.get("MUJOCO_GL"):
        # unpickling run_one imported mujoco, which picked its GL backend then
        raise EngineError(f"MUJOCO_GL is not set on the Dask worker on {socket.gethostname()}: start "
                          "`dask worker` with MUJOCO_GL=egl to render offscreen")
    for name, value in ONE_CORE_ENV.items():  # a cluster's worker: what still takes effect (llvmpipe threads)
        os.environ.setdefault(name, value)
    return run_one(job, report)


def _quiet_logs() -> None:
    """On a local worker about to be closed: only critical log lines from distributed."""
    import logging

    for name in ["distributed", *(n for n in logging.root.manager.loggerDict if n.startswith("distributed."))]:
        logging.getLogger(name).setLevel(logging.CRITICAL)


class Progress:
    """The main process's progress: a line per decided ball as the workers report them, a line per chunk."""

    def __init__(self, total_balls: int, chunks: int) -> None:
        self.total_balls, self.chunks = total_balls, chunks
        self._lock = threading.Lock()
        self._seen: set[tuple[int, int]] = set()
        self._balls = self._returned = self._done = 0
        self._started = time.monotonic()

    def ball(self, chunk: int, ball_id: int, outcome: str) -> None:
        with self._lock:
            if (chunk, ball_id) in self._seen:
                return
            self._seen.add((chunk, ball_id))
            if outcome == "bad_serve":
                return
            self._balls += 1
            self._returned += outcome == "returned"
            print(f"ball {self._balls}/{self.total_balls} (chunk {chunk}, ball {ball_id}): {outcome:10s} "
                  f"return rate {self._returned}/{self._balls} ({100 * self._returned / self._balls:.0f} %)",
                  flush=True)

    def chunk_done(self, result: ChunkResult) -> None:
        for r in result.records:  # the balls whose events have not arrived yet
            self.ball(result.chunk.index, r.ball_id, r.outcome)
        with self._lock:
            self._done += 1
            returned = sum(r.outcome == "returned" for r in result.records)
            counted = sum(r.outcome != "bad_serve" for r in result.records)
            print(f"chunk {result.chunk.index} done ({self._done}/{self.chunks}): {returned}/{counted} returned, "
                  f"{result.wall_s:.1f} s on {result.host} pid {result.pid}; "
                  f"{time.monotonic() - self._started:.0f} s since the start", flush=True)


def run_chunks(jobs: list[ChunkJob], workers: int, run_one: RunOne, scheduler: str | None = None,
               scheduler_timeout_s: float = 10.0, progress: Progress | None = None,
               stop_stacks: Callable[[], None] | None = None) -> tuple[list[ChunkResult], dict[str, Any]]:
    """Run the chunks `workers` at a time with `run_one`; returns their results in chunk order and how the
    engine ran. `stop_stacks` runs on every worker if the run is cut short.

    workers == 1 without a scheduler: one after another in this process, no engine. Otherwise Dask: a
    LocalCluster of `workers` single-threaded worker processes, or the cluster at `scheduler`."""
    if workers < 1:
        raise ValueError("workers must be at least 1")
    on_done = progress.chunk_done if progress else (lambda _result: None)
    if workers == 1 and scheduler is None:
        results = []
        for job in jobs:
            on_ball = (lambda b, o, c=job.chunk.index: progress.ball(c, b, o)) if progress else None
            results.append(run_one(job, on_ball))
            on_done(results[-1])
        return results, {"engine": "sequential, in this process", "engine_start_s": 0.0}
    return _run_dask(jobs, workers, run_one, scheduler, scheduler_timeout_s, progress, on_done, stop_stacks)


def _run_dask(jobs: list[ChunkJob], workers: int, run_one: RunOne, scheduler: str | None, timeout_s: float,
              progress: Progress | None, on_done: Callable[[ChunkResult], None],
              stop_stacks: Callable[[], None] | None) -> tuple[list[ChunkResult], dict[str, Any]]:
    import logging

    import dask
    from distributed import Client, LocalCluster, as_completed

    started = time.perf_counter()
    cluster = client = None
    finished = False
    try:
        if scheduler is None:
            # pre-spawn: set before each worker process starts, so before it imports numpy or mujoco
            with dask.config.set({"distributed.nanny.pre-spawn-environ": ONE_CORE_ENV}):
                cluster = LocalCluster(n_workers=min(workers, len(jobs)), threads_per_worker=1, processes=True,
                                       dashboard_address=None, silence_logs=logging.ERROR)
            client = Client(cluster)
            engine = f"dask LocalCluster, {min(workers, len(jobs))} worker processes"
        else:
            client = _connect(scheduler, timeout_s)
            engine = f"dask scheduler {scheduler}"
        engine_start_s = time.perf_counter() - started
        if progress is not None:
            client.subscribe_topic(BALL_TOPIC, lambda event: progress.ball(event[1]["chunk"], event[1]["ball_id"],
                                                                           event[1]["outcome"]))
        run = uuid.uuid4().hex[:8]  # task keys of this run, apart from other runs on a shared cluster
        pending = iter(jobs)
        futures = as_completed()
        for job in list(itertools.islice(pending, workers)):
            futures.add(client.submit(_dask_chunk, run_one, job, key=f"tt-bench-{run}-chunk-{job.chunk.index}",
                                      pure=False))
        results: dict[int, ChunkResult] = {}
        for future in futures:
            try:
                result = future.result()
            except Exception as exc:
                index = int(future.key.rsplit("-", 1)[1])
                raise EngineError(f"chunk {index} failed: {type(exc).__name__}: {exc}") from exc
            results[result.chunk.index] = result
            on_done(result)
            job = next(pending, None)
            if job is not None:
                futures.add(client.submit(_dask_chunk, run_one, job,
                                          key=f"tt-bench-{run}-chunk-{job.chunk.index}", pure=False))
        finished = True
        return [results[i] for i in sorted(results)], {"engine": engine, "engine_start_s": engine_start_s}
    finally:
        if client is not None and not finished and stop_stacks is not None:
            with contextlib.suppress(Exception):  # already on the way out with the first error
                client.run(stop_stacks)
        if cluster is not None:  # our own workers: a heartbeat that races the close is not worth a traceback
            with contextlib.suppress(Exception):
                client.run(_quiet_logs)
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


def _connect(scheduler: str, timeout_s: float) -> Any:
    """A client of the cluster at `scheduler` with at least one worker, or an EngineError that says why."""
    from distributed import Client

    try:
        client = Client(scheduler, timeout=f"{timeout_s}s")
    except (ValueError, TypeError) as exc:
        raise EngineError(f"--scheduler {scheduler!r} is not a scheduler address like tcp://HOST:8786 "
                          f"({exc})") from exc
    except (OSError, TimeoutError) as exc:
        raise EngineError(f"cannot reach the Dask scheduler at {scheduler} within {timeout_s:g} s: is "
                          "`dask scheduler` running there, and its port open?") from exc
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except (TimeoutError, OSError) as exc:
        client.close()
        raise EngineError(f"no Dask worker joined the scheduler at {scheduler} within {timeout_s:g} s; start "
                          f"some with `dask worker {scheduler} --nthreads 1`") from exc
    return client


def merge(results: list[ChunkResult]) -> tuple[list[Any], dict[str, Any]]:
    """The run's records (ids in chunk order, each with its chunk, seed and id there) and the meta that
    tt/report.py summarizes: sums over the chunks, and timings over every chunk's samples."""
    records, chunks = [], []
    for res in sorted(results, key=lambda r: r.chunk.index):
        first = len(records) + 1
        for r in res.records:
            fields = {**vars(r), "ball_id": len(records) + 1}
            records.append(ChunkBallRecord(**fields, chunk=res.chunk.index, chunk_seed=res.chunk.seed,
                                           chunk_ball_id=r.ball_id))
        chunks.append({"chunk": res.chunk.index, "seed": res.chunk.seed, "first_ball_id": first,
                       "records": len(res.records), "serves": list(res.chunk.serves) if res.chunk.serves else None,
                       "wall_s": res.wall_s, "cpu_s": res.cpu_s, "sim_s": res.meta.get("sim_time_s"),
                       "worker": f"{res.host} pid {res.pid}", "out_dir": res.out_dir})
    metas = [res.meta for res in sorted(results, key=lambda r: r.chunk.index)]
    meta: dict[str, Any] = {"sim_time_s": sum(m.get("sim_time_s", 0.0) for m in metas), "chunks": chunks,
                            "chunk_wall_s_sum": sum(res.wall_s for res in results),
                            "chunk_cpu_s_sum": sum(res.cpu_s for res in results)}
    samples = _concat([m.get("timing_samples_ms") or {} for m in metas])
    if samples:
        meta["timings_ms"] = timing_summary(samples)
    hops = _concat([m.get("hop_latency_samples_ms") or {} for m in metas])
    if hops:
        meta["hop_latency_samples_ms"] = hops
        meta["hop_latency_ms"] = {name: {"median": float(np.median(d)), "p99": float(np.percentile(d, 99)),
                                         "n": len(d)} for name, d in hops.items()}
        meta["hop_latency_window_sim_s"] = sum(m.get("hop_latency_window_sim_s") or 0.0 for m in metas)
    for key in ("counters", "cpu_s", "realtime", "lockstep"):
        parts = [m[key] for m in metas if m.get(key)]
        if parts:
            meta[key] = _sum_numbers(parts)
    if any("cpu_s" in m for m in metas):
        meta["cores"] = os.cpu_count()
    first_hit = next((r for r in records if r.outcome == "returned" and r.racket_contact_ns), None)
    meta["stroke"] = metas[first_hit.chunk]["stroke"] if first_hit else ([], [])
    return records, meta


def _concat(parts: list[dict[str, list[float]]]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for part in parts:
        for name, values in part.items():
            out.setdefault(name, []).extend(values)
    return out


def _sum_numbers(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Counters and CPU seconds of several chunks: numbers added key by key (nested maps too)."""
    out: dict[str, Any] = {}
    for part in parts:
        for key, value in part.items():
            if isinstance(value, dict):
                out[key] = _sum_numbers([out.get(key) or {}, value])
            elif isinstance(value, int | float) and not isinstance(value, bool):
                out[key] = out.get(key, 0) + value
            else:
                out.setdefault(key, value)
    return out


def plan_jobs(args: argparse.Namespace, serves: list[dict[str, list[float]]] | None) -> list[ChunkJob]:
    """A job per chunk of `args` (--balls, --chunk-balls, --seed; `serves`: the serve file's records), its
    files under --out/chunks/NNN."""
    chunks = plan_chunks(args.balls, args.chunk_balls, args.seed, None if serves is None else len(serves))
    out = Path(args.out).resolve()
    return [ChunkJob(c, str(Path(args.config).resolve()), args.inprocess, args.ball_source, args.mode,
                     args.serve_protocol, str(out / "chunks" / f"{c.index:03d}"),
                     None if serves is None else tuple(serves[c.serves[0]:c.serves[1]]))
            for c in chunks]


def run_bench(args: argparse.Namespace, serves: list[dict[str, list[float]]] | None, run_one: RunOne,
              stop_stacks: Callable[[], None] | None = None) -> tuple[list[Any], dict[str, Any]]:
    """`tt bench --workers N`: plan, run and merge; the meta adds how the work was cut and run."""
    jobs = plan_jobs(args, serves)
    started = time.perf_counter()
    results, engine = run_chunks(jobs, args.workers, run_one, args.scheduler, args.scheduler_timeout,
                                 Progress(sum(j.chunk.balls for j in jobs), len(jobs)), stop_stacks)
    wall_s = time.perf_counter() - started
    records, meta = merge(results)
    meta.update({"wall_time_s": wall_s, "real_time_factor": meta["sim_time_s"] / wall_s,
                 "workers": {"workers": args.workers, "chunk_balls": args.chunk_balls, "chunks": len(jobs),
                             "scheduler": args.scheduler, **engine, "seed": args.seed,
                             "chunk_seed": SEED_DERIVATION,
                             "chunks_at_once": meta["chunk_wall_s_sum"] / wall_s}})
    return records, meta


def describe(meta: dict[str, Any]) -> str:
    """One line on how the run was cut and run, for the end of `tt bench`."""
    w = meta["workers"]
    return (f"{w['chunks']} chunks of up to {w['chunk_balls']} balls on {w['engine']}: {meta['wall_time_s']:.1f} s "
            f"wall, {meta['chunk_wall_s_sum']:.1f} s of chunk time ({w['chunks_at_once']:.2f} chunks at once, "
            f"{meta['chunk_cpu_s_sum']:.1f} s of their processes' CPU); engine start {w['engine_start_s']:.1f} s")

