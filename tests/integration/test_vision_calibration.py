"""Checkerboard calibration of the simulated cameras: a textured board rendered by the real cameras at
known poses, intrinsics and extrinsics recovered and compared with SimWorld.calibration."""

from __future__ import annotations

from functools import cache

import cv2
import mujoco
import numpy as np
import pytest

from services.vision import calibration
from services.vision.calibration import (
    Checkerboard,
    calibrate_camera,
    find_corners,
    read_calibration,
)
from sim_bridge.world import DEFAULT_SCENE, CameraConfig, SimWorld, WorldConfig
from tt import calibrate as calibrate_cli

WIDTH, HEIGHT = 640, 480
BOARD = Checkerboard(cols=9, rows=6, square_m=0.1)
#: The board geom: a 1.0 x 0.7 m box whose top face carries 10 x 7 squares of 0.1 m (builtin checker,
#: 2 x 2 squares per texture, repeated 5 x 3.5 times). Square (0, 0) at the geom's (-x, -y) corner is
#: white, so the board frame B (calibration.py: +x +y square of the origin black, z into the board) sits
#: at (0.4, -0.25, top face) in the geom frame G, with x_B = -x_G, y_B = y_G, z_B = -z_G.
HALF = (0.5, 0.35, 0.002)
R_GB = np.diag([-1.0, 1.0, -1.0])
p_GB = np.array([0.4, -0.25, HALF[2]])


@cache
def board_scene() -> tuple[mujoco.MjModel, mujoco.MjData, mujoco.Renderer]:
    """The real scene plus a mocap checkerboard, and a renderer for the real cameras."""
    spec = mujoco.MjSpec.from_file(str(DEFAULT_SCENE))
    spec.add_texture(name="board_tex", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=[0.95, 0.95, 0.95], rgb2=[0.05, 0.05, 0.05],
                     width=256, height=256)
    mat = spec.add_material(name="board_mat")
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "board_tex"
    mat.texrepeat = [5.0, 3.5]
    body = spec.worldbody.add_body(name="board", mocap=True, pos=[0.0, 4.0, 0.0])
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(HALF), material="board_mat")
    # White margin around the squares, as on a printed board: the corner finder needs the quiet zone.
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[HALF[0] + 0.08, HALF[1] + 0.08, HALF[2]],
                  pos=[0.0, 0.0, -0.001], rgba=[0.95, 0.95, 0.95, 1.0])
    model = spec.compile()
    data = mujoco.MjData(model)
    return model, data, mujoco.Renderer(model, HEIGHT, WIDTH)


@cache
def truth(camera: str):
    world = SimWorld(WorldConfig(render=False, cameras=CameraConfig(width=WIDTH, height=HEIGHT)), seed=0)
    return world.calibration(camera)


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]


def board_pose_facing(camera: str, offset_C: tuple[float, float, float], tilt: np.ndarray):
    """Board frame B pose in W (R_WB, p_WB) with the board centre at offset_C in the camera frame and its
    face turned towards the camera, then tilted by `tilt` (a rotation in the camera frame)."""
    cal = truth(camera)
    R_WC, p_WC = cal.R_CW.T, -cal.R_CW.T @ cal.t_CW
    R_CG = tilt @ np.array([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])  # face (+z_G) towards the camera
    R_WG = R_WC @ R_CG
    p_WG = p_WC + R_WC @ np.asarray(offset_C)
    return R_WG @ R_GB, p_WG + R_WG @ p_GB, R_WG, p_WG


def render_board(camera: str, R_WG: np.ndarray, p_WG: np.ndarray) -> np.ndarray:
    model, data, renderer = board_scene()
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R_WG.reshape(-1))
    data.mocap_pos[0], data.mocap_quat[0] = p_WG, quat
    mujoco.mj_forward(model, data)
    renderer.update_scene(data, camera=camera)
    return renderer.render()


def intrinsic_views(camera: str) -> list[np.ndarray]:
    views = []
    for (ax, deg), off in zip([("x", 35), ("x", -35), ("y", 35), ("y", -35), ("z", 20), ("x", 25), ("y", -25),
                               ("x", -20)],
                              [(0, 0, 1.6), (0.1, 0.05, 1.7), (-0.1, 0, 1.6), (0.2, -0.1, 1.8), (0, 0.1, 1.5),
                               (-0.25, 0.15, 1.9), (0.3, 0.2, 2.0), (-0.3, -0.2, 1.9)], strict=True):
        tilt = rot(ax, deg) @ rot("z", 10 * len(views))
        _, _, R_WG, p_WG = board_pose_facing(camera, off, tilt)
        views.append(render_board(camera, R_WG, p_WG))
    return views


def pose_view(camera: str):
    """The board at a known pose about 2.2 m in front of the camera, tilted 20 degrees (a frontal board
    leaves its tilt, and with it the camera's position, poorly determined)."""
    R_WB, p_WB, R_WG, p_WG = board_pose_facing(camera, (0.0, 0.1, 2.2), rot("x", 20))
    return render_board(camera, R_WG, p_WG), R_WB, p_WB


