"""The recorder (payloads in, an MCAP file out: one channel per key, the exact bytes, schemas, counts, the
interval between the publishers' counters marks) and the video rendered from a recording."""

from __future__ import annotations

import json
import threading

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from interfaces import keys
from interfaces.codec import encode
from interfaces.json_schema import schema_bytes
from interfaces.messages import ArmState, BallTruth, CameraFrame, Outcome, ServeCommand
from sim_bridge.world import Q_COMFORT, WorldConfig
from tt.recording import (
    COUNTS_METADATA,
    METADATA,
    KeyCheck,
    Recorder,
    RecordingConfig,
    check_lines,
    iter_recording,
    load_recording,
    read_metadata,
    render_video,
    select_keys,
)

TICK_NS = 2_000_000


def arm(k: int, q: tuple[float, ...] = Q_COMFORT) -> bytes:
    return encode(ArmState(stamp_ns=k * TICK_NS, seq=k, q=np.array(q), qd=np.zeros(7), tau_applied=np.zeros(7)))


def ball(k: int, p_WB: tuple[float, float, float]) -> bytes:
    return encode(BallTruth(stamp_ns=k * TICK_NS, ball_id=1, p_WB=np.array(p_WB), v_WB=np.zeros(3),
                            w_WB=np.zeros(3), in_play=True))


def frame(camera: str, seq: int) -> bytes:
    return encode(CameraFrame(stamp_ns=seq * 16_666_667, camera=camera, seq=seq, width=4, height=2,
                              encoding="rgb8", data=bytes(range(24))))


def outcome(k: int) -> bytes:
    return encode(Outcome(stamp_ns=k * TICK_NS, ball_id=1, outcome="missed", p_WL=None, contact_time_ns=None,
                          detail="test"))


def read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(c.topic, m) for _, c, m in reader.iter_messages(log_time_order=False)]
    return summary, messages


def test_one_channel_per_key_with_its_schema_and_the_exact_payloads(tmp_path):
    rec = Recorder(tmp_path / "r.mcap", metadata={"deployment": "configs/sim.toml", "run_mode": "lockstep"})
    rec.open_all()
    sent = []
    for k in range(5):
        for key, payload in ((keys.SIM_WAM_STATE, arm(k)), (keys.SIM_BALL_TRUTH, ball(k, (0.0, 0.5, 0.3)))):
            rec.on_payload(key, payload, log_time_ns=1_700_000_000_000_000_000 + len(sent))
            sent.append((key, payload))
    for camera in ("cam_left", "cam_right"):
        rec.on_payload(keys.camera_frame_key(camera), frame(camera, 0), log_time_ns=1)
        sent.append((keys.camera_frame_key(camera), frame(camera, 0)))
    truncated = arm(5)[:-3]
    rec.on_payload(keys.SIM_WAM_STATE, truncated, log_time_ns=2)  # recorded as received, counted
    sent.append((keys.SIM_WAM_STATE, truncated))
    checks = rec.close()

    summary, messages = read(rec.path)
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {keys.SIM_WAM_STATE, keys.SIM_BALL_TRUTH, "tt/sim/camera/cam_left/frame",
                           "tt/sim/camera/cam_right/frame"}
    for topic, channel in topics.items():
        schema = summary.schemas[channel.schema_id]
        cls = keys.message_type(topic)
        assert channel.message_encoding == "msgpack"
        assert (schema.name, schema.encoding, schema.data) == (cls.TYPE, "jsonschema", schema_bytes(cls))
    assert len(summary.schemas) == 3  # the two cameras share CameraFrame's
    assert [(t, bytes(m.data)) for t, m in messages] == sent  # in the order received, never re-encoded
    for topic, m in messages[:-1]:
        msg = keys.decode(topic, m.data)
        assert m.publish_time == msg.stamp_ns
    assert messages[0][1].log_time == 1_700_000_000_000_000_000
    assert messages[-1][1].publish_time == 0  # undecodable: no stamp
    assert [m.sequence for t, m in messages if t == keys.SIM_WAM_STATE] == list(range(6))
    counts = {topics[t].id: n for t, n in ((t, 6 if t == keys.SIM_WAM_STATE else 5 if "ball" in t else 1)
                                           for t in topics)}
    assert summary.statistics.channel_message_counts == counts
    meta = read_metadata(rec.path)
    assert meta[METADATA] == {"deployment": "configs/sim.toml", "run_mode": "lockstep"}
    assert json.loads(meta[COUNTS_METADATA][keys.SIM_WAM_STATE]) == {"recorded": 6, "undecodable": 1,
                                                                     "published": None}
    arm_check = next(c for c in checks if c.key == keys.SIM_WAM_STATE)
    assert (arm_check.recorded, arm_check.undecodable, arm_check.published) == (6, 1, None)


