"""The vision process's [vision] table: where frames come from, which cameras make a frame set, the gates."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.config import bounds, load_config

SOURCES = ("sim", "capture")


@dataclass(frozen=True)
class VisionNodeConfig:
    source: str = "sim"  #: sim (frames from sim_bridge) or capture (OpenCV VideoCapture)
    cameras: tuple[str, ...] = ("cam_left", "cam_right")  #: the cameras that make a frame set
    max_residual_px: float = field(default=2.0, metadata=bounds(gt=0.0, le=100.0))  #: reprojection gate [px]
    #: answer an incomplete frame set after this much wall time [ms]
    frame_set_timeout_ms: float = field(default=50.0, metadata=bounds(gt=0.0, le=10_000.0))
    #: sim: wait this long for the calibrations [s]
    calibration_timeout_s: float = field(default=30.0, metadata=bounds(gt=0.0, le=3600.0))
    capture_devices: dict[str, str] = field(default_factory=dict)  #: capture: camera -> device index, file, URL
    calibration_dir: str = ""  #: capture: folder of <camera>.yaml calibration files

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"vision.source: {self.source!r} is not one of {SOURCES}")
        if len(self.cameras) < 2:
            raise ValueError("vision.cameras: at least two cameras are needed to triangulate")
        if self.source == "capture":
            missing = [c for c in self.cameras if c not in self.capture_devices]
            if missing:
                raise ValueError(f"vision.capture_devices: no device for {missing}")
            if not self.calibration_dir or not Path(self.calibration_dir).is_dir():
                raise ValueError(f"vision.calibration_dir: {self.calibration_dir!r} is not a folder")
            from services.vision.calibration import read_calibrations

            try:  # every calibration file there is read and checked before a camera opens
                read_calibrations(self.calibration_dir)
            except (OSError, ValueError) as exc:
                raise ValueError(f"vision.calibration_dir: {exc}") from exc
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"vision.cameras: {list(self.cameras)} names a camera twice")

    @classmethod
    def from_toml(cls, table: dict[str, Any]) -> VisionNodeConfig:
        table = dict(table)
        if "capture_devices" in table:
            if not isinstance(table["capture_devices"], dict):
                raise ValueError("vision.capture_devices must be a table of camera = device")
            table["capture_devices"] = {k: str(v) for k, v in table["capture_devices"].items()}
        return load_config(cls, table, "vision")
