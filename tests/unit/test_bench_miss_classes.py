"""`tt bench`'s miss classes, reach ceiling and per-ball serve figures, from synthetic records with known
answers (tt/report.py miss_class, miss_summary, the report; tt/inprocess.py BallRecord.note_status)."""

import json

import numpy as np
import pytest

from interfaces.messages import Outcome, PlannerStatus
from sim_bridge.node import TruthBatcher
from tt.bench import Collector, lost_lines, miss_line
from tt.inprocess import PLANNER_LOG_LEN, BallRecord
from tt.report import miss_class, miss_summary, planner_reason, reason_kind, spin_kind, summarize, write_results

MS = 1_000_000
REACHABLE = {"bounced": True, "reach": True, "ik": True, "end": "past y -2.4", "candidates": 70,
             "closest_m": 0.84, "first_bounce_W": [0.45, -1.01], "hittable_y": None}
UNREACHABLE = {"bounced": True, "reach": False, "ik": False, "end": "second bounce", "candidates": 117,
               "closest_m": 1.59, "first_bounce_W": [0.01, -0.31], "hittable_y": None}


def ball(ball_id: int, outcome: str, reach: dict | None = REACHABLE, log=(), detail: str = "") -> BallRecord:
    """A ball served at 6 m/s toward the robot with 50 rad/s of topspin, its outcome and the planner's log."""
    rec = BallRecord(ball_id, {"p_WB": [0.0, 1.6, 0.3], "v_WB": [0.0, -6.0, 0.0], "w_WB": [50.0, 0.0, 0.0]},
                     None, outcome=outcome, detail=detail, reach=reach)
    for k, (stage, reason) in enumerate(log):
        rec.note_status(k * 17 * MS, stage, reason)
    return rec


PLANNED = (("awaiting", "no hitting point predicted"), ("preparation", "350 ms to the hitting point"),
           ("hitting", "390 ms to the hitting point (< t_e = 400 ms): plan the hit; hit planned at y = -1.85 m"))
TOO_LATE = (("awaiting", "no hitting point predicted"),
            ("preparation", "no feasible hit: y=-1.85: IK: no posture within 2 mm"),
            ("awaiting", "too late to hit: 110 ms to the hitting point"),
            ("awaiting", "ball already played"), ("awaiting", "ball lost"))


def test_each_class_from_ground_truth_and_the_planner_log():
    assert miss_class(ball(1, "returned", log=PLANNED, detail="over the net")) == ("returned", "over the net")
    out = ball(1, "out", log=PLANNED)
    out.landing_W = [0.9, 1.2, 0.02]
    assert miss_class(out) == ("out", "first bounce at (+0.90, +1.20) m")
    cls, detail = miss_class(ball(2, "missed", UNREACHABLE, log=TOO_LATE))
    assert cls == "unreachable" and "1.59 m" in detail and "second bounce" in detail  # never reachable: not the planner
    cls, detail = miss_class(ball(3, "missed", log=TOO_LATE))
    assert (cls, detail) == ("no_plan", "too late to hit: 110 ms to the hitting point")  # not "ball already played"
    assert miss_class(ball(4, "missed", log=PLANNED)) == ("racket_missed", "missed")
    assert miss_class(ball(5, "hit_arm", log=PLANNED))[0] == "racket_missed"  # the arm, not the racket, touched it
    aborted = PLANNED + (("awaiting", "ball lost while hitting (260 ms): aborting, back to awaiting"),
                         ("awaiting", "ball lost"))
    assert miss_class(ball(5, "missed", log=aborted)) == (
        "racket_missed", "missed; the planner then: ball lost while hitting (260 ms): aborting, back to awaiting")
    finished = PLANNED + (("finishing", "hit time passed: finishing"),
                          ("awaiting", "stroke finished: back to the awaiting posture"), ("awaiting", "ball lost"))
    assert miss_class(ball(5, "missed", log=finished)) == ("racket_missed", "missed")
    assert miss_class(ball(6, "hit_arm", log=TOO_LATE))[0] == "no_plan"
    for outcome in ("net", "out", "own_side", "double_hit", "volley"):  # the racket touched it: the referee's class
        assert miss_class(ball(7, outcome, UNREACHABLE, log=PLANNED))[0] == outcome
    assert miss_class(ball(8, "missed", None, log=TOO_LATE))[0] == "unclassified"  # no reach levels: no guess
    # planned: the planner's own checks found a hit, whatever the middle-target test says
    assert miss_class(ball(8, "missed", UNREACHABLE, log=PLANNED)) == (
        "racket_missed", "missed (classed unreachable from ground truth)")
    no_status = ball(9, "missed")
    assert miss_class(no_status) == ("no_plan", "no planner status while in play")
    cls, detail = miss_class(ball(10, "missed", {**UNREACHABLE, "reach": True}))
    assert cls == "unreachable" and "no hit for the middle target" in detail


