"""The camera node's vision core (docs/CAMERA.md): frame sources, calibration, colour-tag and marker
detectors that map every feature onto the floor at its own height, the synthetic renderer, and the
publisher loop behind `swarm camera`.

    calib = virtual_camera(bounds=(2.0, 5.0, 6.0, 8.5))       # or load_calibration("camera.json")
    frame = Renderer(calib).render({1: Pose(3.0, 6.0, 0.5)}, obstacles, rng)
    found = make_detector("tags", calib).detect(frame)        # Detection(robots, obstacles)
"""

from camera_node.calib import (
    Calibration,
    CalibrationError,
    CameraError,
    CameraModel,
    load_calibration,
    save_calibration,
    virtual_camera,
)
from camera_node.detect import Detection, make_detector
from camera_node.render import Renderer, RenderOptions
from camera_node.sources import Frame, FrameSource, open_source

__all__ = [
    "Calibration",
    "CalibrationError",
    "CameraError",
    "CameraModel",
    "Detection",
    "Frame",
    "FrameSource",
    "RenderOptions",
    "Renderer",
    "load_calibration",
    "make_detector",
    "open_source",
    "save_calibration",
    "virtual_camera",
]
