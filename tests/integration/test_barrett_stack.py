"""The whole stack with the driver's barrett backend (configs/hil.toml): sim_bridge exposes its arm as
simulated WAM pucks on a private Unix socket, the driver drives it through the CAN protocol, in lockstep,
and balls come back; `tt wam-check --simulated` runs its four steps."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from .bus_harness import REPO

BALLS = 3
#: Floor on the returns of seed 0 (3 of 3 measured when it was set; lockstep is deterministic).
MIN_RETURNED = 2


@pytest.fixture(scope="module")
def hil_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("hil")
    pucks = out / "pucks"  # a socket directory of this run only, not configs/hil.toml's shared one
    config = out / "hil.toml"
    text = (REPO / "configs" / "hil.toml").read_text().replace('"out/pucks"', f'"{pucks}"')
    config.write_text(text.replace('extends = "sim.toml"', f'extends = "{REPO / "configs" / "sim.toml"}"'))
    proc = subprocess.run([sys.executable, "-m", "tt.cli", "bench", "--balls", str(BALLS), "--seed", "0",
                           "--config", str(config), "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=600, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return proc, out, pucks


def test_the_stack_returns_balls_through_the_pucks(hil_bench):
    proc, out, pucks = hil_bench
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "results.json").read_text())["summary"]
    assert summary["returned"] >= MIN_RETURNED, summary["outcomes"]
    log = (out / "stack.log").read_text()
    assert "wam_driver: ready backend=barrett mode=lockstep" in log
    assert "barrett fault" not in log and "Traceback" not in log
    assert "wam_driver: stopped" in log
    assert oct(os.stat(pucks).st_mode & 0o777) == "0o700"  # the arm's wire is private to this user


def test_wam_check_rehearses_the_first_power_on():
    proc = subprocess.run([sys.executable, "-m", "tt.cli", "wam-check", "--simulated", "--yes", "--read-s", "0.2",
                           "--gravity-s", "0.5", "--move-s", "0.5"], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for step in ("1/4 idle", "2/4 read positions", "3/4 gravity compensation", "4/4 one slow move",
                 "every step passed"):
        assert step in proc.stdout
