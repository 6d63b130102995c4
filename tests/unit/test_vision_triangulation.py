"""Triangulation: exact on exact pixels with two or more views, least-squares under noise, gated by the
reprojection residual, lens distortion honoured, and nothing from one view."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.vision.calibration import quat_to_matrix
from services.vision.triangulation import PinholeCamera, _dlt, triangulate, triangulate_gated

K = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])


def look_at(name: str, p_WC, target=(0.0, -0.5, 0.2), dist=(0.0,) * 5) -> PinholeCamera:
    """A camera at p_WC looking at `target`, x to the right, y down (OpenCV)."""
    p_WC, target = np.asarray(p_WC, float), np.asarray(target, float)
    z = target - p_WC
    z /= np.linalg.norm(z)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_CW = np.stack([x, y, z])
    return PinholeCamera(name, 640, 480, K, np.asarray(dist, float), R_CW, -R_CW @ p_WC)


CAMS = {c.name: c for c in [look_at("left", (-2.9, -0.35, 1.7)), look_at("right", (2.9, -0.35, 1.7)),
                            look_at("back", (0.3, -4.5, 2.0)), look_at("high", (1.0, 1.0, 3.5))]}
points = st.tuples(st.floats(-0.8, 0.8), st.floats(-2.2, 1.6), st.floats(-0.2, 0.9)).map(np.array)


@settings(max_examples=60, deadline=None)
@given(points, st.integers(2, 4))
def test_exact_pixels_give_the_point_back(p_W, n):
    cams = list(CAMS.values())[:n]
    tri = triangulate(cams, [c.project(p_W) for c in cams])
    np.testing.assert_allclose(tri.p_W, p_W, atol=1e-7)
    assert tri.max_residual_px < 1e-6 and set(tri.residuals_px) == {c.name for c in cams}


def test_two_views_use_opencv_and_agree_with_the_dlt():
    """Two views go through cv2.triangulatePoints, more through the DLT: the same on exact pixels, close on
    noisy ones, and the Gauss-Newton refinement brings either to the least-squares point."""
    p = np.array([0.3, -1.1, 0.4])
    cams = [CAMS["left"], CAMS["right"]]
    exact = [c.project(p) for c in cams]
    np.testing.assert_allclose(triangulate(cams, exact, refine_iterations=0).p_W, _dlt([c.P for c in cams], exact),
                               atol=1e-9)
    uv = [u + d for u, d in zip(exact, [(0.3, -0.2), (-0.25, 0.3)], strict=True)]
    cv = triangulate(cams, uv, refine_iterations=0).p_W
    assert np.linalg.norm(cv - _dlt([c.P for c in cams], uv)) < 0.003
    refined = triangulate(cams, uv).p_W

    def sq(q):
        return sum(np.sum((c.project(q) - u) ** 2) for c, u in zip(cams, uv, strict=True))

    assert sq(refined) <= sq(cv) + 1e-12
    for d in np.eye(3) * 1e-4:  # a local minimum of the reprojection error
        assert sq(refined) <= min(sq(refined + d), sq(refined - d))


def test_pixel_noise_maps_to_millimetres():
    rng = np.random.default_rng(0)
    errors = []
    for _ in range(300):
        p = rng.uniform((-0.7, -2.0, 0.0), (0.7, 1.4, 0.6))
        cams = [CAMS["left"], CAMS["right"]]
        tri = triangulate(cams, [c.project(p) + rng.normal(0, 0.15, 2) for c in cams])
        errors.append(np.linalg.norm(tri.p_W - p))
    assert np.median(errors) < 0.004, np.median(errors)  # 0.15 px at 400 px focal length, ~3.5 m away


def test_fewer_than_two_views_give_nothing():
    p = np.array([0.0, -1.0, 0.3])
    res = triangulate_gated(CAMS, {"left": CAMS["left"].project(p)}, 2.0)
    assert res.triangulation is None and "fewer than two cameras" in res.reason
    assert triangulate_gated(CAMS, {}, 2.0).triangulation is None
    with pytest.raises(ValueError):
        triangulate([CAMS["left"]], [CAMS["left"].project(p)])
    # a detection from a camera without calibration is not a view
    res = triangulate_gated(CAMS, {"left": CAMS["left"].project(p), "nobody": np.zeros(2)}, 2.0)
    assert res.triangulation is None


def test_the_gate_refuses_inconsistent_pairs_and_drops_an_outlier_among_three():
    p = np.array([0.2, -1.5, 0.35])
    uv = {n: c.project(p) for n, c in CAMS.items()}
    pair = {"left": uv["left"], "right": uv["right"] + (0.0, 12.0)}  # off the epipolar line
    res = triangulate_gated(CAMS, pair, 2.0)
    assert res.triangulation is None and res.rejected_by_gate and "above the gate" in res.reason
    three = {"left": uv["left"], "right": uv["right"], "back": uv["back"] + (25.0, -10.0)}
    res = triangulate_gated(CAMS, three, 2.0)
    assert res.triangulation is not None and res.dropped == ("back",)
    np.testing.assert_allclose(res.triangulation.p_W, p, atol=1e-6)
    assert set(res.triangulation.residuals_px) == {"left", "right"}


def test_a_point_behind_a_camera_is_refused():
    """b looks away from a; a pixel in b of a point behind it (the pinhole formula gives one) must not
    make a fix, however well it fits."""
    cam_a = look_at("a", (-2.0, 0.0, 1.0), target=(0.0, 0.0, 1.0))
    cam_b = look_at("b", (2.0, 0.0, 1.0), target=(4.0, 0.0, 1.0))
    p = np.array([0.0, 0.1, 1.1])
    assert cam_a.depth(p) > 0 > cam_b.depth(p)
    res = triangulate_gated({"a": cam_a, "b": cam_b}, {"a": cam_a.project(p), "b": cam_b.project(p)}, 50.0)
    assert res.triangulation is None and "behind camera b" in res.reason


def test_distortion_is_taken_out_before_and_put_back_for_the_residual():
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
    cams = [look_at("l", (-2.9, -0.35, 1.7), dist=dist), look_at("r", (2.9, -0.35, 1.7), dist=dist)]
    for p in (np.array([0.6, -2.0, 0.1]), np.array([-0.7, 1.5, 0.05]), np.array([0.0, 0.0, 0.5])):
        uv = [c.project(p) for c in cams]
        assert cams[0].distorted
        tri = triangulate(cams, uv)
        np.testing.assert_allclose(tri.p_W, p, atol=1e-5)
        assert tri.max_residual_px < 1e-3
        # ignoring the distortion would be far off near the image edges
        flat = [PinholeCamera(c.name, c.width, c.height, c.K, np.zeros(5), c.R_CW, c.t_CW) for c in cams]
        if np.linalg.norm(uv[0] - K[:2, 2]) > 150:
            assert np.linalg.norm(triangulate(flat, uv).p_W - p) > 0.005


def test_cameras_from_any_calibration_object():
    from interfaces.messages import CameraCalibration

    msg = CameraCalibration(stamp_ns=0, camera="c", width=640, height=480, K=K, dist=np.zeros(5),
                            R_CW=quat_to_matrix((1, 0, 0, 0)), t_CW=np.array([0.0, 0.0, 2.0]))
    cam = PinholeCamera.from_calibration(msg)
    np.testing.assert_allclose(cam.p_WC, (0, 0, -2))
    np.testing.assert_allclose(cam.project(np.zeros(3)), (319.5, 239.5))
    assert cam.depth(np.zeros(3)) == pytest.approx(2.0)
