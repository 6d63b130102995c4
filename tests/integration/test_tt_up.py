"""`tt up` and the service lifecycle with real processes: ready, liveliness, clean stop, a dead service, the
MCAP recording (full rate, counted against the publisher) and its video."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
from mcap.reader import make_reader

from interfaces import keys
from tt.recording import iter_recording

from .bus_harness import REPO, Processes, free_port, is_alive, session, wait_alive, write_config

CONFIG = """
[sim_bridge]
mode = "realtime"
render = false
serve_period_s = 1.0
wait_for = []   # alone: serve without waiting for a driver's and a planner's answers

[up]
services = ["sim_bridge"]
"""


LOCKSTEP_ALONE = """
[sim_bridge]
mode = "lockstep"
render = false
serve_period_s = 1.0
wait_for = []

[up]
services = ["sim_bridge"]
"""


def start_up(cfg, *args: str) -> subprocess.Popen:
    """`tt up` with `args` (e.g. `--no-record`: tests never write into the checkout's out/)."""
    return subprocess.Popen([sys.executable, "-m", "tt.cli", "up", "--config", str(cfg), *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def stop_up(up: subprocess.Popen) -> None:
    """Stop a `tt up` that is still running the way a user does (Ctrl-C), so that it stops the processes it
    started; kill it only if it does not exit."""
    if up.poll() is None:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(20)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()


def video_frames(path: Path) -> int:
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def read_until(proc: subprocess.Popen, pattern: str, timeout: float = 90.0) -> list[str]:  # > up.ready_timeout_s
    lines, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip())
        if re.search(pattern, line):
            return lines
    raise AssertionError(f"no line matching {pattern!r}; got:\n" + "\n".join(lines))


def test_tt_up_starts_streams_and_stops_on_ctrl_c(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path, port, CONFIG)
    up = start_up(cfg, "--record", str(tmp_path / "rec"), "--record-seconds", "1")
    try:
        lines = read_until(up, r"stack up")
        s = session(port)
        assert is_alive(s, "sim_bridge")
        lines += read_until(up, r"ball \d+: \w+ +return rate")  # the referee's outcomes with the running rate
        assert any("[sim_bridge" in line and "ready" in line for line in lines)
        pids = [int(m) for m in re.findall(r"started \w+ \(pid (\d+)\)", "\n".join(lines))]
        up.send_signal(signal.SIGINT)
        rest = up.communicate(timeout=30)[0]
        assert up.returncode == 0, rest
        assert re.search(r"video: \S+up\.mp4 \(\d+ frames", rest), rest  # rendered after the stop
        time.sleep(0.5)
        for pid in pids:  # gone, or a zombie waiting to be reaped
            stat = Path(f"/proc/{pid}/stat")
            assert not stat.exists() or stat.read_text().rsplit(")", 1)[1].split()[0] == "Z"
        s.close()
    finally:
        stop_up(up)


def test_tt_up_stops_everything_when_a_service_dies(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path, port, CONFIG)
    up = start_up(cfg, "--no-record")
    try:
        lines = read_until(up, r"stack up")
        pid = int(re.search(r"started sim_bridge \(pid (\d+)\)", "\n".join(lines)).group(1))
        os.kill(pid, signal.SIGKILL)  # a process tt up started for this test
        rest = up.communicate(timeout=20)[0]
        assert up.returncode == 1
        assert "sim_bridge exited with code -9; stopping the stack" in rest
        assert "recording:" not in rest
    finally:
        stop_up(up)


def test_tt_up_records_a_lockstep_run_and_renders_it_after_the_stop(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path, port, LOCKSTEP_ALONE)
    out = tmp_path / "rec"
    # sim_bridge runs on after the recording's 2 s, so that it still answers the counters query at its end
    up = start_up(cfg, "--duration", "6", "--record", str(out), "--record-seconds", "2")
    try:
        text = up.communicate(timeout=90)[0]
        assert up.returncode == 0, text
        assert "sim_bridge finished its run" in text and "recorded the first 2 s of sim time" in text
        recording = re.search(r"recording: (\S+): \d+ keys, \d+ messages, [\d.]+ MB, ([\d.]+) s of sim time", text)
        assert recording, text
        assert Path(recording.group(1)) == out / "recording.mcap", text
        assert 2.0 <= float(recording.group(2)) <= 6.0, text
        # at full rate, every state sim_bridge published while recording (it runs alone at several times real
        # time, so it may be past 2 s when the recording ends)
        counts = {}
        for key in (keys.SIM_WAM_STATE, keys.SIM_BALL_TRUTH, keys.CLOCK):
            m = re.search(rf"{re.escape(key)} +\w+ +(\d+) recorded, (\d+) published\n", text)
            assert m and m.group(1) == m.group(2), (key, text)
            counts[key] = int(m.group(1))
            assert 1000 <= counts[key] <= 3000, text
        outcomes = re.search(r"tt/sim/outcome +Outcome +(\d+) recorded, \1 published", text)
        assert outcomes and int(outcomes.group(1)) >= 1, text  # the ball served at 0.5 s was decided by 2 s
        assert "no message missing" in text, text
        with (out / "recording.mcap").open("rb") as f:
            summary = make_reader(f).get_summary()
        by_topic = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
        assert by_topic[keys.SIM_WAM_STATE] == counts[keys.SIM_WAM_STATE]
        states = [keys.decode(keys.SIM_WAM_STATE, m.data) for _, _, m in iter_recording(out / "recording.mcap",
                                                                                          [keys.SIM_WAM_STATE])]
        assert [s.seq for s in states] == list(range(len(states))), text  # from the first tick, none lost
        video = re.search(r"video: (\S+) \((\d+) frames, 30 fps, 640x480", text)
        assert video, text
        assert Path(video.group(1)) == out / "up.mp4"
        assert int(video.group(2)) == video_frames(out / "up.mp4") >= 59  # 2 s at 30 fps
    finally:
        stop_up(up)


def test_a_service_stops_cleanly_within_2_s_on_sigterm_and_sigint(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path, port, CONFIG)
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session(port)
    try:
        wait_alive(s, "router")
        for sig in (signal.SIGTERM, signal.SIGINT):
            proc = procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
            wait_alive(s, "sim_bridge")
            t0 = time.monotonic()
            proc.send_signal(sig)
            assert proc.wait(5) == 0, procs.log("sim_bridge")
            assert time.monotonic() - t0 < 2.0
            assert not is_alive(s, "sim_bridge")
    finally:
        s.close()
        procs.stop_all()
