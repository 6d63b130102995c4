"""`barrett`: where the real 7-DoF WAM plugs in. Not implemented: `open()` says what is missing.

What a real backend needs (services/wam_driver/README.md, "Adding the real Barrett backend"):

- a way to talk to the pucks (one motor controller per joint, on the WAM's CAN bus at 1 Mbit/s):
  either libbarrett (Barrett's C++ library: `ProductManager`, `LowLevelWam<7>::update()`,
  `getJointPositions()`, `getJointVelocities()`, `setTorques()`) behind a small C shim this module loads
  with ctypes, or python-can on SocketCAN speaking the puck protocol directly;
- the WAM's CAN interface on this machine (SocketCAN: `ip link set can0 up type can bitrate 1000000`);
- a real-time 500 Hz loop in torque mode, with the WAM's safety module in ACTIVE (Shift-activate
  on the pendant) -- the driver core above is the same as in simulation.

Until someone writes that against a real arm, this module refuses to pretend: `open()` raises
BackendUnavailableError naming each missing piece, or, when they are all present, saying that the puck I/O
is not written yet.
"""

from __future__ import annotations

import ctypes.util
import importlib.util
from pathlib import Path

from numpy.typing import ArrayLike

from interfaces.messages import CONTROL_PERIOD_NS
from services.wam_driver.backends.base import Backend, BackendUnavailableError
from services.wam_driver.config import DriverConfig

DEFAULT_LIBBARRETT_CONFIG = Path("/etc/barrett/default.conf")


class BarrettBackend(Backend):
    """The real WAM over its CAN bus (to be written; see the module docstring)."""

    name = "barrett"

    def __init__(self, config: DriverConfig, *, can_interface: str = "can0", libbarrett: str | None = None,
                 libbarrett_config: str = str(DEFAULT_LIBBARRETT_CONFIG)) -> None:
        """can_interface: SocketCAN name of the WAM's bus; libbarrett: path of libbarrett.so (default: search)."""
        super().__init__()
        if config.control_period_ns != CONTROL_PERIOD_NS:
            raise ValueError(f"barrett backend: the WAM's pucks run at 500 Hz; control_period_ns must be "
                             f"{CONTROL_PERIOD_NS}, got {config.control_period_ns}")
        self.can_interface = can_interface
        self.libbarrett = libbarrett
        self.libbarrett_config = Path(libbarrett_config)

    def missing(self) -> list[str]:
        """What this machine lacks for driving a real WAM (empty when everything is there)."""
        missing = []
        lib = self.libbarrett or ctypes.util.find_library("barrett")
        have_lib = lib is not None and (self.libbarrett is None or Path(lib).is_file())
        have_python_can = importlib.util.find_spec("can") is not None
        if not have_lib and not have_python_can:
            missing.append("a way to talk to the WAM's pucks: libbarrett "
                           f"({'not at ' + self.libbarrett if self.libbarrett else 'libbarrett.so not found'}) "
                           "or the python-can package (not installed)")
        if have_lib and not have_python_can and not self.libbarrett_config.is_file():
            missing.append(f"libbarrett's configuration {self.libbarrett_config}")
        if not Path("/sys/class/net", self.can_interface).exists():
            missing.append(f"the WAM's CAN interface {self.can_interface!r} (no SocketCAN device "
                           f"/sys/class/net/{self.can_interface}; set backend_options.can_interface)")
        return missing

    def _open(self) -> None:
        missing = self.missing()
        if missing:
            raise BackendUnavailableError("barrett backend cannot open: missing " + "; ".join(missing)
                                     + ". It also needs a 500 Hz torque-mode loop; see services/wam_driver/README.md.")
        raise BackendUnavailableError("barrett backend: libbarrett/CAN are present, but the puck I/O (500 Hz torque "
                                 "mode) is not written yet; see services/wam_driver/README.md, 'Adding the real "
                                 "Barrett backend'")

    def _read(self) -> tuple[int, ArrayLike, ArrayLike]:  # pragma: no cover -- open() never succeeds
        raise BackendUnavailableError("barrett backend is not implemented")

    def _write(self, tau: ArrayLike) -> ArrayLike:  # pragma: no cover
        raise BackendUnavailableError("barrett backend is not implemented")
