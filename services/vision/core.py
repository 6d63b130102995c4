"""VisionCore: frame sets in, one 3-D ball observation (or an explicit "not seen" and why) out.

Pure (docs/architecture.md, "Layers"): no Zenoh, no threads, no clock reads. Time is the frames' capture
stamps, so the same frame sets give the same observations, in lockstep, in realtime and in tests.

Per frame set: every camera's image is checked against its calibration, the ball is searched in a window
around the pixel where the tracked ball should be (last 3-D fix, flown on by its velocity and gravity,
projected; the whole image when there is no track or the window is empty), the detections are
triangulated and gated by their reprojection residuals. A frame set answered "not seen" says why: which
cameras saw nothing and what their detectors made of it, or which gate refused the point.

The node on top (services/vision/node.py) decodes CameraFrame payloads with `decode_frame`, groups them by
seq with `FrameSetAssembler`, calls `process` and publishes `Observation.to_message(seq)`. It hands each frame
to `detect_ahead` as it arrives, so that a set's first frames are searched while its last one is still on its
way; `process` uses those searches where their inputs are still the set's (the same results as without).
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from interfaces.codec import DecodeError, decode_as
from interfaces.messages import BallObservation, CameraCalibration, CameraFrame
from services.vision.detector import BallDetector, Detection, DetectorConfig
from services.vision.triangulation import PinholeCamera, triangulate_gated

BALL_RADIUS_M = 0.02  #: [m], ITTF 40 mm ball
FrameSet = Mapping[str, tuple[int, np.ndarray]]
"""camera name -> (capture stamp [ns], RGB image (H, W, 3) uint8)."""


@dataclass(frozen=True)
class VisionConfig:
    """How the core detects, tracks and gates. Distances [m], pixels [px], times [ns]."""

    detector: DetectorConfig = field(default_factory=DetectorConfig)
    detectors: Mapping[str, DetectorConfig] = field(default_factory=dict)  #: per-camera overrides
    max_residual_px: float = 2.0  #: reprojection gate: worst camera residual allowed
    max_stamp_skew_ns: int = 1_000_000  #: frames older than the newest of the set by more are stale
    track: bool = True  #: search windows around the predicted ball; False: always the whole image
    track_timeout_ns: int = 100_000_000  #: a track without a fix for this long is dropped
    window_min_half_px: int = 12  #: smallest half size of a search window [px]
    window_radius_factor: float = 4.0  #: half size at least this many expected ball radii
    window_speed_mps: float = 2.0  #: velocity change the window allows for between frames [m/s]
    max_speed_mps: float = 25.0  #: reach of the window when the velocity is not known yet [m/s]
    gravity_W: tuple[float, float, float] = (0.0, 0.0, -9.81)  #: [m/s^2] for the window prediction
    bounds_W: tuple[tuple[float, float], ...] = ((-5.0, 5.0), (-6.0, 6.0), (-1.0, 4.0))
    """Workspace box (x, y, z ranges) [m]; a triangulated point outside it is refused."""


@dataclass(frozen=True)
class CameraView:
    """What the core made of one camera's frame in a frame set."""

    stamp_ns: int  #: capture time of the frame
    detection: Detection | None  #: the candidate used (or the best one if none was used)
    search: str  #: "window", "window+full", "full", or "refused"
    reason: str  #: "" if the ball was found, otherwise why not


@dataclass(frozen=True)
class Observation:
    """Vision's answer to one frame set: the ball in W at the capture stamp, or "not seen" and why."""

    stamp_ns: int  #: capture time of the frame set
    p_WB: np.ndarray | None  #: (3,) triangulated ball centre [m], W; None when not seen
    residuals_px: dict[str, float]  #: camera -> reprojection residual [px] of the cameras used
    views: dict[str, CameraView]  #: every camera of the frame set
    reason: str  #: "" when seen; otherwise why not

    @property
    def seen(self) -> bool:
        return self.p_WB is not None

    @property
    def cameras(self) -> tuple[str, ...]:
        """Cameras whose detection went into p_WB."""
        return tuple(self.residuals_px)

    def to_message(self, seq: int) -> BallObservation:
        """The bus message for this answer; `seq` is the frame set's CameraFrame.seq."""
        return BallObservation(stamp_ns=self.stamp_ns, seq=seq, p_WB=self.p_WB, n_cameras=len(self.residuals_px),
                               residuals_px=dict(self.residuals_px))