def test_between_the_marks_only_and_the_counts_against_the_publishers(tmp_path):
    rec = Recorder(tmp_path / "r.mcap")
    rec.key_exprs = [keys.SIM_WAM_STATE, keys.SIM_CAMERA_FRAME, keys.WAM_STATE]
    rec.on_payload(keys.SIM_WAM_STATE, arm(0))  # before sim_bridge's start mark: not written
    rec.start("sim_bridge", {"tt_sim_wam_state_out": 1, "tt_sim_camera_cam_left_frame_out": 0})
    rec.start("wam_driver", None)  # not on the bus yet: it has published nothing
    rec.start(None, None)
    for k in range(1, 11):
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
    rec.on_payload(keys.camera_frame_key("cam_left"), frame("cam_left", 0))
    rec.on_payload(keys.SIM_SERVE, encode(ServeCommand(stamp_ns=0, ball_id=1, mode="launcher", seed=None,
                                                       p0_WB=None, v0_WB=None, w0_WB=None)))
    # sim_bridge counted 12 states and 3 frames of cam_left, one of cam_right, while recorded: 2 + 2 + 1 lost
    rec.end("sim_bridge", {"tt_sim_wam_state_out": 13, "tt_sim_camera_cam_left_frame_out": 3,
                           "tt_sim_camera_cam_right_frame_out": 1, "tt_clock_out": 13})
    rec.end("wam_driver", None)  # gone at the end: its keys are unchecked
    rec.end(None, None)
    rec.on_payload(keys.SIM_WAM_STATE, arm(11))  # after the end mark: not written
    checks = {c.key: c for c in rec.close()}

    assert rec.stats[keys.SIM_WAM_STATE].early == 1 and rec.stats[keys.SIM_WAM_STATE].late == 1
    assert checks[keys.SIM_WAM_STATE] == KeyCheck(keys.SIM_WAM_STATE, "ArmState", 10, 0, 12)
    assert checks[keys.SIM_WAM_STATE].missing == 2
    assert checks["tt/sim/camera/cam_left/frame"].missing == 2
    assert checks["tt/sim/camera/cam_right/frame"] == KeyCheck("tt/sim/camera/cam_right/frame", "CameraFrame",
                                                               0, 0, 1)  # nothing arrived: still reported
    assert keys.CLOCK not in checks  # counted, but not recorded
    assert checks[keys.WAM_STATE].published is None
    assert checks[keys.SIM_SERVE].recorded == 1 and checks[keys.SIM_SERVE].published is None  # tt's own key
    assert [m.sequence for t, m in read(rec.path)[1] if t == keys.SIM_WAM_STATE] == list(range(10))
    lines = check_lines(list(checks.values()))
    assert any("tt/sim/wam/state" in line and "10 recorded, 12 published  MISSING 2" in line for line in lines)
    assert lines[-1].startswith("  messages missing on 3 key(s): tt/sim/camera/cam_left/frame 2 of 3")


def test_a_clean_check_says_so():
    lines = check_lines([KeyCheck(keys.SIM_WAM_STATE, "ArmState", 10, 0, 10),
                         KeyCheck(keys.WAM_STATE, "WamState", 0, 0, None)])
    assert "no message missing" in lines[-1] and "unchecked" not in lines[-1]
    assert "no publisher answered" in lines[1]


