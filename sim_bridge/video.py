"""Writing an mp4 for people to watch: one helper for every video of the stack (`tt demo`, `tt up`), so
the codec, the colour order and the error on a path that cannot be written are decided once."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType

import numpy as np


class VideoWriter:
    """An mp4 (MPEG-4 part 2, which OpenCV's wheels can always write) from RGB frames of one size.

    Use as a context manager; `frames` counts what was written."""

    def __init__(self, path: Path, fps: int, width_px: int, height_px: int) -> None:
        import cv2

        self.path = Path(path)
        self.size_px = (width_px, height_px)
        self.frames = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, self.size_px)
        if not self._writer.isOpened():
            raise RuntimeError(f"cannot write video {self.path}")

    def write(self, rgb: np.ndarray) -> None:
        """Append one (height, width, 3) uint8 RGB image (what MuJoCo renders); OpenCV wants BGR."""
        if rgb.shape != (self.size_px[1], self.size_px[0], 3):
            raise ValueError(f"frame of shape {rgb.shape}, the video is {self.size_px[0]}x{self.size_px[1]} RGB")
        self._writer.write(np.ascontiguousarray(rgb[..., ::-1]))
        self.frames += 1

    def close(self) -> None:
        self._writer.release()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
