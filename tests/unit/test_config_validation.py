"""The checks that keep bad input out (issue 13): ranges in the one config loader, the configs that use them,
serves, serve files, model files, the tools' message drops and the bounds of a run."""

from __future__ import annotations

import json
import logging
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from runtime.config import Range, bounds, check_ranges, load_config
from sim_bridge.launcher import (
    HALL_Y,
    MAX_SERVE_SPEED,
    BallState,
    LauncherConfig,
    check_serve,
    load_serve_file,
)

MODELS = Path(__file__).resolve().parents[2] / "sim_bridge" / "models" / "barrett_wam"


@dataclass(frozen=True)
class Example:
    width: int = field(default=640, metadata=bounds(ge=16, le=4096))
    period_s: float = field(default=0.0, metadata=bounds(ge=0.1, zero_ok=True))
    gains: tuple[float, ...] = field(default=(1.0, 2.0), metadata=bounds(ge=0.0))
    timeout_s: float = 1.0

    def __post_init__(self) -> None:
        check_ranges(self, "example", timeout_s=Range(gt=0.0, le=60.0))


# ---- the loader's ranges -------------------------------------------------------------------------------
@pytest.mark.parametrize("table,message", [
    ({"width": 0}, "example.width = 0: must be >= 16"),
    ({"width": 5000}, "example.width = 5000: must be <= 4096"),
    ({"period_s": 0.05}, r"example.period_s = 0.05: must be >= 0.1 or 0 \(off\)"),
    ({"gains": [1.0, -2.0]}, r"example.gains\[1\] = -2.0: must be >= 0"),
    ({"timeout_s": 0}, "example.timeout_s = 0.0: must be > 0"),
    ({"timeout_s": 61}, "example.timeout_s = 61.0: must be <= 60"),
    ({"timeout_s": math.nan}, "example.timeout_s: must be finite"),
    ({"period_s": math.inf}, "example.period_s: must be finite"),
])
def test_a_value_outside_its_range_is_refused_naming_the_field(table, message):
    with pytest.raises(ValueError, match=message):
        load_config(Example, table, "example")


def test_values_inside_their_ranges_load():
    cfg = load_config(Example, {"width": 16, "period_s": 0, "gains": [0, 3], "timeout_s": 60}, "example")
    assert (cfg.width, cfg.period_s, cfg.gains, cfg.timeout_s) == (16, 0.0, (0.0, 3.0), 60.0)


def test_range_refuses_nan_whatever_its_bounds():
    assert Range().problem(math.nan) == "must be a number, not nan"
    assert Range(ge=0).problem(0.0) is None
    assert Range(gt=0).problem(0.0) == "must be > 0"


# ---- the configs that use them -------------------------------------------------------------------------
@pytest.mark.parametrize("table,field_name", [
    ({"camera_width": 0}, "sim_bridge.camera_width = 0: must be >= 16"),
    ({"serve_period_s": 0.01}, "sim_bridge.serve_period_s"),
    ({"decision_latency_ms": 5000.0}, "sim_bridge.decision_latency_ms"),
    ({"answer_timeout_s": 1e9}, "sim_bridge.answer_timeout_s"),
    ({"seed": -1}, "sim_bridge.seed"),
    ({"scene_path": "/nonexistent/scene.xml"}, "sim_bridge.scene_path: scene file not found: /nonexistent"),
])
def test_sim_bridge_config_refuses(table, field_name):
    from sim_bridge.config import SimBridgeConfig

    with pytest.raises(ValueError, match=field_name):
        SimBridgeConfig.from_toml(table)


def test_sim_bridge_config_reads_the_serve_file_before_anything_starts(tmp_path):
    from sim_bridge.config import SimBridgeConfig

    path = tmp_path / "serves.json"
    path.write_text(json.dumps({"format": "tt-serves", "version": 1,
                                "serves": [{"p_WB": [0, 1.62, 0.1], "v_WB": [0, -1e6, 0]}]}))
    with pytest.raises(ValueError, match=rf"sim_bridge.serves_file: {path}: serves\[0\]: field 'v_WB'"):
        SimBridgeConfig.from_toml({"serves_file": str(path)})


