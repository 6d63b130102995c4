"""Every outcome class of the referee, from scripted ball trajectories (no physics)."""

import numpy as np
import pytest

from interfaces.messages import OUTCOMES
from sim_bridge.referee import FLOOR, NET, RACKET, TABLE, Referee

MS = 1_000_000  # [ns]


def run(script: list[tuple[float, float, float, float, set[str]]]):
    """Feed (t [ms], y [m], vy [m/s], z [m], contacts) steps; x = 0.3. Returns the outcome."""
    ref = Referee(timeout_ns=3000 * MS, arm_geoms=frozenset({"wam_forearm"}))
    ref.start(ball_id=7, stamp_ns=0)
    for t, y, vy, z, contacts in script:
        out = ref.update(int(t * MS), np.array([0.3, y, z]), np.array([0.0, vy, 0.0]), frozenset(contacts))
        if out is not None:
            return out
    return None


SERVE = [(0, 1.6, -5, 0.3, set()), (200, 0.5, -5, 0.3, set()), (300, -0.3, -5, 0.02, {TABLE}),
         (302, -0.31, -5, 0.02, {TABLE}), (310, -0.35, -5, 0.05, set()), (500, -1.8, -5, 0.2, set())]
HIT = [(520, -1.9, -5, 0.2, {RACKET}), (522, -1.9, 6, 0.2, {RACKET}), (530, -1.8, 6, 0.25, set())]


def test_returned_with_landing_point_and_contact_time():
    out = run(SERVE + HIT + [(700, -0.1, 6, 0.3, set()), (750, 0.2, 6, 0.25, set()),
                             (900, 0.9, 6, 0.02, {TABLE})])
    assert out.outcome == "returned"
    assert out.ball_id == 7
    assert out.p_WL == pytest.approx((0.3, 0.9, 0.02))
    assert out.contact_time_ns == 520 * MS


def test_net_touch_that_still_lands_over_is_returned():
    out = run(SERVE + HIT + [(700, -0.01, 6, 0.17, {NET}), (750, 0.2, 4, 0.2, set()),
                             (900, 0.6, 4, 0.02, {TABLE})])
    assert out.outcome == "returned"
    assert out.detail == "let"


def test_missed_when_the_racket_never_touches():
    out = run(SERVE + [(700, -2.6, -5, -0.74, {FLOOR})])
    assert out.outcome == "missed"
    assert out.contact_time_ns is None


def test_missed_on_a_second_bounce_on_the_robot_side():
    out = run(SERVE + [(600, -0.9, -5, 0.02, {TABLE})])
    assert out.outcome == "missed"


def test_net_when_the_return_falls_back():
    out = run(SERVE + HIT + [(700, -0.01, 6, 0.1, {NET}), (720, -0.05, -1, 0.05, set()),
                             (800, -0.1, -1, 0.02, {TABLE})])
    assert out.outcome == "net"


def test_out_when_the_return_lands_beyond_the_table():
    out = run(SERVE + HIT + [(700, 0.2, 6, 0.3, set()), (1100, 2.0, 6, -0.74, {FLOOR})])
    assert out.outcome == "out"
    assert out.p_WL[1] == pytest.approx(2.0)


def test_out_when_the_return_never_reaches_the_net_but_the_floor():
    out = run(SERVE + HIT + [(700, -1.5, -1, -0.74, {FLOOR})])
    assert out.outcome == "out"


def test_own_side():
    out = run(SERVE + HIT + [(650, -0.8, 5, 0.02, {TABLE})])
    assert out.outcome == "own_side"


def test_double_hit():
    out = run(SERVE + HIT + [(560, -1.7, 6, 0.3, {RACKET})])
    assert out.outcome == "double_hit"


def test_chattering_racket_contact_is_one_hit():
    out = run(SERVE + HIT + [(523, -1.89, 6, 0.2, {RACKET}), (700, 0.2, 6, 0.3, set()),
                             (900, 0.9, 6, 0.02, {TABLE})])
    assert out.outcome == "returned"


def test_hit_arm():
    out = run(SERVE + [(520, -1.9, -5, 0.2, {"wam_forearm"})])
    assert out.outcome == "hit_arm"


def test_volley_before_the_bounce():
    out = run(SERVE[:2] + [(250, -0.2, -5, 0.3, {RACKET})])
    assert out.outcome == "volley"


@pytest.mark.parametrize("contact,y", [(TABLE, 0.8), (NET, 0.0), (FLOOR, 1.0)])
def test_bad_serve(contact, y):
    out = run([(0, 1.6, -5, 0.3, set()), (100, y, -5, 0.02, {contact})])
    assert out.outcome == "bad_serve"


def test_time_limit_ends_an_undecided_ball():
    out = run(SERVE + [(3100, -1.0, 0, 2.0, set())])
    assert out.outcome == "missed"
    assert out.detail == "time limit"


def test_every_class_is_covered_by_a_test_above():
    covered = {"returned", "missed", "net", "out", "own_side", "double_hit", "hit_arm", "volley", "bad_serve"}
    assert covered == set(OUTCOMES)


def test_a_new_serve_ends_an_undecided_ball():
    ref = Referee()
    ref.start(ball_id=1, stamp_ns=0)
    assert ref.update(10 * MS, np.array([0.3, 1.0, 0.5]), np.zeros(3), frozenset()) is None
    ended = ref.start(ball_id=2, stamp_ns=20 * MS)
    assert (ended.ball_id, ended.outcome, ended.detail) == (1, "missed", "next serve")
    assert ref.start(ball_id=3, stamp_ns=30 * MS).ball_id == 2
