"""2-D ball detection in one camera image: colour threshold, morphology, blobs, shape check, sub-pixel centre.

Why this shape of pipeline: the ball is the only saturated orange thing in the scene, but it is small
(3-8 px across at the default resolution), so every step is chosen to keep small blobs intact and their
centre unbiased:

- HSV threshold on hue and saturation with a low value floor. Saturation, not brightness, separates the
  ball (S ~ 1 however it is lit) from the brown racket handle (same hue, S ~ 0.73), and the low value
  floor keeps the shaded lower half of the ball in the mask; a brightness threshold would cut it off and
  bias the centre upward by about half a pixel. Hue keeps out the red racket face (H ~ 0) and the yellow
  flange (H ~ 30 on OpenCV's 0..180 scale).
- Closing (fills highlight holes) but no opening by default: an opening erases a 2-px ball.
- Connected components give each blob's area and bounding box; a blob is kept if its area is within
  bounds and it is round: bounding box aspect near 1 and area near that of the box's inscribed disc.
- Sub-pixel centre: moments of each pixel's coverage by the ball over the blob grown by one pixel, the
  coverage unmixed from the local background and the ball's shading (see `_subpixel_centre`). On a real
  camera the partly covered edge pixels then pull the centre by their coverage (~0.02 px on blurred
  synthetic discs against ~0.15 px for a binary mask); on the renderer's hard-edged discs it reduces to
  the binary centroid.

Pixel convention: OpenCV's, pixel centres on integer coordinates, (u, v) = (column, row). Images are RGB.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


def _median_rows(x: np.ndarray) -> np.ndarray:
    """np.median(x, axis=0) of an (n >= 1, k) float array without NaNs, bit for bit (the same partition, the
    same mean of the middle one or two in x's dtype), at a third of its cost: np.median's generic bookkeeping
    was ~15 % of the detector's time per frame set."""
    n = x.shape[0]
    h = n // 2
    if n % 2:
        return np.partition(x, h, axis=0)[h]
    part = np.partition(x, (h - 1, h), axis=0)
    return (part[h - 1] + part[h]) / 2


@dataclass(frozen=True)
class DetectorConfig:
    """Thresholds of the ball detector. The defaults fit the simulated orange ball (rgba 1 0.45 0)."""

    hue_range: tuple[int, int] = (7, 26)  #: accepted hue, OpenCV scale 0..180 (degrees / 2)
    sat_min: int = 200  #: minimum saturation 0..255 (handle ~185, ball >= 235 in the sim)
    sat_soft: int = 60  #: soft-mask ramp width below sat_min for the sub-pixel centre
    val_min: int = 50  #: minimum value 0..255: dark enough to keep the shaded half of the ball
    close_px: int = 3  #: closing kernel size [px], 0 for none
    open_px: int = 0  #: opening kernel size [px], 0 for none (an opening erases a 2-px ball)
    min_area_px: int = 2  #: smallest blob [px^2] in a whole-image search
    min_area_window_px: int = 1  #: smallest blob [px^2] in a tracking window, where a lone ball-coloured
    #: pixel next to the predicted position is the far ball, not noise (a 2-px-wide ball can cover one)
    max_area_px: int = 5000  #: largest blob [px^2]
    min_aspect: float = 0.5  #: min(w, h) / max(w, h) of the blob's bounding box
    fill_range: tuple[float, float] = (0.6, 1.2)  #: area / (pi/4 max(w, h)^2): a disc ~1, a square 1.27
    small_px: int = 8  #: blobs narrower than this [px] are too coarse for the fill check above...
    small_fill_range: tuple[float, float] = (0.45, 1.3)  #: ...and get this one (a 2x2 ball has 1.27)
    max_candidates: int = 3  #: blobs returned per image, best first


@dataclass(frozen=True)
class Detection:
    """One ball candidate in one image."""

    uv_px: np.ndarray  #: (2,) sub-pixel centre (u, v) [px], OpenCV convention
    radius_px: float  #: radius of the disc with the blob's area [px]
    area_px: int  #: blob area [px^2]
    fill: float  #: area / area of the disc inscribed in max(w, h): roundness, 1 for a disc


@dataclass(frozen=True)
class DetectionResult:
    """All candidates found in one image (best first), or none and why."""

    candidates: tuple[Detection, ...]
    reason: str  #: "" when there are candidates, otherwise why not
    window: tuple[int, int, int, int] | None  #: (u0, v0, u1, v1) searched [px], None = whole image

    @property
    def best(self) -> Detection | None:
        return self.candidates[0] if self.candidates else None


class BallDetector:
    """Finds the orange ball in RGB images of one camera. Stateless apart from its configuration."""

    _CELL_PX = 16  #: grid cell for grouping pre-screened pixels into search boxes [px]
    _UNMIX_MIN_BG = 40.0  #: darker backgrounds cannot tell coverage from shading [RGB levels]
    _UNMIX_MAX_SPREAD = 12.0  #: a ring more mixed than this is no single background [RGB levels]
    _UNMIX_MAX_RESIDUAL = 20.0  #: pixels the ball/background mix explains worse fall back [RGB levels]

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = c = config or DetectorConfig()
        if not 0 <= c.hue_range[0] <= c.hue_range[1] <= 180:
            raise ValueError(f"hue_range {c.hue_range} must be within 0..180 and ordered")
        self._lo = np.array([c.hue_range[0], c.sat_min, c.val_min], np.uint8)
        self._hi = np.array([c.hue_range[1], 255, 255], np.uint8)
        self._close = np.ones((c.close_px, c.close_px), np.uint8) if c.close_px > 1 else None
        self._open = np.ones((c.open_px, c.open_px), np.uint8) if c.open_px > 1 else None
        self._grow = np.ones((3, 3), np.uint8)
        self._ring = np.ones((7, 7), np.uint8)
        self._pre_lo = np.array([c.val_min, 0, 0], np.uint8)  # RGB superset of the HSV mask, see
        self._pre_hi = np.array([255, 255, 255 - c.sat_min], np.uint8)  # _candidate_boxes

    def detect(self, image_rgb: np.ndarray, window: tuple[int, int, int, int] | None = None,
               near_uv_px: np.ndarray | None = None) -> DetectionResult:
        """Ball candidates in `image_rgb` (H, W, 3) uint8, searched in `window` (u0, v0, u1, v1) [px,
        exclusive end] or the whole image. With `near_uv_px`, candidates are ranked by distance to it,
        otherwise by area."""
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
            raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image_rgb.shape} {image_rgb.dtype}")
        h, w = image_rgb.shape[:2]
        if window is not None:
            u0, v0 = max(0, int(window[0])), max(0, int(window[1]))
            u1, v1 = min(w, int(window[2])), min(h, int(window[3]))
            if u1 - u0 < 1 or v1 - v0 < 1:
                return DetectionResult((), "search window outside the image", (u0, v0, u1, v1))
            window = (u0, v0, u1, v1)
            boxes = [window]
        else:
            boxes = self._candidate_boxes(image_rgb)
            if not boxes:
                return DetectionResult((), "no ball-coloured pixels", None)
        found: list[Detection] = []
        rejected: dict[str, int] = {}
        min_area = self.config.min_area_window_px if window is not None else self.config.min_area_px
        for box in boxes:
            self._detect_in(image_rgb, box, found, rejected, min_area)
        if not found:
            if not rejected:
                return DetectionResult((), "no ball-coloured pixels", window)
            return DetectionResult((), "blobs rejected: " + ", ".join(f"{n} {why}" for why, n in rejected.items()),
                                   window)
        if near_uv_px is not None:
            found.sort(key=lambda d: float(np.hypot(*(d.uv_px - near_uv_px))))
        else:
            found.sort(key=lambda d: -d.area_px)
        return DetectionResult(tuple(found[:self.config.max_candidates]), "", window)

    def _candidate_boxes(self, image_rgb: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Boxes (u0, v0, u1, v1) [px] that hold every pixel the HSV threshold can accept, found cheaply.

        Why: a full-frame HSV conversion and labelling costs ~1-3 ms at 640x480, the RGB box test below
        ~0.3 ms. For hues below 60 degrees R is the largest channel and B the smallest, so S >= sat_min
        and V >= val_min imply R >= val_min and B <= 255 - sat_min: a superset of the real mask. Its
        pixels are grouped on a coarse grid; each group's box, padded, is then searched exactly.
        """
        c = self.config
        h, w = image_rgb.shape[:2]
        if c.hue_range[1] > 30:  # beyond 60 degrees the R >= G >= B argument fails: search everything
            return [(0, 0, w, h)]
        pre = cv2.inRange(image_rgb, self._pre_lo, self._pre_hi)
        pts = cv2.findNonZero(pre)
        if pts is None:
            return []
        pts = pts.reshape(-1, 2)
        if len(pts) > 0.25 * h * w:  # most of the image is orange-ish: just search it all
            return [(0, 0, w, h)]
        cell = self._CELL_PX
        grid = np.zeros((h // cell + 1, w // cell + 1), np.uint8)
        grid[pts[:, 1] // cell, pts[:, 0] // cell] = 255
        n, labels, _, _ = cv2.connectedComponentsWithStats(grid, connectivity=8)
        cell_label = labels[pts[:, 1] // cell, pts[:, 0] // cell]
        pad = max(4, c.close_px)  # the centre needs a 3-px ring of background around the blob
        boxes = []
        for k in range(1, n):
            sel = pts[cell_label == k]
            (x0, y0), (x1, y1) = sel.min(axis=0), sel.max(axis=0)
            boxes.append((max(0, int(x0) - pad), max(0, int(y0) - pad), min(w, int(x1) + 1 + pad),
                          min(h, int(y1) + 1 + pad)))
        return boxes

    def _detect_in(self, image_rgb: np.ndarray, box: tuple[int, int, int, int], found: list[Detection],
                   rejected: dict[str, int], min_area: int) -> None:
        """The exact pipeline (HSV threshold, morphology, blobs, shape, centre) inside one box."""
        u0, v0, u1, v1 = box
        rgb = image_rgb[v0:v1, u0:u1]
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        mask = cv2.inRange(hsv, self._lo, self._hi)
        if not cv2.countNonZero(mask):
            return
        if self._close is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._close)
        if self._open is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._open)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for k in range(1, n):
            bx, by, bw, bh, area = (int(s) for s in stats[k])
            why = self._shape_reject(bw, bh, area, min_area)
            if why:
                rejected[why] = rejected.get(why, 0) + 1
                continue
            uv = self._subpixel_centre(rgb, hsv, labels, k, bx, by, bw, bh)
            found.append(Detection(uv + (u0, v0), math.sqrt(area / math.pi), area,
                                   area / (0.25 * math.pi * max(bw, bh) ** 2)))

    def _shape_reject(self, bw: int, bh: int, area: int, min_area: int) -> str:
        """Why a blob of bounding box bw x bh [px] and `area` [px^2] is not the ball ("" if it may be)."""
        c = self.config
        if area < min_area:
            return "too small"
        if area > c.max_area_px:
            return "too large"
        if min(bw, bh) / max(bw, bh) < c.min_aspect:
            return "elongated"
        fill = area / (0.25 * math.pi * max(bw, bh) ** 2)
        lo, hi = c.fill_range if max(bw, bh) >= c.small_px else c.small_fill_range
        if not lo <= fill <= hi:
            return "not round"
        return ""

    def _subpixel_centre(self, rgb: np.ndarray, hsv: np.ndarray, labels: np.ndarray, k: int, bx: int, by: int,
                         bw: int, bh: int) -> np.ndarray:
        """Centre (u, v) [px] of blob k: moments of each pixel's ball coverage over the blob grown by 1 px.

        Coverage comes from unmixing: an edge pixel is p = a L b + (1 - a) g, with b the ball's colour
        direction, L its shading and g the background (median of a ring around the blob). Solving
        p - g = (a L) b - a g for (a L, a) separates coverage from shading, so neither the partly covered
        edge pixels of a blurred or anti-aliased ball nor its shaded half bias the centre. Where that is
        not possible (a dark or mixed background, pixels the model does not explain) a pixel's weight is
        its saturation ramp instead; on the renderer's hard-edged discs both reduce to the blob's centroid.
        """
        c = self.config
        h, w = hsv.shape[:2]
        x0, y0 = max(0, bx - 3), max(0, by - 3)
        x1, y1 = min(w, bx + bw + 3), min(h, by + bh + 3)
        blob = (labels[y0:y1, x0:x1] == k).astype(np.uint8)
        region = cv2.dilate(blob, self._grow) > 0
        other = (labels[y0:y1, x0:x1] > 0) & ~blob.astype(bool)
        ring = (cv2.dilate(blob, self._ring) > 0) & ~region & ~other
        patch = hsv[y0:y1, x0:x1]
        hue, sat, val = patch[..., 0], patch[..., 1].astype(np.float32), patch[..., 2]
        ok = (hue >= c.hue_range[0]) & (hue <= c.hue_range[1]) & (val >= c.val_min) & region & ~other
        soft = max(c.sat_soft, 1)
        weight = np.clip((sat - (c.sat_min - soft)) / soft, 0.0, 1.0) * ok
        colours = rgb[y0:y1, x0:x1].astype(np.float32)
        if np.count_nonzero(ring) >= 6:
            bg = colours[ring]
            g = _median_rows(bg)
            spread = float(np.abs(bg - g).mean())
            if float(g @ g) >= self._UNMIX_MIN_BG ** 2 and spread <= self._UNMIX_MAX_SPREAD:
                core = colours[blob > 0]  # the ball's colour direction: the median chromaticity, so
                b = _median_rows(core / np.maximum(np.sqrt((core * core).sum(axis=1, keepdims=True)), 1e-6))
                b /= max(float(np.sqrt(b @ b)), 1e-6)  # that highlights do not set it
                sel = region & ~other
                pts = colours[sel] - g  # (n, 3)
                # least squares p - g = (a L) b - a g through the 2x2 normal equations
                bb, bg_, gg = float(b @ b), float(-(b @ g)), float(g @ g)
                det = bb * gg - bg_ * bg_
                if det > 1e-6:
                    rb, rg = pts @ b, -(pts @ g)
                    shade = (gg * rb - bg_ * rg) / det  # a L per pixel
                    cover = (bb * rg - bg_ * rb) / det  # a per pixel
                    fit = np.outer(shade, b) - np.outer(cover, g)
                    residual = np.sqrt(((pts - fit) ** 2).sum(axis=1))
                    # A dark pixel (the net beside the ball) fits "covered by an unlit ball": the ball's
                    # brightness L it implies must be one the threshold would accept.
                    lit = (cover < 0.05) | (shade >= c.val_min * np.maximum(cover, 0.0))
                    explained = (residual <= self._UNMIX_MAX_RESIDUAL) & lit
                    weight[sel] = np.where(explained, np.clip(cover, 0.0, 1.0), weight[sel])
        total = float(weight.sum())
        if total <= 0.0:  # the closing filled the blob; fall back to its binary centroid
            weight = blob.astype(np.float32)
            total = float(weight.sum())
        weight = weight.astype(np.float64)  # so the centre does not depend on the crop it came from
        u = float(weight.sum(axis=0) @ np.arange(x0, x1, dtype=np.float64)) / total
        v = float(weight.sum(axis=1) @ np.arange(y0, y1, dtype=np.float64)) / total
        return np.array([u, v])
