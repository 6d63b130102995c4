"""`tt calibrate`: calibrate a camera from checkerboard images, or export the simulated cameras'
calibrations, to OpenCV FileStorage YAML (format: services/vision/calibration.py, README.md).

    tt calibrate --camera cam_left --images calib/left/ --board 9x6 --square 0.1 \\
                 --pose-image calib/left_pose.png --board-pose 0.4 -0.25 0.002 0 1 0 0 --out cam_left.yaml
    tt calibrate --export-sim configs/calibration/ --width 640 --height 480
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from interfaces.messages import CameraCalibration
from services.vision.calibration import (
    CalibrationError,
    Checkerboard,
    calibrate_intrinsics,
    export_calibrations,
    extrinsics_from_board,
    quat_to_matrix,
    read_calibration,
    write_calibration,
)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def _board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"board size {text!r}: expected COLSxROWS inner corners, e.g. 9x6") from None
    return cols, rows


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: not an image OpenCV can read")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tt calibrate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--camera", help="camera name (the <name> of tt/sim/camera/<name>/frame)")
    p.add_argument("--images", type=Path, help="folder of checkerboard images for the intrinsics")
    p.add_argument("--board", type=_board, help="inner corners COLSxROWS, e.g. 9x6 (cols + rows odd for the pose)")
    p.add_argument("--square", type=float, help="square size [m]")
    p.add_argument("--pose-image", type=Path, help="image with the board at --board-pose")
    p.add_argument("--board-pose", type=float, nargs=7, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                   help="board frame B in W: origin [m] and orientation quaternion (w, x, y, z)")
    p.add_argument("--intrinsics", type=Path, help="reuse K and distortion from this calibration file "
                                                   "instead of calibrating them from --images")
    p.add_argument("--zero-distortion", action="store_true",
                   help="assume a distortion-free lens (fix k1, k2, k3, p1, p2 at zero)")
    p.add_argument("--out", type=Path, help="calibration file to write (YAML)")
    p.add_argument("--export-sim", type=Path, metavar="DIR",
                   help="write the simulated cameras' calibrations to DIR/<camera>.yaml and exit")
    p.add_argument("--width", type=int, default=None, help="--export-sim: image width [px] (world default)")
    p.add_argument("--height", type=int, default=None, help="--export-sim: image height [px] (world default)")
    return p


def _export_sim(folder: Path, width: int | None, height: int | None) -> int:
    from sim_bridge.world import CameraConfig, SimWorld, WorldConfig  # only this mode needs the simulator

    defaults = CameraConfig()
    cams = CameraConfig(width=width or defaults.width, height=height or defaults.height)
    world = SimWorld(WorldConfig(render=False, cameras=cams), seed=0)
    for path in export_calibrations([world.calibration(n) for n in cams.names], folder):
        print(f"wrote {path}")
    world.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.export_sim is not None:
        return _export_sim(args.export_sim, args.width, args.height)
    missing = [f"--{n.replace('_', '-')}" for n in ("camera", "board", "square", "pose_image", "board_pose", "out")
               if getattr(args, n) is None]
    if args.images is None and args.intrinsics is None:
        missing.append("--images (or --intrinsics)")
    if missing:
        parser.error("missing " + ", ".join(missing))
    try:
        board = Checkerboard(*args.board, args.square)
        if args.intrinsics is not None:
            prior = read_calibration(args.intrinsics)
            K, dist, width, height = prior.K, prior.dist, prior.width, prior.height
            print(f"intrinsics from {args.intrinsics}")
        else:
            paths = sorted(p for p in args.images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not paths:
                raise ValueError(f"{args.images}: no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
            flags = cv2.CALIB_FIX_K3
            if args.zero_distortion:
                flags |= cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2
            intr = calibrate_intrinsics([_read_rgb(p) for p in paths], board, flags)
            K, dist, width, height = intr.K, intr.dist, intr.width, intr.height
            print(f"intrinsics: board found in {len(intr.used)} of {len(paths)} images, RMS {intr.rms_px:.3f} px")
            print(f"  fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f} px; "
                  f"dist {np.array2string(dist, precision=4)}")
        pose = _read_rgb(args.pose_image)
        if pose.shape[:2] != (height, width):
            raise ValueError(f"{args.pose_image}: {pose.shape[1]}x{pose.shape[0]}, the calibration is for "
                             f"{width}x{height}")
        x, y, z, *q = args.board_pose
        ext = extrinsics_from_board(pose, board, K, dist, quat_to_matrix(q), np.array([x, y, z]))
        cal = CameraCalibration(stamp_ns=0, camera=args.camera, width=width, height=height, K=np.asarray(K),
                                dist=np.asarray(dist), R_CW=ext.R_CW, t_CW=ext.t_CW)
        write_calibration(args.out, cal, rms_px=ext.rms_px)
    except (CalibrationError, ValueError, OSError) as exc:
        print(f"tt calibrate: {exc}", file=sys.stderr)
        return 1
    print(f"extrinsics: RMS {ext.rms_px:.3f} px; camera at {np.array2string(ext.p_WC, precision=4)} m in W")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
