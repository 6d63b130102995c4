"""Where a run's CPU goes (`tt bench` report): by thread ("CPU by thread": /proc's per-thread ticks of a real
process, the difference over a run by thread name, the report's table), and the machine's steal."""

from __future__ import annotations

import os
import threading
import time

import pytest

from sim_bridge.node import name_os_thread
from tt.report import _report_md, summarize
from tt.up import steal_s, thread_cpu_s, thread_ticks


def test_a_busy_named_thread_is_seen_by_name_and_the_idle_one_is_not():
    go, burnt, release = threading.Event(), threading.Event(), threading.Event()

    def work(name: str, busy: bool) -> None:
        name_os_thread(name)
        go.wait()
        start = time.thread_time()
        while busy and time.thread_time() - start < 0.15:  # its own CPU: however busy the machine is
            pass
        if busy:
            burnt.set()
        release.wait(30.0)  # alive when the test looks again

    workers = [threading.Thread(target=work, args=("tt-test-busy", True)),
               threading.Thread(target=work, args=("tt-test-idle", False))]
    for w in workers:
        w.start()
    time.sleep(0.05)  # both named
    before = thread_ticks(os.getpid())
    go.set()
    assert burnt.wait(30.0)
    after = thread_ticks(os.getpid())
    release.set()
    for w in workers:
        w.join()
    assert any(name == "main" and tid == os.getpid() for tid, name in before)
    used = thread_cpu_s(before, after)
    assert used["tt-test-busy"] >= 0.12  # 0.15 s burnt between the two looks (10 ms ticks)
    assert used["tt-test-idle"] <= 0.02
    assert list(used)[0] == "tt-test-busy"  # most first
    assert thread_ticks(2**22 + 12345) == {}  # no such process


def test_threads_of_one_name_are_summed_and_a_thread_born_between_the_looks_counts_from_zero():
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK")
    before = {(10, "main"): 100, (11, "rx-0"): 50, (12, "rx-0"): 20}
    after = {(10, "main"): 130, (11, "rx-0"): 60, (12, "rx-0"): 25, (13, "sim-render"): 40}
    used = thread_cpu_s(before, after)
    assert list(used) == ["sim-render", "main", "rx-0"]  # most first
    assert used == pytest.approx({"sim-render": 40 * tick_s, "main": 30 * tick_s, "rx-0": 15 * tick_s})


def test_the_report_gives_each_processs_threads_as_shares_of_a_core():
    s = {**summarize([], {"mode": "realtime"}), "wall_time_s": 10.0,
         "cpu_s": {"sim_bridge": 5.0, "vision": 1.0},
         "cpu_threads_s": {"vision": {"main": 0.9, "rx-0": 0.03, "rx-1": 0.02},
                           "sim_bridge": {"sim-render": 2.2, "main": 1.9, "tx-0": 0.6}}}
    text = _report_md(s, {})
    assert "## CPU by thread" in text
    rows = [line for line in text.splitlines() if line.startswith("| sim_bridge |") or line.startswith("| vision |")]
    assert rows == ["| sim_bridge | 50.0 % | sim-render 22.0 %, main 19.0 %, tx-0 6.0 % |",
                    "| vision | 10.0 % | main 9.0 %, the rest 0.5 % |"]
    assert "## CPU by thread" not in _report_md({**s, "cpu_threads_s": None}, {})


def test_the_steal_is_read_from_proc_and_reported_in_realtime():
    first = steal_s()
    assert first is not None and first >= 0.0  # Linux: /proc/stat has the column
    assert steal_s() >= first  # a counter since boot
    base = {**summarize([], {"mode": "realtime"}), "cores": 2}
    rt = {"ticks": 1000, "driver_deadline_misses": 0, "slips": 1}
    assert "- steal (the hypervisor's time on this machine's vCPUs) over the run: 30 ms of the 2 cores' time" \
        in _report_md({**base, "realtime": {**rt, "steal_s": 0.03}}, {})
    assert "- steal" not in _report_md({**base, "realtime": {**rt, "steal_s": None}}, {})
