"""Camera sources outside the simulator: OpenCV VideoCapture on a device index, a video file or a URL.

A source yields (stamp_ns, RGB image). Stamps: for a file, the frame's position in the file
(CAP_PROP_POS_MSEC, or frame index / fps when the container gives none) plus `start_ns`, so a recorded
video replays with its own timing; for a live device or stream, the clock passed in (the wall clock by
default) read right after the grab, which is the nearest the OS lets us get to the capture time. This is
I/O, not a core: reading a clock here is allowed, and the stamps it makes are what the core sees.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np


class SourceError(RuntimeError):
    """A camera source that cannot be opened or read."""


class VideoSource:
    """Frames from cv2.VideoCapture as (stamp_ns, RGB uint8 image)."""

    def __init__(self, source: int | str | Path, camera: str = "camera", *, start_ns: int = 0,
                 fps: float | None = None, clock_ns: Callable[[], int] = time.time_ns,
                 size: tuple[int, int] | None = None) -> None:
        """`source`: device index (int or digits), file path, or URL ('rtsp://...', 'http://...').
        `fps` overrides the file's frame rate for index-based stamps; `size` (width, height) [px] asks a
        device for a resolution and checks that it got it."""
        self.camera = camera
        self.start_ns = int(start_ns)
        self._clock_ns = clock_ns
        if isinstance(source, str) and source.isdigit():
            source = int(source)
        if isinstance(source, int):
            self.kind = "device"
        elif "://" in str(source):
            self.kind = "url"
        else:
            self.kind = "file"
            if not Path(source).is_file():
                raise SourceError(f"camera {camera}: video file {str(source)!r} does not exist")
        self.source = source
        self._cap = cv2.VideoCapture(source if isinstance(source, int) else str(source))
        if not self._cap.isOpened():
            self._cap.release()
            hint = {"device": "is the camera connected and free (not opened by another process)?",
                    "url": "is the stream reachable and the URL right?",
                    "file": "is it a video in a format this OpenCV build can decode (e.g. FFV1 or MJPG .avi)?"}
            raise SourceError(f"camera {camera}: cannot open {self.kind} {source!r}; {hint[self.kind]}")
        if size is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
        self.fps = float(fps or self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if self.kind == "file" and self.fps <= 0:
            raise SourceError(f"camera {camera}: {source!r} has no frame rate; pass fps=")
        self._index = 0
        self._last_ms = -1.0
        self._size = size

    def read(self) -> tuple[int, np.ndarray] | None:
        """The next frame as (stamp_ns, RGB image), or None at the end of a file."""
        ok, bgr = self._cap.read()
        if not ok or bgr is None:
            if self.kind == "file":
                return None
            raise SourceError(f"camera {self.camera}: {self.kind} {self.source!r} gave no frame")
        stamp_ns = self._stamp_ns()
        self._index += 1
        if self._size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(self._size):
            raise SourceError(f"camera {self.camera}: asked for {self._size[0]}x{self._size[1]}, "
                              f"got {bgr.shape[1]}x{bgr.shape[0]}")
        if bgr.ndim == 2:
            return stamp_ns, cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
        return stamp_ns, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _stamp_ns(self) -> int:
        if self.kind != "file":
            return int(self._clock_ns())
        ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC))
        if ms > self._last_ms and (self._index == 0 or ms > 0.0):  # containers without timestamps give 0
            self._last_ms = ms
            return self.start_ns + round(ms * 1e6)
        return self.start_ns + round(self._index * 1e9 / self.fps)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        while (frame := self.read()) is not None:
            yield frame

    def close(self) -> None:
        self._cap.release()

    def __enter__(self) -> VideoSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
