"""3-D ball position from its pixel positions in two or more calibrated cameras.

Two views go through cv2.triangulatePoints, more through a linear least-squares DLT (the same algebra
with more rows); either result is then polished by a few Gauss-Newton steps on the reprojection error,
because the linear solution weights each camera by the ball's depth in it, not by pixels. The result is
gated by the worst per-camera reprojection residual [px]: a detection that does not fit the others (a
false blob, a ball half hidden) is refused rather than averaged in. With three or more cameras the subsets
with one camera fewer are tried, and so on down to pairs.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np

from interfaces.messages import CameraCalibration

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
"""OpenCV's default is 5 fixed iterations: 0.1 px off near the edge of a strongly distorted image."""


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """One calibrated camera, OpenCV conventions: uv ~ K (R_CW p_W + t_CW), then lens distortion."""

    name: str
    width: int  #: [px]
    height: int  #: [px]
    K: np.ndarray  #: (3, 3) intrinsics [px]
    dist: np.ndarray  #: (5,) distortion k1, k2, p1, p2, k3
    R_CW: np.ndarray  #: (3, 3) rotation W -> C (x right, y down, z along the optical axis)
    t_CW: np.ndarray  #: (3,) origin of W in C [m]

    @classmethod
    def from_calibration(cls, cal: CameraCalibration) -> PinholeCamera:
        """From a calibration message (the bus's, a calibration file's or the simulator's)."""
        return cls(str(cal.camera), int(cal.width), int(cal.height), np.asarray(cal.K, float).reshape(3, 3),
                   np.asarray(cal.dist, float).reshape(-1)[:5], np.asarray(cal.R_CW, float).reshape(3, 3),
                   np.asarray(cal.t_CW, float).reshape(3))

    P: np.ndarray = field(init=False, repr=False)  #: (3, 4) projection K [R_CW | t_CW] (derived)
    distorted: bool = field(init=False, repr=False)  #: any non-zero distortion coefficient (derived)
    p_WC: np.ndarray = field(init=False, repr=False)  #: camera centre in W [m] (derived)
    rvec: np.ndarray = field(init=False, repr=False)  #: Rodrigues vector of R_CW (derived)

    def __post_init__(self) -> None:
        object.__setattr__(self, "P", self.K @ np.hstack([self.R_CW, self.t_CW.reshape(3, 1)]))
        object.__setattr__(self, "distorted", bool(np.any(self.dist != 0.0)))
        object.__setattr__(self, "p_WC", -self.R_CW.T @ self.t_CW)
        object.__setattr__(self, "rvec", cv2.Rodrigues(self.R_CW)[0])

    def depth(self, p_W: np.ndarray) -> float:
        """Distance of p_W in front of the camera along its optical axis [m] (negative: behind)."""
        return float(self.R_CW[2] @ p_W + self.t_CW[2])

    def project(self, p_W: np.ndarray) -> np.ndarray:
        """Pixel (u, v) [px] of the world point p_W [m], with distortion."""
        if self.distorted:
            uv, _ = cv2.projectPoints(np.asarray(p_W, float).reshape(1, 3), self.rvec, self.t_CW, self.K,
                                      self.dist)
            return uv.reshape(2)
        x = self.P @ np.append(p_W, 1.0)
        return x[:2] / x[2]

    def undistort(self, uv_px: np.ndarray) -> np.ndarray:
        """The pixel (u, v) [px] the point would have in an ideal pinhole camera with the same K."""
        if not self.distorted:
            return np.asarray(uv_px, float)
        pts = cv2.undistortPoints(np.asarray(uv_px, float).reshape(1, 1, 2), self.K, self.dist, P=self.K,
                                  criteria=_UNDISTORT_CRITERIA)
        return pts.reshape(2)


@dataclass(frozen=True)
class Triangulation:
    """A triangulated point and how well it fits each camera."""

    p_W: np.ndarray  #: (3,) [m]
    residuals_px: dict[str, float]  #: camera -> reprojection error [px]

    @property
    def max_residual_px(self) -> float:
        return max(self.residuals_px.values())


def _dlt(P: list[np.ndarray], uv: list[np.ndarray]) -> np.ndarray:
    """Linear least squares (DLT) point from n >= 2 views: the null vector of the stacked constraints."""
    rows = []
    for Pi, (u, v) in zip(P, uv, strict=True):
        rows.append(u * Pi[2] - Pi[0])
        rows.append(v * Pi[2] - Pi[1])
    A = np.array(rows)
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    X = np.linalg.svd(A)[2][-1]
    return X[:3] / X[3]


