"""The mission end to end: the four processes over Zenoh in lockstep, the ball seen only through rendered
cameras, return balls; the run shuts down cleanly; and the in-process harness gives the same outcome and
landing point for every ball of the same seed."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tt.inprocess import InProcessStack

from .bus_harness import REPO

BALLS = 20
SEED = 0
#: Floor on the return rate of this seed (measured 20/20 when the floor was set; lockstep is deterministic,
#: so a drop below it is a regression of the stack, not noise).
MIN_RETURNED = 17


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run([sys.executable, "-m", "tt.cli", "bench", "--balls", str(BALLS), "--seed", str(SEED),
                           "--mode", "lockstep", "--ball-source", "vision", "--out", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=1200, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return proc, out


def test_the_distributed_stack_returns_balls_and_stops_cleanly(bench):
    proc, out = bench
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    summary = results["summary"]
    assert summary["balls"] == BALLS
    assert summary["returned"] >= MIN_RETURNED, summary["outcomes"]
    assert (out / "report.md").is_file() and (out / "landing.png").is_file()
    log = (out / "stack.log").read_text()
    for service in ("sim_bridge", "wam_driver", "vision", "planner"):
        assert f"{service}: stopped" in log, service
    assert "did not stop within" not in log
    assert "Traceback" not in log


def test_in_process_harness_gives_the_same_outcome_for_every_ball(bench):
    _, out = bench
    multi = {b["ball_id"]: b for b in json.loads((out / "results.json").read_text())["balls"]}
    stack = InProcessStack(REPO / "configs" / "sim.toml", ball_source="vision", seed=SEED)
    single = {r.ball_id: r for r in stack.run(BALLS)}
    assert set(single) == set(multi)
    for ball_id, rec in single.items():
        assert rec.outcome == multi[ball_id]["outcome"], ball_id
        assert rec.landing_W == multi[ball_id]["landing_W"], ball_id  # bit for bit
        assert rec.racket_contact_ns == multi[ball_id]["racket_contact_ns"], ball_id
