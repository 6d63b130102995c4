"""Frame -> trajectory at the driver: tt bench's listener takes the driver's WamStatus that name a trajectory
(one per trajectory, however often it comes), and report.md gives median, p99 and n in realtime, and says
why there is no figure in lockstep."""

from __future__ import annotations

from interfaces.messages import WamStatus
from tt.bench import Collector
from tt.report import _report_md, summarize

MS = 1_000_000


def status(seq: int | None, latency_ms: float | None) -> WamStatus:
    return WamStatus(stamp_ns=0, state="active", reason="", counters={}, trajectory_seq=seq,
                     trajectory_latency_ns=None if latency_ms is None else round(latency_ms * MS))


def test_the_listener_keeps_one_latency_per_trajectory():
    c = Collector()
    for msg in (status(None, None), status(1, 10.0), status(2, 14.0), status(2, 14.0), status(3, 30.0),
                status(None, None)):
        c._on_wam_status(msg, 0)
    got = c.trajectory_latency()
    assert got["n"] == 3 and got["median"] == 14.0 and 29.0 < got["p99"] <= 30.0
    assert Collector().trajectory_latency() == {"median": None, "p99": None, "n": 0}


def test_the_plan_times_come_from_the_planners_counters():
    from tt.bench import plan_times_ms

    assert plan_times_ms({"trajectories": 4, "trajectory_planning_us": 22_000, "trajectory_planning_cpu_us": 18_000}) \
        == {"wall": 5.5, "cpu": 4.5, "n": 4}
    assert plan_times_ms({"trajectories": 0}) is None and plan_times_ms({}) is None
    base = summarize([], {"mode": "realtime"})
    realtime = {**base, "realtime": {"ticks": 1000, "driver_deadline_misses": 1, "slips": 0,
                                     "plan_ms": {"wall": 5.5, "cpu": 4.5, "n": 4}}}
    assert "- planner, an update that sent a trajectory: mean 5.50 ms of wall time, 4.50 ms of CPU (4 updates)" \
        in _report_md(realtime, {})


def test_report_line_in_realtime_and_in_lockstep():
    base = summarize([], {"mode": "realtime"})
    realtime = {**base, "realtime": {"ticks": 1000, "driver_deadline_misses": 1, "slips": 0,
                                     "frame_to_trajectory_ms": {"median": 11.96, "p99": 24.04, "n": 7}}}
    assert "- frame -> trajectory at the driver: median 12.0 ms, p99 24.0 ms (n = 7 trajectories)" in \
        _report_md(realtime, {})
    lockstep = {**base, "realtime": None, "lockstep": {"wall_s": 1.0}}
    text = _report_md(lockstep, {})
    assert "frame -> trajectory at the driver: not measured in lockstep" in text and " ms, p99" not in text
