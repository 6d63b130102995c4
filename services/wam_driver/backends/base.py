"""The one thing every arm backend is: a hardware interface with a lifecycle, as in ros2_control.

    closed --open()--> open --activate()--> active --deactivate()--> open --close()--> closed

- `open()` connects to the arm (a simulator session, a CAN bus) and reads its first state; nothing is
  commanded yet. `read()` works in `open` and `active`, so the driver can see the arm before it drives it.
- `activate()` puts the arm under torque control; from then on the driver must `write()` every control
  period. `write()` works only in `active`.
- `deactivate()` stops torque control (the arm goes to whatever the backend's safe idle is: the real WAM's
  safety module idles it and its brakes hold; the fake simply stops applying torque).
- `close()` releases everything. It is idempotent and deactivates first if needed, so it can sit in a
  `finally` block (or use the backend as a context manager).

A call in the wrong state raises LifecycleError that says what state the backend is in and what to call
first; a backend that cannot run here raises BackendUnavailableError from `open()` naming what is missing.
The safety rules (limits, clamping, watchdogs) are not here: they live above the backend, in the driver
core, so they are the same in simulation and in the lab. A backend only checks that what it is given is
7 finite numbers, and reports the torque it actually sent.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from typing import ClassVar, NamedTuple, Self

import numpy as np
from numpy.typing import ArrayLike

from interfaces.messages import N_JOINTS

BACKEND_STATES = ("closed", "open", "active")


class BackendError(RuntimeError):
    """Anything a backend cannot do."""


class LifecycleError(BackendError):
    """A backend method called in a state that does not allow it."""


class BackendUnavailableError(BackendError):
    """The backend cannot run on this machine; the message names what is missing."""


class JointReading(NamedTuple):
    """One measurement of the arm: unpacks as (stamp_ns, q, qd)."""

    stamp_ns: int  #: measurement time [ns] (sim time in simulation, wall clock in the lab)
    q: np.ndarray  #: joint angles [rad], joints 1..7
    qd: np.ndarray  #: joint velocities [rad/s]


class Backend(abc.ABC):
    """Base class: the lifecycle checks live here, a backend implements the `_open` ... `_close` hooks."""

    #: Registry name ('fake', 'sim', 'barrett'); error messages use it.
    name: str = "backend"
    #: Whether the backend talks to its arm over the node's own bus session (the simulated arm does); such a
    #: backend is built with `service=` and `lockstep=` (create_backend), the others never see them.
    needs_bus: ClassVar[bool] = False

    def __init__(self) -> None:
        self._state = "closed"

    @property
    def state(self) -> str:
        """One of BACKEND_STATES."""
        return self._state

    # ---- lifecycle -----------------------------------------------------------------------------------
    def open(self) -> None:
        """Connect to the arm; afterwards `read()` works and nothing is commanded."""
        self._require("open", "closed")
        self._open()
        self._state = "open"

    def activate(self) -> None:
        """Start torque control: from now on `write()` must be called every control period."""
        self._require("activate", "open")
        self._activate()
        self._state = "active"

    def deactivate(self) -> None:
        """Stop torque control and leave the arm in the backend's safe idle."""
        self._require("deactivate", "active")
        self._deactivate()
        self._state = "open"

    def close(self) -> None:
        """Release the arm (deactivating first if needed). Calling it again does nothing."""
        if self._state == "active":
            self.deactivate()
        if self._state == "open":
            self._close()
            self._state = "closed"

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- I/O -----------------------------------------------------------------------------------------
    def read(self) -> JointReading:
        """The latest measured state (stamp_ns, q [rad], qd [rad/s])."""
        self._require("read", "open", "active")
        stamp_ns, q, qd = self._read()
        return JointReading(int(stamp_ns), np.array(q, dtype=float), np.array(qd, dtype=float))

    def wait_for_state(self, timeout_s: float) -> bool:
        """Block until the arm has a state newer than the last `read()`; False on timeout.

        A clocked backend (the simulator's tick, the real WAM's CAN cycle) paces the driver's loop through
        this. The default is for backends whose state is always current (the fake, advanced by its caller).
        """
        self._require("wait_for_state", "open", "active")
        return True

    def push_states(self, callback: Callable[[], None] | None) -> bool:
        """Call `callback()` on the thread that receives each new state, right after it is stored, so that a
        driver can answer it there instead of waking another thread (`wait_for_state`) for it; None stops it.
        False if this backend cannot (the default: the driver then waits with `wait_for_state`)."""
        return False

    def command_barrier(self) -> int | None:
        """The seq of the trajectory the driver must hold before it answers the state just read, and the
        newest it may take in for it (-1: none yet); None: no barrier, answer at once with whatever has come.
        An arm clocked by a lockstep simulation names one (runtime/lockstep.py), so that a seed gives the
        same run every time; a real arm never does, and this default is its answer."""
        return None

    def epoch(self) -> int | None:
        """The epoch of the world the state last read comes from (ArmState.epoch: it changes when a simulated
        world restarts and its clock starts again at 0); None for an arm that has only one (the real WAM)."""
        return None

    def write(self, tau: ArrayLike) -> np.ndarray:
        """Send joint torques tau [N m] for the next control period; returns the torques actually sent."""
        self._require("write", "active")
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (N_JOINTS,) or not (math.isfinite(sum(tau.tolist())) or np.all(np.isfinite(tau))):
            raise ValueError(f"{self.name}: write() needs {N_JOINTS} finite torques [N m], got {tau!r}")
        return np.array(self._write(tau.copy()), dtype=float)

    def brake(self) -> None:
        """Command nothing this period: the arm holds on its brakes (a tick the driver has no torque for,
        in idle or fault). The real WAM's safety module idles and brakes an arm that gets no commands, so
        the default sends nothing; the simulated arm is told explicitly, since lockstep waits for an answer."""
        self._require("brake", "active")
        self._brake()

    def _brake(self) -> None:  # noqa: B027 -- optional hook
        """Engage the brakes for this period."""

    def _require(self, method: str, *states: str) -> None:
        if self._state in states:
            return
        hint = {"closed": "call open() first", "open": "call activate() first",
                "active": "call deactivate() first"}[self._state]
        if method == "open" and self._state != "closed":
            hint = "it is already open"
        if method == "activate" and self._state == "active":
            hint = "it is already active"
        raise LifecycleError(f"{self.name} backend: {method}() needs state {' or '.join(map(repr, states))}, "
                             f"but the backend is {self._state!r} ({hint})")

    # ---- hooks for the implementations ---------------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None: ...

    def _activate(self) -> None:  # noqa: B027 -- optional hook: most backends need nothing here
        """Put the arm under torque control."""

    def _deactivate(self) -> None:  # noqa: B027 -- optional hook
        """Leave torque control."""

    def _close(self) -> None:  # noqa: B027 -- optional hook
        """Release resources."""

    @abc.abstractmethod
    def _read(self) -> tuple[int, ArrayLike, ArrayLike]: ...

    @abc.abstractmethod
    def _write(self, tau: np.ndarray) -> ArrayLike: ...