def test_the_planner_reason_and_its_kind():
    assert reason_kind("too late to hit: 110 ms to the hitting point") == "too late"
    assert reason_kind("no feasible hit: y=-1.85: IK: no posture; y=-1.95: too late (80 ms)") == "IK"  # the first
    assert reason_kind("no feasible hit: y=-1.85: goal: no convergence") == "goal"
    assert reason_kind("something new 12 ms") == "something new # ms"
    assert planner_reason(ball(1, "missed", log=(("awaiting", "no ball"),))) == "no ball"  # only the aftermath
    lost = (("preparation", "350 ms to the hitting point"), ("awaiting", "ball lost: back to awaiting"),
            ("awaiting", "no ball"))
    assert planner_reason(ball(1, "missed", log=lost)) == "ball lost: back to awaiting"  # lost before it was given up
    assert reason_kind(planner_reason(ball(1, "missed", log=lost))) == "ball lost"


def test_the_planner_log_keeps_runs_that_differ_in_numbers_once_and_is_bounded():
    rec = BallRecord(1, {}, None)
    for k in range(30):
        rec.note_status(k * MS, "preparation", f"{500 - k} ms to the hitting point")
    rec.note_status(31 * MS, "hitting", "hit planned at y = -1.85 m")
    rec.note_status(32 * MS, "hitting", "hitting")
    assert rec.planner_log == [(29 * MS, "preparation", "471 ms to the hitting point"),
                               (31 * MS, "hitting", "hit planned at y = -1.85 m"), (32 * MS, "hitting", "hitting")]
    assert rec.hit_planned_ns == 31 * MS
    for k in range(3 * PLANNER_LOG_LEN):
        rec.note_status((40 + k) * MS, "hitting" if k % 2 else "finishing", "x")
    assert len(rec.planner_log) == PLANNER_LOG_LEN and rec.planner_log[-1][0] == (39 + 3 * PLANNER_LOG_LEN) * MS


def test_spin_kind_relative_to_the_flight():
    v = [0.0, -6.0, 0.0]  # toward the robot: topspin turns the ball's top toward -y, w along +x (w x v down)
    assert spin_kind(v, [50.0, 0.0, 0.0]) == "topspin"
    assert spin_kind(v, [-50.0, 0.0, 0.0]) == "backspin"
    assert spin_kind(v, [5.0, 0.0, 40.0]) == "sidespin"
    assert spin_kind(v, [0.0, 30.0, 0.0]) == "gyro"
    assert spin_kind(v, [1.0, 1.0, 1.0]) == "none"


def sample_run() -> list[BallRecord]:
    return [ball(1, "returned", log=PLANNED), ball(2, "returned", UNREACHABLE, log=PLANNED),
            ball(3, "missed", UNREACHABLE), ball(4, "missed", log=TOO_LATE), ball(5, "missed", log=PLANNED),
            ball(6, "net", log=PLANNED), ball(7, "bad_serve", None)]


def test_the_summary_counts_classes_the_ceiling_and_the_return_rate_among_reachable_balls():
    s = miss_summary(sample_run())
    assert s["miss_classes"] == {"returned": 2, "unreachable": 1, "no_plan": 1, "racket_missed": 1, "net": 1}
    assert s["reach_ceiling"]["reachable"] == 4 and s["reach_ceiling"]["balls"] == 6  # the bad serve not counted
    assert s["reach_ceiling"]["rate"] == pytest.approx(4 / 6)
    rr = s["return_rate_reachable"]
    assert (rr["returned"], rr["reachable"]) == (1, 4) and rr["wilson95"][0] < 0.25 < rr["wilson95"][1]
    assert s["returned_unreachable"] == 1  # a return of a ball classed unreachable is shown, not hidden
    assert s["no_plan_reasons"] == {"too late": 1}
    assert s["serve_speed_mps"]["median"] == pytest.approx(6.0) and s["serve_spin_radps"]["median"] == pytest.approx(50)
    assert s["spin_kinds"] == {"topspin": 6}


