"""The referee: watches one served ball and names how its episode ended.

A ball is **returned** when the racket touched it, it then crossed the net plane (y = 0) moving toward the
opponent, and its first bounce after that is on the opponent's court (table, y > 0). A return that touches
the net and still lands on the opponent's court counts, as in the ITTF laws. Every other ending has a name:

- ``bad_serve``: the launcher's ball did not bounce first on the robot's court (not the robot's fault);
- ``missed``: the racket never touched the ball;
- ``hit_arm``: the ball touched the arm (not the racket face) before any racket contact;
- ``double_hit``: the racket touched the ball twice before its next bounce;
- ``volley``: the racket touched the ball before it bounced on the robot's court;
- ``own_side``: after the hit its first bounce was on the robot's own court;
- ``net``: after the hit it hit the net and did not get over;
- ``out``: after the hit it crossed the net but its first bounce was off the table (or it never came down
  before the time limit).

The core is pure: it is fed the ball's state and the set of things it touches at each physics step, with
the simulation time, and reads no clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from interfaces.messages import Outcome

#: Geom names as the referee knows them (scene.xml names).
TABLE, NET, FLOOR, RACKET = "table_top", "net", "floor", "racket_face"

#: Two touches of the same geom closer than this in time are one contact that chattered [ns]
#: (a soft contact can lose and regain touch for a physics step in the middle of a bounce).
CONTACT_MERGE_NS = 5_000_000


@dataclass
class _Episode:
    ball_id: int
    start_ns: int
    served_bounce: bool = False  # the serve has bounced on the robot's court
    racket_contacts: list[int] = field(default_factory=list)  # start times of distinct racket contacts [ns]
    crossed_net: bool = False
    touched_net_after_hit: bool = False
    last_touch_ns: dict[str, int] = field(default_factory=dict)  # geom -> last step it was touched [ns]


class Referee:
    """Decides the outcome of each served ball from per-step contacts and ball states."""

    def __init__(self, timeout_ns: int = 4_000_000_000, arm_geoms: frozenset[str] = frozenset()) -> None:
        self._timeout_ns = timeout_ns
        self._arm_geoms = arm_geoms
        self._episode: _Episode | None = None

    @property
    def active(self) -> bool:
        return self._episode is not None

    def start(self, ball_id: int, stamp_ns: int) -> Outcome | None:
        """A new ball has left the launcher. An unfinished episode ends now, judged as at its time limit."""
        ended = None
        if self._episode is not None:
            ep = self._episode
            ended = self._end(ep, stamp_ns, "out" if ep.racket_contacts else "missed", None, "next serve")
        self._episode = _Episode(ball_id=ball_id, start_ns=stamp_ns)
        return ended

    def update(self, stamp_ns: int, p_WB: np.ndarray, v_WB: np.ndarray, touching: frozenset[str]) -> Outcome | None:
        """Feed one physics step: time [ns], ball position [m] and velocity [m/s] in W, geoms in contact.

        Returns the outcome when this step decides it, else None.
        """
        ep = self._episode
        if ep is None:
            return None
        new_contacts = frozenset(
            g for g in touching if stamp_ns - ep.last_touch_ns.get(g, -CONTACT_MERGE_NS - 1) > CONTACT_MERGE_NS
        )
        for g in touching:
            ep.last_touch_ns[g] = stamp_ns
        outcome = self._judge(ep, stamp_ns, p_WB, v_WB, new_contacts)
        if outcome is None and stamp_ns - ep.start_ns > self._timeout_ns:
            outcome = self._end(ep, stamp_ns, "out" if ep.racket_contacts else "missed", None, "time limit")
        if outcome is not None:
            self._episode = None
        return outcome

    def _judge(
        self, ep: _Episode, t: int, p: np.ndarray, v: np.ndarray, new: frozenset[str]
    ) -> Outcome | None:
        point = (float(p[0]), float(p[1]), float(p[2]))
        hit = bool(ep.racket_contacts)
        if RACKET in new:
            ep.racket_contacts.append(t)
            if not ep.served_bounce:
                return self._end(ep, t, "volley", point)
            if len(ep.racket_contacts) > 1:
                return self._end(ep, t, "double_hit", point)
        if new & self._arm_geoms and not hit:
            return self._end(ep, t, "hit_arm", point)
        if not ep.served_bounce:
            return self._judge_serve(ep, t, p, new, point)
        if not hit:
            if FLOOR in new or TABLE in new:
                return self._end(ep, t, "missed", point)
            return None
        # After the hit: watch the net plane and the first bounce.
        if NET in new:
            ep.touched_net_after_hit = True
        if not ep.crossed_net and p[1] > 0.0 and v[1] > 0.0:
            ep.crossed_net = True
        if TABLE in new:
            if p[1] > 0.0 and ep.crossed_net:
                return self._end(ep, t, "returned", point, "over the net" if not ep.touched_net_after_hit else "let")
            if p[1] <= 0.0:
                return self._end(ep, t, "net" if ep.touched_net_after_hit else "own_side", point)
        if FLOOR in new:
            if ep.crossed_net:
                return self._end(ep, t, "out", point)
            return self._end(ep, t, "net" if ep.touched_net_after_hit else "out", point)
        return None

    def _judge_serve(self, ep: _Episode, t: int, p: np.ndarray, new: frozenset[str], point) -> Outcome | None:
        if TABLE in new:
            if p[1] < 0.0:
                ep.served_bounce = True
                return None
            return self._end(ep, t, "bad_serve", point, "first bounce on the launcher's side")
        if NET in new or FLOOR in new:
            return self._end(ep, t, "bad_serve", point, f"serve touched the {'net' if NET in new else 'floor'}")
        return None

    def _end(self, ep: _Episode, t: int, outcome: str, point, detail: str = "") -> Outcome:
        first_contact = ep.racket_contacts[0] if ep.racket_contacts else None
        return Outcome(stamp_ns=t, ball_id=ep.ball_id, outcome=outcome, p_WL=point, contact_time_ns=first_contact,
                       detail=detail)
