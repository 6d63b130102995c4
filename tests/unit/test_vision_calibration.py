"""Calibration files: OpenCV FileStorage YAML round trip, refusal of bad files naming file and field."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from interfaces.messages import CameraCalibration
from services.vision.calibration import (
    CalibrationError,
    Checkerboard,
    export_calibrations,
    quat_to_matrix,
    read_calibration,
    read_calibrations,
    write_calibration,
)
from sim_bridge.world import CameraConfig, SimWorld, WorldConfig


@pytest.fixture(scope="module")
def sim_cals():
    world = SimWorld(WorldConfig(render=False, cameras=CameraConfig(width=320, height=240)), seed=0)
    return [world.calibration(n) for n in world.config.cameras.names]


def good(**over) -> CameraCalibration:
    fields = dict(stamp_ns=123_456_789_012_345, camera="cam_x", width=640, height=480,
                  K=np.array([[500.0, 0, 319.5], [0, 501.0, 239.5], [0, 0, 1]]),
                  dist=np.array([0.1, -0.05, 0.001, -0.002, 0.01]), R_CW=quat_to_matrix((0.9, 0.1, -0.3, 0.2)),
                  t_CW=np.array([0.1, -0.2, 3.0]))
    fields.update(over)
    return CameraCalibration(**fields)


def test_round_trip_keeps_every_field_exactly(tmp_path):
    cal = good()
    path = write_calibration(tmp_path / "cam_x.yaml", cal, rms_px=0.12)
    text = path.read_text()
    assert text.startswith("%YAML") and "camera_matrix: !!opencv-matrix" in text
    back = read_calibration(path)
    assert back == cal


def test_export_of_the_simulated_cameras_reads_back_identical(tmp_path, sim_cals):
    paths = export_calibrations(sim_cals, tmp_path)
    assert sorted(p.name for p in paths) == ["cam_left.yaml", "cam_right.yaml"]
    cals = read_calibrations(tmp_path)
    for sim in sim_cals:
        assert cals[sim.camera] == sim


def replace_in(path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, text
    path.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize("field, old, new, what", [
    ("camera_matrix", "camera_matrix", "camera_matrx", "missing"),
    ("camera_matrix", "rows: 3", "rows: 1", "rows x cols"),
    ("image_width", "image_width: 640", "image_width: -3", "outside"),
    ("image_height", "image_height: 480", "image_height: 4.5", "integer"),
    ("camera", "camera: cam_x", "camera: \"cam/x\"", "not a valid name"),
    ("distortion_coefficients", "distortion_coefficients", "dist", "missing"),
    ("t_CW", "t_CW: !!opencv-matrix\n   rows: 3", "t_CW: !!opencv-matrix\n   rows: 2", ""),
    ("stamp_ns", "stamp_ns: \"123456789012345\"", "stamp_ns: \"soon\"", "integer"),
])
def test_bad_files_are_refused_naming_the_file_and_the_field(tmp_path, field, old, new, what):
    path = write_calibration(tmp_path / "bad.yaml", good())
    replace_in(path, old, new)
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    assert err.value.field == field and str(path) in str(err.value) and what in err.value.what


def test_non_rotations_and_transposed_intrinsics_are_refused(tmp_path):
    path = write_calibration(tmp_path / "bad.yaml", good())
    text = path.read_text()
    # scale the first row of R_CW: no longer orthonormal
    start = text.index("R_CW")
    data = text.index("data: [", start) + len("data: [")
    first = text[data:text.index(",", data)]
    path.write_text(text[:data] + str(float(first) * 1.1) + text[data + len(first):])
    with pytest.raises(CalibrationError, match=r"field 'R_CW': not a rotation"):
        read_calibration(path)
    path2 = tmp_path / "k.yaml"
    cal = good()
    write_calibration(path2, cal)
    text = path2.read_text()
    start = text.index("camera_matrix")
    data = text.index("data: [", start)
    end = text.index("]", data)
    path2.write_text(text[:data] + "data: [ 500., 0., 0., 0., 501., 0., 319.5, 239.5, 1. " + text[end:])
    with pytest.raises(CalibrationError, match=r"field 'camera_matrix': must be upper triangular"):
        read_calibration(path2)


def test_missing_and_garbage_files_are_refused_clearly(tmp_path):
    with pytest.raises(CalibrationError, match="no such file"):
        read_calibration(tmp_path / "nope.yaml")
    junk = tmp_path / "junk.yaml"
    junk.write_text("this: [is not: {closed\n")
    with pytest.raises(CalibrationError, match="junk.yaml"):
        read_calibration(junk)
    twice = tmp_path / "twice"
    write_calibration(twice / "a.yaml", good())
    write_calibration(twice / "b.yaml", good())
    with pytest.raises(CalibrationError, match="calibrated twice"):
        read_calibrations(twice)


def test_quaternions_follow_mujoco():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        want = np.zeros(9)
        mujoco.mju_quat2Mat(want, q)
        np.testing.assert_allclose(quat_to_matrix(q), want.reshape(3, 3), atol=1e-12)


def test_board_points_and_orientability():
    board = Checkerboard(9, 6, 0.025)
    pts = board.points_B
    assert pts.shape == (54, 3) and np.allclose(pts[1], (0.025, 0, 0)) and np.allclose(pts[9], (0, 0.025, 0))
    assert board.orientable and not Checkerboard(8, 6, 0.025).orientable
    with pytest.raises(ValueError):
        Checkerboard(2, 6, 0.025)
