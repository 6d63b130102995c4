"""Every bad input gets a clear error and nothing runs on it (issue 13).

Each case runs the real command (`python -m sim_bridge`, `python -m services.*`, `tt up`, `tt bench`) in a
subprocess on a bad command line, deployment file, serve file, model file or calibration file, and checks
that it stops before anything starts: exit code 2 (argparse's for a bad flag, a config error's otherwise),
a message naming the file and the field, and no traceback. The model files are copies in tmp_path; the
repository's are never touched. Every case fails in argument or config loading, so the suite is fast.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "sim_bridge" / "models" / "barrett_wam"
#: An open bus on a port nothing listens on: a case that is wrongly accepted fails on joining it (quickly).
BUS = '[bus]\nmode = "client"\nauth = "none"\nconnect = ["tcp/127.0.0.1:9"]\nconnect_timeout_ms = 300\n\n'
#: What sim.toml needs for the in-process bench to be valid apart from the case's own fault.
PLANNER_OK = '[planner]\nlatency_ns = 24_000_000\n\n'

SIM = ["-m", "sim_bridge"]
PLANNER = ["-m", "services.planner"]
DRIVER = ["-m", "services.wam_driver"]
VISION = ["-m", "services.vision"]
UP = ["-m", "tt.cli", "up", "--no-record"]
BENCH = ["-m", "tt.cli", "bench", "--inprocess", "--ball-source", "truth", "--balls", "1", "--out", "{tmp}/out"]


@dataclass(frozen=True)
class Case:
    command: list[str]  #: after the python executable; {cfg} is the deployment, {tmp} the test's folder
    toml: str = ""  #: the deployment file's body after BUS (None-like "": only BUS)
    expect: tuple[str, ...] = ()  #: each must be in the output ({tmp} replaced)
    files: dict[str, str] = field(default_factory=dict)  #: more files to write, relative to tmp
    models: str = ""  #: "": none; else "copy" or "<file>:<missing|corrupt|wrong>" in a copy at {tmp}/models
    config: bool = True  #: pass --config {cfg}


def serves(*records: dict, **doc: object) -> str:
    return json.dumps({"format": "tt-serves", "version": 1, "serves": list(records), **doc})


GOOD_SERVE = {"p_WB": [0.0, 1.62, 0.10], "v_WB": [0.70, -4.62, 2.81]}
CAL_OK = """%YAML:1.0
---
camera: cam_left
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
R_CW: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]
t_CW: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ 0., 0., 3. ]
"""
CAPTURE = ('[vision]\nsource = "capture"\ncalibration_dir = "{tmp}/cal"\n'
           'capture_devices = { cam_left = "0", cam_right = "1" }\n')

CASES: dict[str, Case] = {
    # ---- deployment files: syntax, tables, keys, types -------------------------------------------------
    "toml-syntax": Case(SIM, "[sim_bridge\n", ("{cfg}", "not valid TOML")),
    "toml-unknown-table": Case(SIM, "[simbridge]\nseed = 1\n", ("{cfg}", "unknown table", "simbridge")),
    "toml-unknown-field": Case(SIM, "[sim_bridge]\ncamera_widht = 320\n", ("{cfg}", "sim_bridge.camera_widht")),
    "toml-wrong-type-string": Case(SIM, '[sim_bridge]\ncamera_width = "320"\n', ("{cfg}", "sim_bridge.camera_width")),
    "toml-wrong-type-float-for-int": Case(SIM, "[sim_bridge]\nballs = 2.5\n", ("{cfg}", "sim_bridge.balls")),
    "toml-table-not-table": Case(SIM, "sim_bridge = 3\n", ("{cfg}", "sim_bridge")),
    "config-missing": Case(SIM + ["--config", "{tmp}/nope.toml"], config=False, expect=("{tmp}/nope.toml",)),
    "config-is-a-folder": Case(SIM + ["--config", "{tmp}"], config=False, expect=("{tmp}", "cannot read")),
    "config-not-text": Case(SIM + ["--config", "{tmp}/bin.toml"], config=False, files={"bin.toml": "\udcff"},
                            expect=("{tmp}/bin.toml", "cannot read")),
    # ---- [sim_bridge] values ---------------------------------------------------------------------------
    "sim-camera-width-0": Case(SIM, "[sim_bridge]\ncamera_width = 0\n",
                               ("{cfg}", "sim_bridge.camera_width = 0: must be >= 16")),
    "sim-camera-height-negative": Case(SIM, "[sim_bridge]\ncamera_height = -480\n",
                                       ("{cfg}", "sim_bridge.camera_height")),
    "sim-camera-width-huge": Case(SIM, "[sim_bridge]\ncamera_width = 100000\n", ("{cfg}", "sim_bridge.camera_width")),
    "sim-serve-period-nan": Case(SIM, "[sim_bridge]\nserve_period_s = nan\n", ("{cfg}", "sim_bridge.serve_period_s")),
    "sim-serve-period-tiny": Case(SIM, "[sim_bridge]\nserve_period_s = 0.001\n",
                                  ("{cfg}", "sim_bridge.serve_period_s")),
    "sim-answer-timeout-nan": Case(SIM, "[sim_bridge]\nanswer_timeout_s = nan\n",
                                   ("{cfg}", "sim_bridge.answer_timeout_s")),
    "sim-answer-timeout-inf": Case(SIM, "[sim_bridge]\nanswer_timeout_s = inf\n",
                                   ("{cfg}", "sim_bridge.answer_timeout_s")),
    "sim-answer-timeout-0": Case(SIM, "[sim_bridge]\nanswer_timeout_s = 0\n", ("{cfg}", "sim_bridge.answer_timeout_s")),
    "sim-decision-latency-nan": Case(SIM, "[sim_bridge]\ndecision_latency_ms = nan\n",
                                     ("{cfg}", "sim_bridge.decision_latency_ms")),
    "sim-decision-latency-huge": Case(SIM, "[sim_bridge]\ndecision_latency_ms = 1e9\n",
                                      ("{cfg}", "sim_bridge.decision_latency_ms")),
    "sim-startup-timeout-negative-inf": Case(SIM, "[sim_bridge]\nstartup_timeout_s = -inf\n",
                                             ("{cfg}", "sim_bridge.startup_timeout_s")),
    "sim-duration-negative": Case(SIM, "[sim_bridge]\nduration_s = -5.0\n", ("{cfg}", "sim_bridge.duration_s")),
    "sim-balls-negative": Case(SIM, "[sim_bridge]\nballs = -1\n", ("{cfg}", "sim_bridge.balls")),
    "sim-seed-negative": Case(SIM, "[sim_bridge]\nseed = -1\n", ("{cfg}", "sim_bridge.seed")),
    "sim-mode-unknown": Case(SIM, '[sim_bridge]\nmode = "fast"\n', ("{cfg}", "sim_bridge.mode")),
    "sim-serve-protocol-unknown": Case(SIM, '[sim_bridge]\nserve_protocol = "any"\n',
                                       ("{cfg}", "sim_bridge.serve_protocol")),
    "sim-torque-delay-huge": Case(SIM, "[sim_bridge]\ntorque_delay_ticks = 100\n",
                                  ("{cfg}", "sim_bridge.torque_delay_ticks")),
    "scheduling-priority-200": Case(SIM, "[scheduling]\nrealtime_priority = { sim_bridge = 200 }\n",
                                    ("{cfg}", "scheduling.realtime_priority.sim_bridge")),
    # ---- the other processes' tables ------------------------------------------------------------------
    "planner-t-e-nan": Case(PLANNER, "[planner]\nt_e = nan\n", ("{cfg}", "planner.t_e")),
    "planner-ik-wrong-type": Case(PLANNER, '[planner.ik]\nmax_iters = "x"\n', ("{cfg}", "planner.ik.max_iters")),
    "planner-arm-state-timeout-inf": Case(PLANNER, "[planner]\narm_state_timeout_s = inf\n",
                                          ("{cfg}", "planner.arm_state_timeout_s")),
    "planner-goal-tries-huge": Case(PLANNER, "[planner]\nmax_goal_tries = 1000000000\n",
                                    ("{cfg}", "planner.max_goal_tries")),
    "driver-kp-wrong-length": Case(DRIVER, "[wam_driver]\nkp = [1.0, 2.0]\n", ("{cfg}", "kp")),
    "driver-tau-ff-fraction-2": Case(DRIVER, "[wam_driver]\ntau_ff_fraction = 2.0\n", ("{cfg}", "tau_ff_fraction")),
    "driver-backend-unknown": Case(DRIVER, '[wam_driver]\nbackend = "robot"\n', ("{cfg}", "backend")),
    "vision-residual-0": Case(VISION, "[vision]\nmax_residual_px = 0\n", ("{cfg}", "vision.max_residual_px")),
    "vision-one-camera": Case(VISION, '[vision]\ncameras = ["cam_left"]\n', ("{cfg}", "vision.cameras")),
    "vision-frame-set-timeout-nan": Case(VISION, "[vision]\nframe_set_timeout_ms = nan\n",
                                         ("{cfg}", "vision.frame_set_timeout_ms")),
    "up-ready-timeout-nan": Case(UP, "[up]\nready_timeout_s = nan\n", ("{cfg}", "up.ready_timeout_s")),
    "up-ready-timeout-0": Case(UP, "[up]\nready_timeout_s = 0\n", ("{cfg}", "up.ready_timeout_s")),
    "up-sim-camera-width-0": Case(UP, "[sim_bridge]\ncamera_width = 0\n", ("{cfg}", "sim_bridge.camera_width")),
    "up-planner-latency-below-decision": Case(UP + ["--run-mode", "lockstep"], "[planner]\nlatency_ns = 5_000_000\n",
                                              ("{cfg}", "planner.latency_ns")),
    "bench-sim-serve-period-nan": Case(BENCH, PLANNER_OK + "[sim_bridge]\nserve_period_s = nan\n",
                                       ("{cfg}", "sim_bridge.serve_period_s")),
    "bench-serve-period-0": Case(BENCH, PLANNER_OK + "[sim_bridge]\nserve_period_s = 0\n",
                                 ("{cfg}", "sim_bridge.serve_period_s = 0")),
    "bench-driver-hold-decel-0": Case(BENCH, PLANNER_OK + "[wam_driver]\nhold_decel_rad_s2 = 0\n",
                                      ("{cfg}", "hold_decel_rad_s2")),
    # ---- command lines ---------------------------------------------------------------------------------
    "up-duration-nan": Case(UP + ["--duration", "nan"], expect=("--duration", "nan")),
    "up-duration-inf": Case(UP + ["--duration", "inf"], expect=("--duration", "inf")),
    "up-duration-negative": Case(UP + ["--duration", "-1"], expect=("--duration", "-1")),
    "up-record-seconds-nan": Case(UP[:-1] + ["--record-seconds", "nan"], expect=("--record-seconds", "nan")),
    "sim-cli-duration-nan": Case(SIM + ["--duration", "nan"], expect=("{cfg}", "sim_bridge.duration_s")),
    "sim-cli-seed-negative": Case(SIM + ["--seed", "-3"], expect=("{cfg}", "sim_bridge.seed")),
    "sim-cli-seed-not-a-number": Case(SIM + ["--seed", "x"], expect=("--seed", "'x'")),
    "bench-balls-0": Case(BENCH + ["--balls", "0"], PLANNER_OK, ("--balls",)),
    "bench-seed-negative": Case(BENCH + ["--seed", "-1"], PLANNER_OK, ("--seed",)),
    "bench-scheduler-timeout-nan": Case(BENCH + ["--workers", "1", "--scheduler-timeout", "nan"], PLANNER_OK,
                                        ("--scheduler-timeout",)),
    "bench-out-is-a-file": Case(BENCH + ["--out", "{tmp}/file"], PLANNER_OK, ("--out", "{tmp}/file"),
                                files={"file": "x"}),
    "tt-unknown-command": Case(["-m", "tt.cli", "benchh"], config=False, expect=("benchh",)),
    # ---- serve files (docs/serves.md) ------------------------------------------------------------------
    "serves-missing": Case(SIM + ["--serves", "{tmp}/none.json"], expect=("{tmp}/none.json",)),
    "serves-empty": Case(SIM + ["--serves", "{tmp}/s.json"], files={"s.json": ""}, expect=("{tmp}/s.json", "empty")),
    "serves-not-json": Case(SIM + ["--serves", "{tmp}/s.json"], files={"s.json": "p_WB,v_WB\n0,1,2\n"},
                            expect=("{tmp}/s.json", "not valid JSON")),
    "serves-wrong-format": Case(SIM + ["--serves", "{tmp}/s.json"], files={"s.json": json.dumps({"format": "csv"})},
                                expect=("{tmp}/s.json", "format")),
    "serves-no-records": Case(SIM + ["--serves", "{tmp}/s.json"], files={"s.json": serves()},
                              expect=("{tmp}/s.json", "serves")),
    "serves-missing-column": Case(SIM + ["--serves", "{tmp}/s.json"],
                                  files={"s.json": serves(GOOD_SERVE, {"p_WB": [0.0, 1.62, 0.1]})},
                                  expect=("{tmp}/s.json", "serves[1]", "v_WB")),
    "serves-wrong-columns": Case(SIM + ["--serves", "{tmp}/s.json"],
                                 files={"s.json": serves({"p_WB": [0.0, 1.62], "v_WB": [0.7, -4.6, 2.8]})},
                                 expect=("{tmp}/s.json", "serves[0]", "p_WB")),
    "serves-unknown-column": Case(SIM + ["--serves", "{tmp}/s.json"],
                                  files={"s.json": serves(dict(GOOD_SERVE, spin=[0, 0, 0]))},
                                  expect=("{tmp}/s.json", "serves[0]", "spin")),
    "serves-string-value": Case(SIM + ["--serves", "{tmp}/s.json"],
                                files={"s.json": serves({"p_WB": [0.0, "1.62", 0.1], "v_WB": [0.7, -4.6, 2.8]})},
                                expect=("{tmp}/s.json", "serves[0]", "p_WB")),
    "serves-nan": Case(SIM + ["--serves", "{tmp}/s.json"],
                       files={"s.json": serves(GOOD_SERVE, {"p_WB": [0.0, 1.62, 0.1], "v_WB": [0.7, "NaN", 2.8]})
                              .replace('"NaN"', "NaN")},
                       expect=("{tmp}/s.json", "serves[1]", "v_WB")),
    "serves-1e6-m-per-s": Case(SIM + ["--serves", "{tmp}/s.json"],
                               files={"s.json": serves({"p_WB": [0.0, 1.62, 0.1], "v_WB": [0.0, -1e6, 0.0]})},
                               expect=("{tmp}/s.json", "serves[0]", "v_WB", "40 m/s")),
    "serves-1e308-m": Case(SIM + ["--serves", "{tmp}/s.json"],
                           files={"s.json": serves({"p_WB": [1e308, 1.62, 0.1], "v_WB": [0.7, -4.6, 2.8]})},
                           expect=("{tmp}/s.json", "serves[0]", "p_WB", "hall")),
    "serves-outside-hall": Case(SIM + ["--serves", "{tmp}/s.json"],
                                files={"s.json": serves(GOOD_SERVE, {"p_WB": [0.0, 9.0, 0.1], "v_WB": [0, -5, 1]})},
                                expect=("{tmp}/s.json", "serves[1]", "hall")),
    "serves-inside-table": Case(SIM + ["--serves", "{tmp}/s.json"],
                                files={"s.json": serves({"p_WB": [0.0, 0.5, -0.01], "v_WB": [0, -5, 1]})},
                                expect=("{tmp}/s.json", "serves[0]", "table")),
    "serves-spin-huge": Case(SIM + ["--serves", "{tmp}/s.json"],
                             files={"s.json": serves(dict(GOOD_SERVE, w_WB=[0, 0, 1e5]))},
                             expect=("{tmp}/s.json", "serves[0]", "w_WB")),
    "serves-in-toml": Case(SIM, '[sim_bridge]\nserves_file = "{tmp}/s.json"\n', files={"s.json": "[]"},
                           expect=("{tmp}/s.json", "sim_bridge.serves_file")),
    "bench-serves-1e6-m-per-s": Case(BENCH + ["--serves", "{tmp}/s.json"], PLANNER_OK,
                                     files={"s.json": serves({"p_WB": [0, 1.62, 0.1], "v_WB": [0, -1e6, 0]})},
                                     expect=("{tmp}/s.json", "serves[0]", "v_WB")),
    "bench-workers-serves-nan": Case(BENCH + ["--workers", "1", "--serves", "{tmp}/s.json"], PLANNER_OK,
                                     files={"s.json": serves({"p_WB": [0, 1.62, 0.1], "v_WB": [0, 1, 2]})
                                            .replace("2]", "NaN]")},
                                     expect=("{tmp}/s.json", "serves[0]", "v_WB")),
    # ---- model files (copies in tmp_path) --------------------------------------------------------------
    "model-wam7-missing-planner": Case(PLANNER, '[planner]\nmodel_path = "{tmp}/models/wam7.xml"\n',
                                       ("{cfg}", "planner.model_path", "{tmp}/models/wam7.xml"),
                                       models="wam7.xml:missing"),
    "model-wam7-corrupt-planner": Case(PLANNER, '[planner]\nmodel_path = "{tmp}/models/wam7.xml"\n',
                                       ("{cfg}", "planner.model_path", "{tmp}/models/wam7.xml"),
                                       models="wam7.xml:corrupt"),
    "model-wam7-not-the-arm-planner": Case(PLANNER, '[planner]\nmodel_path = "{tmp}/models/wam7.xml"\n',
                                           ("{cfg}", "planner.model_path", "{tmp}/models/wam7.xml"),
                                           models="wam7.xml:wrong"),
    "model-wam7-corrupt-driver": Case(DRIVER, '[wam_driver]\nmodel_path = "{tmp}/models/wam7.xml"\n',
                                      ("{cfg}", "model_path", "{tmp}/models/wam7.xml"), models="wam7.xml:corrupt"),
    "model-scene-missing": Case(SIM, '[sim_bridge]\nscene_path = "{tmp}/models/scene.xml"\n',
                                ("{cfg}", "sim_bridge.scene_path", "{tmp}/models/scene.xml"),
                                models="scene.xml:missing"),
    "model-scene-corrupt": Case(SIM, '[sim_bridge]\nscene_path = "{tmp}/models/scene.xml"\n',
                                ("{cfg}", "sim_bridge.scene_path", "{tmp}/models/scene.xml"),
                                models="scene.xml:corrupt"),
    "model-scene-includes-corrupt-wam7": Case(SIM, '[sim_bridge]\nscene_path = "{tmp}/models/scene.xml"\n',
                                              ("{cfg}", "sim_bridge.scene_path", "wam7.xml"),
                                              models="wam7.xml:corrupt"),
    "model-scene-not-the-world": Case(SIM, '[sim_bridge]\nscene_path = "{tmp}/models/scene.xml"\n',
                                      ("{cfg}", "sim_bridge.scene_path", "{tmp}/models/scene.xml"),
                                      models="scene.xml:wrong"),
    "bench-model-wam7-corrupt": Case(BENCH, PLANNER_OK.replace("\n\n", "\n") +
                                     'model_path = "{tmp}/models/wam7.xml"\n\n',
                                     ("{cfg}", "planner.model_path", "{tmp}/models/wam7.xml"),
                                     models="wam7.xml:corrupt"),
    # ---- calibration files (vision, capture source) ---------------------------------------------------
    "calibration-dir-missing": Case(VISION, CAPTURE, ("{cfg}", "vision.calibration_dir")),
    "calibration-corrupt": Case(VISION, CAPTURE, ("{cfg}", "vision.calibration_dir", "{tmp}/cal/cam_left.yaml"),
                                files={"cal/cam_left.yaml": "%YAML:1.0\n---\ncamera: [unclosed\n"}),
    "calibration-wrong-shape": Case(VISION, CAPTURE, ("{cfg}", "{tmp}/cal/cam_left.yaml", "camera_matrix"),
                                    files={"cal/cam_left.yaml": CAL_OK.replace("rows: 3\n   cols: 3\n   dt: d\n"
                                                                               "   data: [ 500.", "rows: 1\n   cols: 9"
                                                                               "\n   dt: d\n   data: [ 500.", 1)}),
    "calibration-not-finite": Case(VISION, CAPTURE, ("{cfg}", "{tmp}/cal/cam_left.yaml", "t_CW"),
                                   files={"cal/cam_left.yaml": CAL_OK.replace("0., 0., 3.", "0., 0., .nan")}),
}


def _models(tmp: Path, spec: str) -> None:
    if not spec:
        return
    shutil.copytree(MODELS, tmp / "models")
    name, _, fault = spec.partition(":")
    target = tmp / "models" / name
    if fault == "missing":
        target.unlink()
    elif fault == "corrupt":
        target.write_text(target.read_text()[: len(target.read_text()) // 2])  # cut off mid-file
    elif fault == "wrong":
        target.write_text('<mujoco model="empty"><worldbody><body name="b"><geom size="0.1"/></body>'
                          '</worldbody></mujoco>\n')


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_a_clear_error_and_nothing_runs(tmp_path, name):
    case = CASES[name]
    tmp = tmp_path
    cfg = tmp / "deployment.toml"

    def fill(text: str) -> str:
        return text.replace("{tmp}", str(tmp)).replace("{cfg}", str(cfg))

    cfg.write_text(BUS + fill(case.toml))
    for rel, text in case.files.items():
        path = tmp / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if text == "\udcff":
            path.write_bytes(b"\xff\xfe\x00[sim_bridge]\n")
        else:
            path.write_text(fill(text))
    _models(tmp, case.models)
    argv = [sys.executable, *[fill(a) for a in case.command]] + (["--config", str(cfg)] if case.config else [])
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=90, env=env)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, f"exit {proc.returncode}:\n{out[-3000:]}"
    assert "Traceback" not in out, out[-3000:]
    for text in case.expect:
        assert fill(text) in out, f"{fill(text)!r} not in:\n{out[-3000:]}"
    assert "started" not in out and "is up" not in out, out[-3000:]  # nothing ran on it


# ---- runs that are bounded and stop on SIGTERM; messages the tools cannot use --------------------------
RUN_TOML = BUS + PLANNER_OK + "[sim_bridge]\nserve_period_s = 2.5\n"


def _start(argv: list[str], tmp: Path) -> subprocess.Popen:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, *argv], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, start_new_session=True)


def _wait_for_line(proc: subprocess.Popen, text: str, timeout_s: float) -> list[str]:
    """The output lines up to and including the first that holds `text` (the test fails after timeout_s)."""
    import selectors
    import time

    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    while time.monotonic() < deadline:
        if not sel.select(timeout=0.5):
            continue
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f"{text!r} did not appear within {timeout_s} s:\n{''.join(lines)[-3000:]}")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()  # by its own pid
        proc.wait()


def test_tt_bench_inprocess_stops_on_sigterm_with_a_message_and_a_nonzero_exit(tmp_path):
    import signal
    import time

    cfg = tmp_path / "deployment.toml"
    cfg.write_text(RUN_TOML)
    proc = _start(["-m", "tt.cli", "bench", "--inprocess", "--ball-source", "truth", "--balls", "200",
                   "--config", str(cfg), "--out", str(tmp_path / "out")], tmp_path)
    try:
        lines = _wait_for_line(proc, "serving 200 balls", timeout_s=240)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=60)
        out = "".join(lines) + rest
        assert proc.returncode == 128 + signal.SIGTERM, out[-3000:]
        assert time.monotonic() - t0 < 30, out[-3000:]
        assert "tt bench: stopped by SIGTERM" in out and "Traceback" not in out, out[-3000:]
    finally:
        _stop(proc)


def test_tt_bench_inprocess_ends_when_a_serve_file_is_done_before_its_balls(tmp_path):
    cfg = tmp_path / "deployment.toml"
    cfg.write_text(RUN_TOML)
    (tmp_path / "s.json").write_text(serves(GOOD_SERVE))
    proc = subprocess.run([sys.executable, "-m", "tt.cli", "bench", "--inprocess", "--ball-source", "truth",
                           "--balls", "5", "--serves", str(tmp_path / "s.json"), "--config", str(cfg),
                           "--out", str(tmp_path / "out")], cwd=REPO, capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]  # it used to wait for ever for balls 2 to 5
    assert "of 1 returned" in out, out[-3000:]


def test_tt_up_drops_a_malformed_outcome_and_stops_on_sigterm(tmp_path):
    import signal
    import socket

    import numpy as np

    from interfaces import keys
    from interfaces.codec import encode
    from interfaces.messages import Outcome
    from runtime.bus import open_session
    from runtime.bus_config import BusConfig

    with socket.socket() as sock:  # a free loopback port for this test's router
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = tmp_path / "deployment.toml"
    cfg.write_text(f'[bus]\nmode = "client"\nauth = "none"\nconnect = ["{endpoint}"]\n\n'
                   f'[router]\nlisten = ["{endpoint}"]\n\n[up]\nservices = ["planner"]\n\n' + PLANNER_OK)
    proc = _start(["-m", "tt.cli", "up", "--no-record", "--config", str(cfg)], tmp_path)
    session = None
    try:
        lines = _wait_for_line(proc, "stack up", timeout_s=120)
        session = open_session(BusConfig(mode="client", auth="none", connect=(endpoint,)), "tt")
        pub = session.declare_publisher(keys.SIM_OUTCOME)
        for payload in (b"\x00not msgpack", b"\x81\xa4type\xa7Outcome", b"[" * 5000):
            pub.put(payload)
        pub.put(encode(Outcome(stamp_ns=1, ball_id=7, outcome="missed", p_WL=np.zeros(3), contact_time_ns=None,
                               detail="test")))
        lines += _wait_for_line(proc, "ball 7", timeout_s=30)
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=60)
        out = "".join(lines) + rest
        assert "dropped" in out and "tt/sim/outcome" in out, out[-3000:]
        assert "Traceback" not in out, out[-3000:]
        assert proc.returncode == 128 + signal.SIGTERM and "stopped by SIGTERM" in out, out[-3000:]
    finally:
        if session is not None:
            session.close()
        _stop(proc)
