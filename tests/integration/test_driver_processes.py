"""The driver as a real process against sim_bridge: it holds the arm, follows a trajectory, holds when
the trajectory publisher dies mid-stroke, and faults (no torque after it) when sim_bridge dies."""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from interfaces import keys
from interfaces.codec import encode
from interfaces.messages import ArmState, JointTrajectory, LockstepTick
from interfaces.trajectory import quintic_segment
from services.arm_model import load_arm_model

from .bus_harness import Processes, credentials_for, free_port, session, session_when_up, wait_alive, write_config

CONFIG = """
[sim_bridge]
mode = "realtime"
render = false

[wam_driver]
backend = "sim"
state_timeout_ns = 15_000_000
required_peers = []   # the driver alone with sim_bridge: no brakes for missing peers
"""


class Recorder:
    def __init__(self, s: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.states, self.statuses, self.torques, self.arm = [], [], [], []
        for key, sink in ((keys.WAM_STATE, self.states), (keys.WAM_STATUS, self.statuses),
                          (keys.SIM_WAM_TORQUE, self.torques), (keys.SIM_WAM_STATE, self.arm)):
            s.declare_subscriber(key, self._sink(sink))

    def _sink(self, sink: list):
        def on(sample):
            msg = keys.decode(str(sample.key_expr), sample.payload.to_bytes())
            with self.lock:
                sink.append((time.monotonic(), msg))
        return on


def start_stack(tmp_path, port):
    cfg = write_config(tmp_path, port, CONFIG)
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session(port)
    wait_alive(s, "router")
    rec = Recorder(s)
    procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
    wait_alive(s, "sim_bridge")
    procs.start("wam_driver", "services.wam_driver", "--config", str(cfg))
    wait_alive(s, "wam_driver")
    return procs, s, rec


def test_driver_holds_then_follows_a_stroke_and_holds_when_the_planner_dies(tmp_path):
    port = free_port()
    procs, s, rec = start_stack(tmp_path, port)
    arm = load_arm_model()
    try:
        time.sleep(1.0)
        with rec.lock:
            assert rec.statuses and rec.statuses[-1][1].state == "holding"
        # a stand-in planner process publishes one stroke and is killed in the middle of it
        planner = procs.start("fake_planner", "tests.integration.publish_once", str(port),
                              str(credentials_for(tmp_path)))
        deadline = time.monotonic() + 20
        while "published" not in procs.log("fake_planner") and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3 + 0.8)  # into the stroke
        planner.kill()
        planner.wait()
        time.sleep(2.0)  # the stroke runs out; the driver must hold
        with rec.lock:
            states = [m for _, m in rec.statuses]
            q = np.array([m.q for _, m in rec.states])
            err = np.array([m.tracking_error for _, m in rec.states])
        assert "active" in [m.state for m in states]
        assert states[-1].state == "holding"
        # one status named the stroke as it was taken in, with its frame -> trajectory latency from stamps:
        # publish_once stamps it 0.3 s of sim time after the newest state it saw, and publishes it 0.2 s of
        # wall time later, so the driver's "now" (its newest state plus the wall time since) is 0.1-0.3 s
        # before that stamp (sim time runs at most as fast as the wall)
        taken = [m for m in states if m.trajectory_seq is not None]
        assert [m.trajectory_seq for m in taken] == [0]
        assert -300_000_000 <= taken[0].trajectory_latency_ns <= -50_000_000
        assert np.all(q >= arm.q_min) and np.all(q <= arm.q_max)
        assert np.abs(err).max() < 0.05
    finally:
        s.close()
        procs.stop_all()


def test_sim_bridge_killed_gives_a_fault_within_20_ms_and_no_torque_after(tmp_path):
    procs, s, rec = start_stack(tmp_path, free_port())
    try:
        time.sleep(1.0)
        procs.procs["sim_bridge"].kill()  # the process this test started
        procs.procs["sim_bridge"].wait()
        time.sleep(1.0)
        with rec.lock:
            last_arm, last_state = rec.arm[-1]
            faults = [(t, m) for t, m in rec.statuses if m.state == "fault" and t > last_arm]
            torques = list(rec.torques)
        assert faults, "no fault status"
        assert faults[0][0] - last_arm < 0.020 + 0.005  # 20 ms, plus the status's own transport
        # The answer to the last state may still be in flight at the kill; nothing after it is sent:
        assert all(m.seq <= last_state.seq for _, m in torques)
        assert [t for t, _ in torques if t > faults[0][0] + 0.005] == []
        assert "state" in faults[0][1].reason.lower()
    finally:
        s.close()
        procs.stop_all()


