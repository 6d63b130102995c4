"""Camera calibration: OpenCV FileStorage YAML files, export of the simulated cameras, and calibration of
real cameras from checkerboard images.

File format (one camera per file, OpenCV's own YAML, the names of OpenCV's calibration sample):

    %YAML 1.2                      # OpenCV 5 writes 1.2, OpenCV 4 "%YAML:1.0"; both read
    ---
    camera: cam_left               # name, the <name> of tt/sim/camera/<name>/frame
    image_width: 640               # [px]
    image_height: 480              # [px]
    camera_matrix: !!opencv-matrix # K [px]: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixel centres on integers
    distortion_coefficients: ...   # (5, 1): k1, k2, p1, p2, k3
    R_CW: !!opencv-matrix          # (3, 3) rotation W -> camera (x right, y down, z along the optical axis)
    t_CW: !!opencv-matrix          # (3, 1) [m]: origin of W in the camera frame; p_C = R_CW p_W + t_CW
    stamp_ns: 0                    # (optional) time from which the calibration holds [ns]
    rms_px: 0.12                   # (optional) reprojection RMS of the calibration [px]

Checkerboard frame B (for the board's known pose in W): origin at an inner corner, x along a row of inner
corners, y along a column, z = x cross y, into the board (away from the printed face). Of the two inner
corners that could be the origin (the board looks the same turned by 180 degrees), it is the one whose
+x +y square is black; that needs cols + rows (inner corners) odd, e.g. 9 x 6. Object points are
p_B = (i s, j s, 0), i = 0..cols-1 along x, j = 0..rows-1 along y, s the square size [m].
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from interfaces.codec import NAME_RE, FieldError
from interfaces.messages import CameraCalibration

ROTATION_TOL = 1e-6


class CalibrationError(ValueError):
    """A calibration file or input that cannot be used: names the file and the field."""

    def __init__(self, path: str | Path, field: str, what: str) -> None:
        super().__init__(f"{path}: field '{field}': {what}")
        self.path = str(path)
        self.field = field
        self.what = what


# ---- files ---------------------------------------------------------------------------------------------
def write_calibration(path: str | Path, cal: CameraCalibration, rms_px: float | None = None) -> Path:
    """Write one camera's calibration as OpenCV FileStorage YAML (see the module docstring)."""
    msg = cal
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    if not fs.isOpened():
        raise CalibrationError(path, "-", "cannot open the file for writing")
    try:
        fs.write("camera", msg.camera)
        fs.write("image_width", msg.width)
        fs.write("image_height", msg.height)
        fs.write("camera_matrix", np.asarray(msg.K, np.float64))
        fs.write("distortion_coefficients", np.asarray(msg.dist, np.float64).reshape(5, 1))
        fs.write("R_CW", np.asarray(msg.R_CW, np.float64))
        fs.write("t_CW", np.asarray(msg.t_CW, np.float64).reshape(3, 1))
        fs.write("stamp_ns", str(msg.stamp_ns))  # a string: FileStorage ints are 32 bit
        if rms_px is not None:
            fs.write("rms_px", float(rms_px))
    finally:
        fs.release()
    return path


def _matrix(fs: cv2.FileStorage, path: Path, name: str, shapes: Sequence[tuple[int, int]]) -> np.ndarray:
    node = fs.getNode(name)
    if node.empty() or node.isNone():
        raise CalibrationError(path, name, "missing")
    if not node.isMap():
        raise CalibrationError(path, name, "expected an !!opencv-matrix")
    try:
        m = node.mat()
    except cv2.error:
        m = None
    if m is None:
        raise CalibrationError(path, name, "not a readable !!opencv-matrix (do rows x cols match the data?)")
    m = np.asarray(m, np.float64)
    if m.ndim == 1:
        m = m.reshape(-1, 1)
    if tuple(m.shape) not in shapes:
        raise CalibrationError(path, name, f"shape {m.shape[0]}x{m.shape[1]}, expected "
                                           + " or ".join(f"{r}x{c}" for r, c in shapes))
    if not np.all(np.isfinite(m)):
        raise CalibrationError(path, name, "not finite")
    return m


def _int(fs: cv2.FileStorage, path: Path, name: str, lo: int, hi: int) -> int:
    node = fs.getNode(name)
    if node.empty() or node.isNone():
        raise CalibrationError(path, name, "missing")
    if not node.isInt():
        raise CalibrationError(path, name, "expected an integer")
    value = int(node.real())
    if not lo <= value <= hi:
        raise CalibrationError(path, name, f"{value} outside {lo}..{hi}")
    return value


