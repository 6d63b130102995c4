"""DriverConfig: defaults from the references, TOML tables validated, every error names its key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from services.arm_model import DEFAULT_WAM_MJCF
from services.wam_driver.config import RL_KD, RL_KP, DriverConfig


def test_defaults_are_the_reference_values():
    cfg = DriverConfig()
    assert cfg.control_period_ns == 2_000_000
    assert cfg.kp == RL_KP == (200.0, 300.0, 100.0, 50.0, 10.0, 10.0, 2.5)
    assert cfg.kd == RL_KD == (7.0, 15.0, 5.0, 2.5, 0.3, 0.3, 0.075)
    assert cfg.model_path == DEFAULT_WAM_MJCF
    assert cfg.state_timeout_ns == 10_000_000
    assert (cfg.splice_q_tol_rad, cfg.splice_qd_tol_rad_s) == (1e-3, 1e-2)
    assert cfg.backend == "fake"


def test_from_toml_reads_a_deployment_table():
    text = f"""
    [wam_driver]
    backend = "barrett"
    model_path = "{DEFAULT_WAM_MJCF}"
    kp = [100, 150, 50, 25, 5, 5, 1.25]
    state_timeout_ns = 6_000_000
    splice_q_tol_rad = 2e-3

    [wam_driver.backend_options]
    can_interface = "can1"
    """
    cfg = DriverConfig.from_toml(tomllib.loads(text)["wam_driver"])
    assert cfg.backend == "barrett"
    assert cfg.model_path == Path(DEFAULT_WAM_MJCF)  # it must exist: the config checks the file
    assert cfg.kp == (100.0, 150.0, 50.0, 25.0, 5.0, 5.0, 1.25)
    assert all(isinstance(k, float) for k in cfg.kp)
    assert cfg.state_timeout_ns == 6_000_000
    assert cfg.backend_options == {"can_interface": "can1"}
    assert cfg.kd == RL_KD


@pytest.mark.parametrize(("table", "key", "words"), [
    ({"kpp": [1] * 7}, "kpp", "unknown key"),
    ({"kp": [1] * 6}, "kp", "expected 7 numbers"),
    ({"kd": [1, 1, 1, 1, 1, 1, -1]}, "kd", "joint 7"),
    ({"kp": "200"}, "kp", "expected a list"),
    ({"kd": [1, 1, 1, 1, 1, 1, float("nan")]}, "kd", "finite"),
    ({"control_period_ns": 2.0e6}, "control_period_ns", "expected an integer"),
    ({"control_period_ns": 0}, "control_period_ns", "outside"),
    ({"state_timeout_ns": 1_000_000}, "state_timeout_ns", "outside"),
    ({"splice_q_tol_rad": -1e-3}, "splice_q_tol_rad", "outside"),
    ({"splice_qd_tol_rad_s": "0.01"}, "splice_qd_tol_rad_s", "expected a number"),
    ({"tau_ff_fraction": 0.0}, "tau_ff_fraction", "outside"),
    ({"tau_ff_fraction": 1.5}, "tau_ff_fraction", "outside"),
    ({"hold_decel_rad_s2": True}, "hold_decel_rad_s2", "expected a number"),
    ({"hold_decel_rad_s2": float("inf")}, "hold_decel_rad_s2", "finite"),
    ({"backend": "sym"}, "backend", "is not a backend"),
    ({"backend_options": [1, 2]}, "backend_options", "table"),
    ({"model_path": 3}, "model_path", "expected a path"),
    ({"max_trajectory_s": float("nan")}, "max_trajectory_s", "finite"),
    ({"max_trajectory_s": 0.0}, "max_trajectory_s", "outside"),
    ({"max_trajectory_segments": 17}, "max_trajectory_segments", "outside"),
    ({"queue_length": 0}, "queue_length", "outside"),
    ({"check_budget_per_tick": 1.5}, "check_budget_per_tick", "expected an integer"),
    ({"backwards_states_fault": 0}, "backwards_states_fault", "outside"),
    ({"epoch_brake_ns": -1}, "epoch_brake_ns", "outside"),
    ({"required_peers": ["planer"]}, "required_peers", "is not a service"),
    ({"required_peers": ["wam_driver"]}, "required_peers", "is not a service"),
    ({"required_peers": "planner"}, "required_peers", "expected a list"),
])

def test_bad_values_name_their_key(table, key, words):
    with pytest.raises(ValueError, match=rf"\b{key}\b.*{words}") as info:
        DriverConfig.from_toml(table)
    assert key in str(info.value)


def test_required_peers_default_to_the_other_services_of_the_profile():
    assert DriverConfig(backend="sim").required_peers == ("sim_bridge", "vision", "planner")
    assert DriverConfig(backend="barrett").required_peers == ("vision", "planner")
    assert DriverConfig.from_toml({"required_peers": []}).required_peers == ()
    assert DriverConfig.from_toml({"required_peers": ["planner", "planner"]}).required_peers == ("planner",)


def test_direct_construction_is_validated_too():
    with pytest.raises(ValueError, match="'q_margin_rad'"):
        DriverConfig(q_margin_rad=float("inf"))


def test_not_a_table():
    with pytest.raises(ValueError, match=r"\[wam_driver\] must be a table"):
        DriverConfig.from_toml([("kp", 1)])
