"""When the world serves by itself: the first ball at `first_ns`, then one every `period_ns`, at most
`balls` (0: no limit), launcher draws or the states of a serve file in order. The sim_bridge node and
the in-process harness both serve by this schedule, so their runs line up ball for ball."""

from __future__ import annotations

from dataclasses import dataclass

from sim_bridge.launcher import BallState


@dataclass(frozen=True)
class Serve:
    state: BallState | None  #: None: a launcher draw


class ServeSchedule:
    def __init__(self, period_ns: int, first_ns: int = 500_000_000, balls: int = 0,
                 states: list[BallState] | None = None) -> None:
        if period_ns < 0 or first_ns < 0 or balls < 0:
            raise ValueError("serve schedule: period, first serve time and ball count must not be negative")
        self.period_ns = period_ns
        self._first_ns = first_ns
        self._next_ns = first_ns
        self._states = states or []
        self.limit = balls or len(self._states)
        self.served = 0

    @property
    def finished(self) -> bool:
        return self.period_ns == 0 or (self.limit > 0 and self.served >= self.limit)

    def delay_first(self, t_ns: int) -> None:
        """Before the first serve: let it come `first_ns` after t_ns [ns] instead (sim_bridge in realtime,
        while the rest of the stack is not answering yet: a ball served then is lost to a startup)."""
        if self.served == 0:
            self._next_ns = t_ns + self._first_ns

    def due(self, t_ns: int) -> Serve | None:
        """The serve to make at sim time t_ns [ns], if one is due."""
        if self.finished or t_ns < self._next_ns:
            return None
        state = self._states[self.served % len(self._states)] if self._states else None
        self.served += 1
        self._next_ns += self.period_ns
        return Serve(state)