# ---- faults survived and bad input, on an open bus (auth = "none": these test the driver, not security) ----
OPEN_STACK = """
[sim_bridge]
mode = "realtime"
render = false

[wam_driver]
backend = "sim"
state_timeout_ns = 1_000_000_000   # this shared machine stalls sim_bridge for tens of ms: not what is tested
required_peers = ["sim_bridge", "planner"]
"""
#: A stand-in that holds the planner's liveliness token until it is killed (python -c, by pid).
TOKEN_HOLDER = """
import sys, time
from runtime.bus import open_session
from runtime.bus_config import BusConfig
s = open_session(BusConfig(connect=(f"tcp/127.0.0.1:{sys.argv[1]}",), auth="none"), "planner")
token = s.liveliness().declare_token("tt/alive/planner")
print("token", flush=True)
while True:
    time.sleep(1)
"""


def _token_holder(tmp_path, port: int):
    import subprocess
    import sys

    from .bus_harness import REPO

    log = open(tmp_path / "token_holder.log", "a")  # noqa: SIM115 (closed with the process)
    return subprocess.Popen([sys.executable, "-c", TOKEN_HOLDER, str(port)], cwd=REPO, stdout=log,
                            stderr=subprocess.STDOUT)


def _start_open_stack(tmp_path, port):
    cfg = write_config(tmp_path, port, OPEN_STACK, auth="none")
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session_when_up(port)
    rec = Recorder(s)
    procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
    wait_alive(s, "sim_bridge")
    procs.start("wam_driver", "services.wam_driver", "--config", str(cfg))
    wait_alive(s, "wam_driver")
    return cfg, procs, s, rec


def _wait_for(rec: Recorder, what, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with rec.lock:
            found = what()
        if found:
            return found
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what.__doc__ or what}")


def test_brakes_within_20_ms_of_sim_time_when_a_peer_dies_and_holds_when_it_is_back(tmp_path):
    port = free_port()
    _, procs, s, rec = _start_open_stack(tmp_path, port)
    holder = None
    try:
        # before the planner is there the brakes are on, and the status names it
        braked = _wait_for(rec, lambda: [m for _, m in rec.statuses if m.state == "braked"])
        assert "planner" in braked[-1].reason
        holder = _token_holder(tmp_path, port)
        _wait_for(rec, lambda: rec.statuses[-1][1].state == "holding")
        time.sleep(0.5)
        gone: list[int] = []  # sim time (the newest arm state's stamp) when the test saw the token go

        def on_token(sample):
            if sample.kind == zenoh.SampleKind.DELETE:
                with rec.lock:
                    gone.append(rec.arm[-1][1].stamp_ns)

        watch = s.liveliness().declare_subscriber("tt/alive/planner", on_token)
        latencies_ms, from_kill_ms = [], []
        for _ in range(3):
            with rec.lock:
                n_torques, n_gone = len(rec.torques), len(gone)
                sim_at_kill = rec.arm[-1][1].stamp_ns
            holder.kill()  # kill -9 of the process holding the token
            holder.wait()
            first_brake = _wait_for(rec, lambda n=n_torques: next((m for _, m in rec.torques[n:] if m.brake), None))
            token_gone = _wait_for(rec, lambda n=n_gone: gone[n] if len(gone) > n else None)
            latencies_ms.append((first_brake.stamp_ns - token_gone) / 1e6)
            from_kill_ms.append((first_brake.stamp_ns - sim_at_kill) / 1e6)
            status = _wait_for(rec, lambda: next((m for _, m in reversed(rec.statuses) if m.state == "braked"), None))
            assert "planner not on the bus" in status.reason and status.counters["peer_losses"] >= 1
            holder = _token_holder(tmp_path, port)  # restarted by hand: released into a hold
            with rec.lock:
                n_status = len(rec.statuses)
            _wait_for(rec, lambda n=n_status: any(m.state == "holding" for _, m in rec.statuses[n:]))
        watch.undeclare()
        print(f"\nbrake latency [sim ms] from the token's disappearance: {latencies_ms}; from the kill -9: "
              f"{from_kill_ms}")
        assert max(latencies_ms) <= 20.0
        with rec.lock:
            q = np.array([m.q for _, m in rec.states])
        assert np.all(np.abs(np.diff(q, axis=0)) < 0.01)  # no jumps: braked, then held where it stopped
    finally:
        if holder is not None and holder.poll() is None:
            holder.kill()
            holder.wait()
        s.close()
        procs.stop_all()


