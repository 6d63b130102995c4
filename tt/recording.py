"""What `tt up` leaves behind for a person to look at: a recording of the run and a video made from it.

While the stack runs, `Recorder` keeps a thinned copy of what sim_bridge publishes (the arm's joint
angles, the ball's true position, the referee's outcomes) for the first seconds of sim time in a JSON-lines
file. Rendering costs about as much CPU as the whole stack can spare on 2 cores, so it waits: after the
stack has stopped, `render_video` replays the recording into the same scene and writes an mp4 from the
spectator camera.

File format (one JSON object per line, `kind` says which): a `header`; then, in arrival order, `arm`
(`t_ns` sim time [ns], `seq`, `q` [rad], joints 1..7), `ball` (`t_ns`, `ball_id`, `in_play`, `p_WB` [m],
world frame W) and `outcome` (`t_ns`, `ball_id`, `outcome`, `p_WL` [m] or null, `contact_time_ns` or
null, `detail`); a `summary` with the counters last.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from interfaces import keys
from interfaces.codec import DecodeError

if TYPE_CHECKING:
    import zenoh

    from sim_bridge.world import WorldConfig

FORMAT = "tt-recording"
VERSION = 1
RECORDING_FILE = "recording.jsonl"
VIDEO_FILE = "up.mp4"
#: The keys recorded, and the name each one's records carry in the file.
STREAMS = {keys.SIM_WAM_STATE: "arm", keys.SIM_BALL_TRUTH: "ball", keys.SIM_OUTCOME: "outcome"}
#: Streams published every control tick, which the recorder thins (outcomes are kept whole).
THINNED = frozenset({"arm", "ball"})


@dataclass(frozen=True)
class RecordingConfig:
    """What is recorded and how the video looks."""

    duration_s: float = 20.0  #: record the first this many seconds of sim time [s]
    keep_every: int = 8  #: keep one arm state and one ball state in this many (500 Hz -> 62.5 Hz)
    fps: int = 30  #: video frames per second of sim time
    width_px: int = 640
    height_px: int = 480
    camera: str = "spectator"  #: a camera of the scene
    overlay: bool = True  #: draw the sim time and the latest outcome into the video

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"recording duration must be a positive number of seconds, got {self.duration_s}")
        if self.keep_every < 1 or not 1 <= self.fps <= 240:
            raise ValueError("recording keep_every must be >= 1 and fps between 1 and 240")
        if not (16 <= self.width_px <= 1280 and 16 <= self.height_px <= 720):
            raise ValueError("video size must be between 16x16 and 1280x720 px (the scene's offscreen buffer)")


def _rounded(values: np.ndarray, digits: int) -> list[float]:
    return [round(v, digits) for v in np.asarray(values, dtype=float).tolist()]


class Recorder:
    """Payloads in, lines out; no Zenoh, so that it can be tested with any bytes.

    `on_payload` is called from Zenoh's callback threads, hence the lock. Of every `keep_every` arm or
    ball payloads only the first is decoded (the cost on a loaded machine is the decoding); a malformed
    payload is dropped and counted, and the next one is decoded in its place. Counters: `<stream>_kept`,
    `<stream>_thinned` (not decoded), `malformed`, `malformed_<stream>`, `unknown_key`.
    """

    def __init__(self, path: Path, config: RecordingConfig, header: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.config = config
        self.counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._skip = dict.fromkeys(THINNED, 0)
        self._duration_ns = round(config.duration_s * 1e9)
        self._start_ns: int | None = None  #: first stamp seen: the window is [start, start + duration)
        self._done = False
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w")
        self._write({"kind": "header", "format": FORMAT, "version": VERSION, "duration_s": config.duration_s,
                     "keep_every": config.keep_every, **(header or {})})

    @property
    def done(self) -> bool:
        """The window is over: nothing more will be written, and the subscriptions may go."""
        return self._done

    def on_payload(self, key: str, payload: bytes) -> None:
        if self._done:
            return
        stream = STREAMS.get(key)
        with self._lock:
            if self._done or self._closed:
                return
            if stream is None:
                self.counters["unknown_key"] += 1
                return
            if stream in THINNED and self._skip[stream] > 0:
                self._skip[stream] -= 1
                self.counters[f"{stream}_thinned"] += 1
                return
            try:
                msg = keys.decode(key, payload)
            except DecodeError:
                self.counters["malformed"] += 1
                self.counters[f"malformed_{stream}"] += 1
                return
            if self._start_ns is None:
                self._start_ns = msg.stamp_ns
            if msg.stamp_ns >= self._start_ns + self._duration_ns:
                if stream in THINNED:  # a periodic stream past the window: the window is over
                    self._done = True
                    self._file.flush()
                return
            self._write(self._record(stream, msg))
            self.counters[f"{stream}_kept"] += 1
            if stream in THINNED:
                self._skip[stream] = self.config.keep_every - 1

    @staticmethod
    def _record(stream: str, msg: Any) -> dict[str, Any]:
        if stream == "arm":
            return {"kind": "arm", "t_ns": msg.stamp_ns, "seq": msg.seq, "q": _rounded(msg.q, 6)}
        if stream == "ball":
            return {"kind": "ball", "t_ns": msg.stamp_ns, "ball_id": msg.ball_id, "in_play": msg.in_play,
                    "p_WB": _rounded(msg.p_WB, 5)}
        return {"kind": "outcome", "t_ns": msg.stamp_ns, "ball_id": msg.ball_id, "outcome": msg.outcome,
                "p_WL": None if msg.p_WL is None else _rounded(msg.p_WL, 4),
                "contact_time_ns": msg.contact_time_ns, "detail": msg.detail}

    def _write(self, record: dict[str, Any]) -> None:
        self._file.write(json.dumps(record, separators=(",", ":")) + "\n")

    def close(self) -> dict[str, int]:
        """Write the summary and close the file; returns the counters."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._write({"kind": "summary", "counters": dict(self.counters)})
                self._file.close()
            return dict(self.counters)


