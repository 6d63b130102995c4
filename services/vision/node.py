"""The vision process: camera frames in, one BallObservation per frame set out.

Sources: `sim` (CameraFrames and calibrations from sim_bridge over Zenoh) or `capture` (real cameras or
video files through OpenCV VideoCapture, with calibration files in OpenCV's YAML format; docs in
services/vision/README.md). Every frame set gets exactly one answer, `p_WB` nil when the ball was not
seen, so that the planner, and lockstep, can count on it. In realtime a set a camera never completes is
answered from the cameras it has after `frame_set_timeout_ms`; in lockstep every set completes (the world
publishes its frames blocking), and vision waits for it. A frame stamped before the previous one of its
camera means that sim time restarted (a restarted sim_bridge, a new epoch): the sets and the core start
afresh, or every frame of the new epoch would be refused as late.
"""

from __future__ import annotations

import queue
import threading
import time

from interfaces import keys
from interfaces.messages import CameraCalibration
from runtime.deployment import build
from runtime.service import Service, run_node
from services.vision.calibration import read_calibrations
from services.vision.config import VisionNodeConfig
from services.vision.core import FrameSetAssembler, VisionConfig, VisionCore, configure_opencv
from services.vision.sources import VideoSource

#: A capture source that cannot be opened (the lab without its cameras or calibrations) stays reported on
#: the bus this long, as the counter camera_source_missing of tt/admin/vision/counters, before exiting [s].
SOURCE_MISSING_LINGER_S = 10.0


class VisionNode:
    def __init__(self, config: VisionNodeConfig, service: Service, lockstep: bool) -> None:
        self.config = config
        self.service = service
        self.lockstep = lockstep
        self._payloads: queue.Queue[bytes] = queue.Queue()
        self._calibrations: dict[str, CameraCalibration] = {}
        self._cal_lock = threading.Lock()
        self._pub = service.publisher(keys.VISION_BALL, block=lockstep)
        configure_opencv(1)

    def run(self) -> None:
        self.run_sim() if self.config.source == "sim" else self.run_capture()

    # ---- sim source --------------------------------------------------------------------------------------
    def _on_calibration(self, _key: str, msg: CameraCalibration) -> None:
        with self._cal_lock:
            self._calibrations.setdefault(msg.camera, msg)

    def _wait_for_calibrations(self) -> dict[str, CameraCalibration]:
        deadline = time.monotonic() + self.config.calibration_timeout_s
        while not self.service.stopping.is_set():
            with self._cal_lock:
                if all(c in self._calibrations for c in self.config.cameras):
                    return {c: self._calibrations[c] for c in self.config.cameras}
            if time.monotonic() > deadline:
                raise RuntimeError(f"no calibration for {self.config.cameras} on {keys.SIM_CAMERA_CALIBRATION} "
                                   f"within {self.config.calibration_timeout_s} s: is sim_bridge running?")
            time.sleep(0.05)
        return {}

    def run_sim(self) -> None:
        s = self.service
        s.subscribe(keys.SIM_CAMERA_CALIBRATION, self._on_calibration)
        calibrations = self._wait_for_calibrations()
        if not calibrations:
            return
        core = VisionCore(calibrations, VisionConfig(max_residual_px=self.config.max_residual_px))
        assembler = FrameSetAssembler(self.config.cameras)
        newest_ns: dict[str, int] = {}  # camera -> stamp of its newest frame
        # Frames are decoded by the core (it checks them against the calibrations), not by the generic
        # subscriber, so that an image is unpacked once; queued by the network thread that received them (no
        # hand-over to a callback thread: one wake-up less between a frame and its search)
        s.subscribe_payloads(keys.SIM_CAMERA_FRAME, lambda _key, payload: self._payloads.put(payload), direct=True)
        s.ready(source="sim", cameras=",".join(self.config.cameras))
        timeout_s = self.config.frame_set_timeout_ms / 1e3
        while not s.stopping.is_set():
            try:
                payload = self._payloads.get(timeout=timeout_s)
            except queue.Empty:
                # Realtime: a camera stopped, answer what there is. Lockstep: every frame of a set comes
                # (the world publishes them blocking), however late a loaded machine delivers it; answering
                # early by the wall clock would make the run depend on the machine's load.
                if not self.lockstep:
                    self._answer(core, assembler.flush())
                continue
            frame = core.decode_frame(payload)
            if frame is None:
                s.count("frames_refused")
                s.warning("dropped a frame", reason=core.last_refusal)
                continue
            if frame.stamp_ns < newest_ns.get(frame.camera, frame.stamp_ns):
                s.warning("sim time went back: a new epoch, frame sets start afresh", camera=frame.camera,
                          stamp_ns=frame.stamp_ns, previous_ns=newest_ns[frame.camera])
                s.count("epochs")
                core = VisionCore(calibrations, VisionConfig(max_residual_px=self.config.max_residual_px))
                assembler = FrameSetAssembler(self.config.cameras)
                newest_ns.clear()
            newest_ns[frame.camera] = frame.stamp_ns
            core.detect_ahead(frame)  # while the set's other frames are still being rendered or sent
            self._answer(core, assembler.add(frame))
        self._answer(core, assembler.flush())

    def _answer(self, core: VisionCore, frame_sets: list) -> None:
        for seq, frame_set in frame_sets:
            obs = core.process(frame_set)
            if obs is None:
                continue
            self._pub.put(obs.to_message(seq))
            self.service.count("seen" if obs.seen else "not_seen")

    # ---- capture source ----------------------------------------------------------------------------------
    def run_capture(self) -> None:
        """Real cameras: read one frame from each camera in turn, a frame set per round."""
        cfg, s = self.config, self.service
        try:
            calibrations = read_calibrations(cfg.calibration_dir)
            missing = [c for c in cfg.cameras if c not in calibrations]
            if missing:
                raise RuntimeError(f"{cfg.calibration_dir}: no calibration for cameras {missing}")
            core = VisionCore({c: calibrations[c] for c in cfg.cameras},
                              VisionConfig(max_residual_px=cfg.max_residual_px))
            sources = {c: VideoSource(cfg.capture_devices[c], camera=c) for c in cfg.cameras}
        except RuntimeError as exc:  # SourceError too: the lab without its cameras
            # Say so on the bus before exiting: the counters queryable (tt/admin/vision/counters) answers
            # camera_source_missing = 1 for a while; the error itself is logged when the process exits.
            s.count("camera_source_missing")
            s.warning("no camera source: reporting it on the counters queryable before exiting",
                      linger_s=SOURCE_MISSING_LINGER_S, error=str(exc))
            s.stopping.wait(SOURCE_MISSING_LINGER_S)
            raise
        s.ready(source="capture", cameras=",".join(cfg.cameras))
        seq = 0
        try:
            while not s.stopping.is_set():
                frame_set = {}
                for camera, source in sources.items():
                    got = source.read()
                    if got is not None:
                        frame_set[camera] = got
                if not frame_set:
                    s.info("all sources ended")
                    break
                self._answer(core, [(seq, frame_set)])
                seq += 1
        finally:
            for source in sources.values():
                source.close()


def main(argv: list[str] | None = None) -> int:
    return run_node("services.vision", __doc__, argv, lambda doc: build(doc, "vision", VisionNodeConfig.from_toml),
                    VisionNode)