def test_the_window_is_sim_time_on_the_periodic_keys(tmp_path):
    rec = Recorder(tmp_path / "r.mcap", duration_s=0.1)
    rec.open_all()
    rec.on_payload(keys.SIM_SERVE, encode(ServeCommand(stamp_ns=10**12, ball_id=1, mode="launcher", seed=None,
                                                       p0_WB=None, v0_WB=None, w0_WB=None)))
    for k in range(10, 60):  # 0.098 s after the first state
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
    rec.on_payload(keys.SIM_OUTCOME, outcome(1000))
    rec.close()
    assert not rec.window_over.is_set()  # neither a serve for later nor an event ends it
    rec = Recorder(tmp_path / "r2.mcap", duration_s=0.1)
    rec.open_all()
    for k in range(10, 61):
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
    rec.close()
    assert rec.window_over.is_set()


def test_payloads_from_many_threads_are_all_recorded_in_each_threads_order(tmp_path):
    rec = Recorder(tmp_path / "r.mcap")
    rec.open_all()
    payloads = {key: [arm(k) for k in range(2000)] for key in (keys.SIM_WAM_STATE, keys.SIM_BALL_TRUTH,
                                                               keys.SIM_LOCKSTEP_TICK, keys.WAM_STATE)}

    def feed(key):
        for p in payloads[key]:
            rec.on_payload(key, p)

    threads = [threading.Thread(target=feed, args=(key,)) for key in payloads]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    rec.close()
    _, messages = read(rec.path)
    for key, sent in payloads.items():
        assert [bytes(m.data) for t, m in messages if t == key] == sent  # wrong types: recorded all the same
    assert rec.stats[keys.SIM_WAM_STATE].undecodable == 0 and rec.stats[keys.WAM_STATE].undecodable == 2000


def test_a_recording_cut_short_is_read_up_to_where_it_breaks(tmp_path):
    rec = Recorder(tmp_path / "r.mcap")
    rec.open_all()
    for k in range(100):
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
    rec.close()
    data = rec.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # what a killed recorder leaves: no summary, a broken record
    truncated: list[str] = []
    assert len(list(iter_recording(cut, None, truncated))) <= 100
    assert truncated
    assert load_recording(cut).truncated


@pytest.mark.parametrize(("patterns", "frames", "expected"), [
    (None, False, [k.key for k in keys.TOPICS if k.key not in (keys.SIM_CAMERA_FRAME, keys.ADMIN_COUNTERS)]),
    (["tt/sim/wam/*"], False, [keys.SIM_WAM_STATE, keys.SIM_WAM_TORQUE]),
    (["tt/sim/camera/*"], False, [keys.SIM_CAMERA_CALIBRATION]),
    (["tt/sim/camera/*"], True, [keys.SIM_CAMERA_FRAME, keys.SIM_CAMERA_CALIBRATION]),
    ([keys.SIM_CAMERA_FRAME], False, [keys.SIM_CAMERA_FRAME]),
    (["tt/sim/camera/cam_left/frame", "*/state"], False,
     ["tt/sim/camera/cam_left/frame", keys.SIM_WAM_STATE, keys.WAM_STATE]),
])
def test_key_selection(patterns, frames, expected):
    assert select_keys(patterns, frames) == expected
    assert keys.SIM_CAMERA_FRAME in select_keys(None, frames=True)


@pytest.mark.parametrize("pattern", ["tt/nothing/*", "tt/admin/*/counters", "tt/sim/wam/stat"])
def test_a_pattern_that_selects_nothing_is_refused(pattern):
    with pytest.raises(ValueError, match="selects no key"):
        select_keys([pattern])


@pytest.mark.parametrize("bad", [{"duration_s": 0.0}, {"duration_s": float("nan")}, {"fps": 0},
                                 {"width_px": 4000}])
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


