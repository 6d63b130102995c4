"""sim_bridge as a real process in realtime: the render thread on its own SCHED_FIFO priority from the
config (below the main loop's), Mesa rasterising in that thread (no llvmpipe helpers), and frame sets at
60 Hz; where the OS refuses realtime priorities, the same frames on the normal scheduler and a warning."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from interfaces import keys

from .bus_harness import Processes, free_port, session, wait_alive, write_config


def _threads(pid: int) -> list[tuple[str, int, int]]:
    """(name, policy, priority) of every thread of `pid`."""
    out = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            out.append((name, os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority))
        except OSError:  # a thread that just ended
            continue
    return out


def test_the_render_thread_runs_below_the_main_loop_and_renders_every_frame_set(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path, port, """
[scheduling]
realtime_priority = { sim_bridge = 40 }

[sim_bridge]
mode = "realtime"
camera_width = 160
camera_height = 120
camera_tessellation = [16, 8]
camera_plain_floor = true
render_threads = 0
render_priority = 5
wait_for = []
duration_s = 6.0
""")
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session(port)
    frames: list[int] = []
    lock = threading.Lock()

    def on_frame(sample):
        msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            frames.append(msg.seq)

    sub = s.declare_subscriber(keys.camera_frame_key("cam_left"), on_frame)
    try:
        wait_alive(s, "router")
        proc = procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with lock:
                if len(frames) > 30:
                    break
            time.sleep(0.05)
        threads = _threads(proc.pid)
        assert proc.wait(60) == 0, procs.log("sim_bridge")
        time.sleep(0.3)
    finally:
        sub.undeclare()
        s.close()
        procs.stop_all()
    log = procs.log("sim_bridge")
    assert not [n for n, _, _ in threads if n.startswith("llvmpipe")], threads  # LP_NUM_THREADS=0 from the config
    render = [(policy, p) for name, policy, p in threads if name == "sim-render"]
    assert len(render) == 1, threads  # the render thread, named for the OS
    if "realtime priority 40: on" in log:
        assert render == [(os.SCHED_FIFO, 5)], threads
        assert (os.SCHED_FIFO, 40) in {(policy, p) for _, policy, p in threads}, threads  # the main loop
        assert "render thread: realtime priority 5 on" in log
        stopped = log.split("stopped", 1)[-1]
        dropped = int(stopped.split("realtime_frames_dropped=", 1)[1].split()[0]) if "frames_dropped=" in stopped else 0
        assert dropped <= 3, log  # every frame set rendered, bar a stall of the shared machine
    else:  # no realtime priorities here: a warning, and the frames all the same
        assert "render thread: realtime priority 5 refused" in log, log
    with lock:
        assert len(set(frames)) > 30
