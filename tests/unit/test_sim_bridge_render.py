"""sim_bridge's cameras: the renderer's own model copy (small offscreen buffer, chosen tessellation, plain floor)
and the render settings read from the deployment (rasteriser threads, the render thread's priority)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from runtime.deployment import DEFAULT_CONFIG, ConfigError, load_deployment  # noqa: E402
from sim_bridge.config import SimBridgeConfig  # noqa: E402
from sim_bridge.node import check_render_priority, prepare_rendering  # noqa: E402
from sim_bridge.world import CameraConfig, CameraRenderer, FrameSnapshot, SimWorld, WorldConfig, camera_model  # noqa: E402


@pytest.fixture(scope="module")
def world():
    w = SimWorld(WorldConfig(cameras=CameraConfig(width=160, height=120)), seed=0)
    w.serve()
    for _ in range(100):  # the ball in flight, in view
        w.step(w.data.qfrc_bias[:7].copy())
    yield w
    w.close()


def test_the_camera_model_is_a_copy_with_the_cameras_buffer_and_tessellation(world):
    before = (world.model.vis.global_.offwidth, world.model.vis.global_.offheight,
              world.model.vis.quality.numslices, world.model.vis.quality.numstacks)
    m = camera_model(world.model, CameraConfig(width=160, height=120, tessellation=(12, 6)))
    assert (m.vis.global_.offwidth, m.vis.global_.offheight) == (160, 120)
    assert (m.vis.quality.numslices, m.vis.quality.numstacks) == (12, 6)
    # the world's model (and the videos rendered from it at their own size) keeps the scene's values
    assert before == (1280, 720, 28, 16)
    assert (world.model.vis.global_.offwidth, world.model.vis.global_.offheight,
            world.model.vis.quality.numslices, world.model.vis.quality.numstacks) == before
    untouched = camera_model(world.model, CameraConfig(width=160, height=120))
    assert (untouched.vis.quality.numslices, untouched.vis.quality.numstacks) == (28, 16)
    assert untouched.nbody == world.model.nbody and np.array_equal(untouched.geom_size, world.model.geom_size)


def _snapshot(world: SimWorld) -> FrameSnapshot:
    qpos = world.data.qpos.copy()
    return FrameSnapshot(0, world.time_ns, qpos, qpos[7:10].copy())


def test_the_small_buffer_renders_the_same_pixels_as_the_scenes_and_fewer_triangles_differ(world):
    """The offscreen buffer's size changes no pixel; a coarser tessellation changes a few edge pixels only."""
    names = world.config.cameras.names
    mujoco_view = {n: world.render(n) for n in names}  # the world's own renderer: the scene's 1280x720 buffer
    same = CameraRenderer(world.model, world.config.cameras)
    coarse = CameraRenderer(world.model, CameraConfig(width=160, height=120, tessellation=(16, 8)))
    try:
        # the snapshot's state is the world's, so kinematics agree with world.render's
        frames = {f.camera: f.image() for f in same.render(_snapshot(world))}
        coarse_frames = {f.camera: f.image() for f in coarse.render(_snapshot(world))}
    finally:
        same.close()
        coarse.close()
    for n in names:
        assert frames[n].shape == (120, 160, 3)
        assert np.array_equal(frames[n], mujoco_view[n]), n
        differing = np.count_nonzero(np.any(coarse_frames[n] != frames[n], axis=-1))
        assert 0 < differing < 0.05 * 160 * 120, (n, differing)


def test_render_settings_come_from_the_table_and_bad_ones_name_the_field():
    c = SimBridgeConfig.from_toml({"camera_tessellation": [16, 8], "render_threads": 0, "render_priority": 10})
    assert c.camera_config("realtime").tessellation == (16, 8)
    # lockstep, and the world that the in-process harness renders, keep the scene's: the same frames as ever
    assert c.camera_config("lockstep").tessellation is None and c.world_config().cameras.tessellation is None
    assert c.camera_config("realtime").width == c.camera_width
    assert (c.render_threads, c.render_priority) == (0, 10)
    assert SimBridgeConfig.from_toml({}).camera_config("realtime").tessellation is None
    plain = SimBridgeConfig.from_toml({"camera_plain_floor": True})
    assert plain.camera_config("realtime").plain_floor and not plain.camera_config("lockstep").plain_floor
    assert not plain.world_config().cameras.plain_floor and not SimBridgeConfig().camera_config("realtime").plain_floor
    for table, field in (({"camera_tessellation": [2, 8]}, "sim_bridge.camera_tessellation"),
                         ({"render_priority": 100}, "sim_bridge.render_priority"),
                         ({"render_threads": -1}, "sim_bridge.render_threads"),
                         ({"camera_plain_floor": 1}, "sim_bridge.camera_plain_floor")):
        with pytest.raises(ValueError, match=field):
            SimBridgeConfig.from_toml(table)


def test_the_shipped_deployment_renders_below_every_realtime_priority():
    doc = load_deployment(DEFAULT_CONFIG)
    config = SimBridgeConfig.from_toml(doc["sim_bridge"])
    assert config.render_priority > 0 and config.render_threads == 0
    check_render_priority(doc, config)  # no error
    with pytest.raises(ConfigError, match=r"sim_bridge.render_priority = 20 must be below.*vision"):
        check_render_priority(doc, SimBridgeConfig(render_priority=20))


def test_prepare_rendering_sets_mesas_threads_from_the_config():
    environ = {"MUJOCO_GL": "osmesa", "LP_NUM_THREADS": "4"}
    prepare_rendering(SimBridgeConfig(render_threads=0), environ)
    assert environ == {"MUJOCO_GL": "osmesa", "LP_NUM_THREADS": "0"}
    environ = {}
    prepare_rendering(SimBridgeConfig(render_threads=2), environ)
    assert environ == {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "2"}


def test_the_plain_floor_changes_only_the_floor_and_keeps_its_mean_shade(world):
    """camera_plain_floor: the floor untextured in the cameras' copy only, as bright as the checker on average,
    every other pixel as it was (the net is translucent: the floor shows through it)."""
    cams = CameraConfig(width=160, height=120)
    plain_cams = CameraConfig(width=160, height=120, plain_floor=True)
    floor_mat = world.model.geom_matid[world.model.geom("floor").id]
    assert camera_model(world.model, plain_cams).mat_texid[floor_mat].max() == -1
    assert world.model.mat_texid[floor_mat].max() >= 0  # the world's model (videos, lockstep) keeps its checker
    checker, plain = CameraRenderer(world.model, cams), CameraRenderer(world.model, plain_cams)
    seg = mujoco.Renderer(camera_model(world.model, cams), 120, 160)
    seg.enable_segmentation_rendering()
    try:
        for name in cams.names:
            a = {f.camera: f.image().astype(float) for f in checker.render(_snapshot(world))}[name]
            b = {f.camera: f.image().astype(float) for f in plain.render(_snapshot(world))}[name]
            seg.update_scene(checker.data, camera=name)
            ids = seg.render()[..., 0]
            floor = ids == world.model.geom("floor").id
            net = ids == world.model.geom("net").id
            assert floor.mean() > 0.2, name  # the floor is a good part of the picture
            assert abs(b[floor].mean() - a[floor].mean()) < 0.05 * a[floor].mean(), name
            assert np.array_equal(a[~floor & ~net], b[~floor & ~net]), name
    finally:
        checker.close()
        plain.close()
        seg.close()