def _expensive(t0_ns: int, seq: int, q0: np.ndarray) -> JointTrajectory:
    """28 s of slow move, then 0.1 s far beyond joint 2's torque limit: ~14 000 inverse dynamics to refuse."""
    z = np.zeros(7)
    q1 = q0.copy()
    q1[0] += 0.05
    q2 = q1.copy()
    q2[1] += 0.3
    a = quintic_segment(t0_ns, 28.0, q0, z, z, q1, z, z)
    return JointTrajectory(stamp_ns=0, seq=seq, segments=(a, quintic_segment(a.end_ns, 0.1, q1, z, z, q2, z, z)))


def test_floods_of_bad_and_expensive_trajectories_and_a_new_epoch_do_not_stop_the_driver(tmp_path):
    port = free_port()
    cfg, procs, s, rec = _start_open_stack(tmp_path, port)
    holder = _token_holder(tmp_path, port)
    try:
        _wait_for(rec, lambda: rec.statuses[-1][1].state == "holding")
        pub = s.declare_publisher(keys.PLANNER_TRAJECTORY, congestion_control=zenoh.CongestionControl.BLOCK)
        # 5000 malformed payloads: counted per key in WamStatus, a few log lines
        deep = b"\x83\xa1v\x01\xa4type" + b"\x91" * 1000 + b"\x01\xa8stamp_ns\x00"
        for i in range(5000):
            pub.put(deep if i % 2 else b"\xc1 not msgpack")
        # (each is a decode error, or dropped undecoded as superseded by newer ones: never decoded at all)
        status = _wait_for(rec, lambda: next((m for _, m in reversed(rec.statuses)
                                              if m.counters["tt_planner_trajectory_decode_errors"]
                                              + m.counters["dropped_superseded"] == 5000), None))
        assert status.counters["tt_planner_trajectory_in"] == 5000
        assert status.counters["tt_planner_trajectory_decode_errors"] >= 1 and status.counters["accepted"] == 0
        print(f"\n5000 malformed: {status.counters['tt_planner_trajectory_decode_errors']} decode errors, "
              f"{status.counters['dropped_superseded']} dropped undecoded")
        # 5000 trajectories that each take ~20 ms to refuse, in about a second; first a second without, as the
        # baseline of this (shared, loaded) machine
        def unanswered(n_arm: int, n_torque: int) -> tuple[int, int]:
            with rec.lock:
                arm_seqs = [m.seq for _, m in rec.arm[n_arm:]]
                answered = {m.seq for _, m in rec.torques[n_torque:]}
            return len(arm_seqs), len([k for k in arm_seqs[:-2] if k not in answered])

        with rec.lock:
            n_arm, n_torque = len(rec.arm), len(rec.torques)
            overruns_start, ticks_start = (rec.statuses[-1][1].counters[k] for k in ("loop_overruns", "ticks"))
        time.sleep(1.0)
        base_ticks, base_missed = unanswered(n_arm, n_torque)
        with rec.lock:
            before = rec.statuses[-1][1].counters
            overruns_before, max_before, ticks_before = before["loop_overruns"], before["loop_max_us"], before["ticks"]
            q0 = np.asarray(rec.states[-1][1].q_desired)
            t_now = rec.arm[-1][1].stamp_ns
            n_arm, n_torque = len(rec.arm), len(rec.torques)
        started = time.monotonic()
        for k in range(5000):
            pub.put(encode(_expensive(t_now + 100_000_000, k, q0)))
        time.sleep(1.0)
        flood_s = time.monotonic() - started
        ticks, missed = unanswered(n_arm, n_torque)
        status = _wait_for(rec, lambda: rec.statuses[-1][1] if rec.statuses[-1][1].counters.get(
            "dropped_superseded", 0) > 4000 else None)
        c = status.counters
        overruns = c["loop_overruns"] - overruns_before
        base_overruns, base_driver_ticks = overruns_before - overruns_start, ticks_before - ticks_start
        flood_ticks = c["ticks"] - ticks_before
        print(f"\nwithout a flood: {base_ticks} ticks, {base_missed} not answered (seen by the test); flood of 5000 "
              f"in {flood_s:.2f} s: {ticks} ticks, {missed} not answered (the flood shares the router's links with "
              f"the realtime traffic, which is dropped, not queued, when they are full); driver: loop_max_us "
              f"{c['loop_max_us']} (before the flood {max_before}), loop_overruns {overruns} in {flood_ticks} "
              f"ticks during the flood, {base_overruns} in {base_driver_ticks} in the second before, "
              f"dropped {c['dropped_superseded']}, refused_torque {c['refused_torque']}, "
              f"checks_deferred {c['checks_deferred']}, accepted {c['accepted']}")
        assert procs.procs["sim_bridge"].poll() is None and procs.procs["wam_driver"].poll() is None
        # It keeps answering and its loop keeps going (an unbounded queue checked in full every tick stalled it
        # and sim_bridge exited). How many ticks overrun depends on the machine: on this shared one a tick's
        # budget of checks, ~0.5 ms of CPU, often takes more than a period of wall time.
        assert ticks - missed > 0.5 * ticks
        assert flood_ticks > 0.5 * ticks
        assert overruns / flood_ticks <= 0.5
        assert c["accepted"] == 0 and status.state == "holding"
        log = procs.log("wam_driver")
        print(f"driver log lines: {log.count('dropped a malformed message')} 'dropped a malformed message', "
              f"{log.count('trajectory refused') + log.count('trajectory dropped')} refused/dropped")
        assert log.count("dropped a malformed message") <= 30
        assert log.count("trajectory refused") + log.count("trajectory dropped") <= 60
        # a forged arm state (seq 2^62, stamp 0) is dropped, not a fault
        forged = ArmState(stamp_ns=0, seq=2**62, q=q0, qd=np.zeros(7), tau_applied=np.zeros(7),
                          epoch=rec.arm[-1][1].epoch)
        # (blocking: on a loaded machine a put of the default congestion control may be dropped on a full link)
        s.put(keys.SIM_WAM_STATE, encode(forged), congestion_control=zenoh.CongestionControl.BLOCK)
        # (on this loaded machine sim_bridge itself may stall past the state timeout: those faults are not the
        # forged state's; a time fault would be)
        status = _wait_for(rec, lambda: next((m for _, m in reversed(rec.statuses)
                                              if m.counters["states_backwards"] >= 1), None))
        assert status.counters["fault_time"] == 0
        _wait_for(rec, lambda: rec.statuses[-1][1].state == "holding")
        # sim_bridge restarted: a new epoch at t = 0; the driver brakes, then holds again, no fault
        procs.procs["sim_bridge"].kill()
        procs.procs["sim_bridge"].wait()
        time.sleep(0.3)
        with rec.lock:
            n_status = len(rec.statuses)
        procs.start("sim_bridge", "sim_bridge", "--config", str(cfg))
        status = _wait_for(rec, lambda: next((m for _, m in rec.statuses[n_status:] if m.state == "holding"
                                              and m.counters["epochs"] >= 1), None), timeout_s=60)
        assert status.counters["epochs"] == 1 and status.counters["fault_time"] == 0
        with rec.lock:
            later = [m.state for _, m in rec.statuses[n_status:]]
        assert "braked" in later[:later.index("holding")]  # braked first, then holding
    finally:
        holder.kill()
        holder.wait()
        s.close()
        procs.stop_all()