def read_calibration(path: str | Path) -> CameraCalibration:
    """Read and check one camera's calibration file; any problem raises CalibrationError naming the file
    and the field."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(path, "-", "no such file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the parser's errors surface as either
        raise CalibrationError(path, "-", f"not an OpenCV FileStorage file ({str(exc).strip()[-80:]})") from None
    if not fs.isOpened():
        raise CalibrationError(path, "-", "cannot be opened as an OpenCV FileStorage file")
    try:
        node = fs.getNode("camera")
        if node.empty() or not node.isString():
            raise CalibrationError(path, "camera", "missing or not a string")
        camera = node.string()
        if not NAME_RE.fullmatch(camera):
            raise CalibrationError(path, "camera", f"{camera!r} is not a valid name ({NAME_RE.pattern})")
        width = _int(fs, path, "image_width", 1, 8192)
        height = _int(fs, path, "image_height", 1, 8192)
        K = _matrix(fs, path, "camera_matrix", [(3, 3)])
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(path, "camera_matrix", "focal lengths fx, fy must be positive")
        if abs(K[1, 0]) > 1e-9 or np.abs(K[2] - (0.0, 0.0, 1.0)).max() > 1e-9:
            raise CalibrationError(path, "camera_matrix", "must be upper triangular with last row 0 0 1")
        dist = _matrix(fs, path, "distortion_coefficients", [(4, 1), (5, 1), (1, 4), (1, 5)]).reshape(-1)
        dist = np.pad(dist, (0, 5 - dist.size))
        R = _matrix(fs, path, "R_CW", [(3, 3)])
        if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOL or np.linalg.det(R) <= 0:
            raise CalibrationError(path, "R_CW", f"not a rotation (orthonormal, det +1, tolerance {ROTATION_TOL})")
        t = _matrix(fs, path, "t_CW", [(3, 1), (1, 3)]).reshape(3)
        stamp_ns = 0
        node = fs.getNode("stamp_ns")
        if not node.empty() and not node.isNone():
            text = node.string() if node.isString() else str(int(node.real()))
            if not text.isdigit():
                raise CalibrationError(path, "stamp_ns", f"{text!r} is not a non-negative integer [ns]")
            stamp_ns = int(text)
    finally:
        fs.release()
    try:
        return CameraCalibration(stamp_ns=stamp_ns, camera=camera, width=width, height=height, K=K, dist=dist,
                                 R_CW=R, t_CW=t)
    except FieldError as exc:
        raise CalibrationError(path, exc.path, exc.what) from None


def read_calibrations(paths: str | Path | Iterable[str | Path]) -> dict[str, CameraCalibration]:
    """Calibrations by camera name from files, or from every *.yaml / *.yml in a folder."""
    if isinstance(paths, str | Path) and Path(paths).is_dir():
        paths = sorted([*Path(paths).glob("*.yaml"), *Path(paths).glob("*.yml")])
    elif isinstance(paths, str | Path):
        paths = [paths]
    out: dict[str, CameraCalibration] = {}
    for p in paths:
        cal = read_calibration(p)
        if cal.camera in out:
            raise CalibrationError(p, "camera", f"{cal.camera!r} is calibrated twice")
        out[cal.camera] = cal
    return out


def export_calibrations(calibrations: Iterable[Any], folder: str | Path) -> list[Path]:
    """Write each calibration (e.g. SimWorld.calibration(name) for every camera) to <folder>/<camera>.yaml."""
    return [write_calibration(Path(folder) / f"{c.camera}.yaml", c) for c in calibrations]


# ---- checkerboards -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Checkerboard:
    """A checkerboard target: inner corners per row (cols) and per column (rows), square size [m]."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3 or not self.square_m > 0:
            raise ValueError(f"checkerboard needs at least 3 x 3 inner corners and a positive square size, "
                             f"got {self.cols} x {self.rows}, {self.square_m} m")

    @property
    def points_B(self) -> np.ndarray:
        """(rows*cols, 3) inner corners in the board frame B [m], row by row."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=1) * self.square_m

    @property
    def orientable(self) -> bool:
        """Whether the origin can be told from the corner 180 degrees away (cols + rows odd)."""
        return (self.cols + self.rows) % 2 == 1


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def find_corners(image: np.ndarray, board: Checkerboard, orient: bool = True) -> np.ndarray | None:
    """Sub-pixel inner corners (rows*cols, 2) [px] of `board` in an RGB or grey image, row by row in the
    board frame's order (see the module docstring) when `orient`; None if the board is not found."""
    gray = _gray(image)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
    if not ok:
        return None
    c = corners.reshape(board.rows, board.cols, 2)
    # Sub-pixel window: under half the smallest corner spacing, so no window holds two corners.
    spacing = min(np.linalg.norm(np.diff(c, axis=1), axis=2).min(), np.linalg.norm(np.diff(c, axis=0), axis=2).min())
    win = int(max(2, min(11, math.floor(spacing / 2 - 1))))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), criteria)
    c = corners.reshape(board.rows, board.cols, 2).astype(np.float64)
    if orient:
        c = _orient(gray, c)
    return c.reshape(-1, 2)


