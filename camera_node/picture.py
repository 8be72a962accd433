"""The camera's picture for an operator: a small JPEG of a frame and where its detections are in it.

`swarm camera --image-hz N` publishes one `ImageMsg` N times a second.  The dashboard and Foxglove draw
the marks themselves (ids, headings, the features, obstacle outlines), so the JPEG stays the camera's
picture and the marks stay sharp at any zoom.  It costs the camera loop a resize and an encode a few
times a second (0.9 ms from a 1280x720 frame, 3.9 ms from 1920x1080); the poses never wait on a picture
(they are published first).
"""

from __future__ import annotations

import cv2
import numpy as np

from camera_node.calib import Calibration
from camera_node.detect import Detection, obstacle_marks, robot_marks
from camera_node.sources import Frame
from shared.geometry import wrap
from shared.protocol import MAX_JPEG_BYTES, ImageMsg

QUALITIES = (70, 55, 40, 25)
"""JPEG qualities tried in turn until the picture fits MAX_JPEG_BYTES (a rendered floor at 640 px wide
takes about 12 KB at 70; a real, textured one more)."""


class Picture:
    """Makes the `ImageMsg` of a frame: the frame scaled to `width` pixels (never enlarged) and its marks
    in the same pixels."""

    def __init__(self, calib: Calibration, source: str, width: int = 640) -> None:
        self.calib, self.source = calib, source[:100]
        w, h = calib.camera.resolution
        self.scale = min(1.0, width / w)
        self.size = (max(1, round(w * self.scale)), max(1, round(h * self.scale)))
        self._obstacles = np.zeros((0, 3))  # the last obstacles found (they are detected once a second)

    def message(self, frame: Frame, found: Detection) -> ImageMsg | None:
        """The picture of `frame`, or None when no quality fits it in MAX_JPEG_BYTES."""
        image = frame.image
        if self.scale < 1.0:
            image = cv2.resize(image, self.size, interpolation=cv2.INTER_AREA)
        jpeg = _jpeg(image)
        if jpeg is None:
            return None
        s = self.scale
        marks = robot_marks(found, self.calib) * s
        robots = tuple(
            (rid, *_px(m[0]), *_px(m[1]), x, y, wrap(th))
            for (rid, x, y, th), m in zip(found.robots, marks, strict=True)
        )
        if found.obstacles:
            self._obstacles = obstacle_marks(found, self.calib) * s
        return ImageMsg(
            t=frame.t,
            frame=frame.number,
            source=self.source,
            width=self.size[0],
            height=self.size[1],
            scale=s,
            jpeg=jpeg,
            robots=robots[:256],
            features=tuple(_px(np.array(f) * s) for f in found.features[:1024]),
            obstacles=tuple((*_px(o[:2]), round(float(o[2]), 1)) for o in self._obstacles[:256]),
        )


def _jpeg(image: np.ndarray) -> bytes | None:
    for quality in QUALITIES:
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok and len(data) <= MAX_JPEG_BYTES:
            return data.tobytes()
    return None


def _px(point: np.ndarray) -> tuple[float, float]:
    """A pixel clipped to the message's range (a mark projected from far outside the picture)."""
    return (round(float(np.clip(point[0], -1e4, 1e4)), 1), round(float(np.clip(point[1], -1e4, 1e4)), 1))
