"""tt view: a small MCAP recording in the bus's format becomes an .rrd with the scene, the ball, the planner's
plan, the outcomes and the arm, thinned as documented; without rerun it says which package to install."""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer
from rerun.chunk import RrdReader

from interfaces import keys
from interfaces.codec import Message, encode
from interfaces.messages import ArmState, BallObservation, BallTruth, Outcome, PlannerStatus, WamState
from tt import view

TICK_NS = 2_000_000  # [ns], 500 Hz
TICKS = 50  # 0.1 s of sim time
Q0 = np.array([0.8, -0.3, 0.1, 1.6, -1.4, 0.0, 0.2])  # [rad]


def q_at(k: int) -> np.ndarray:
    """A posture that changes every tick, so that a series shows which ticks were kept."""
    return Q0 + 0.001 * k


def write_mcap(path: Path, messages: list[tuple[str, Message | bytes]]) -> None:
    """The recording format: one channel per key, msgpack payloads, publish_time = stamp_ns."""
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        channels: dict[str, int] = {}
        for i, (key, msg) in enumerate(messages):
            if key not in channels:
                channels[key] = writer.register_channel(key, "msgpack", 0)
            data, stamp_ns = (msg, 0) if isinstance(msg, bytes) else (encode(msg), msg.stamp_ns)
            writer.add_message(channels[key], log_time=1_000_000 + i, data=data, publish_time=stamp_ns, sequence=i)
        writer.finish()


def recording() -> list[tuple[str, Message | bytes]]:
    """0.1 s: arm, driver and ball every tick (the ball decided at tick 40), vision and planner at 60 Hz."""
    out: list[tuple[str, Message | bytes]] = []
    for k in range(TICKS):
        t = k * TICK_NS
        q = q_at(k)
        out.append((keys.SIM_WAM_STATE, ArmState(stamp_ns=t, seq=k, q=q, qd=np.zeros(7), tau_applied=np.zeros(7))))
        out.append((keys.WAM_STATE, WamState(stamp_ns=t, q=q, qd=np.zeros(7), tau=np.zeros(7), q_desired=q + 0.01,
                                             tracking_error=np.full(7, 0.01))))
        out.append((keys.SIM_BALL_TRUTH, BallTruth(stamp_ns=t, ball_id=1, p_WB=np.array([0.2, 1.0 - 0.05 * k, 0.3]),
                                                   v_WB=np.array([0.0, -5.0, 0.0]), w_WB=np.zeros(3),
                                                   in_play=k < 40)))
    seen = [True, True, False, True, False, False]
    planned = [True, True, True, False, False, False]
    for i in range(6):
        t = i * 16_000_000
        p = np.array([0.2, 1.0 - 0.4 * i, 0.3]) if seen[i] else None
        out.append((keys.VISION_BALL, BallObservation(stamp_ns=t, seq=i, p_WB=p, n_cameras=2 if seen[i] else 0,
                                                      residuals_px={"cam_left": 0.3, "cam_right": 0.4}
                                                      if seen[i] else {})))
        out.append((keys.PLANNER_STATUS, PlannerStatus(
            stamp_ns=t, obs_seq=i, stage="hitting" if planned[i] else "finishing", track_id=1,
            p_WH=np.array([0.3, -1.9, 0.1]) if planned[i] else None,
            hit_time_ns=t + 300_000_000 if planned[i] else None,
            goal_bounce_xy_W=np.array([0.1, 0.9]) if planned[i] else None, goal_net_z_W=0.2 if planned[i] else None,
            trajectory_seq=1, reason="test")))
    out.append((keys.SIM_OUTCOME, Outcome(stamp_ns=80_000_000, ball_id=1, outcome="returned",
                                          p_WL=np.array([0.1, 0.9, 0.02]), contact_time_ns=60_000_000,
                                          detail="over the net")))
    out.append((keys.SIM_BALL_TRUTH, b"not msgpack"))  # recorded as received; must be counted, not fatal
    out.append((keys.CLOCK, encode(ArmState(stamp_ns=0, seq=0, q=Q0, qd=np.zeros(7), tau_applied=np.zeros(7)))))
    return out


def rows_by_entity(path: Path) -> tuple[dict[str, int], set[str]]:
    """Rows on the sim_time timeline per entity path, and the entities with static data."""
    rows: dict[str, int] = defaultdict(int)
    static: set[str] = set()
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            assert view.TIMELINE in chunk.timeline_names, chunk.entity_path
            rows[chunk.entity_path] += chunk.num_rows
    return dict(rows), static