def test_a_copied_scene_is_used_and_a_corrupt_one_is_refused(tmp_path):
    from sim_bridge.config import SimBridgeConfig

    shutil.copytree(MODELS, tmp_path / "m")
    scene = tmp_path / "m" / "scene.xml"
    assert SimBridgeConfig.from_toml({"scene_path": str(scene)}).world_config().scene_path == scene
    scene.write_text(scene.read_text()[:500])
    with pytest.raises(ValueError, match=f"sim_bridge.scene_path: {scene}: not a usable scene"):
        SimBridgeConfig.from_toml({"scene_path": str(scene)})


def test_a_corrupt_arm_model_is_refused_by_the_planner_and_the_driver(tmp_path):
    from services.arm_model import ModelFileError, load_arm_model
    from services.planner.config import split_config
    from services.wam_driver.config import DriverConfig

    wam = tmp_path / "wam7.xml"
    wam.write_text((MODELS / "wam7.xml").read_text()[:2000])
    with pytest.raises(ModelFileError, match=f"{wam}: not a usable arm model"):
        load_arm_model(wam)
    with pytest.raises(ValueError, match=f"planner.model_path: {wam}"):
        split_config({"model_path": str(wam)})
    with pytest.raises(ValueError, match=f"'model_path': {wam}"):
        DriverConfig.from_toml({"model_path": str(wam)})


@pytest.mark.parametrize("table,message", [
    ({"max_goal_tries": 10**9}, "planner.max_goal_tries"),
    ({"arm_state_timeout_s": 0.0}, "planner.arm_state_timeout_s"),
    ({"latency_ns": 10**12}, "planner.latency_ns"),
])
def test_planner_config_refuses(table, message):
    from services.planner.config import split_config

    with pytest.raises(ValueError, match=message):
        split_config(table)


def test_vision_capture_reads_its_calibration_files_before_a_camera_opens(tmp_path):
    from services.vision.config import VisionNodeConfig

    (tmp_path / "cam_left.yaml").write_text("%YAML:1.0\n---\ncamera: [unclosed\n")
    with pytest.raises(ValueError, match=f"vision.calibration_dir: {tmp_path / 'cam_left.yaml'}"):
        VisionNodeConfig.from_toml({"source": "capture", "calibration_dir": str(tmp_path),
                                    "capture_devices": {"cam_left": "0", "cam_right": "1"}})


# ---- serves ---------------------------------------------------------------------------------------------
GOOD = BallState((0.0, 1.62, 0.10), (0.70, -4.62, 2.81))


@pytest.mark.parametrize("state,message", [
    (BallState((0.0, 1.62, 0.1), (0.0, -1e6, 0.0)), "speed 1e\\+06 m/s is above the 40 m/s"),
    (BallState((1e308, 1.62, 0.1), GOOD.v_WB), "outside the hall"),
    (BallState((0.0, HALL_Y[1] + 0.1, 0.1), GOOD.v_WB), "outside the hall"),
    (BallState((0.0, 1.62, 0.1), (math.nan, 0.0, 0.0)), "field 'v_WB' must be 3 finite numbers"),
    (BallState((0.0, 1.62, 0.1), GOOD.v_WB, (0.0, 0.0, 5000.0)), "spin"),
    (BallState((0.0, 0.5, -0.01), GOOD.v_WB), "inside the table"),
])
def test_a_serve_nothing_can_run_on_is_refused(state, message):
    with pytest.raises(ValueError, match=message):
        check_serve(state, "here")


def test_a_serve_at_the_speed_limit_and_the_launchers_mouth_pass():
    check_serve(BallState(LauncherConfig().p_mouth_W, (0.0, -MAX_SERVE_SPEED, 0.0)), "here")


