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

from interfaces import graph
from interfaces.messages import CONTROL_PERIOD_NS, MAX_SEGMENTS, N_JOINTS
from runtime.config import load_config
from services.arm_model import DEFAULT_WAM_MJCF, check_arm_model_file
from services.wam_driver.backends.registry import backend_names

#: RL joint PD gains (docs/reference.md 1.3, `initializeWAM.m`): Kp [N m/rad].
RL_KP = (200.0, 300.0, 100.0, 50.0, 10.0, 10.0, 2.5)
#: RL joint PD gains: Kd [N m s/rad].
RL_KD = (7.0, 15.0, 5.0, 2.5, 0.3, 0.3, 0.075)
#: python-can interfaces the barrett backend opens: the WAM's SocketCAN device, the simulated pucks' private
#: Unix socket (runtime/can_unix.py), python-can's in-process virtual bus (tests).
BARRETT_INTERFACES = ("socketcan", "unix", "virtual")


@dataclass(frozen=True)
class BarrettConfig:
    """`[wam_driver.barrett]`: the WAM's CAN bus and the backend's timing (docs/hardware.md)."""

    interface: str = "socketcan"  #: one of BARRETT_INTERFACES
    channel: str = "can0"  #: SocketCAN device, the pucks' socket directory (unix) or a virtual channel name
    reply_timeout_ms: float = 1.5  #: a puck's answer must come this soon (realtime; a 2 ms tick has ~1 ms of bus)
    wake_wait_s: float = 1.0  #: after waking sleeping pucks (libbarrett's WAKE_UP_TIME, puck.h); 0 for simulated ones
    activate_wait_s: float = 0.0  #: activate() waits this long for Shift-activate on the pendant
    velocity_limit_m_s: float = 0.0  #: > 0: set the safety module's velocity fault limit (elbow, wrist) [m/s]
    velocity_cutoff_rad_s: float = 180.0  #: low-pass of the differentiated velocity (wam7w.conf; 0: none)
    require_zeroed: bool = True  #: refuse a WAM whose safety module says it is not zeroed

    def __post_init__(self) -> None:
        if self.interface not in BARRETT_INTERFACES:
            raise ValueError(f"interface: {self.interface!r} is not one of {BARRETT_INTERFACES}")
        if not isinstance(self.channel, str) or not self.channel:
            raise ValueError("channel: expected a non-empty name")
        for key, lo, hi in (("reply_timeout_ms", 0.1, 10_000.0), ("wake_wait_s", 0.0, 10.0),
                            ("activate_wait_s", 0.0, 3600.0), ("velocity_limit_m_s", 0.0, 20.0),
                            ("velocity_cutoff_rad_s", 0.0, 1e5)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
                raise ValueError(f"{key}: {value!r} is outside [{lo:g}, {hi:g}]")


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
    #: Longest trajectory taken, first start to last end [s]. The planner's longest (a posture move stretched
    #: 2.25x over the whole joint range) is under 20 s; after its end the driver holds by itself, so nothing
    #: needs a longer one, and the exact torque check costs one inverse dynamics per tick of it.
    max_trajectory_s: float = 30.0
    #: Most segments per trajectory taken (the planner sends 1 or 2; the wire allows 16).
    max_trajectory_segments: int = 8
    #: Trajectories waiting to be checked: only the newest this many are kept, older ones are dropped
    #: (counted `dropped_superseded`): each would replace the future of the one before it anyway.
    queue_length: int = 4
    #: Checking work per control tick, in inverse dynamics evaluations (~1 us each): a trajectory's torque
    #: check goes on over as many ticks as it needs, so a flood of trajectories costs each tick at most about
    #: this much (lockstep takes in the trajectories its barrier names without this limit: no deadline there).
    check_budget_per_tick: int = 400
    #: What the cheap checks and the exact position/speed extrema of one trajectory count against that budget.
    check_base_cost: int = 150
    #: Arm states in a row whose stamp goes back (within one epoch) before it is a fault; fewer are dropped.
    backwards_states_fault: int = 10
    #: After a new epoch of the world (a restarted simulator), the brakes stay on this long before the
    #: driver holds at the measured position [ns].
    epoch_brake_ns: int = 10_000_000
    #: Services the arm's motion depends on (their liveliness tokens tt/alive/<service>): while any is missing
    #: the brakes are on. None: every other service of the deployment's profile (interfaces/graph.py:
    #: sim for the sim backend, else lab); [] for a driver run alone.
    required_peers: tuple[str, ...] | None = None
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
    #: The barrett backend's CAN bus and timing (`[wam_driver.barrett]`).
    barrett: BarrettConfig = field(default_factory=BarrettConfig)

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
        try:  # a missing or corrupt wam7.xml stops the driver before it starts (loaded once per file version)
            check_arm_model_file(self.model_path)
        except (OSError, ValueError) as exc:
            raise ValueError(f"wam_driver config key 'model_path': {exc}") from exc
        for name in ("kp", "kd"):
            object.__setattr__(self, name, _joint_vector(name, getattr(self, name)))
        _check_float(self, "splice_q_tol_rad", lo=0.0)
        _check_float(self, "splice_qd_tol_rad_s", lo=0.0)
        _check_float(self, "q_margin_rad", lo=0.0, hi=0.5)
        _check_float(self, "tau_ff_fraction", lo=0.0, hi=1.0, lo_open=True)
        _check_float(self, "max_trajectory_s", lo=0.0, hi=600.0, lo_open=True)
        _check_int(self, "max_trajectory_segments", lo=1, hi=MAX_SEGMENTS)
        _check_int(self, "queue_length", lo=1, hi=1000)
        _check_int(self, "check_budget_per_tick", lo=10, hi=10_000_000)
        _check_int(self, "check_base_cost", lo=0, hi=100_000)
        _check_int(self, "backwards_states_fault", lo=1, hi=100_000)
        _check_int(self, "epoch_brake_ns", lo=0, hi=10_000_000_000)
        object.__setattr__(self, "required_peers", _peers(self.required_peers, self.backend))
        _check_int(self, "state_timeout_ns", lo=self.control_period_ns, hi=1_000_000_000)
        _check_float(self, "fault_q_beyond_limit_rad", lo=0.0, hi=1.0)
        _check_float(self, "fault_qd_factor", lo=1.0, hi=10.0)
        _check_float(self, "hold_min_duration_s", lo=0.0, hi=10.0, lo_open=True)
        _check_float(self, "hold_decel_rad_s2", lo=0.0, hi=1e4, lo_open=True)

    @property
    def profile(self) -> str:
        """The deployment profile the backend implies: the simulated arm only exists in `sim`."""
        return "sim" if self.backend == "sim" else "lab"

    @classmethod
    def from_toml(cls, table: Mapping[str, Any]) -> DriverConfig:
        """Build from the `[wam_driver]` table of a deployment's TOML file; unknown keys are refused."""
        return load_config(cls, table, "wam_driver")


def _peers(value: Any, backend: str) -> tuple[str, ...]:
    """required_peers: None -> every other service of the backend's profile; else known service names."""
    if value is None:
        profile = "sim" if backend == "sim" else "lab"
        return tuple(s.name for s in graph.services_in(profile) if s.name != "wam_driver")
    known = [s.name for s in graph.SERVICES if s.name != "wam_driver"]
    if isinstance(value, str | bytes) or not isinstance(value, tuple | list):
        raise ValueError(f"wam_driver config key 'required_peers': expected a list of service names, got {value!r}")
    for name in value:
        if name not in known:
            raise ValueError(f"wam_driver config key 'required_peers': {name!r} is not a service (known: "
                             f"{', '.join(known)})")
    return tuple(dict.fromkeys(value))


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