def test_the_report_shows_the_ceiling_the_classes_and_each_balls_speed_and_spin(tmp_path):
    records = sample_run()
    meta = {"reach": {"definition": "reachable = the ik level", "serves": 6, "cpu_s": 0.06}}
    summary = summarize(records, meta)
    write_results(tmp_path, records, summary)
    md = (tmp_path / "report.md").read_text()
    assert "**reach ceiling 66.7 %** (4/6 balls reachable" in md
    assert "**return rate among reachable balls 25.0 %** (1/4)" in md
    assert "| no_plan | 1 |" in md and "Definition: reachable = the ik level." in md
    assert "| 4 | no_plan | missed | 6.00 | 50 | topspin | yes | yes | no | too late to hit: 110 ms" in md
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["summary"]["reach_ceiling"]["reachable"] == 4 and data["summary"]["reach_ceiling"]["cpu_s"] == 0.06
    assert "reach" not in data["summary"]  # the reach meta lives in reach_ceiling only
    row = next(b for b in data["balls"] if b["ball_id"] == 4)
    assert row["miss_class"] == "no_plan" and row["speed_mps"] == pytest.approx(6.0)
    assert row["spin_radps"] == pytest.approx(50.0) and row["spin_kind"] == "topspin" and row["reach"]["ik"]


def test_the_multi_process_listener_keeps_the_planners_statuses_of_the_ball_in_play():
    """`tt bench` over Zenoh hears PlannerStatus on tt/planner/status: its stage and reason go to the ball in
    play, none to a decided one (Collector's callbacks, given decoded messages)."""
    def status(t_ms: int, stage: str, reason: str) -> PlannerStatus:
        return PlannerStatus(stamp_ns=t_ms * MS, obs_seq=t_ms, stage=stage, track_id=1, p_WH=None, hit_time_ns=None,
                             goal_bounce_xy_W=None, goal_net_z_W=None, trajectory_seq=None, reason=reason)

    c = Collector()
    (serve,) = TruthBatcher(2 * MS).add(2 * MS, 1, np.array([0.0, 1.6, 0.3]), np.array([0.0, -6.0, 0.0]),
                                        np.array([50.0, 0.0, 0.0]), True)  # a serve's first tick, in a batch alone
    c._on_truth_batch(serve)
    c._on_status(status(20, "preparation", "350 ms to the hitting point"), 0)
    c._on_status(status(40, "awaiting", "too late to hit: 110 ms to the hitting point"), 0)
    c._on_outcome(Outcome(stamp_ns=900 * MS, ball_id=1, outcome="missed", p_WL=None, contact_time_ns=None,
                          detail="never touched"), 0)
    c._on_status(status(950, "hitting", "after the outcome"), 0)
    rec = c.records[1]
    assert [r for _, _, r in rec.planner_log] == ["350 ms to the hitting point",
                                                  "too late to hit: 110 ms to the hitting point"]
    assert rec.hit_planned_ns is None and rec.serve_W["w_WB"] == [50.0, 0.0, 0.0]
    rec.reach = REACHABLE
    assert miss_class(rec) == ("no_plan", "too late to hit: 110 ms to the hitting point")


def test_the_end_of_run_print_lists_each_lost_ball_and_the_ceiling():
    lines = lost_lines(sample_run())
    assert lines[0] == "lost balls:" and len(lines) == 1 + 4  # balls 3-6: not the returns, not the bad serve
    assert "ball    4 no_plan       |v|  6.0 m/s |w|  50.0 rad/s topspin   too late to hit" in lines[2]
    text = miss_line(summarize(sample_run(), {"reach": {"serves": 6, "cpu_s": 0.1}}))
    assert text.startswith("reach ceiling 66.7 % (4/6 reachable from ground truth); return rate among reachable "
                           "25.0 % (1/4) (reach levels: 0.1 s of CPU for 6 serves)")
    assert "no_plan, the planner's last reason: {'too late': 1}" in text
