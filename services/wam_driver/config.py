"""DriverConfig: every number the driver runs by, with units, validated once when the driver is built.

A deployment writes the `[wam_driver]` table of its TOML file (configs/sim.toml, configs/lab.toml);
`DriverConfig.from_toml(table)` turns it into this dataclass and refuses a bad value or an unknown key
with a ValueError that names the key, so a typo in the lab fails at start and not at the first stroke.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from interfaces.messages import CONTROL_PERIOD_NS, N_JOINTS
from runtime.config import load_config
from services.arm_model import DEFAULT_WAM_MJCF
from services.wam_driver.backends.registry import backend_names

#: RL joint PD gains (docs/reference.md 1.3, `initializeWAM.m`): Kp [N m/rad].
RL_KP = (200.0, 300.0, 100.0, 50.0, 10.0, 10.0, 2.5)
#: RL joint PD gains: Kd [N m s/rad].
RL_KD = (7.0, 15.0, 5.0, 2.5, 0.3, 0.3, 0.075)


@dataclass(frozen=True)
class DriverConfig:
    """Control period, gains, safety thresholds and backend of the WAM driver (SI units, ns for time)."""

    control_period_ns: int = CONTROL_PERIOD_NS  #: one tick [ns]: 500 Hz, as the RL setup and libbarrett run
    backend: str = "fake"  #: backend name in the registry (services.wam_driver.backends)
    backend_options: Mapping[str, Any] = field(default_factory=dict)  #: passed to the backend as keywords
    model_path: Path = DEFAULT_WAM_MJCF  #: arm MJCF for Pinocchio (by path: no sim_bridge in the lab)
    kp: tuple[float, ...] = RL_KP  #: joint stiffness [N m/rad]
    kd: tuple[float, ...] = RL_KD  #: joint damping gain [N m s/rad]
    #: Splice: a new trajectory's position at its start may differ from the current desired one by this [rad].
    splice_q_tol_rad: float = 1e-3
    #: Splice: the same for velocity [rad/s].
    splice_qd_tol_rad_s: float = 1e-2
    #: A trajectory must stay this far inside the joint limits [rad] (RL player.cpp uses 0.02).
    q_margin_rad: float = 0.02
    #: A trajectory's feed-forward torque may use this fraction of tau_max (the rest is left for feedback).
    tau_ff_fraction: float = 1.0
    #: Spacing of the samples at which a trajectory's feed-forward torque is checked [s].
    torque_check_dt_s: float = 0.004
    #: At most this many torque samples per trajectory (longer ones are sampled more sparsely).
    torque_check_max_samples: int = 2000
    #: Arm state older than this is a fault [ns]: 5 control periods.
    state_timeout_ns: int = 10_000_000
    #: A measured joint angle this far beyond its limit is a fault [rad].
    fault_q_beyond_limit_rad: float = 0.05
    #: A measured joint speed above this multiple of qd_max is a fault.
    fault_qd_factor: float = 1.5
    #: Shortest hold: the quintic that brings the arm to rest when the commands stop [s].
    hold_min_duration_s: float = 0.2
    #: Peak deceleration of that quintic [rad/s^2]; a faster arm gets a longer hold (1.5 |qd| / this).
    hold_decel_rad_s2: float = 50.0

    def __post_init__(self) -> None:
        _check_int(self, "control_period_ns", lo=100_000, hi=100_000_000)
        if not isinstance(self.backend, str) or self.backend not in backend_names():
            raise ValueError(f"wam_driver config key 'backend': {self.backend!r} is not a backend "
                             f"(known: {', '.join(backend_names())})")
        if not isinstance(self.backend_options, Mapping) or not all(
                isinstance(k, str) for k in self.backend_options):
            raise ValueError("wam_driver config key 'backend_options': expected a table of name = value")
        object.__setattr__(self, "backend_options", dict(self.backend_options))
        if not isinstance(self.model_path, str | Path):
            raise ValueError(f"wam_driver config key 'model_path': expected a path, got {self.model_path!r}")
        object.__setattr__(self, "model_path", Path(self.model_path))
        for name in ("kp", "kd"):
            object.__setattr__(self, name, _joint_vector(name, getattr(self, name)))
        _check_float(self, "splice_q_tol_rad", lo=0.0)
        _check_float(self, "splice_qd_tol_rad_s", lo=0.0)
        _check_float(self, "q_margin_rad", lo=0.0, hi=0.5)
        _check_float(self, "tau_ff_fraction", lo=0.0, hi=1.0, lo_open=True)
        _check_float(self, "torque_check_dt_s", lo=1e-4, hi=1.0)
        _check_int(self, "torque_check_max_samples", lo=10, hi=1_000_000)
        _check_int(self, "state_timeout_ns", lo=self.control_period_ns, hi=1_000_000_000)
        _check_float(self, "fault_q_beyond_limit_rad", lo=0.0, hi=1.0)
        _check_float(self, "fault_qd_factor", lo=1.0, hi=10.0)
        _check_float(self, "hold_min_duration_s", lo=0.0, hi=10.0, lo_open=True)
        _check_float(self, "hold_decel_rad_s2", lo=0.0, hi=1e4, lo_open=True)

    @classmethod
    def from_toml(cls, table: Mapping[str, Any]) -> DriverConfig:
        """Build from the `[wam_driver]` table of a deployment's TOML file; unknown keys are refused."""
        return load_config(cls, table, "wam_driver")


def _joint_vector(key: str, value: Any) -> tuple[float, ...]:
    if isinstance(value, str | bytes) or not hasattr(value, "__len__") or len(value) != N_JOINTS:
        raise ValueError(f"wam_driver config key {key!r}: expected {N_JOINTS} numbers (joint 1..7), got {value!r}")
    out = []
    for i, x in enumerate(value):
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or x < 0:
            raise ValueError(f"wam_driver config key {key!r}: joint {i + 1}: expected a finite number >= 0, "
                             f"got {x!r}")
        out.append(float(x))
    return tuple(out)


def _check_float(cfg: DriverConfig, key: str, lo: float, hi: float = math.inf, lo_open: bool = False) -> None:
    x = getattr(cfg, key)
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
        raise ValueError(f"wam_driver config key {key!r}: expected a finite number, got {x!r}")
    if x < lo or (lo_open and x == lo) or x > hi:
        low = f"({lo}" if lo_open else f"[{lo}"
        raise ValueError(f"wam_driver config key {key!r}: {x} is outside {low}, {hi}]")
    object.__setattr__(cfg, key, float(x))


def _check_int(cfg: DriverConfig, key: str, lo: int, hi: int) -> None:
    x = getattr(cfg, key)
    if isinstance(x, bool) or not isinstance(x, int):
        raise ValueError(f"wam_driver config key {key!r}: expected an integer, got {x!r}")
    if not lo <= x <= hi:
        raise ValueError(f"wam_driver config key {key!r}: {x} is outside [{lo}, {hi}]")