@dataclass
class VisionCounters:
    """Health and accuracy counters, for logs, status messages and the benchmark."""

    frame_sets: int = 0
    seen: int = 0
    not_seen: int = 0
    detections: Counter[str] = field(default_factory=Counter)  #: camera -> frames with a ball found
    no_detection: Counter[str] = field(default_factory=Counter)  #: camera -> frames without
    window_searches: int = 0  #: per camera frame, searched in a tracking window
    window_fallbacks: int = 0  #: window empty, then searched the whole image
    full_searches: int = 0  #: per camera frame, searched the whole image without a window
    single_view: int = 0  #: frame sets where exactly one camera found the ball (no output)
    gate_rejections: int = 0  #: frame sets refused by the reprojection gate (or a point behind a camera)
    outside_bounds: int = 0  #: frame sets whose point fell outside the workspace box
    outliers_dropped: Counter[str] = field(default_factory=Counter)  #: camera -> left out by the gate
    frames_refused: Counter[str] = field(default_factory=Counter)  #: reason -> frames not used

    def as_dict(self) -> dict[str, Any]:
        return {k: dict(v) if isinstance(v, Counter) else v for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class DecodedFrame:
    """A CameraFrame accepted for processing: RGB pixels and its header fields."""

    camera: str
    seq: int
    stamp_ns: int  #: capture time
    image: np.ndarray  #: (H, W, 3) uint8 RGB


def rgb_image(frame: CameraFrame) -> np.ndarray:
    """The frame's pixels as RGB (H, W, 3) uint8; bgr8 is converted, mono8 refused (no colour, no ball)."""
    if frame.encoding == "rgb8":
        return frame.image()
    if frame.encoding == "bgr8":
        return cv2.cvtColor(frame.image(), cv2.COLOR_BGR2RGB)
    raise ValueError(f"encoding {frame.encoding!r}: the colour detector needs rgb8 or bgr8")


def configure_opencv(threads: int = 1) -> None:
    """Process-wide OpenCV setup for a vision process (the node calls it once, the core never does).

    Why: the images are small and the work per call tiny, so OpenCV's worker threads cost more than they
    give and compete with the renderer and the other services on a 2-core machine; one thread measured
    ~0.33 ms per frame set at 320x240 against ~0.45 ms with two.
    """
    cv2.setNumThreads(threads)


class VisionCore:
    """Detectors per camera, tracking windows, triangulation and counters."""

    def __init__(self, calibrations: Mapping[str, CameraCalibration] | Sequence[CameraCalibration],
                 config: VisionConfig | None = None) -> None:
        """`calibrations`: camera -> calibration, or a sequence of them (from the bus, a calibration file or
        SimWorld.calibration: all the one message type)."""
        self.config = c = config or VisionConfig()
        cals = calibrations.values() if isinstance(calibrations, Mapping) else calibrations
        self.cameras: dict[str, PinholeCamera] = {}
        for cal in cals:
            cam = PinholeCamera.from_calibration(cal)
            self.cameras[cam.name] = cam
        if len(self.cameras) < 2:
            raise ValueError(f"vision needs at least two calibrated cameras, got {sorted(self.cameras)}")
        self.detectors = {n: BallDetector(c.detectors.get(n, c.detector)) for n in self.cameras}
        self.counters = VisionCounters()
        self.last_refusal = ""
        self._gravity = np.array(c.gravity_W, float)
        self._bounds = np.array(c.bounds_W, float)
        self._track_version = 0  #: moves with every change of the track (what a frame searched ahead used)
        self.reset()

    def reset(self) -> None:
        """Forget the track (for instance between runs); the counters stay."""
        self._p_last: np.ndarray | None = None
        self._v_last: np.ndarray | None = None
        self._t_last: int | None = None
        self._track_version += 1
        self._ahead: dict[str, _Ahead] = {}

    def detect_ahead(self, frame: DecodedFrame) -> None:
        """Search one frame now, before its frame set is complete; `process` takes the result when the set's
        time is this frame's stamp and the track has not moved since (else it searches again)."""
        if frame.camera not in self.cameras:
            return
        p_pred, reach_m = self._predict(frame.stamp_ns)
        found = self._detect(frame.camera, frame.image, frame.stamp_ns, p_pred, reach_m)
        self._ahead[frame.camera] = _Ahead(frame.stamp_ns, frame.image, self._track_version, found)

    # ---- frames --------------------------------------------------------------------------------------
    def decode_frame(self, payload: bytes | bytearray | memoryview) -> DecodedFrame | None:
        """Decode one CameraFrame payload; a bad one (invalid message, unknown camera, wrong size for its
        calibration, unusable encoding) is refused: None, counted, and its reason in `last_refusal`."""
        try:
            msg = decode_as(CameraFrame, payload)
            if msg.camera not in self.cameras:
                raise ValueError(f"unknown camera {msg.camera!r} (calibrated: {', '.join(sorted(self.cameras))})")
            image = rgb_image(msg)
            self._check_image(msg.camera, image)
        except (DecodeError, ValueError) as exc:
            return self._refuse(f"frame refused: {exc}", type(exc).__name__)
        self.last_refusal = ""
        return DecodedFrame(msg.camera, msg.seq, msg.stamp_ns, image)

    def _refuse(self, reason: str, kind: str) -> None:
        self.last_refusal = reason
        self.counters.frames_refused[kind] += 1
        return None

    def _check_image(self, camera: str, image: np.ndarray) -> None:
        cam = self.cameras[camera]
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.shape != (cam.height, cam.width, 3):
            shape = getattr(image, "shape", None)
            raise ValueError(f"{camera}: image {shape} {getattr(image, 'dtype', type(image).__name__)}, but the "
                             f"calibration is for ({cam.height}, {cam.width}, 3) uint8 RGB")

    # ---- frame sets ----------------------------------------------------------------------------------
    def process(self, frame_set: FrameSet) -> Observation | None:
        """The ball in this frame set (camera -> (stamp_ns, RGB image)), or an explicit "not seen".
        None only for an empty frame set (there is nothing to answer for)."""
        if not frame_set:
            return None
        c, k = self.config, self.counters
        k.frame_sets += 1
        views: dict[str, CameraView] = {}
        usable: dict[str, tuple[int, np.ndarray]] = {}
        for name, (stamp_ns, image) in frame_set.items():
            try:
                if name not in self.cameras:
                    raise ValueError(f"unknown camera {name!r}")
                self._check_image(name, image)
            except ValueError as exc:
                k.frames_refused["bad frame"] += 1
                views[name] = CameraView(int(stamp_ns), None, "refused", str(exc))
                continue
            usable[name] = (int(stamp_ns), image)
        if not usable:
            return self._not_seen(max(int(s) for s, _ in frame_set.values()), views, "no usable frame")
        t_ns = max(s for s, _ in usable.values())
        for name, (stamp_ns, _) in list(usable.items()):
            if t_ns - stamp_ns > c.max_stamp_skew_ns:
                k.frames_refused["stale"] += 1
                views[name] = CameraView(stamp_ns, None, "refused", f"stale: {t_ns - stamp_ns} ns older than "
                                                                    f"the newest frame of the set")
                del usable[name]

        p_pred, reach_m = self._predict(t_ns)
        candidates: dict[str, tuple[Detection, ...]] = {}
        for name, (stamp_ns, image) in usable.items():
            ahead = self._ahead.pop(name, None)
            if (ahead is not None and ahead.image is image and ahead.stamp_ns == stamp_ns == t_ns
                    and ahead.track_version == self._track_version):
                views[name], found = ahead.result  # searched on arrival with these very inputs
            else:
                views[name], found = self._detect(name, image, stamp_ns, p_pred, reach_m)
            self._count_search(views[name].search)
            if found:
                candidates[name] = found
                k.detections[name] += 1
            else:
                k.no_detection[name] += 1

        if len(candidates) < 2:
            if len(candidates) == 1:
                k.single_view += 1
            return self._not_seen(t_ns, views, self._why_not(views, candidates))
        best, reason, gated, out_of_bounds = None, "", False, False
        for combo in itertools.islice(itertools.product(*candidates.values()), 64):
            uv = {n: d.uv_px for n, d in zip(candidates, combo, strict=True)}
            res = triangulate_gated(self.cameras, uv, c.max_residual_px)
            tri = res.triangulation
            if tri is None:
                reason, gated = res.reason, gated or res.rejected_by_gate
                continue
            if np.any(tri.p_W < self._bounds[:, 0]) or np.any(tri.p_W > self._bounds[:, 1]):
                reason, out_of_bounds = f"point {np.round(tri.p_W, 3).tolist()} m outside the workspace", True
                continue
            key = (-len(tri.residuals_px), tri.max_residual_px)
            if best is None or key < best[0]:
                best = (key, tri, combo, res.dropped)
        if best is None:
            if out_of_bounds:
                k.outside_bounds += 1
            else:
                k.gate_rejections += int(gated)
            return self._not_seen(t_ns, views, reason)
        _, tri, combo, dropped = best
        for name in dropped:
            k.outliers_dropped[name] += 1
        for name, det in zip(candidates, combo, strict=True):
            views[name] = CameraView(views[name].stamp_ns, det, views[name].search, views[name].reason)
        self._update_track(t_ns, tri.p_W)
        k.seen += 1
        return Observation(t_ns, tri.p_W, dict(tri.residuals_px), views, "")

    def _not_seen(self, t_ns: int, views: dict[str, CameraView], reason: str) -> Observation:
        self.counters.not_seen += 1
        if self._t_last is not None and t_ns - self._t_last > self.config.track_timeout_ns:
            self.reset()
        return Observation(t_ns, None, {}, views, "not seen: " + reason)

    @staticmethod
    def _why_not(views: dict[str, CameraView], candidates: Mapping[str, Any]) -> str:
        found = ", ".join(candidates) or "none"
        missing = "; ".join(f"{n}: {v.reason}" for n, v in views.items() if n not in candidates)
        return f"fewer than two cameras found the ball (found: {found}; {missing})"

    # ---- tracking ------------------------------------------------------------------------------------
    def _predict(self, t_ns: int) -> tuple[np.ndarray | None, float]:
        """Where the tracked ball should be at t_ns [m], W, and how far off it may be [m]."""
        c = self.config
        if not c.track or self._t_last is None:
            return None, 0.0
        dt = (t_ns - self._t_last) * 1e-9
        if dt < 0 or t_ns - self._t_last > c.track_timeout_ns:
            return None, 0.0
        if self._v_last is None:
            return self._p_last, c.max_speed_mps * dt
        p = self._p_last + self._v_last * dt + 0.5 * self._gravity * dt * dt
        return p, c.window_speed_mps * dt

    def _update_track(self, t_ns: int, p_W: np.ndarray) -> None:
        """New fix: the velocity from the last fix, for ballistic flight (v at t_ns includes g dt / 2)."""
        c = self.config
        if self._t_last is not None and 0 < t_ns - self._t_last <= c.track_timeout_ns:
            dt = (t_ns - self._t_last) * 1e-9
            self._v_last = (p_W - self._p_last) / dt + 0.5 * self._gravity * dt
        else:
            self._v_last = None
        self._p_last, self._t_last = p_W.copy(), t_ns
        self._track_version += 1

    def _window(self, cam: PinholeCamera, p_pred: np.ndarray, reach_m: float
                ) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
        """Search window (u0, v0, u1, v1) [px] around the projection of p_pred, and that pixel."""
        depth = cam.depth(p_pred)
        if depth <= BALL_RADIUS_M:
            return None
        c = self.config
        uv = cam.project(p_pred)
        f_px = float(cam.K[0, 0])
        half = max(c.window_min_half_px, c.window_radius_factor * f_px * BALL_RADIUS_M / depth)
        half += f_px * reach_m / depth
        u0, v0, u1, v1 = (int(np.floor(uv[0] - half)), int(np.floor(uv[1] - half)),
                          int(np.ceil(uv[0] + half)) + 1, int(np.ceil(uv[1] + half)) + 1)
        if u1 <= 0 or v1 <= 0 or u0 >= cam.width or v0 >= cam.height:
            return None
        return (u0, v0, u1, v1), uv

    def _detect(self, name: str, image: np.ndarray, stamp_ns: int, p_pred: np.ndarray | None,
                reach_m: float) -> tuple[CameraView, tuple[Detection, ...]]:
        """The search of one image (counted by process, from the view's `search`, once it is used)."""
        detector = self.detectors[name]
        win = self._window(self.cameras[name], p_pred, reach_m) if p_pred is not None else None
        if win is not None:
            res = detector.detect(image, win[0], near_uv_px=win[1])
            if res.candidates:
                return CameraView(stamp_ns, res.best, "window", ""), res.candidates
            res = detector.detect(image, None, near_uv_px=win[1])
            return CameraView(stamp_ns, res.best, "window+full", res.reason), res.candidates
        res = detector.detect(image)
        return CameraView(stamp_ns, res.best, "full", res.reason), res.candidates

    def _count_search(self, search: str) -> None:
        k = self.counters
        if search == "full":
            k.full_searches += 1
        else:  # "window", or "window+full": the window was empty
            k.window_searches += 1
            k.window_fallbacks += search == "window+full"


@dataclass(frozen=True)
class _Ahead:
    """A frame searched on arrival (VisionCore.detect_ahead): its inputs, and what _detect found."""

    stamp_ns: int
    image: np.ndarray
    track_version: int  #: VisionCore._track_version when searched: the track's prediction it used
    result: tuple[CameraView, tuple[Detection, ...]]


class FrameSetAssembler:
    """Groups decoded frames into frame sets by seq, for the node.

    A set is complete when every camera has delivered its frame. Zenoh keeps order per publisher, so once
    a later set is complete, an older incomplete one can never complete and is handed out as it is (vision
    then answers it "not seen" or from the cameras it has). A camera that is gone entirely holds back at
    most `max_pending` sets.
    """

    def __init__(self, cameras: Sequence[str], max_pending: int = 3) -> None:
        self.cameras = frozenset(cameras)
        self.max_pending = max_pending
        self._pending: dict[int, dict[str, tuple[int, np.ndarray]]] = {}
        self._last_out = -1
        self.dropped_late = 0  #: frames for a seq already handed out, or of an unknown camera

    def add(self, frame: DecodedFrame) -> list[tuple[int, dict[str, tuple[int, np.ndarray]]]]:
        """Frame sets (seq, camera -> (stamp_ns, image)) this frame completes or gives up, oldest first."""
        if frame.seq <= self._last_out or frame.camera not in self.cameras:
            self.dropped_late += 1
            return []
        self._pending.setdefault(frame.seq, {})[frame.camera] = (frame.stamp_ns, frame.image)
        complete = [s for s, fs in self._pending.items() if fs.keys() >= self.cameras]
        upto = max(complete) if complete else None
        if len(self._pending) > self.max_pending:
            oldest_needed = sorted(self._pending)[len(self._pending) - self.max_pending - 1]
            upto = oldest_needed if upto is None else max(upto, oldest_needed)
        return self._emit(upto) if upto is not None else []

    def flush(self) -> list[tuple[int, dict[str, tuple[int, np.ndarray]]]]:
        """Every pending set, complete or not (at shutdown, or when the node's patience runs out)."""
        return self._emit(max(self._pending)) if self._pending else []

    def _emit(self, upto: int) -> list[tuple[int, dict[str, tuple[int, np.ndarray]]]]:
        out = [(s, self._pending.pop(s)) for s in sorted(self._pending) if s <= upto]
        if out:
            self._last_out = out[-1][0]
        return out