def _refine(P: list[np.ndarray], uv: list[np.ndarray], p_W: np.ndarray, iterations: int) -> np.ndarray:
    """Gauss-Newton on the pinhole reprojection error (undistorted pixels): the maximum-likelihood point
    under equal pixel noise in every camera."""
    Ps, target = np.stack(P), np.stack(uv)  # (n, 3, 4), (n, 2)
    for _ in range(iterations):
        x = Ps[:, :, :3] @ p_W + Ps[:, :, 3]  # (n, 3) homogeneous pixels
        z = x[:, 2:3]
        r = (x[:, :2] / z - target).reshape(-1)
        J = ((Ps[:, :2, :3] * z[:, :, None] - x[:, :2, None] * Ps[:, 2:3, :3]) / (z * z)[:, :, None]).reshape(-1, 3)
        step = np.linalg.solve(J.T @ J, -J.T @ r)
        p_W = p_W + step
        if float(step @ step) < 1e-16:
            break
    return p_W


def triangulate(cameras: list[PinholeCamera], uv_px: list[np.ndarray], refine_iterations: int = 3) -> Triangulation:
    """The point seen at uv_px[i] [px] (raw, distorted pixels) by cameras[i]; at least two views."""
    if len(cameras) != len(uv_px) or len(cameras) < 2:
        raise ValueError(f"triangulation needs two or more views with one pixel each, got {len(cameras)} "
                         f"cameras and {len(uv_px)} pixels")
    ideal = [cam.undistort(uv) for cam, uv in zip(cameras, uv_px, strict=True)]
    P = [cam.P for cam in cameras]
    if len(cameras) == 2:
        X = cv2.triangulatePoints(P[0], P[1], ideal[0].reshape(2, 1), ideal[1].reshape(2, 1)).reshape(4)
        p_W = X[:3] / X[3]
    else:
        p_W = _dlt(P, ideal)
    if refine_iterations:
        p_W = _refine(P, ideal, p_W, refine_iterations)
    residuals = {cam.name: float(np.linalg.norm(cam.project(p_W) - np.asarray(uv, float)))
                 for cam, uv in zip(cameras, uv_px, strict=True)}
    return Triangulation(p_W, residuals)


@dataclass(frozen=True)
class GatedResult:
    """The outcome of a gated triangulation: a point, or None and why."""

    triangulation: Triangulation | None
    reason: str  #: "" when accepted
    rejected_by_gate: bool = False  #: refused because a residual exceeded the gate
    dropped: tuple[str, ...] = ()  #: cameras left out as outliers


def triangulate_gated(cameras: Mapping[str, PinholeCamera], uv_px: Mapping[str, np.ndarray],
                      max_residual_px: float, refine_iterations: int = 3) -> GatedResult:
    """Triangulate the detections `uv_px` (camera -> pixel), accept only if every camera's residual is
    within max_residual_px [px] and the point is in front of every camera. With more than two views and a
    failed gate, the subsets with one camera fewer are tried (leave-one-out: an outlier drags the joint
    fit, so the worst residual of the full set need not be the outlier's) and the best passing one kept."""
    names = [n for n in uv_px if n in cameras]
    if len(names) < 2:
        return GatedResult(None, f"fewer than two cameras see the ball ({', '.join(names) or 'none'})")
    uv = {n: np.asarray(uv_px[n], float) for n in names}
    first_failure = ""
    for size in range(len(names), 1, -1):
        passed: list[Triangulation] = []
        for subset in itertools.combinations(names, size):
            tri = triangulate([cameras[n] for n in subset], [uv[n] for n in subset], refine_iterations)
            why = _gate(cameras, subset, tri, max_residual_px)
            if not why:
                passed.append(tri)
            elif not first_failure:
                first_failure = why
        if passed:
            best = min(passed, key=lambda t: t.max_residual_px)
            return GatedResult(best, "", False, tuple(n for n in names if n not in best.residuals_px))
    return GatedResult(None, first_failure, True)


def _gate(cameras: Mapping[str, PinholeCamera], names: tuple[str, ...], tri: Triangulation,
          max_residual_px: float) -> str:
    """Why a triangulation is refused ("" if it passes)."""
    behind = [n for n in names if cameras[n].depth(tri.p_W) <= 0.0]
    if behind:
        return f"triangulated point behind camera {behind[0]}"
    worst = max(names, key=lambda n: tri.residuals_px[n])
    if tri.residuals_px[worst] > max_residual_px:
        return f"reprojection error {tri.residuals_px[worst]:.2f} px in {worst} above the gate {max_residual_px:g} px"
    return ""