def subscribe(session: zenoh.Session, recorder: Recorder) -> Callable[[], None]:
    """Feed `recorder` from the bus; returns the function that ends the subscriptions (call it when the
    recorder is done, so that the 500 Hz streams stop costing anything)."""
    subscribers = [session.declare_subscriber(
        key, lambda sample: recorder.on_payload(str(sample.key_expr), sample.payload.to_bytes()))
        for key in STREAMS]

    def undeclare() -> None:
        while subscribers:
            subscribers.pop().undeclare()

    return undeclare


@dataclass
class Recording:
    """A recording read back, each stream sorted by time."""

    t_arm_ns: np.ndarray  #: (N,) sim time [ns]
    q_rad: np.ndarray  #: (N, 7) joint angles [rad]
    t_ball_ns: np.ndarray  #: (M,) sim time [ns]
    p_WB_m: np.ndarray  #: (M, 3) ball centre [m], W
    in_play: np.ndarray  #: (M,) served and not yet decided
    outcomes: list[dict[str, Any]] = field(default_factory=list)  #: sorted by t_ns
    header: dict[str, Any] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)  #: the recorder's (empty if it never closed)
    bad_lines: int = 0  #: lines that did not parse (a run killed mid-write leaves a partial last line)


def load_recording(path: Path) -> Recording:
    arm: list[tuple[int, list[float]]] = []
    ball: list[tuple[int, list[float], bool]] = []
    rec = Recording(np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros((0, 3)),
                    np.zeros(0, bool))
    with Path(path).open() as f:
        for line in f:
            try:
                r = json.loads(line)
                kind = r["kind"]
                if kind == "arm":
                    arm.append((int(r["t_ns"]), r["q"]))
                elif kind == "ball":
                    ball.append((int(r["t_ns"]), r["p_WB"], bool(r["in_play"])))
                elif kind == "outcome":
                    rec.outcomes.append(r)
                elif kind == "header":
                    rec.header = r
                elif kind == "summary":
                    rec.counters = r["counters"]
            except (ValueError, KeyError, TypeError):
                rec.bad_lines += 1
    arm.sort(key=lambda a: a[0])
    ball.sort(key=lambda b: b[0])
    if arm:
        rec.t_arm_ns = np.array([a[0] for a in arm], np.int64)
        rec.q_rad = np.array([a[1] for a in arm], float).reshape(-1, 7)
    if ball:
        rec.t_ball_ns = np.array([b[0] for b in ball], np.int64)
        rec.p_WB_m = np.array([b[1] for b in ball], float).reshape(-1, 3)
        rec.in_play = np.array([b[2] for b in ball], bool)
    rec.outcomes.sort(key=lambda o: o["t_ns"])
    return rec


@dataclass(frozen=True)
class VideoResult:
    path: Path
    frames: int
    wall_s: float  #: how long rendering took


