"""`docker compose up` for real (tt/compose_smoke.py): the image builds here, the stack in containers returns
>= 90 % of 10 launcher balls, the secured bus refuses every client without the deployment's credentials and
every identity's puts on keys it does not own, the lab profile runs without sim_bridge and its driver and
vision report on the bus what is missing, and `down` leaves no container.

Skipped, with the smoke's own reason, only where no container engine can be started (no Docker and no root
to install and start one). It takes minutes (the first run makes the base image and downloads the wheels),
so it is marked slow; `.ci/run` runs it with the rest of the suite."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TIMEOUT_S = 1800


class ComposeSmokeSummary(UserWarning):
    """The smoke's counts, as a warning so that pytest's summary (and so the CI log) shows them on a pass."""


@pytest.mark.slow
def test_compose_stack_returns_balls_refuses_intruders_and_leaves_nothing():
    proc = subprocess.run([sys.executable, "-m", "tt.compose_smoke", "--balls", "10", "--min-return", "0.9"],
                          cwd=REPO, capture_output=True, text=True, timeout=TIMEOUT_S)
    log = proc.stdout + proc.stderr
    print(log)  # the CI log shows the balls, the security counts and what `down` left
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no summary line from tt/compose_smoke.py (exit {proc.returncode}):\n{log[-4000:]}"
    summary = json.loads(lines[-1])
    if proc.returncode == 3:
        pytest.skip(f"no container engine can be started here: {summary['error']}")
    assert proc.returncode == 0, f"compose smoke failed: {summary['error']}\n{log[-4000:]}"
    assert summary["served"] >= 10 and summary["returned"] >= 0.9 * summary["served"], summary
    security = summary["security"]
    assert security["logins_tried"] >= 4 and security["logins_refused"] == security["logins_tried"], security
    assert security["forgeries_sent"] > 0 and security["forgeries_delivered"] == 0, security
    assert security["decode_errors_added"] == 0, security
    assert security["controls_arrived"] == security["controls_tried"] == 5, security
    lab = summary["lab"]
    assert "sim_bridge" not in lab["services"] and lab["driver_faults"] >= 1 and lab["vision_source_missing"], lab
    assert summary["left_after_down"] == [], summary
    warnings.warn(ComposeSmokeSummary(
        f"compose stack: {summary['returned']}/{summary['served']} balls returned; bad logins refused "
        f"{security['logins_refused']}/{security['logins_tried']}; forgeries delivered "
        f"{security['forgeries_delivered']}/{security['forgeries_sent']}; control puts arrived "
        f"{security['controls_arrived']}/{security['controls_tried']}; lab profile: {lab['services']}, driver "
        f"fault on the bus naming the CAN interface, vision camera_source_missing; containers left after down: 0; "
        f"{summary['elapsed_s']:.0f} s"), stacklevel=1)
