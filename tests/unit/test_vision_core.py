"""VisionCore on synthetic frame sets (balls drawn where the calibrated cameras would see them): 3-D fixes
with stamps and residuals, tracking windows, explicit "not seen" with reasons, robustness to dropped
cameras and bad frames, counters, and the frame-set assembler."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from interfaces.codec import decode_as, encode
from interfaces.messages import BallObservation, CameraCalibration, CameraFrame
from services.vision.core import DecodedFrame, FrameSetAssembler, VisionConfig, VisionCore
from services.vision.triangulation import PinholeCamera

W, H = 320, 240
K = np.array([[200.0, 0.0, 159.5], [0.0, 200.0, 119.5], [0.0, 0.0, 1.0]])
TABLE = (13, 51, 115)
ORANGE = (255, 115, 0)
G = np.array([0.0, 0.0, -9.81])


def calibration(name: str, p_WC, target=(0.15, -0.35, 0.15)) -> CameraCalibration:
    p_WC, target = np.asarray(p_WC, float), np.asarray(target, float)
    z = (target - p_WC) / np.linalg.norm(target - p_WC)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    R_CW = np.stack([x, np.cross(z, x), z])
    return CameraCalibration(stamp_ns=0, camera=name, width=W, height=H, K=K, dist=np.zeros(5), R_CW=R_CW,
                             t_CW=-R_CW @ p_WC)


CALS = {c.camera: c for c in [calibration("cam_left", (-2.9, -0.35, 1.7)), calibration("cam_right", (2.9, -0.35, 1.7))]}
CAMS = {n: PinholeCamera.from_calibration(c) for n, c in CALS.items()}


def image(camera: str, p_WB=None, extra=()) -> np.ndarray:
    """What `camera` sees: the table colour and a hard-edged ball at p_WB (as the renderer draws it)."""
    img = np.full((H, W, 3), TABLE, np.uint8)
    ys, xs = np.mgrid[0:H, 0:W]
    for uv, r in extra:
        img[(xs - uv[0]) ** 2 + (ys - uv[1]) ** 2 <= r * r] = ORANGE
    if p_WB is not None:
        cam = CAMS[camera]
        uv, r = cam.project(np.asarray(p_WB, float)), 200.0 * 0.02 / cam.depth(np.asarray(p_WB, float))
        img[(xs - uv[0]) ** 2 + (ys - uv[1]) ** 2 <= r * r] = ORANGE
    return img


def frame_set(stamp_ns: int, p_WB=None, cameras=("cam_left", "cam_right")):
    return {c: (stamp_ns, image(c, p_WB)) for c in cameras}


def flight(n: int, dt_ns: int = 16_666_667):
    """n states of a ball flying towards the robot: (stamp_ns, p_WB)."""
    p0, v0 = np.array([0.1, 1.4, 0.2]), np.array([0.3, -5.5, 1.5])
    return [(k * dt_ns, p0 + v0 * (k * dt_ns * 1e-9) + 0.5 * G * (k * dt_ns * 1e-9) ** 2) for k in range(n)]


@pytest.fixture
def core():
    return VisionCore(CALS, VisionConfig())


def test_a_ball_seen_by_both_cameras_is_triangulated_with_its_capture_stamp(core):
    p = np.array([0.3, -0.6, 0.25])
    obs = core.process(frame_set(123_456_789, p))
    assert obs.seen and obs.reason == "" and obs.stamp_ns == 123_456_789
    assert np.linalg.norm(obs.p_WB - p) < 0.01
    assert set(obs.residuals_px) == {"cam_left", "cam_right"} and max(obs.residuals_px.values()) < 1.0
    assert obs.cameras == ("cam_left", "cam_right")
    msg = obs.to_message(seq=7)
    back = decode_as(BallObservation, encode(msg))
    assert back.seq == 7 and back.n_cameras == 2 and back.stamp_ns == 123_456_789
    np.testing.assert_allclose(back.p_WB, obs.p_WB)
    assert core.counters.seen == 1 and core.counters.detections == {"cam_left": 1, "cam_right": 1}


def test_not_seen_is_explicit_and_says_why(core):
    obs = core.process(frame_set(0))
    assert not obs.seen and obs.p_WB is None and obs.residuals_px == {}
    assert obs.reason.startswith("not seen") and "no ball-coloured pixels" in obs.reason
    msg = obs.to_message(seq=0)
    assert msg.p_WB is None and msg.n_cameras == 0
    assert core.process({}) is None  # nothing to answer for


def test_tracking_windows_follow_a_flying_ball(core):
    errors = []
    for stamp, p in flight(30):
        obs = core.process(frame_set(stamp, p))
        assert obs.seen, obs.reason
        errors.append(np.linalg.norm(obs.p_WB - p))
    c = core.counters
    assert c.full_searches == 2 and c.window_searches == 2 * 29 and c.window_fallbacks == 0
    assert all(v.search == "window" for v in obs.views.values())
    assert np.median(errors) < 0.006


def test_a_lost_window_falls_back_to_the_whole_image(core):
    for stamp, p in flight(5):
        core.process(frame_set(stamp, p))
    obs = core.process(frame_set(6 * 16_666_667, (0.4, -1.8, 0.6)))  # somewhere else entirely
    assert obs.seen and np.linalg.norm(obs.p_WB - (0.4, -1.8, 0.6)) < 0.01
    assert core.counters.window_fallbacks == 2
    assert {v.search for v in obs.views.values()} == {"window+full"}


def test_the_track_times_out(core):
    for stamp, p in flight(3):
        core.process(frame_set(stamp, p))
    for k in range(3, 12):
        core.process(frame_set(k * 16_666_667))  # ball gone for 150 ms
    before = core.counters.full_searches
    core.process(frame_set(12 * 16_666_667, (0.0, 0.0, 0.4)))
    assert core.counters.full_searches == before + 2


def _views(obs) -> dict:
    return {n: (v.stamp_ns, v.search, v.reason, None if v.detection is None else
                (tuple(v.detection.uv_px), v.detection.radius_px, v.detection.area_px)) for n, v in obs.views.items()}


def _frames(stamp_ns: int, p_WB, seq: int) -> list[DecodedFrame]:
    return [DecodedFrame(c, seq, stamp_ns, image(c, p_WB)) for c in ("cam_left", "cam_right")]


def test_frames_searched_ahead_give_the_same_observations_and_counters():
    """detect_ahead (the node's search of each frame on arrival) changes nothing that process answers: its
    search is used only where the inputs are the set's (same image, stamp and track), else searched again."""
    plain, ahead = VisionCore(CALS, VisionConfig()), VisionCore(CALS, VisionConfig())
    searches = {"n": 0}
    detect = ahead._detect

    def counted(*args):
        searches["n"] += 1
        return detect(*args)

    ahead._detect = counted
    states = flight(16)
    used = 0
    for k, (stamp, p) in enumerate(states):
        frames = _frames(stamp, None if k == 9 else p, k)
        sets = [{f.camera: (f.stamp_ns, f.image) for f in frames}]
        if k % 4 == 1:  # the next set's left frame arrives before this set is processed: searched again
            nxt = _frames(states[k + 1][0], states[k + 1][1], k + 1)[0]
            for f in frames:
                ahead.detect_ahead(f)
            ahead.detect_ahead(nxt)
        elif k % 4 == 2:  # a frame of another stamp (skew): not the set's time, searched again
            frames[1] = DecodedFrame("cam_right", k, stamp - 1_000, frames[1].image)
            sets = [{f.camera: (f.stamp_ns, f.image) for f in frames}]
            for f in frames:
                ahead.detect_ahead(f)
        else:
            for f in frames:
                ahead.detect_ahead(f)
        before = searches["n"]
        a, b = plain.process(sets[0]), ahead.process(sets[0])
        used += searches["n"] == before  # no search in process: both taken from detect_ahead
        assert a.seen == b.seen and a.reason == b.reason and _views(a) == _views(b)
        assert (a.p_WB is None and b.p_WB is None) or np.array_equal(a.p_WB, b.p_WB)
    assert plain.counters == ahead.counters
    assert used >= 6


def test_one_camera_dropped_gives_no_output_and_no_crash(core):
    states = flight(12)
    for k, (stamp, p) in enumerate(states):
        cams = ("cam_left",) if 4 <= k < 8 else ("cam_left", "cam_right")
        obs = core.process(frame_set(stamp, p, cams))
        if len(cams) == 1:
            assert not obs.seen and "fewer than two cameras found the ball" in obs.reason
            assert "cam_left" in obs.views and "cam_right" not in obs.views
        else:
            assert obs.seen
    assert core.counters.single_view == 4 and core.counters.seen == 8
    # the right camera's frame is there but empty: still one view, still no output
    obs = core.process({"cam_left": (1, image("cam_left", (0, -1, 0.3))), "cam_right": (1, image("cam_right"))})
    assert not obs.seen and "cam_right: no ball-coloured pixels" in obs.reason


def test_bad_frames_in_a_set_are_refused_with_a_reason_and_the_core_goes_on(core):
    p = np.array([0.2, -1.0, 0.3])
    bad = {"cam_left": (5, image("cam_left", p)), "cam_right": (5, np.zeros((480, 640, 3), np.uint8)),
           "cam_top": (5, image("cam_left", p))}
    obs = core.process(bad)
    assert not obs.seen
    assert obs.views["cam_right"].search == "refused" and "(240, 320, 3)" in obs.views["cam_right"].reason
    assert "unknown camera" in obs.views["cam_top"].reason
    assert core.counters.frames_refused["bad frame"] == 2
    assert core.process(frame_set(6, p)).seen  # and the next good set is fine


def test_stale_frames_are_left_out():
    core = VisionCore(CALS, VisionConfig(max_stamp_skew_ns=1_000_000))
    p = np.array([0.2, -1.0, 0.3])
    obs = core.process({"cam_left": (10_000_000, image("cam_left", p)),
                        "cam_right": (5_000_000, image("cam_right", p))})
    assert not obs.seen and obs.views["cam_right"].reason.startswith("stale")
    assert obs.stamp_ns == 10_000_000 and core.counters.frames_refused["stale"] == 1


def test_a_second_orange_blob_is_sorted_out_by_the_epipolar_gate(core):
    p = np.array([0.1, -0.4, 0.3])
    decoy = (CAMS["cam_right"].project(p) + (40.0, -25.0), 2.0)
    obs = core.process({"cam_left": (0, image("cam_left", p)), "cam_right": (0, image("cam_right", p, [decoy]))})
    assert obs.seen and np.linalg.norm(obs.p_WB - p) < 0.01
    # two blobs that are not the same point: refused by the gate, counted
    core.reset()
    obs = core.process({"cam_left": (1, image("cam_left", p)), "cam_right": (1, image("cam_right", None, [decoy]))})
    assert not obs.seen and "above the gate" in obs.reason and core.counters.gate_rejections == 1


def test_points_outside_the_workspace_are_refused(core):
    tight = VisionCore(CALS, VisionConfig(bounds_W=((-1.0, 1.0), (-1.0, 1.0), (0.0, 0.2))))
    obs = tight.process(frame_set(0, (0.2, -0.5, 0.5)))
    assert not obs.seen and "outside the workspace" in obs.reason and tight.counters.outside_bounds == 1


def frame_payload(camera="cam_left", seq=3, stamp_ns=50, img=None, encoding="rgb8", data=None, width=W, height=H):
    """A CameraFrame payload; with `data`/`encoding` overrides written straight into the msgpack map, so
    that payloads the message class would refuse to build can be sent."""
    img = image(camera if camera in CAMS else "cam_left", (0.0, -1.0, 0.3)) if img is None else img
    good = CameraFrame(stamp_ns=stamp_ns, camera=camera, seq=seq, width=img.shape[1], height=img.shape[0],
                       encoding="rgb8", data=img.tobytes())
    raw = msgpack.unpackb(encode(good), raw=False)
    raw.update(encoding=encoding, width=width, height=height)
    if data is not None:
        raw["data"] = data
    return msgpack.packb(raw, use_bin_type=True)


def test_decode_frame_accepts_good_frames_and_converts_bgr(core):
    f = core.decode_frame(frame_payload())
    assert f.camera == "cam_left" and f.seq == 3 and f.stamp_ns == 50 and f.image.shape == (H, W, 3)
    img = image("cam_left", (0.0, -1.0, 0.3))
    bgr = core.decode_frame(frame_payload(img=img[..., ::-1].copy(), encoding="bgr8"))
    np.testing.assert_array_equal(bgr.image, img)


@pytest.mark.parametrize("overrides, why", [
    (dict(data=b"\x00" * (W * H * 3 - 5)), "data: 230395 bytes, but width*height*channels"),
    (dict(width=W // 2), "data: 230400 bytes, but width*height*channels"),
    (dict(encoding="yuv422"), "encoding"),
    (dict(encoding="mono8", data=b"\x00" * (W * H)), "mono8"),
    (dict(camera="cam_top"), "unknown camera"),
    (dict(img=np.zeros((480, 640, 3), np.uint8), width=640, height=480), "calibration is for (240, 320, 3)"),
])
def test_bad_camera_frames_are_refused_with_a_reason_and_the_core_keeps_going(core, overrides, why):
    payload = frame_payload(**overrides)
    assert core.decode_frame(payload) is None
    assert core.last_refusal.startswith("frame refused") and why in core.last_refusal, core.last_refusal
    assert sum(core.counters.frames_refused.values()) == 1
    # the core keeps going: the next frames decode and make a fix
    frames = [core.decode_frame(frame_payload(camera=c, img=image(c, (0.1, -0.8, 0.3)))) for c in CALS]
    assert core.last_refusal == ""
    obs = core.process({f.camera: (f.stamp_ns, f.image) for f in frames})
    assert obs.seen


def test_garbage_payloads_are_refused(core):
    assert core.decode_frame(b"\xc1 not msgpack") is None and "msgpack" in core.last_refusal
    other = BallObservation(stamp_ns=0, seq=0, p_WB=None, n_cameras=0, residuals_px={})
    assert core.decode_frame(encode(other)) is None
    assert "type" in core.last_refusal


def test_the_assembler_hands_out_complete_sets_and_gives_up_on_incomplete_ones(core):
    asm = FrameSetAssembler(CALS)

    def frame(cam, seq):
        return core.decode_frame(frame_payload(camera=cam, seq=seq, stamp_ns=seq * 10, img=image(cam)))

    assert asm.add(frame("cam_left", 0)) == []
    out = asm.add(frame("cam_right", 0))
    assert [s for s, _ in out] == [0] and set(out[0][1]) == set(CALS)
    asm.add(frame("cam_left", 1))  # cam_right's frame 1 is lost
    asm.add(frame("cam_left", 2))
    out = asm.add(frame("cam_right", 2))
    assert [(s, sorted(fs)) for s, fs in out] == [(1, ["cam_left"]), (2, ["cam_left", "cam_right"])]
    assert asm.add(frame("cam_right", 1)) == [] and asm.dropped_late == 1  # too late
    for seq in range(3, 8):  # cam_right dies: at most max_pending sets wait for it
        out = asm.add(frame("cam_left", seq))
    assert [s for s, _ in out] == [4]
    assert [s for s, _ in asm.flush()] == [5, 6, 7]
    # an incomplete set goes through the core as an explicit "not seen"
    obs = core.process({"cam_left": (0, image("cam_left", (0.0, -1.0, 0.3)))})
    assert not obs.seen
