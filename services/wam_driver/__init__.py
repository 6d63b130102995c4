"""WAM driver service: the only process that talks to an arm (services/wam_driver/README.md).

Pure parts (no Zenoh, no threads, no clock reads; time is an argument):

- ``config``: DriverConfig (gains, thresholds, backend) with TOML validation;
- ``core``: DriverCore -- trajectories in, one clamped torque per 2 ms tick out, hold and watchdogs;
- ``safety``: the limit checks and the torque clamp the core applies;
- ``backends``: the hardware interface (lifecycle open/activate/read/write/deactivate/close) and the
  registry: ``fake`` (ideal in-process arm), ``sim`` (sim_bridge's arm over the bus), ``barrett`` (the real
  WAM over its CAN bus, or sim_bridge's simulated pucks).
"""

from __future__ import annotations

import numpy as np

from services.wam_driver.backends import Backend, create_backend
from services.wam_driver.config import DriverConfig
from services.wam_driver.core import Command, DriverCore, Verdict

__all__ = ["Backend", "Command", "DriverConfig", "DriverCore", "Verdict", "create_backend", "tick_with_backend"]


def tick_with_backend(core: DriverCore, backend: Backend, now_ns: int) -> tuple[Command, np.ndarray | None]:
    """One control tick against a backend: read the state, tick, write the torque (if any).

    Returns the command and the torque the backend reports as sent (None if nothing was written). This is
    the loop body of a node and of in-process runs; the backend must be active.
    """
    stamp_ns, q, qd = backend.read()
    core.on_state(stamp_ns, q, qd, backend.epoch())
    command = core.tick(now_ns)
    sent = backend.write(command.tau) if command.tau is not None else None
    return command, sent
