"""The lockstep protocol: the one statement of its barrier and step order, used by sim_bridge's node, the
planner's node and the in-process harness (tt/inprocess.py), so that all of them run the same steps and a
seed gives the same outcome for every ball in both (docs/architecture.md, "Lockstep").

Control tick k at sim time t_k = k * CONTROL_PERIOD_NS, in this order:

1. Frame sets due: every frame set captured at t_f with t_f + decision latency <= t_k has been seen by
   vision and answered by the planner (its PlannerStatus, or in-process its outputs) before tick k goes
   out. The planner planned it from the driver's state of the last tick at or before t_f
   (`state_at_or_before`). `FrameBarrier` keeps the frame sets not yet due and, from the planner's
   answers, the newest trajectory seq they name.
2. Tick k goes out: the arm's state at t_k, and (over the bus) a LockstepTick naming that trajectory seq;
   the driver answers tick k only once it holds that trajectory.
3. The world steps one control period with the driver's answer to tick k - torque_delay_ticks
   (`answered_tick`; the brakes before the first answer), and the frame sets captured during the step
   join the barrier.

Pure: no Zenoh, no threads, no clock reads. The nodes add the waiting (with timeouts) around it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import Generic, Protocol, TypeVar

from interfaces.messages import CONTROL_PERIOD_NS

Item = TypeVar("Item")


class FrameBarrier(Generic[Item]):
    """Frame sets captured and not yet due, and the trajectory seq the planner's answers name.

    An item is whatever the user keeps per frame set (sim_bridge: its seq; the in-process harness: the
    snapshot itself), in capture order.
    """

    def __init__(self, decision_latency_ns: int) -> None:
        if decision_latency_ns < 0:
            raise ValueError(f"decision latency must not be negative, got {decision_latency_ns} ns")
        self.decision_latency_ns = decision_latency_ns
        self._waiting: deque[tuple[Item, int]] = deque()  # (item, t_f [ns])
        self._answers: deque[tuple[int, int | None]] = deque()  # (frame seq, trajectory seq or None)
        self.required_trajectory_seq: int | None = None
        """The newest trajectory seq named by the answers to the frame sets that are due."""

    def captured(self, item: Item, t_f_ns: int) -> None:
        """A frame set captured at t_f (in capture order)."""
        self._waiting.append((item, t_f_ns))

    def due(self, t_k_ns: int) -> list[Item]:
        """The frame sets that must be answered before tick t_k goes out (not removed)."""
        return [item for item, t_f in self._waiting if t_f + self.decision_latency_ns <= t_k_ns]

    def take_due(self, t_k_ns: int) -> list[Item]:
        """The frame sets due at t_k, removed from the barrier (once they are answered or handled)."""
        out = []
        while self._waiting and self._waiting[0][1] + self.decision_latency_ns <= t_k_ns:
            out.append(self._waiting.popleft()[0])
        return out

    def answered(self, frame_seq: int, trajectory_seq: int | None) -> None:
        """The planner answered frame set `frame_seq`; `trajectory_seq` is the newest trajectory it had sent."""
        self._answers.append((frame_seq, trajectory_seq))

    def forget_trajectories(self) -> None:
        """A restarted planner numbers its trajectories anew: none it acknowledged before is required now,
        and answers it gave but that were not taken in yet are dropped."""
        self._answers.clear()
        self.required_trajectory_seq = None

    def settle(self, up_to_frame_seq: int) -> int | None:
        """Take in the answers to frame sets <= up_to_frame_seq; returns `required_trajectory_seq`."""
        while self._answers and self._answers[0][0] <= up_to_frame_seq:
            _, seq = self._answers.popleft()
            if seq is not None:
                self.required_trajectory_seq = seq
        return self.required_trajectory_seq


def answered_tick(k: int, torque_delay_ticks: int) -> int | None:
    """The tick whose answer tick k applies, or None before the first answer (the arm's brakes hold)."""
    answered = k - torque_delay_ticks
    return answered if answered >= 0 else None


def check_latencies(planner_latency_ns: int, decision_latency_ns: int) -> None:
    """A plan must never act before its frame's decision time: the planner's latency exceeds the
    world's decision latency (by at least a tick, so that the tick it starts at has been answered)."""
    if planner_latency_ns <= decision_latency_ns:
        raise ValueError(f"planner.latency_ns {planner_latency_ns} must exceed sim_bridge's decision latency "
                         f"{decision_latency_ns} ns")


class Stamped(Protocol):
    stamp_ns: int


S = TypeVar("S", bound=Stamped)


def state_at_or_before(states: Iterable[S], t_f_ns: int) -> S | None:
    """The state of the last control tick at or before t_f, or None when that tick has not arrived yet
    (no state at or after it): the planner plans a frame set from exactly this state in lockstep."""
    tick_ns = t_f_ns - t_f_ns % CONTROL_PERIOD_NS
    best: S | None = None
    newest = -1
    for s in states:
        newest = max(newest, s.stamp_ns)
        if s.stamp_ns <= tick_ns and (best is None or s.stamp_ns > best.stamp_ns):
            best = s
    return best if newest >= tick_ns else None