def recording_of(tmp_path, ticks: range, p_WB) -> Recorder:
    rec = Recorder(tmp_path / "recording.mcap")
    rec.open_all()
    for k in ticks:
        rec.on_payload(keys.SIM_WAM_STATE, arm(k))
        rec.on_payload(keys.SIM_BALL_TRUTH, ball(k, p_WB(k)))
    rec.on_payload(keys.SIM_OUTCOME, outcome(ticks[-1]))
    rec.close()
    return rec


def test_loading_thins_the_states_to_the_video_rate_and_keeps_the_outcomes(tmp_path):
    rec = recording_of(tmp_path, range(250), lambda k: (0.0, 0.0, 0.3))  # 0.5 s at 500 Hz
    full, thinned = load_recording(rec.path), load_recording(rec.path, fps=30)
    assert len(full.t_arm_ns) == 250 and len(full.q_rad) == 250
    period_ns = 1_000_000_000 // 30
    stamps = [k * TICK_NS for k in range(250)]
    assert thinned.t_arm_ns.tolist() == [t for i, t in enumerate(stamps)  # the first of every 1/30 s
                                         if i == 0 or t // period_ns != stamps[i - 1] // period_ns]
    assert len(thinned.t_ball_ns) == 15 and [o.outcome for o in thinned.outcomes] == ["missed"]
    assert full.q_rad[0] == pytest.approx(Q_COMFORT)


def test_a_tiny_recording_renders_to_an_mp4_in_which_the_ball_moves(tmp_path):
    # 0.5 s: the ball flies over the table towards the robot, the arm stays still
    rec = recording_of(tmp_path, range(250), lambda k: (0.6, -0.2 - 0.005 * k, 0.4))
    config = RecordingConfig(fps=30, width_px=640, height_px=480, overlay=False)  # the ball is ~5 px wide
    result = render_video(load_recording(rec.path, fps=30), tmp_path / "up.mp4", WorldConfig(), config)
    assert result.frames == 15  # 0.498 s at 30 fps: frames at 0, 1/30, ..., 14/30 s
    frames = frames_of(result.path)
    assert len(frames) == 15 and frames[0].shape == (480, 640, 3)
    changed = np.abs(frames[0].astype(int) - frames[-1].astype(int)).max(axis=2) > 60
    ys, xs = np.nonzero(changed)
    assert changed.sum() > 20  # the ball left its first place and showed up elsewhere,
    assert xs.max() - xs.min() > 30  # far from it,
    assert changed.mean() < 0.01  # and nothing else changed (the arm stood still)


def test_a_still_recording_renders_still_frames_and_the_overlay_shows_the_time(tmp_path):
    rec = recording_of(tmp_path, range(100), lambda k: (0.0, 0.0, 0.3))
    recording = load_recording(rec.path)
    plain = RecordingConfig(width_px=320, height_px=240, overlay=False)
    frames = frames_of(render_video(recording, tmp_path / "still.mp4", WorldConfig(), plain).path)
    assert len(frames) == 6
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).max() < 40  # codec noise only
    text = RecordingConfig(width_px=320, height_px=240)
    frames = frames_of(render_video(recording, tmp_path / "text.mp4", WorldConfig(), text).path)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).max() > 100  # the clock changed


def test_rendering_needs_arm_states(tmp_path):
    rec = Recorder(tmp_path / "recording.mcap")
    rec.close()
    with pytest.raises(ValueError, match="no arm state"):
        render_video(load_recording(rec.path), tmp_path / "up.mp4", WorldConfig(), RecordingConfig())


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


@pytest.mark.parametrize(("args", "message"), [
    (["--out", "x.mcap", "--keys", "tt/nothing"], "selects no key"),
    (["--out", "x.mcap", "--duration", "0"], "--duration must be positive"),
    ([], "the following arguments are required: --out"),
])
def test_tt_record_refuses_bad_flags(args, message, capsys):
    from tt.record import main

    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
