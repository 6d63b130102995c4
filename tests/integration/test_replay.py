"""Record and replay with real processes: the multi-process stack runs in lockstep while `tt record` records
the planner's inputs and outputs; a fresh planner, alone on its own bus, is then fed the recorded
observations and driver states by `tt replay --speed lockstep` and must send the same trajectories, bit for
bit. That is what a recording is for: replay a run into a changed planner and see what it does differently.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time

from interfaces import keys
from runtime.service import query_counters
from tt.recording import Recorder, check_lines, iter_recording, read_metadata

from .bus_harness import REPO, Processes, credentials_for, free_port, session_when_up, use_credentials, wait_alive

#: The planner's inputs (observations, the driver's states) and its output.
INPUTS = (keys.VISION_BALL, keys.WAM_STATE)
RECORDED = (*INPUTS, keys.PLANNER_TRAJECTORY)
#: Serves at 0.5 s and 3.0 s of sim time: one whole ball and the start of the next [s]. Not a frame time:
#: a frame captured at the very end would have no driver state of its tick (the planner waits for one).
DURATION_S = 4.01


def deployment(tmp_path, port: int):
    """configs/sim.toml on a private port."""
    path = tmp_path / "deployment.toml"
    use_credentials(port, credentials_for(tmp_path))
    text = (REPO / "configs" / "sim.toml").read_text().replace("tls/127.0.0.1:7447", f"tls/127.0.0.1:{port}")
    path.write_text(text.replace('auth = "tls"', f'auth = "tls"\ncredentials = "{credentials_for(tmp_path)}"', 1))
    return path


def wait_for_log(procs: Processes, name: str, pattern: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not re.search(pattern, procs.log(name)):
        assert procs.procs[name].poll() is None, procs.log(name)
        assert time.monotonic() < deadline, f"{name}: no {pattern!r} in its log:\n{procs.log(name)}"
        time.sleep(0.1)


def wait_until_quiet(session, services: tuple[str, ...], timeout: float = 60.0) -> None:
    """Until the services' counters stop changing: vision and the planner answer the last frame sets after
    sim_bridge has finished its run."""
    deadline, last, same_since = time.monotonic() + timeout, None, time.monotonic()
    while time.monotonic() < deadline:
        now = {s: query_counters(session, s) for s in services}
        # what they answer frame sets with (an idle planner also says so in a status twice a second)
        now = {s: {k: v for k, v in c.items() if k.endswith("_out") and "status" not in k} for s, c in now.items()}
        if now != last:
            last, same_since = now, time.monotonic()
        elif time.monotonic() - same_since > 1.0:
            return
        time.sleep(0.2)
    raise AssertionError(f"{services} did not go quiet within {timeout} s")


def payloads(path, topic: str) -> list[bytes]:
    return [bytes(m.data) for _, _, m in iter_recording(path, [topic])]


def test_a_planner_fed_the_recorded_inputs_sends_the_recorded_trajectories_bit_for_bit(tmp_path):
    port = free_port()
    cfg = deployment(tmp_path, port)
    original = tmp_path / "original.mcap"
    procs = Processes(tmp_path)
    try:
        # ---- the original run: the whole stack in lockstep, recorded by `tt record` ----------------------
        procs.start("router", "tt.router", "--config", str(cfg))
        s = session_when_up(port)
        wait_alive(s, "router")
        procs.start("record", "tt.cli", "record", "--config", str(cfg), "--run-mode", "lockstep", "--keys",
                    *RECORDED, "--out", str(original))
        wait_for_log(procs, "record", r"tt record: recording")  # subscribed before anything is published
        procs.start("sim_bridge", "sim_bridge", "--config", str(cfg), "--run-mode", "lockstep",
                    "--duration", str(DURATION_S))
        for name, module in (("wam_driver", "services.wam_driver"), ("vision", "services.vision"),
                             ("planner", "services.planner")):
            procs.start(name, module, "--config", str(cfg), "--run-mode", "lockstep")
        assert procs.procs["sim_bridge"].wait(180) == 0, procs.log("sim_bridge")
        wait_until_quiet(s, ("vision", "planner"))
        assert procs.stop("record") == 0, procs.log("record")
        log = procs.log("record")
        assert "no message missing" in log, log
        for key in RECORDED:
            assert re.search(rf"{re.escape(key)} +\w+ +(\d+) recorded, \1 published", log), (key, log)
        meta = read_metadata(original)["tt"]
        assert meta["run_mode"] == "lockstep" and meta["command"].startswith("tt record")
        assert "no driver state" not in procs.log("planner")
        s.close()
        for name in ("planner", "vision", "wam_driver", "router"):
            procs.stop(name)

        recorded = {topic: payloads(original, topic) for topic in RECORDED}
        assert len(recorded[keys.WAM_STATE]) >= 0.95 * DURATION_S * 500
        assert len(recorded[keys.VISION_BALL]) >= 0.95 * DURATION_S * 60
        assert recorded[keys.PLANNER_TRAJECTORY], "the original planner planned nothing: nothing to compare"

        # ---- the replay: a fresh planner alone on its own bus ---------------------------------------------
        port2 = free_port()
        endpoint = f"tls/127.0.0.1:{port2}"
        use_credentials(port2, credentials_for(tmp_path))
        procs.start("router2", "tt.router", "--config", str(cfg), "-l", endpoint)
        s2 = session_when_up(port2)
        procs.start("planner2", "services.planner", "--config", str(cfg), "--run-mode", "lockstep", "-e", endpoint)
        wait_alive(s2, "planner")
        replayed = Recorder(tmp_path / "replayed.mcap")
        replayed.attach(s2, [keys.PLANNER_TRAJECTORY])
        replayed.mark_start(s2, ["planner"])
        run = subprocess.run([sys.executable, "-m", "tt.cli", "replay", str(original), "--keys", *INPUTS,
                              "--speed", "lockstep", "--wait-s", "30", "--config", str(cfg), "-e", endpoint],
                             cwd=REPO, capture_output=True, text=True, timeout=180)
        assert run.returncode == 0, run.stdout + run.stderr + procs.log("planner2")
        assert "paced by tt/planner/status (planner) for tt/vision/ball" in run.stdout, run.stdout
        for key in INPUTS:
            assert re.search(rf"{re.escape(key)} +{len(recorded[key])}\n", run.stdout), run.stdout
        replayed.mark_end(s2, ["planner"])
        checks = replayed.close()
        assert [c.missing for c in checks] == [0], check_lines(checks)
        s2.close()
        assert "no driver state" not in procs.log("planner2")
        assert payloads(replayed.path, keys.PLANNER_TRAJECTORY) == recorded[keys.PLANNER_TRAJECTORY]
    finally:
        procs.stop_all()
