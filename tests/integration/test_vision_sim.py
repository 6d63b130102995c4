"""VisionCore on frames rendered by SimWorld: a served ball tracked in 3-D against ground truth, nothing
found when there is no ball (arm in any posture), and the same through video files and VideoSource."""

from __future__ import annotations

import cv2
import mujoco
import numpy as np
import pytest

from services.vision.core import VisionConfig, VisionCore
from services.vision.detector import BallDetector
from services.vision.sources import SourceError, VideoSource
from sim_bridge.world import P_BALL_PARKED_W, CameraConfig, SimWorld, WorldConfig

WIDTH, HEIGHT = 320, 240  # the resolution recommended for realtime (services/vision/README.md)


@pytest.fixture(scope="module")
def world():
    # One physics step per control period: the frame is rendered at the end of the step, so the state it
    # shows (geom_xpos, computed before the integration) is still in data when step() returns.
    w = SimWorld(WorldConfig(control_period_ns=500_000, cameras=CameraConfig(width=WIDTH, height=HEIGHT)), seed=5)
    yield w
    w.close()


def calibrations(world: SimWorld):
    return {n: world.calibration(n) for n in world.config.cameras.names}


def serve_and_record(world: SimWorld, max_sets: int = 150):
    """Serve one ball; the frame sets of its flight with the rendered ball position, until it is parked."""
    world.reset()
    world.serve()
    ball = world.model.geom("ball").id
    out = []
    while len(out) < max_sets:
        res = world.step(world.data.qfrc_bias[:7].copy())
        if res.frames:
            out.append(({f.camera: (f.stamp_ns, f.image()) for f in res.frames}, world.data.geom_xpos[ball].copy()))
            if np.allclose(world.ball_truth().p_WB, P_BALL_PARKED_W):
                break
    return out


def test_a_served_ball_is_tracked_in_3d(world):
    core = VisionCore(calibrations(world), VisionConfig())
    sets = serve_and_record(world)
    errors, seen_in_view, in_view = [], 0, 0
    for frame_set, p_render in sets:
        obs = core.process(frame_set)
        # out of the launcher and above the table's surface, where nothing hides it
        visible = p_render[1] < 1.55 and p_render[2] > 0.02 and all(
            0 <= c.project(p_render)[0] < WIDTH and 0 <= c.project(p_render)[1] < HEIGHT for c in core.cameras.values())
        in_view += visible
        if obs.seen:
            seen_in_view += visible
            errors.append(np.linalg.norm(obs.p_WB - p_render))
            assert max(obs.residuals_px.values()) <= core.config.max_residual_px
    assert in_view > 40 and seen_in_view >= 0.95 * in_view, (seen_in_view, in_view)
    assert np.median(errors) < 0.005 and max(errors) < 0.02, (np.median(errors), max(errors))
    assert core.counters.window_searches > core.counters.full_searches  # it tracked
    assert not core.process(sets[-1][0]).seen  # parked: nothing


def test_no_ball_no_detection_whatever_the_arm_does(world):
    """The racket (red), handle (brown), flange, arm, table, net, lines and floor in 30 random postures."""
    core = VisionCore(calibrations(world), VisionConfig())
    detector = BallDetector()
    world.reset()
    rng = np.random.default_rng(11)
    lo, hi = world.model.jnt_range[:7, 0], world.model.jnt_range[:7, 1]
    for k in range(30):
        world.data.qpos[:7] = rng.uniform(lo, hi)
        mujoco.mj_forward(world.model, world.data)
        images = {n: world.render(n) for n in world.config.cameras.names}
        for n, img in images.items():
            assert detector.detect(img).best is None, (k, n)
        assert not core.process({n: (k, img) for n, img in images.items()}).seen


def write_video(path, images, fourcc: str, fps: int = 60) -> None:
    h, w = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert writer.isOpened(), f"{fourcc} cannot write {path}"
    for img in images:
        writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    writer.release()


@pytest.mark.parametrize("fourcc", ["FFV1", "png "])
def test_video_files_through_videosource_give_the_same_detections(world, tmp_path, fourcc):
    """Lossless codecs (FFV1, PNG in .avi) give identical detections. Not MJPG: its 4:2:0 chroma
    subsampling washes a 2-4 px ball out (found in 6 % of frames at 320x240, 93 % at 640x480)."""
    tolerance_px = 1e-6  # the pixels are identical; float sums over different crops are not
    sets = serve_and_record(world, max_sets=45)[5:]
    names = list(sets[0][0])
    for n in names:
        write_video(tmp_path / f"{n}.avi", [fs[n][1] for fs, _ in sets], fourcc)
    core = VisionCore(calibrations(world), VisionConfig())
    raw = VisionCore(calibrations(world), VisionConfig())
    sources = {n: VideoSource(tmp_path / f"{n}.avi", n, start_ns=1_000_000_000) for n in names}
    found = 0
    for k, (frame_set, _) in enumerate(sets):
        from_files = {n: sources[n].read() for n in names}
        for stamp_ns, img in from_files.values():
            assert img.shape == (HEIGHT, WIDTH, 3)
            assert abs(stamp_ns - (1_000_000_000 + round(k * 1e9 / 60))) <= 1000  # CAP_PROP_POS_MSEC
        obs, want = core.process(from_files), raw.process(frame_set)
        assert obs.seen == want.seen
        if obs.seen:
            found += 1
            for n in names:
                d = obs.views[n].detection.uv_px - want.views[n].detection.uv_px
                assert np.hypot(*d) <= tolerance_px, (fourcc, n, d)
    assert found >= 30
    assert all(s.read() is None for s in sources.values())  # end of file
    for s in sources.values():
        s.close()


def test_videosource_says_what_cannot_be_opened(tmp_path):
    with pytest.raises(SourceError, match="does not exist"):
        VideoSource(tmp_path / "missing.avi", "cam_left")
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video at all")
    with pytest.raises(SourceError, match="cannot open file"):
        VideoSource(junk, "cam_left")
    with pytest.raises(SourceError, match="cannot open device 97"):
        VideoSource(97, "cam_left")