def _orient(gray: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Put the corner grid (rows, cols, 2) into the board frame's order: right-handed as seen from the
    printed face, origin's +x +y square black."""
    x_dir, y_dir = c[0, 1] - c[0, 0], c[1, 0] - c[0, 0]
    if x_dir[0] * y_dir[1] - x_dir[1] * y_dir[0] < 0:  # mirrored order: flip the rows
        c = c[::-1]

    def level(a: np.ndarray) -> float:
        u, v = a
        return float(cv2.getRectSubPix(gray, (3, 3), (float(u), float(v))).mean())

    first = level(c[:2, :2].reshape(-1, 2).mean(axis=0))
    beside = level(c[:2, 1:3].reshape(-1, 2).mean(axis=0))
    if first > beside:  # the origin's square is the white one: the board is seen turned by 180 degrees
        c = c[::-1, ::-1]
    return c


@dataclass(frozen=True)
class Intrinsics:
    """Result of an intrinsic calibration."""

    K: np.ndarray  #: (3, 3) [px]
    dist: np.ndarray  #: (5,)
    width: int  #: [px]
    height: int  #: [px]
    rms_px: float  #: reprojection RMS over all corners [px]
    used: tuple[int, ...]  #: indices of the images in which the board was found


def calibrate_intrinsics(images: Sequence[np.ndarray], board: Checkerboard, flags: int = cv2.CALIB_FIX_K3,
                         min_views: int = 5) -> Intrinsics:
    """K and distortion from several views of the board (tilted in different directions; the more the
    focal length is to be right, the more the board must be foreshortened). `flags`: cv2.calibrateCamera's."""
    if not images:
        raise ValueError("no images")
    h, w = images[0].shape[:2]
    obj, img, used = [], [], []
    for n, image in enumerate(images):
        if image.shape[:2] != (h, w):
            raise ValueError(f"image {n} is {image.shape[1]}x{image.shape[0]}, the first one {w}x{h}")
        corners = find_corners(image, board, orient=False)
        if corners is not None:
            obj.append(board.points_B.astype(np.float32))
            img.append(corners.astype(np.float32).reshape(-1, 1, 2))
            used.append(n)
    if len(used) < min_views:
        raise ValueError(f"board {board.cols}x{board.rows} found in {len(used)} of {len(images)} images, "
                         f"need at least {min_views}")
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, (w, h), None, None, flags=flags)
    return Intrinsics(K, np.asarray(dist, float).reshape(-1)[:5], w, h, float(rms), tuple(used))


def quat_to_matrix(q_wxyz: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), MuJoCo's order."""
    w, x, y, z = np.asarray(q_wxyz, float) / np.linalg.norm(q_wxyz)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@dataclass(frozen=True)
class Extrinsics:
    """Camera pose in W from one view of the board at a known pose."""

    R_CW: np.ndarray  #: (3, 3)
    t_CW: np.ndarray  #: (3,) [m]
    rms_px: float  #: reprojection RMS of the board corners [px]

    @property
    def p_WC(self) -> np.ndarray:
        """Camera centre in W [m]."""
        return -self.R_CW.T @ self.t_CW


def extrinsics_from_board(image: np.ndarray, board: Checkerboard, K: np.ndarray, dist: np.ndarray,
                          R_WB: np.ndarray, p_WB: np.ndarray) -> Extrinsics:
    """R_CW, t_CW from an image of the board whose frame B sits at (R_WB, p_WB [m]) in W."""
    if not board.orientable:
        raise ValueError(f"a {board.cols}x{board.rows} board looks the same turned by 180 degrees; use one with "
                         f"cols + rows odd for extrinsics")
    corners = find_corners(image, board, orient=True)
    if corners is None:
        raise ValueError(f"board {board.cols}x{board.rows} not found in the pose image")
    obj = board.points_B
    ok, rvec, tvec = cv2.solvePnP(obj, corners, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("solvePnP failed on the pose image")
    rvec, tvec = cv2.solvePnPRefineLM(obj, corners, K, dist, rvec, tvec)
    R_CB = cv2.Rodrigues(rvec)[0]
    t_CB = tvec.reshape(3)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - corners) ** 2, axis=1))))
    # p_C = R_CB p_B + t_CB and p_B = R_WB^T (p_W - p_WB)
    R_CW = R_CB @ np.asarray(R_WB, float).T
    t_CW = t_CB - R_CW @ np.asarray(p_WB, float)
    U, _, Vt = np.linalg.svd(R_CW)  # re-orthonormalise to machine precision for the file's check
    return Extrinsics(U @ Vt, t_CW, rms)


def calibrate_camera(camera: str, intrinsic_images: Sequence[np.ndarray], pose_image: np.ndarray,
                     board: Checkerboard, R_WB: np.ndarray, p_WB: np.ndarray,
                     flags: int = cv2.CALIB_FIX_K3) -> tuple[CameraCalibration, Intrinsics, Extrinsics]:
    """Full calibration of one camera: intrinsics from the views, extrinsics from the board at its pose."""
    intr = calibrate_intrinsics(intrinsic_images, board, flags)
    if pose_image.shape[:2] != (intr.height, intr.width):
        raise ValueError(f"pose image is {pose_image.shape[1]}x{pose_image.shape[0]}, the views "
                         f"{intr.width}x{intr.height}")
    ext = extrinsics_from_board(pose_image, board, intr.K, intr.dist, R_WB, p_WB)
    cal = CameraCalibration(stamp_ns=0, camera=camera, width=intr.width, height=intr.height, K=intr.K,
                            dist=intr.dist, R_CW=ext.R_CW, t_CW=ext.t_CW)
    return cal, intr, ext