@pytest.mark.parametrize("text,message", [
    ("", "the serve file is empty"),
    ("   \n", "the serve file is empty"),
    ('{"format": "tt-serves", "version": 1, "serves": [], "extra": 1}', "unknown field"),
    ('{"format": "tt-serves", "version": 1, "serves": [{"p_WB": [0, 1.6, 0.1], "v_WB": [0, -5, 1], "x": 1}]}',
     r"serves\[0\]: unknown field"),
    ("[" * 100_000, "not valid JSON"),
])
def test_bad_serve_files_name_the_file(tmp_path, text, message):
    path = tmp_path / "serves.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        load_serve_file(path)
    assert str(path) in str(info.value)


def test_a_missing_serve_file_is_a_value_error_naming_it(tmp_path):
    with pytest.raises(ValueError, match=f"{tmp_path / 'x.json'}: serve file not found"):
        load_serve_file(tmp_path / "x.json")


# ---- what a tool does with a message it cannot use ------------------------------------------------------
class Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = self
        self._payload = payload

    def to_bytes(self) -> bytes:
        return self._payload


def test_malformed_messages_are_dropped_counted_and_logged_at_most_once_per_interval(caplog):
    from interfaces import keys
    from interfaces.codec import encode
    from interfaces.messages import Outcome
    from tt.drops import Drops

    got = []
    drops = Drops(logging.getLogger("test drops"), log_every_s=3600.0)
    on = drops.handler(got.append)
    with caplog.at_level(logging.WARNING, logger="test drops"):
        for payload in (b"\x00garbage", b"\x81\xa4type\xa7Outcome", b"[" * 5000):
            on(Sample(keys.SIM_OUTCOME, payload))
        good = Outcome(stamp_ns=1, ball_id=3, outcome="missed", p_WL=None, contact_time_ns=None, detail="")
        on(Sample(keys.SIM_OUTCOME, encode(good)))
    assert drops.counts[keys.SIM_OUTCOME] == 3
    assert len(got) == 1 and got[0].ball_id == 3
    assert len([r for r in caplog.records if "dropped" in r.getMessage()]) == 1


def test_a_flat_decoder_drops_and_counts_as_the_full_one(caplog):
    """Drops.handler with a FlatCodec decoder (the ball truth's values, as sim_bridge packs them): a bad payload
    is dropped and counted as with the full decoder, a good one reaches the handler with the message's fields."""
    import numpy as np

    from interfaces import keys
    from interfaces.codec import encode
    from interfaces.messages import BallTruth
    from sim_bridge.node import BALL_TRUTH
    from tt.drops import Drops

    got = []
    drops = Drops(logging.getLogger("test drops"), log_every_s=3600.0)
    on = drops.handler(got.append, decoder=BALL_TRUTH.unpack)
    truth = BallTruth(stamp_ns=4_000_000, ball_id=2, p_WB=np.array([0.1, -1.2, 0.3]), v_WB=np.array([0.0, -5.0, 1.0]),
                      w_WB=np.zeros(3), in_play=True)
    with caplog.at_level(logging.WARNING, logger="test drops"):
        for payload in (b"\x00garbage", encode(truth)[:-3], b"[" * 5000):
            on(Sample(keys.SIM_BALL_TRUTH, payload))
        on(Sample(keys.SIM_BALL_TRUTH, encode(truth)))
    assert drops.counts[keys.SIM_BALL_TRUTH] == 3
    assert len(got) == 1
    m = got[0]
    assert (m.stamp_ns, m.ball_id, m.in_play, list(m.p_WB)) == (4_000_000, 2, True, [0.1, -1.2, 0.3])


# ---- the bounds of a run --------------------------------------------------------------------------------
def test_a_runs_sim_time_budget_covers_its_balls_and_as_many_bad_serves():
    from sim_bridge.config import SimBridgeConfig
    from tt.inprocess import sim_budget_s

    sim = SimBridgeConfig(serve_period_s=2.5, first_serve_s=0.5)
    assert sim_budget_s(sim, 20, referee_timeout_ns=4_000_000_000) == pytest.approx(0.5 + 50 * 4.0)
    slow = SimBridgeConfig(serve_period_s=6.0, first_serve_s=0.5)
    assert sim_budget_s(slow, 1, referee_timeout_ns=4_000_000_000) == pytest.approx(0.5 + 12 * 6.0)
