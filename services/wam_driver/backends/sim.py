"""`sim`: the simulated arm of sim_bridge over Zenoh.

sim_bridge publishes the arm's state once per control tick (ArmState on tt/sim/wam/state) and applies the
JointTorque that answers it (tt/sim/wam/torque, same seq). The backend is clocked by those ticks:
`wait_for_state` returns when a new tick has arrived, `read` gives it, `write` answers it. In lockstep a
LockstepTick of the same seq (tt/sim/lockstep/tick) names the trajectory the driver must hold before it
answers; a tick is ready only with both, and `command_barrier()` hands that seq to the driver, which knows
nothing of the simulator (runtime/lockstep.py).

Bad states. A state of the same epoch that is older in both seq and stamp than the newest is a duplicate
and dropped; anything else goes to the driver's core, which judges stamps (a forged seq alone cannot hide
the real stream). In lockstep, where every tick is answered in order, a state of the same epoch is queued
only if it is the next tick (seq + 1); a new epoch (a restarted sim_bridge) starts the queue again.
Dropped states are counted (`sim_states_dropped`). A tick whose LockstepTick is lost (a driver that joins
a running world) is answered naming no trajectory once a later tick's is there (`sim_ticks_without_barrier`).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from interfaces import keys
from interfaces.codec import FlatCodec
from interfaces.messages import ArmState, JointTorque, LockstepTick
from services.wam_driver.backends.base import Backend, BackendUnavailableError

if TYPE_CHECKING:
    from runtime.service import Service
    from services.wam_driver.config import DriverConfig


#: The arm's state and the torque that answers it, 500 Hz each way: decoded and encoded without building
#: messages (the same checks and bytes as decode_as and encode: interfaces.codec.FlatCodec). A state reaches
#: the backend as ARM_STATE.Values (stamp_ns, seq, q, qd, tau_applied, epoch; arrays as lists of float).
ARM_STATE = FlatCodec(ArmState)
JOINT_TORQUE = FlatCodec(JointTorque)
_ZERO_TAU = [0.0] * 7


class SimBackend(Backend):
    """The arm of sim_bridge, through the node's bus session."""

    name = "sim"
    needs_bus = True

    def __init__(self, config: DriverConfig, *, service: Service | None = None, first_state_timeout_s: float = 30.0,
                 lockstep: bool = False) -> None:
        super().__init__()
        if service is None:
            raise ValueError("sim backend: needs the node's bus service (service=...)")
        self._service = service
        self._first_state_timeout_s = float(first_state_timeout_s)
        self._lockstep = bool(lockstep)
        self._cond = threading.Condition()
        self._latest: Any = None  # ARM_STATE.Values
        self._read_seq = -1
        # Lockstep answers every tick in order (sim_bridge may publish tick k+1 before the answer to k);
        # realtime answers the newest tick, since a stale one is of no use.
        self._queue: deque[Any] = deque()  # of ARM_STATE.Values
        self._current: Any = None  # ARM_STATE.Values
        self._barriers: dict[int, int | None] = {}  # lockstep: tick seq -> trajectory seq it needs
        self._barrier: int | None = None  # lockstep: that of the tick last read
        self._newest_tick: int | None = None  # lockstep: seq of the newest LockstepTick
        self._queued: Any = None  # ARM_STATE.Values; lockstep: the newest state queued
        self._publisher: Any = None
        self._pushed: Callable[[], None] | None = None  # realtime: push_states' callback

    def push_states(self, callback: Callable[[], None] | None) -> bool:
        """Realtime only: each new state goes to `callback` on the bus thread that received it (lockstep
        answers every tick in order, with its barrier, from the driver's loop)."""
        if self._lockstep:
            return False
        self._pushed = callback
        return True

    def command_barrier(self) -> int | None:
        """Lockstep: the trajectory the driver must hold to answer the tick last read, -1 while the planner
        has sent none for a frame set that is due (None in realtime: no barrier)."""
        if not self._lockstep:
            return None
        return -1 if self._barrier is None else self._barrier

    def _on_tick(self, _key: str, msg: LockstepTick) -> None:
        with self._cond:
            if self._newest_tick is not None and msg.seq < self._newest_tick:
                # one sim_bridge numbers its ticks upwards, in order on this key: this is a new world's, and
                # the old world's unread ticks must not stand for the new world's ticks of the same seq
                for seq in [s for s in self._barriers if s > msg.seq]:
                    del self._barriers[seq]
            self._newest_tick = msg.seq
            self._barriers[msg.seq] = msg.trajectory_seq
            self._cond.notify_all()

    def _tick_ready(self) -> bool:
        """(under the lock) Whether a tick newer than the last read is here; lockstep: with its LockstepTick,
        or with a later queued tick's (see `_lost_barrier`)."""
        if not self._lockstep:
            return self._latest is not None and self._latest.seq != self._read_seq
        queue = self._queue
        return bool(queue) and (queue[0].seq in self._barriers or self._lost_barrier())

    def _lost_barrier(self) -> bool:
        """(under the lock) Lockstep: whether the head tick's LockstepTick will never come: a later queued
        tick of the same world has its LockstepTick, and those come in order (one publisher, one key). A
        driver that joins a running world gets a tick's ArmState without its LockstepTick, published before
        its subscription matched. Such a tick names no trajectory; it is answered, not skipped, since
        sim_bridge may be waiting for exactly that answer."""
        return any(msg.seq in self._barriers for msg in list(self._queue)[1:])

    def _on_state(self, _key: str, msg: Any) -> None:
        """msg: ARM_STATE.Values (or an ArmState: the same attributes)."""
        with self._cond:
            latest = self._latest
            if (latest is not None and msg.epoch == latest.epoch and msg.seq <= latest.seq
                    and msg.stamp_ns <= latest.stamp_ns):
                self._service.count("sim_states_dropped")
                return  # a duplicate or older tick
            if self._lockstep:
                last = self._queued
                if last is not None and msg.epoch == last.epoch and msg.seq != last.seq + 1:
                    self._service.count("sim_states_dropped")
                    return  # not the next tick of this world: lockstep answers every tick in order
                if last is not None and msg.epoch != last.epoch:
                    self._queue.clear()  # a new world: the old one's ticks will never be stepped
                self._queued = msg
                self._queue.append(msg)
            self._latest = msg
            if len(self._barriers) > 1000:  # ticks that never came (forged): keep the newest
                for seq in sorted(self._barriers)[:-100]:
                    del self._barriers[seq]
            self._cond.notify_all()
        pushed = self._pushed
        if pushed is not None:
            pushed()

    def _open(self) -> None:
        self._publisher = self._service.publisher(keys.SIM_WAM_TORQUE, block=self._lockstep)
        if self._lockstep:  # before the state: sim_bridge starts once both are matched
            self._service.subscribe(keys.SIM_LOCKSTEP_TICK, self._on_tick)
        # realtime: the state is answered where it arrives (push_states), on the network thread itself
        self._service.subscribe(keys.SIM_WAM_STATE, self._on_state, direct=not self._lockstep,
                                decoder=ARM_STATE.unpack)
        if self._lockstep:
            return  # the first tick comes only once the driver is on the bus (sim_bridge waits for it)
        deadline = time.monotonic() + self._first_state_timeout_s
        with self._cond:
            while self._latest is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._service.stopping.is_set():
                    raise BackendUnavailableError(f"sim backend: no arm state on {keys.SIM_WAM_STATE} within "
                                                  f"{self._first_state_timeout_s} s: is sim_bridge running?")
                self._cond.wait(min(remaining, 0.1))

    def wait_for_state(self, timeout_s: float) -> bool:
        self._require("wait_for_state", "open", "active")
        latest = self._latest
        if not self._lockstep and latest is not None and latest.seq != self._read_seq:
            return True  # realtime, a newer tick is here (what _tick_ready says, without the lock)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._tick_ready():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
        return True

    def _read(self) -> tuple[int, list[float], list[float]]:
        with self._cond:
            msg = self._queue.popleft() if self._lockstep and self._queue else self._latest
            if self._lockstep and msg is not None:
                if msg.seq not in self._barriers:
                    self._service.count("sim_ticks_without_barrier")  # its LockstepTick was lost: names none
                self._barrier = self._barriers.pop(msg.seq, None)
        assert msg is not None  # open() or wait_for_state() saw a state
        self._current = msg
        self._read_seq = msg.seq
        return msg.stamp_ns, msg.q, msg.qd  # read() makes the arrays

    def epoch(self) -> int | None:
        msg = self._current
        return None if msg is None else msg.epoch

    def _brake(self) -> None:
        msg = self._current
        if msg is not None:
            self._publisher.put_packed(JOINT_TORQUE, msg.stamp_ns, msg.seq, _ZERO_TAU, True)

    def _write(self, tau: np.ndarray) -> np.ndarray:
        msg = self._current
        assert msg is not None
        self._publisher.put_packed(JOINT_TORQUE, msg.stamp_ns, msg.seq, tau, False)
        return tau
