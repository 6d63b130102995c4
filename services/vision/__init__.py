"""Vision service: camera frames -> 2-D ball detections -> triangulated 3-D ball with the capture stamp.

Pure core (no Zenoh, no threads, no clock reads; time is an argument), what the node calls:

- ``core``: ``VisionCore(calibrations, VisionConfig())``; ``process(frame_set) -> Observation`` (ball in
  W, or "not seen" and why), ``decode_frame(payload)``, ``counters``; ``FrameSetAssembler`` groups frames
  by seq; ``Observation.to_message(seq)`` is the BallObservation to publish;
- ``detector``: HSV ball detector per camera, sub-pixel centre, search windows;
- ``triangulation``: two-view cv2.triangulatePoints, n-view DLT, reprojection gate;
- ``calibration``: OpenCV FileStorage YAML files, checkerboard calibration (intrinsics, extrinsics);
- ``sources``: OpenCV VideoCapture camera sources (device, file, URL), for the lab;

See README.md in this folder.
"""

from services.vision.core import (
    FrameSetAssembler,
    Observation,
    VisionConfig,
    VisionCore,
    VisionCounters,
    configure_opencv,
)
from services.vision.detector import BallDetector, DetectorConfig

__all__ = ["BallDetector", "DetectorConfig", "FrameSetAssembler", "Observation", "VisionConfig", "VisionCore",
           "VisionCounters", "configure_opencv"]
