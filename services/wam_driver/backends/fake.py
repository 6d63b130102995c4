"""`fake`: an ideal arm in process, for unit tests and for running the driver without a simulator.

It is the Pinocchio model of the same MJCF the driver uses, integrated with the articulated-body
algorithm (pin.aba, which includes the rotor armature) under the written torque minus the model's joint
damping, with semi-implicit Euler substeps. Time belongs to the caller: the state changes only in
`advance()`, so a test decides exactly when time passes, and two runs with the same calls are identical
bit for bit. While the backend is not active the arm is braked (its state does not change), so a test
can open it, look at it and activate it without the arm falling in between.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from interfaces.messages import N_JOINTS
from services.arm_model import ArmModel, load_arm_model
from services.wam_driver.backends.base import Backend
from services.wam_driver.config import DriverConfig

#: The RL default rest posture "RIGHT" [rad] (docs/reference.md 1.6), where the fake starts.
Q_REST_RIGHT = (1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3)


class FakeBackend(Backend):
    """Ideal arm: exact model, no noise, no delay, torques applied as written."""

    name = "fake"

    def __init__(self, config: DriverConfig, *, q0: ArrayLike = Q_REST_RIGHT, qd0: ArrayLike | None = None,
                 stamp0_ns: int = 0, substeps: int = 4, arm: ArmModel | None = None) -> None:
        """q0 [rad], qd0 [rad/s]: initial state; substeps per control period; arm: a loaded model to share."""
        super().__init__()
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"fake backend option 'substeps': expected an integer >= 1, got {substeps!r}")
        self._arm = arm if arm is not None else load_arm_model(config.model_path)
        self._data = self._arm.model.createData()
        self._period_ns = config.control_period_ns
        self._substeps = substeps
        self.set_state(q0, np.zeros(N_JOINTS) if qd0 is None else qd0)
        self._stamp_ns = int(stamp0_ns)
        self._tau = np.zeros(N_JOINTS)

    # ---- test controls -------------------------------------------------------------------------------
    @property
    def stamp_ns(self) -> int:
        """Time of the current state [ns]."""
        return self._stamp_ns

    @property
    def tau_applied(self) -> np.ndarray:
        """Torque [N m] that the next `advance()` applies (zero unless active)."""
        return self._tau.copy() if self.state == "active" else np.zeros(N_JOINTS)

    def set_state(self, q: ArrayLike, qd: ArrayLike) -> None:
        """Put the arm at q [rad] with qd [rad/s] (tests: start anywhere)."""
        q, qd = np.array(q, dtype=float), np.array(qd, dtype=float)
        if q.shape != (N_JOINTS,) or qd.shape != (N_JOINTS,) or not (np.isfinite(q).all() and np.isfinite(qd).all()):
            raise ValueError(f"fake backend: state must be 2 x {N_JOINTS} finite numbers, got {q!r}, {qd!r}")
        self._q, self._qd = q, qd

    def advance(self, duration_ns: int | None = None) -> None:
        """Let `duration_ns` (default: one control period) pass under the last written torque."""
        duration_ns = self._period_ns if duration_ns is None else int(duration_ns)
        if duration_ns < 0:
            raise ValueError(f"fake backend: cannot go back in time ({duration_ns} ns)")
        if self.state == "active" and duration_ns > 0:
            n = max(1, round(self._substeps * duration_ns / self._period_ns))
            h = duration_ns / n * 1e-9
            model, data, q, qd = self._arm.model, self._data, self._q, self._qd
            for _ in range(n):
                qdd = pin.aba(model, data, q, qd, self._tau - model.damping * qd)
                qd = qd + h * qdd
                q = q + h * qd
            self._q, self._qd = q, qd
        self._stamp_ns += duration_ns

    # ---- hooks ---------------------------------------------------------------------------------------
    def _open(self) -> None:
        self._tau = np.zeros(N_JOINTS)

    def _deactivate(self) -> None:
        self._tau = np.zeros(N_JOINTS)

    def _read(self) -> tuple[int, np.ndarray, np.ndarray]:
        return self._stamp_ns, self._q.copy(), self._qd.copy()

    def _write(self, tau: np.ndarray) -> np.ndarray:
        self._tau = tau
        return tau.copy()