def test_lab_without_an_arm_reports_a_fault_on_the_bus_and_exits_with_one_line(tmp_path):
    port = free_port()
    cfg = write_config(tmp_path, port, '[wam_driver]\nbackend = "barrett"\nrequired_peers = []\n\n'
                                       '[wam_driver.barrett]\nchannel = "can_none9"\n', auth="none")
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session_when_up(port)
    got = []
    s.declare_subscriber(keys.WAM_STATUS, lambda sample: got.append(
        keys.decode(str(sample.key_expr), sample.payload.to_bytes())))
    try:
        driver = procs.start("wam_driver", "services.wam_driver", "--config", str(cfg))
        assert driver.wait(30) != 0
        assert got and got[0].state == "fault" and "can_none9" in got[0].reason
        log = procs.log("wam_driver")
        assert "Traceback" not in log
        assert [line for line in log.splitlines() if " error " in line and "can_none9" in line]
    finally:
        s.close()
        procs.stop_all()


# ---- lockstep: a refused trajectory that ticks name, and a lost sim_bridge that sends no more ticks ----------
LOCKSTEP_DRIVER = """
[sim_bridge]
mode = "lockstep"

[wam_driver]
backend = "sim"
required_peers = ["sim_bridge", "planner"]
"""
PERIOD_NS = 2_000_000


