"""The recorder's check against the publishers' counters, on a real process mid-stream: sim_bridge runs in
realtime (500 Hz keys, congestion control DROP) and a recording starts and ends while it publishes. Between
its marks the recording must hold exactly what sim_bridge counted, a gapless run of ticks, both in peer mode
(direct links, as configs/sim.toml) and through the router (client mode)."""

from __future__ import annotations

import time

import pytest

from interfaces import keys
from runtime.bus import open_session
from tt.recording import Recorder, check_lines, iter_recording, select_keys

from .bus_harness import Processes, bus_for, free_port, session_when_up, wait_alive, write_config

SIM_BRIDGE_ALONE = """
[sim_bridge]
mode = "realtime"
render = false
serve_period_s = 0.5
wait_for = []
"""


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_a_recording_started_and_ended_mid_stream_has_exactly_what_was_published(tmp_path, mode):
    port = free_port()
    cfg = write_config(tmp_path, port, SIM_BRIDGE_ALONE)
    if mode == "peer":
        cfg.write_text(cfg.read_text().replace('mode = "client"', 'mode = "peer"\nlisten = ["tls/127.0.0.1:0"]', 1))
    procs = Processes(tmp_path)
    try:
        procs.start("router", "tt.router", "--config", str(cfg))
        admin = session_when_up(port)
        procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
        wait_alive(admin, "sim_bridge")
        s = open_session(bus_for(port, mode), "tt")
        rec = Recorder(tmp_path / "r.mcap")
        key_exprs = select_keys([keys.CLOCK, keys.SIM_WAM_STATE, keys.SIM_BALL_TRUTH])
        rec.attach(s, key_exprs)
        time.sleep(1.0)  # links settle; what arrives before the start mark is not recorded
        rec.mark_start(s, ["sim_bridge"])
        time.sleep(1.5)
        rec.mark_end(s, ["sim_bridge"])
        time.sleep(0.3)  # what arrives after the end mark is not recorded either
        checks = {c.key: c for c in rec.close()}
        s.close()
        admin.close()
    finally:
        procs.stop_all()
    for key in key_exprs:
        c = checks[key]
        # 750 in 1.5 s, fewer when a loaded machine makes sim time slip
        assert c.published is not None and c.published >= 100, check_lines(list(checks.values()))
        assert c.missing == 0, check_lines(list(checks.values()))
        assert rec.stats[key].early > 0 and rec.stats[key].late > 0  # the marks cut a running stream
    # tick k is sim_bridge's ArmState number k: the recording is exactly the ticks it counted between the marks
    seqs = [keys.decode(keys.SIM_WAM_STATE, m.data).seq for _, _, m in iter_recording(rec.path, [keys.SIM_WAM_STATE])]
    counted = [rec.marks[(phase, "sim_bridge")]["tt_sim_wam_state_out"] for phase in ("start", "end")]
    assert seqs == list(range(*counted))