def scalars(path: Path, entity: str) -> list[float]:
    values: list[tuple[int, float]] = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            times = batch.column(view.TIMELINE).cast("int64").to_pylist()
            data = batch.column("Scalars:scalars").to_pylist()
            values += [(t, v[0]) for t, v in zip(times, data, strict=True)]
    return [v for _, v in sorted(values)]


@pytest.fixture(scope="module")
def converted(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    folder = tmp_path_factory.mktemp("view")
    mcap_path, rrd_path = folder / "run.mcap", folder / "run.rrd"
    write_mcap(mcap_path, recording())
    return rrd_path, view.main([str(mcap_path), "--out", str(rrd_path)])


def test_the_rrd_holds_the_scene_the_ball_the_plan_the_outcome_and_the_arm(converted):
    rrd_path, code = converted
    assert code == 0 and rrd_path.stat().st_size > 0
    rows, static = rows_by_entity(rrd_path)
    # the scene from the MJCF, static
    for entity in ("/world/scene/table/table_top", "/world/scene/table/net", "/world/scene/world/floor",
                   "/world/arm/racket_body/racket_face", "/world/arm/wam_link3/wam_upper_arm"):
        assert entity in static, entity
    # 500 Hz thinned to 100 Hz: ticks 0, 5, ..., 45 of the 50
    kept = TICKS // 5
    for body in ("wam_base", "wam_link1", "wam_link4", "wam_link7", "racket_body"):
        assert rows[f"/world/arm/{body}"] == kept, body
    assert rows["/world/arm/racket"] == rows["/world/arm/skeleton"] == kept
    for j in range(1, 8):
        assert rows[f"/joints/j{j}/q"] == kept and rows[f"/joints/j{j}/q_desired"] == kept
    np.testing.assert_allclose(scalars(rrd_path, "/joints/j4/q"), [q_at(k)[3] for k in range(0, TICKS, 5)])
    np.testing.assert_allclose(scalars(rrd_path, "/joints/j4/q_desired"),
                               [q_at(k)[3] + 0.01 for k in range(0, TICKS, 5)])
    # the ball in play at ticks 0..35 (8 kept), then cleared once when the referee has decided
    assert rows["/world/ball/trail"] == 8
    assert rows["/world/ball/truth"] == 8 + 1
    # vision: seen, seen, clear, seen, clear (the last "not seen" changes nothing)
    assert rows["/world/ball/estimate"] == 5
    # the planner: three plans, then one clear; a log line per stage change
    assert rows["/world/planner/hitting_point"] == 4
    assert rows["/world/planner/goal_bounce"] == 4
    assert rows["/log/planner"] == 2
    assert rows["/log/outcome"] == 1 and rows["/world/outcome/landing"] == 1
    assert not any(entity.startswith("/clock") for entity in rows)


def test_rate_zero_keeps_every_tick(tmp_path):
    mcap_path, rrd_path = tmp_path / "run.mcap", tmp_path / "all.rrd"
    write_mcap(mcap_path, recording())
    summary = view.convert(mcap_path, rrd_path, rate_hz=0, progress=None)
    assert summary.kept[keys.SIM_WAM_STATE] == TICKS and summary.kept[keys.SIM_BALL_TRUTH] == TICKS
    assert summary.undecodable == 1 and not summary.thinned
    assert summary.t_first_ns == 0 and summary.t_last_ns == (TICKS - 1) * TICK_NS
    rows, _ = rows_by_entity(rrd_path)
    assert rows["/world/arm/wam_link4"] == TICKS and rows["/joints/j1/q"] == TICKS


def test_without_rerun_it_names_the_package_to_install(tmp_path, monkeypatch, capsys):
    recording_path = tmp_path / "run.mcap"
    write_mcap(recording_path, recording()[:3])
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now raises ImportError
    assert view.main([str(recording_path)]) == 2
    err = capsys.readouterr().err
    assert "rerun-sdk" in err and "pip install -e '.[viewer]'" in err
    assert not (tmp_path / "run.rrd").exists()


def test_a_missing_recording_is_an_error_not_a_traceback(tmp_path, capsys):
    assert view.main([str(tmp_path / "nothing.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err
