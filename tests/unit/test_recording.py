"""The recorder of `tt up` (payloads in, JSON lines out, bad input counted) and the video rendered from a
recording (frame count, the ball visibly moving)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from interfaces import keys
from interfaces.codec import encode
from interfaces.messages import ArmState, BallTruth, Outcome
from sim_bridge.world import Q_COMFORT, WorldConfig
from tt.recording import Recorder, RecordingConfig, load_recording, render_video

TICK_NS = 2_000_000


def arm(k: int, q: tuple[float, ...] = Q_COMFORT) -> bytes:
    return encode(ArmState(stamp_ns=k * TICK_NS, seq=k, q=np.array(q), qd=np.zeros(7), tau_applied=np.zeros(7)))


def ball(k: int, p_WB: tuple[float, float, float]) -> bytes:
    return encode(BallTruth(stamp_ns=k * TICK_NS, ball_id=1, p_WB=np.array(p_WB), v_WB=np.zeros(3),
                            w_WB=np.zeros(3), in_play=True))


def lines(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_recorder_thins_keeps_the_window_and_counts_malformed_payloads(tmp_path):
    path = tmp_path / "rec" / "recording.jsonl"
    rec = Recorder(path, RecordingConfig(duration_s=0.1, keep_every=4), header={"config": "test"})
    z7 = np.zeros(7)
    bad_arm = encode(ArmState(stamp_ns=0, seq=0, q=z7, qd=z7, tau_applied=z7))[:-3]  # truncated
    rec.on_payload(keys.SIM_WAM_STATE, bad_arm)  # dropped; the next payload is decoded in its place
    rec.on_payload(keys.SIM_WAM_STATE, b"\x00not msgpack")
    rec.on_payload(keys.SIM_BALL_TRUTH, arm(0))  # an ArmState on the ball key: wrong type
    rec.on_payload("tt/sim/something/else", arm(0))
    for k in range(100):  # 0.2 s of ticks, twice the window
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
        rec.on_payload(keys.SIM_BALL_TRUTH, ball(k, (0.0, -1.0 + 0.01 * k, 0.3)))
        if k == 30:
            rec.on_payload(keys.SIM_OUTCOME, encode(Outcome(stamp_ns=k * TICK_NS, ball_id=1, outcome="missed",
                                                            p_WL=None, contact_time_ns=None, detail="test")))
            rec.on_payload(keys.SIM_OUTCOME, b"\x93\x01\x02\x03")
        if k == 60:
            assert rec.done
    counters = rec.close()
    assert rec.close() == counters  # closing twice is harmless
    rec.on_payload(keys.SIM_WAM_STATE, arm(0))  # after close: ignored, no error

    records = lines(path)
    assert records[0]["kind"] == "header" and records[0]["config"] == "test" and records[0]["keep_every"] == 4
    assert records[-1] == {"kind": "summary", "counters": counters}
    arms = [r for r in records if r["kind"] == "arm"]
    balls = [r for r in records if r["kind"] == "ball"]
    outcomes = [r for r in records if r["kind"] == "outcome"]
    assert [r["seq"] for r in arms] == list(range(0, 50, 4))  # every 4th tick of the first 0.1 s
    assert all(r["t_ns"] < 100_000_000 for r in arms + balls)
    assert arms[1]["q"] == pytest.approx(Q_COMFORT)
    assert [r["t_ns"] for r in balls] == [r["t_ns"] for r in arms]
    assert balls[2]["p_WB"] == pytest.approx([0.0, -0.92, 0.3])
    assert outcomes == [{"kind": "outcome", "t_ns": 30 * TICK_NS, "ball_id": 1, "outcome": "missed", "p_WL": None,
                         "contact_time_ns": None, "detail": "test"}]
    assert counters["malformed"] == 4
    assert counters["malformed_arm"] == 2 and counters["malformed_ball"] == 1 and counters["malformed_outcome"] == 1
    assert counters["unknown_key"] == 1
    assert counters["arm_kept"] == 13 and counters["ball_kept"] == 13 and counters["outcome_kept"] == 1
    assert counters["arm_thinned"] == 3 * 12 + 3  # between the kept ones, and up to the one that ended it

    back = load_recording(path)
    assert back.t_arm_ns.tolist() == [r["t_ns"] for r in arms] and back.q_rad.shape == (13, 7)
    assert back.p_WB_m[2] == pytest.approx([0.0, -0.92, 0.3])
    assert back.counters == counters and back.bad_lines == 0


def test_a_partial_last_line_is_skipped_on_load(tmp_path):
    path = tmp_path / "recording.jsonl"
    rec = Recorder(path, RecordingConfig(keep_every=1))
    for k in range(3):
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
    rec.close()
    with path.open("a") as f:
        f.write('{"kind":"arm","t_ns":9')  # what a killed process leaves
    back = load_recording(path)
    assert len(back.t_arm_ns) == 3 and back.bad_lines == 1


@pytest.mark.parametrize("bad", [{"duration_s": 0.0}, {"duration_s": float("nan")}, {"keep_every": 0},
                                 {"fps": 0}, {"width_px": 4000}])
def test_recording_config_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        RecordingConfig(**bad)


def frames_of(path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, image = cap.read()
        if not ok:
            break
        frames.append(image)
    cap.release()
    return frames


def test_a_tiny_recording_renders_to_an_mp4_in_which_the_ball_moves(tmp_path):
    path = tmp_path / "recording.jsonl"
    rec = Recorder(path, RecordingConfig(keep_every=1))
    for k in range(0, 250, 8):  # 0.5 s: the ball flies over the table towards the robot, the arm stays still
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
        rec.on_payload(keys.SIM_BALL_TRUTH, ball(k, (0.6, -0.2 - 0.005 * k, 0.4)))
    rec.close()
    config = RecordingConfig(fps=30, width_px=640, height_px=480, overlay=False)  # the ball is ~5 px wide
    result = render_video(load_recording(path), tmp_path / "up.mp4", WorldConfig(), config)
    assert result.frames == 15  # 0.496 s at 30 fps: frames at 0, 1/30, ..., 14/30 s
    frames = frames_of(result.path)
    assert len(frames) == 15 and frames[0].shape == (480, 640, 3)
    changed = np.abs(frames[0].astype(int) - frames[-1].astype(int)).max(axis=2) > 60
    ys, xs = np.nonzero(changed)
    assert changed.sum() > 20  # the ball left its first place and showed up elsewhere,
    assert xs.max() - xs.min() > 30  # far from it,
    assert changed.mean() < 0.01  # and nothing else changed (the arm stood still)


def test_a_still_recording_renders_still_frames_and_the_overlay_shows_the_time(tmp_path):
    path = tmp_path / "recording.jsonl"
    rec = Recorder(path, RecordingConfig(keep_every=1))
    for k in range(0, 100, 8):
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
        rec.on_payload(keys.SIM_BALL_TRUTH, ball(k, (0.0, 0.0, 0.3)))
    rec.close()
    recording = load_recording(path)
    plain = RecordingConfig(width_px=320, height_px=240, overlay=False)
    frames = frames_of(render_video(recording, tmp_path / "still.mp4", WorldConfig(), plain).path)
    assert len(frames) == 6
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).max() < 40  # codec noise only
    text = RecordingConfig(width_px=320, height_px=240)
    frames = frames_of(render_video(recording, tmp_path / "text.mp4", WorldConfig(), text).path)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).max() > 100  # the clock changed


def test_rendering_needs_arm_states(tmp_path):
    path = tmp_path / "recording.jsonl"
    Recorder(path, RecordingConfig()).close()
    with pytest.raises(ValueError, match="no arm state"):
        render_video(load_recording(path), tmp_path / "up.mp4", WorldConfig(), RecordingConfig())


@pytest.mark.parametrize(("args", "message"), [
    (["--record-seconds", "0"], "--record-seconds: must be a positive number of seconds, got '0'"),
    (["--record-seconds", "-3"], "must be a positive number of seconds"),
    (["--record-seconds", "inf"], "must be a positive number of seconds"),
    (["--record-seconds", "soon"], "--record-seconds: expected a number of seconds, got 'soon'"),
    (["--no-record", "--record", "x"], "not allowed with argument --no-record"),
])
def test_tt_up_refuses_bad_recording_flags_before_starting_anything(args, message, capsys):
    from tt.up import main

    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_tt_up_refuses_a_recording_directory_that_is_a_file(tmp_path, capsys):
    from tt.up import main

    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    with pytest.raises(SystemExit):
        main(["--record", str(not_a_dir)])
    assert f"--record: {not_a_dir} exists and is not a directory" in capsys.readouterr().err
