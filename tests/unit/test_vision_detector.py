"""Ball detector on synthetic images: sub-pixel centres, small balls, windows, and the scene's other
colours (racket, handle, flange, table, lines, net, floor) never taken for the ball."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.vision.detector import BallDetector, DetectorConfig

ORANGE = (255, 115, 0)  #: the ball's rgba 1 0.45 0
SCENE = {  # approximate rendered colours (RGB) of everything else in the scene
    "floor": (102, 102, 109), "table": (13, 51, 115), "line": (242, 242, 242), "net": (20, 20, 20),
    "arm": (200, 200, 200), "racket": (191, 13, 13), "handle": (140, 89, 38), "flange": (255, 255, 0),
    "sky": (0, 0, 0),
}
SS = 8  # supersampling for anti-aliased synthetic discs


def disc_image(uv, radius_px, size=(240, 320), colour=ORANGE, background=SCENE["floor"], shade=True):
    """An anti-aliased disc at sub-pixel centre uv (OpenCV convention), lit from above when `shade`:
    each pixel averages SS x SS samples, the lower half of the ball darker."""
    h, w = size
    img = np.empty((h, w, 3), np.float32)
    img[:] = background
    u0, v0 = max(0, int(uv[0] - radius_px) - 1), max(0, int(uv[1] - radius_px) - 1)
    u1, v1 = min(w, int(uv[0] + radius_px) + 2), min(h, int(uv[1] + radius_px) + 2)
    ys, xs = np.mgrid[v0 * SS:v1 * SS, u0 * SS:u1 * SS]
    u, v = (xs + 0.5) / SS - 0.5, (ys + 0.5) / SS - 0.5
    inside = (u - uv[0]) ** 2 + (v - uv[1]) ** 2 <= radius_px ** 2
    light = 1.0 - 0.45 * np.clip((v - uv[1]) / radius_px, -1, 1) if shade else np.ones_like(u)
    big = np.empty(u.shape + (3,), np.float32)
    big[:] = background
    big[inside] = np.array(colour, np.float32)[None, :] * light[inside][:, None]
    img[v0:v1, u0:u1] = big.reshape(v1 - v0, SS, u1 - u0, SS, 3).mean(axis=(1, 3))
    return img.round().clip(0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def detector():
    return BallDetector()


@pytest.mark.parametrize("radius", [1.2, 2.0, 3.0, 6.0, 12.0])
def test_finds_shaded_balls_of_every_size_with_a_sub_pixel_centre(detector, radius):
    rng = np.random.default_rng(int(radius * 10))
    errors = []
    for _ in range(10):
        uv = rng.uniform((40, 40), (280, 200))
        res = detector.detect(disc_image(uv, radius))
        assert res.best is not None, res.reason
        errors.append(np.hypot(*(res.best.uv_px - uv)))
        assert abs(res.best.radius_px - radius) < max(0.6, 0.15 * radius)
    # shading darkens the lower half; the saturation mask keeps it and the unmixing of coverage from
    # shading keeps the edge pixels honest, so no upward bias
    assert np.median(errors) < 0.08 and max(errors) < 0.2, errors


def test_hard_edged_discs_as_the_renderer_draws_them(detector):
    """The renderer samples pixel centres (no anti-aliasing): centroid error stays a fraction of a pixel."""
    rng = np.random.default_rng(0)
    for radius in (1.1, 1.6, 2.5, 4.0):
        errors = []
        for _ in range(30):
            uv = rng.uniform((20, 20), (300, 220))
            img = np.full((240, 320, 3), SCENE["table"], np.uint8)
            ys, xs = np.mgrid[0:240, 0:320]
            img[(xs - uv[0]) ** 2 + (ys - uv[1]) ** 2 <= radius ** 2] = ORANGE
            res = detector.detect(img)
            assert res.best is not None, (radius, uv, res.reason)
            errors.append(np.hypot(*(res.best.uv_px - uv)))
        assert np.median(errors) < 0.1 + 0.25 / radius, (radius, np.median(errors))


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(sorted(SCENE)), st.sampled_from(sorted(SCENE)), st.floats(1.5, 20), st.floats(0.3, 1.0))
def test_the_scene_s_other_colours_are_never_the_ball(name_a, name_b, radius, light):
    """Discs, bars and squares in every other colour of the scene, at any brightness: no detection.
    Hard edges, as the renderer draws them: on a real camera the blurred edge between yellow and brown
    can hold a fringe of orange pixels, which the triangulation gate (not the detector) has to refuse."""
    img = np.full((120, 160, 3), SCENE[name_a], np.uint8)
    colour = tuple(int(c * light) for c in SCENE[name_b])
    cv2.circle(img, (60, 60), int(radius), colour, -1, cv2.LINE_8)
    cv2.rectangle(img, (100, 20), (110, 100), colour, -1)
    cv2.line(img, (0, 110), (159, 105), SCENE["line"], 2, cv2.LINE_AA)
    res = BallDetector().detect(img)
    assert res.best is None, (name_a, name_b, res.best)


def test_a_ball_in_front_of_the_racket_and_handle_is_found_and_only_it(detector):
    img = np.full((240, 320, 3), SCENE["floor"], np.uint8)
    cv2.circle(img, (200, 120), 25, SCENE["racket"], -1)
    cv2.rectangle(img, (196, 145), (204, 200), SCENE["handle"], -1)
    cv2.circle(img, (150, 180), 5, SCENE["flange"], -1)
    img = np.maximum(img, 0)
    ball = disc_image((60.3, 80.7), 3.0, background=SCENE["floor"])
    img[60:100, 40:80] = ball[60:100, 40:80]
    res = detector.detect(img)
    assert len(res.candidates) == 1
    np.testing.assert_allclose(res.best.uv_px, (60.3, 80.7), atol=0.15)


def test_orange_things_that_are_not_round_are_refused_with_a_reason(detector):
    img = np.full((120, 160, 3), SCENE["table"], np.uint8)
    cv2.rectangle(img, (10, 10), (60, 14), ORANGE, -1)  # a bar
    cv2.rectangle(img, (100, 50), (130, 80), ORANGE, -1)  # a big square
    res = detector.detect(img)
    assert res.best is None
    assert "elongated" in res.reason and "not round" in res.reason
    assert detector.detect(np.zeros((50, 50, 3), np.uint8)).reason == "no ball-coloured pixels"


def test_a_window_limits_the_search_and_ranks_by_distance(detector):
    img = disc_image((50.0, 50.0), 3.0)
    img2 = disc_image((250.0, 180.0), 3.0)
    img = np.where(img2 != SCENE["floor"], img2, img)
    both = detector.detect(img)
    assert len(both.candidates) == 2
    near = detector.detect(img, near_uv_px=np.array([240.0, 170.0]))
    np.testing.assert_allclose(near.best.uv_px, (250, 180), atol=0.2)
    win = detector.detect(img, window=(230, 160, 270, 200))
    assert len(win.candidates) == 1 and win.window == (230, 160, 270, 200)
    np.testing.assert_allclose(win.best.uv_px, (250, 180), atol=0.2)
    assert detector.detect(img, window=(100, 100, 140, 140)).best is None
    assert detector.detect(img, window=(400, 400, 500, 500)).reason == "search window outside the image"
    edge = detector.detect(img, window=(-20, -20, 60, 60))  # clipped to the image
    np.testing.assert_allclose(edge.best.uv_px, (50, 50), atol=0.2)


def test_read_only_images_and_bad_input(detector):
    img = disc_image((30.0, 40.0), 2.5)
    img.setflags(write=False)
    assert detector.detect(img).best is not None
    with pytest.raises(ValueError, match="RGB"):
        detector.detect(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="hue_range"):
        BallDetector(DetectorConfig(hue_range=(30, 10)))


def test_a_wider_hue_range_still_finds_the_ball_without_the_pre_screen():
    wide = BallDetector(DetectorConfig(hue_range=(5, 40)))
    res = wide.detect(disc_image((100.2, 60.6), 3.0))
    np.testing.assert_allclose(res.best.uv_px, (100.2, 60.6), atol=0.15)


@pytest.mark.parametrize("n", [1, 2, 3, 6, 7, 40, 41])
def test_the_detectors_median_is_numpys_bit_for_bit(n):
    from services.vision.detector import _median_rows

    rng = np.random.default_rng(n)
    for _ in range(50):
        x = (rng.integers(0, 256, size=(n, 3)) / rng.uniform(1.0, 300.0)).astype(np.float32)
        expected = np.median(x, axis=0)
        got = _median_rows(x)
        assert got.dtype == expected.dtype and got.tobytes() == expected.tobytes()