def _latest_at(t_ns: np.ndarray, t_frames_ns: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each frame time (the first one before it starts): a held
    sample never blends the ball's jump from where the referee collected it into a streak."""
    return np.clip(np.searchsorted(t_ns, t_frames_ns, side="right") - 1, 0, None)


def _ball_px(p_WB: np.ndarray, cam_pos_W: np.ndarray, R_WC: np.ndarray, f_px: float,
             size_px: tuple[int, int]) -> tuple[int, int] | None:
    """Pixel of the ball's centre in a MuJoCo camera (axes x right, y up, z backwards), None if behind it."""
    p_C = R_WC.T @ (p_WB - cam_pos_W)
    if p_C[2] > -0.05:
        return None
    w, h = size_px
    return round(0.5 * w + f_px * p_C[0] / -p_C[2]), round(0.5 * h - f_px * p_C[1] / -p_C[2])


def _overlay(rgb: np.ndarray, t_ns: int, outcomes: list[dict[str, Any]], ball_px: tuple[int, int] | None) -> None:
    """Sim time, the latest verdict, and a ring round the ball (40 mm: a few pixels from the spectator)."""
    import cv2

    if ball_px is not None:
        cv2.circle(rgb, ball_px, 9, (255, 200, 0), 1, cv2.LINE_AA)
    cv2.putText(rgb, f"sim t = {t_ns / 1e9:6.2f} s", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1,
                cv2.LINE_AA)
    shown = [o for o in outcomes if 0 <= t_ns - o["t_ns"] < 2_000_000_000]  # each verdict shows for 2 s
    if shown:
        o = shown[-1]
        cv2.putText(rgb, f"ball {o['ball_id']}: {o['outcome']}", (10, 48), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (255, 230, 120), 1, cv2.LINE_AA)


def render_video(recording: Recording, video_path: Path, world: WorldConfig, config: RecordingConfig) -> VideoResult:
    """Replay `recording` into the scene of `world` and write an mp4 from `config.camera`.

    One frame per 1/fps of sim time from the first arm state to the last sample; each frame shows the
    latest arm state and ball position at or before its time. Raises ValueError for a recording without
    arm states.
    """
    import mujoco

    from sim_bridge.video import VideoWriter
    from sim_bridge.world import ARM_JOINTS, P_BALL_PARKED_W, CameraConfig, CameraRenderer, FrameSnapshot, load_scene

    if len(recording.t_arm_ns) == 0:
        raise ValueError("the recording holds no arm state: nothing to render")
    started = time.monotonic()
    model = load_scene(world)
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, config.camera) < 0:
        raise ValueError(f"scene {world.scene_path} has no camera named {config.camera!r}")
    arm_qpos = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
    ball_qpos = int(model.joint("ball_free").qposadr[0])
    t0_ns = int(recording.t_arm_ns[0])
    t_end_ns = int(max(recording.t_arm_ns[-1], recording.t_ball_ns[-1] if len(recording.t_ball_ns) else 0))
    n_frames = (t_end_ns - t0_ns) * config.fps // 1_000_000_000 + 1
    t_frames_ns = t0_ns + np.arange(n_frames, dtype=np.int64) * 1_000_000_000 // config.fps
    arm_i = _latest_at(recording.t_arm_ns, t_frames_ns)
    have_ball = len(recording.t_ball_ns) > 0
    ball_i = _latest_at(recording.t_ball_ns, t_frames_ns)  # used only where have_ball
    renderer = CameraRenderer(model, CameraConfig(names=(config.camera,), width=config.width_px,
                                                  height=config.height_px, fps=config.fps))
    cam = model.camera(config.camera)
    f_px = 0.5 * config.height_px / np.tan(0.5 * np.deg2rad(cam.fovy[0]))
    qpos = model.qpos0.copy()
    qpos[ball_qpos + 3:ball_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
    try:
        with VideoWriter(video_path, config.fps, config.width_px, config.height_px) as writer:
            for k, t_ns in enumerate(t_frames_ns.tolist()):
                qpos[arm_qpos] = recording.q_rad[arm_i[k]]
                before_ball = not have_ball or t_ns < recording.t_ball_ns[0]
                p_WB = np.array(P_BALL_PARKED_W) if before_ball else recording.p_WB_m[ball_i[k]]
                qpos[ball_qpos:ball_qpos + 3] = p_WB
                rgb = renderer.render(FrameSnapshot(k, t_ns, qpos, p_WB))[0].image().copy()
                if config.overlay:
                    in_play = not before_ball and bool(recording.in_play[ball_i[k]])
                    d = renderer.data  # the camera's pose as the renderer just computed it
                    ball_px = _ball_px(p_WB, d.cam_xpos[cam.id], d.cam_xmat[cam.id].reshape(3, 3), f_px,
                                       (config.width_px, config.height_px)) if in_play else None
                    _overlay(rgb, t_ns, recording.outcomes, ball_px)
                writer.write(rgb)
    finally:
        renderer.close()
    return VideoResult(Path(video_path), writer.frames, time.monotonic() - started)