def test_lockstep_ticks_naming_a_refused_trajectory_are_answered_at_once_and_sim_bridges_loss_is_named(tmp_path):
    """sim_bridge and the planner are stand-ins: test sessions with their identities and tokens. Every tick that
    names a refused trajectory is answered at once (the driver used to wait 30 s on each); when sim_bridge's
    token goes, no tick comes any more, and a WamStatus names it all the same."""
    from services.wam_driver.backends.fake import Q_REST_RIGHT

    port = free_port()
    cfg = write_config(tmp_path, port, LOCKSTEP_DRIVER)
    procs = Processes(tmp_path)
    procs.start("router", "tt.router", "--config", str(cfg))
    s = session_when_up(port)
    sim, planner = session(port, "sim_bridge"), session(port, "planner")
    answered: dict[int, tuple[float, bool]] = {}  # tick seq -> (wall time of its answer, brake)
    cond = threading.Condition()

    def on_torque(sample):
        msg = keys.decode(keys.SIM_WAM_TORQUE, sample.payload.to_bytes())
        with cond:
            answered[msg.seq] = (time.monotonic(), msg.brake)
            cond.notify_all()

    try:
        wait_alive(s, "router")
        rec = Recorder(s)
        sim_token = sim.liveliness().declare_token("tt/alive/sim_bridge")
        planner_token = planner.liveliness().declare_token("tt/alive/planner")  # noqa: F841 (held till the end)
        pub_tick, pub_state = sim.declare_publisher(keys.SIM_LOCKSTEP_TICK), sim.declare_publisher(keys.SIM_WAM_STATE)
        pub_traj = planner.declare_publisher(keys.PLANNER_TRAJECTORY)
        sim.declare_subscriber(keys.SIM_WAM_TORQUE, on_torque)
        procs.start("wam_driver", "services.wam_driver", "--config", str(cfg))
        wait_alive(s, "wam_driver", timeout=60)
        time.sleep(0.5)  # its subscriptions reach the stand-ins
        q0, zero = np.array(Q_REST_RIGHT), np.zeros(7)

        def tick(k: int, trajectory_seq: int | None) -> float:
            """Send tick k; the wall time [s] until its answer."""
            sent = time.monotonic()
            pub_tick.put(encode(LockstepTick(stamp_ns=k * PERIOD_NS, seq=k, trajectory_seq=trajectory_seq)))
            pub_state.put(encode(ArmState(stamp_ns=k * PERIOD_NS, seq=k, q=q0, qd=zero, tau_applied=zero, epoch=1)))
            with cond:
                assert cond.wait_for(lambda: k in answered, timeout=40.0), f"tick {k} not answered"
                return answered[k][0] - sent

        for k in range(10):
            tick(k, None)
        assert not answered[9][1]  # holding, not braked
        jump = JointTrajectory(stamp_ns=0, seq=1, segments=(
            quintic_segment(12 * PERIOD_NS, 0.5, q0 + 0.2, zero, zero, q0 + 0.3, zero, zero),))
        pub_traj.put(encode(jump))  # starts 0.2 rad away from the hold: refused
        waits = [tick(k, 1) for k in range(10, 60)]  # a periodic WamStatus every 50 ticks
        with rec.lock:
            reasons = [m.reason for _, m in rec.statuses]
        print(f"\nanswer times of the ticks naming the refused trajectory [ms]: {[round(w * 1e3) for w in waits]}")
        assert any("refused trajectory 1" in r for r in reasons), reasons[-3:]
        assert "trajectory refused seq=1" in procs.log("wam_driver")
        assert max(waits) < 0.5  # the first waited for the trajectory to arrive; none waits for another copy
        assert not any(answered[k][1] for k in range(10, 60))  # answered on the hold, not the brakes

        gone_at = time.monotonic()
        sim_token.undeclare()  # sim_bridge is gone: no more ticks
        deadline = gone_at + 1.0
        named = None
        while named is None and time.monotonic() < deadline:
            with rec.lock:
                named = next((t - gone_at for t, m in rec.statuses if t > gone_at and m.state == "braked"
                              and "sim_bridge" in m.reason), None)
            time.sleep(0.01)
        print(f"sim_bridge's loss named by a WamStatus after {named} s (wall), with no tick")
        assert named is not None
    finally:
        for x in (sim, planner, s):
            x.close()
        procs.stop_all()