def check(cal, camera: str) -> None:
    want = truth(camera)
    assert cal.width == WIDTH and cal.height == HEIGHT
    np.testing.assert_allclose([cal.K[0, 0], cal.K[1, 1]], [want.K[0, 0], want.K[1, 1]], rtol=0.01)
    np.testing.assert_allclose(cal.K[:2, 2], want.K[:2, 2], atol=2.0)  # principal point [px]
    p_WC, want_p_WC = -cal.R_CW.T @ cal.t_CW, -want.R_CW.T @ want.t_CW
    assert np.linalg.norm(p_WC - want_p_WC) < 0.01, (p_WC, want_p_WC)
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(cal.R_CW @ want.R_CW.T)[0]))
    assert angle < 0.5, angle


def test_calibration_of_a_simulated_camera_recovers_focal_length_and_pose():
    views = intrinsic_views("cam_left")
    pose, R_WB, p_WB = pose_view("cam_left")
    cal, intr, ext = calibrate_camera("cam_left", views, pose, BOARD, R_WB, p_WB)
    assert len(intr.used) == len(views) and intr.rms_px < 0.2 and ext.rms_px < 0.2
    check(cal, "cam_left")


def test_corners_come_in_the_board_frame_order_whichever_way_the_board_is_seen():
    """The same board turned by 180 degrees about its normal: the corner finder must still put the origin
    on the corner whose +x +y square is black, so the first corner projects from B's origin."""
    cam = truth("cam_right")
    for roll in (0.0, 180.0):
        _, _, R_WG, p_WG = board_pose_facing("cam_right", (0.0, 0.0, 1.8), rot("z", roll) @ rot("x", 15))
        corners = find_corners(render_board("cam_right", R_WG, p_WG), BOARD)
        assert corners is not None
        R_WB, p_WB = R_WG @ R_GB, p_WG + R_WG @ p_GB
        p_W = p_WB[:, None] + R_WB @ BOARD.points_B.T  # (3, N)
        x = cam.K @ (cam.R_CW @ p_W + cam.t_CW[:, None])
        np.testing.assert_allclose(corners, (x[:2] / x[2]).T, atol=0.5)
        # OpenCV happens to order this board consistently; the orientation step must also undo a
        # reversed or mirrored order, as other OpenCV versions and boards give.
        grid = corners.reshape(BOARD.rows, BOARD.cols, 2)
        gray = cv2.cvtColor(render_board("cam_right", R_WG, p_WG), cv2.COLOR_RGB2GRAY)
        for scrambled in (grid[::-1, ::-1], grid[::-1], grid[:, ::-1]):
            np.testing.assert_array_equal(calibration._orient(gray, scrambled.copy()), grid)


def test_tt_calibrate_writes_a_calibration_file_from_a_folder_of_images(tmp_path, capsys):
    views = intrinsic_views("cam_right")
    folder = tmp_path / "views"
    folder.mkdir()
    for i, view in enumerate(views):
        cv2.imwrite(str(folder / f"view_{i:02d}.png"), cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
    pose, R_WB, p_WB = pose_view("cam_right")
    cv2.imwrite(str(tmp_path / "pose.png"), cv2.cvtColor(pose, cv2.COLOR_RGB2BGR))
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R_WB.reshape(-1))
    out = tmp_path / "cam_right.yaml"
    argv = ["--camera", "cam_right", "--images", str(folder), "--board", "9x6", "--square", "0.1",
            "--pose-image", str(tmp_path / "pose.png"), "--board-pose", *map(str, [*p_WB, *quat]), "--out", str(out)]
    assert calibrate_cli.main(argv) == 0
    assert "wrote" in capsys.readouterr().out
    check(read_calibration(out), "cam_right")
    # the same with the intrinsics reused from that file
    out2 = tmp_path / "again.yaml"
    argv2 = [*argv[:argv.index("--images")], "--intrinsics", str(out), *argv[argv.index("--board"):-1], str(out2)]
    assert calibrate_cli.main(argv2) == 0
    check(read_calibration(out2), "cam_right")


def test_tt_calibrate_says_what_is_wrong(tmp_path, capsys):
    folder = tmp_path / "empty"
    folder.mkdir()
    argv = ["--camera", "cam_left", "--images", str(folder), "--board", "9x6", "--square", "0.1",
            "--pose-image", str(tmp_path / "none.png"), "--board-pose", "0", "0", "0", "1", "0", "0", "0",
            "--out", str(tmp_path / "x.yaml")]
    assert calibrate_cli.main(argv) == 1
    assert "no images" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        calibrate_cli.main(["--camera", "cam_left"])
    assert "missing" in capsys.readouterr().err


def test_tt_calibrate_exports_the_simulated_cameras(tmp_path):
    assert calibrate_cli.main(["--export-sim", str(tmp_path), "--width", "320", "--height", "240"]) == 0
    for name in ("cam_left", "cam_right"):
        cal = read_calibration(tmp_path / f"{name}.yaml")
        world = SimWorld(WorldConfig(render=False, cameras=CameraConfig(width=320, height=240)), seed=0)
        want = world.calibration(name)
        assert (cal.width, cal.height) == (320, 240)
        np.testing.assert_allclose(cal.K, want.K, atol=1e-9)
        np.testing.assert_allclose(cal.R_CW, want.R_CW, atol=1e-12)
        np.testing.assert_allclose(cal.t_CW, want.t_CW, atol=1e-12)
