"""Detectors: colour tags and square markers give robots, dark discs give obstacles; every feature is
mapped onto the floor at its own height through the calibrated camera (camera_node.calib).

Colour tags follow the paper (HSV threshold, moments, tag midpoint, tag-to-tag angle), done right
(VISION-NOTES.md): one saturation/value mask and a hue lookup table, in which red owns two hue ranges;
connected components with statistics instead of contours (so nothing encloses anything else, and the
centroid of a tiny blob is never a division by zero); only the tag centroids are undistorted; tags are
paired by their known spacing in floor metres and the robot footprint, never nearest-first; identity is
the unordered colour pair and the heading is atan2 of front minus rear tag in floor coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from camera_node.calib import MARKER_DICTIONARIES, Calibration

RobotRow = tuple[int, float, float, float]  # id, x m, y m, theta rad
ObstacleRow = tuple[float, float, float]  # x m, y m, radius m


@dataclass(frozen=True, slots=True)
class Detection:
    """What one frame shows, in floor metres and radians."""

    robots: tuple[RobotRow, ...] = ()
    obstacles: tuple[ObstacleRow, ...] = ()
    features: tuple[tuple[float, float], ...] = field(default=(), compare=False)
    """Pixel positions of the features that made the robots (tag centroids, marker centres): overlays."""


def floor_gains(frame: np.ndarray) -> np.ndarray | None:
    """Grey-world white balance against the floor: per-channel gains, or None when already balanced.

    The floor and the robot bodies are neutral and cover most of the view, so the channel means of a
    sparse grid give the colour cast; dividing it out keeps the hues where they were calibrated.  With 9
    hues 20 units apart a +-30 % white-balance shift or tungsten light otherwise moves tags into the
    neighbouring class (and saturates the grey floor past the tag threshold)."""
    means = frame[::8, ::8].reshape(-1, 3).mean(axis=0)
    if np.any(means < 1.0):
        return None
    gains = means.mean() / means
    return None if np.all(np.abs(gains - 1.0) < 0.03) else gains


def apply_gains(image: np.ndarray, gains: np.ndarray | None) -> np.ndarray:
    return image if gains is None else cv2.multiply(image, (*gains.tolist(), 0.0))


def balance_to_floor(frame: np.ndarray) -> np.ndarray:
    """The frame with the floor's colour cast divided out (see floor_gains)."""
    return apply_gains(frame, floor_gains(frame))


class ObstacleFinder:
    """Dark discs (HSV value <= v_max) from a half-resolution value channel: obstacles are large, and
    their centre and radius do not need full resolution."""

    def __init__(self, calib: Calibration) -> None:
        self.calib = calib
        cfg = calib.obstacles
        mpp = calib.camera.metres_per_pixel(cfg.height_m) * 2.0
        self._min_area = 0.5 * math.pi * (cfg.min_radius_m / mpp) ** 2
        self._v_max = cfg.v_max

    def find(self, frame: np.ndarray, gains: np.ndarray | None = None) -> tuple[ObstacleRow, ...]:
        """Obstacles of a BGR frame (white-balanced by `gains`).  The HSV value (the brightest channel),
        not grey: a saturated blue tag is dark in grey."""
        small = apply_gains(cv2.pyrDown(frame), gains)
        small = cv2.max(cv2.max(small[:, :, 0], small[:, :, 1]), small[:, :, 2])
        _, mask = cv2.threshold(small, self._v_max, 255, cv2.THRESH_BINARY_INV)
        n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        h, w = small.shape
        cam, z = self.calib.camera, self.calib.obstacles.height_m
        found = []
        for i in range(1, n):
            x, y, bw, bh, area = stats[i]
            if area < self._min_area or x == 0 or y == 0 or x + bw >= w or y + bh >= h:
                continue  # too small to be an obstacle, or cut by the image border (centre unknown)
            c = centroids[i] * 2.0 + 0.5  # half-resolution pixel centres -> full resolution
            r_px = math.sqrt(area / math.pi) * 2.0
            pts = cam.pixels_to_floor(np.array([c, c + [r_px, 0.0], c + [0.0, r_px]]), z)
            radius = 0.5 * (np.hypot(*(pts[1] - pts[0])) + np.hypot(*(pts[2] - pts[0])))
            found.append((float(pts[0, 0]), float(pts[0, 1]), float(radius)))
        return tuple(found)


class TagDetector:
    """Two colour discs per robot (camera_node.calib.TagConfig)."""

    kind = "tags"

    def __init__(self, calib: Calibration) -> None:
        calib.require_pose()
        self.calib = calib
        tags = calib.tags
        self._names = [h.name for h in tags.hues]
        lut = np.zeros(256, np.uint8)
        for index, hue in enumerate(tags.hues, start=1):
            for lo, hi in hue.ranges:
                lut[lo : hi + 1] = index
        self._lut = lut
        index_of = {name: i for i, name in enumerate(self._names, start=1)}
        self._pair_id: dict[tuple[int, int], int] = {}
        for rid, (front, rear) in tags.ids.items():
            self._pair_id[(index_of[front], index_of[rear])] = rid
        self._n_classes = len(self._names) + 1
        mpp = calib.camera.metres_per_pixel(tags.height_m)
        tag_area = math.pi * (tags.diameter_m / 2 / mpp) ** 2
        # Barrel distortion shrinks tags towards the corners, blur and JPEG eat the rim: a wide window.
        self._area = (max(4.0, 0.25 * tag_area), 2.5 * tag_area)
        diameter_px = tags.diameter_m / mpp
        self._step = int(min(max(diameter_px // 5, 1), 4))
        self._bbox_px = (max(0.4 * diameter_px / self._step - 1, 1), 1.8 * diameter_px / self._step + 2)
        self._spacing_tol = max(0.25 * tags.spacing_m, 3.0 * mpp)
        self._lower = np.array([0, tags.s_min, tags.v_min], np.uint8)
        self._upper = np.array([255, 255, 255], np.uint8)
        self.obstacles = ObstacleFinder(calib)

    def tags(self, frame: np.ndarray, gains: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(pixel centroids (N, 2), colour index (N,)) of the tag-sized saturated blobs of a BGR frame.

        Candidates come from a subsampled frame (every `step`-th pixel: tags stay >= 5 px wide there),
        which cuts the full-frame HSV conversion and labelling, the bulk of the cost, by step^2.  Each
        candidate is then measured at full resolution in its own window: the binary moments' centroid
        (m00 guarded) and the majority hue class.  The white-balance `gains` are applied to the small
        frame and the windows only, not to the whole frame."""
        k = self._step
        h, w = frame.shape[:2]
        small = frame if k == 1 else cv2.resize(frame, (w // k, h // k), interpolation=cv2.INTER_NEAREST)
        mask = cv2.inRange(
            cv2.cvtColor(apply_gains(small, gains), cv2.COLOR_BGR2HSV), self._lower, self._upper
        )
        # RETR_CCOMP: every outer boundary, also one inside a hole of another blob (RETR_EXTERNAL would
        # lose tags inside a coloured boundary tape); holes are skipped through the hierarchy.
        contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        lo_px, hi_px = self._bbox_px
        a_lo, a_hi = self._area
        points, classes = [], []
        for contour, link in zip(contours, hierarchy[0] if hierarchy is not None else (), strict=False):
            if link[3] != -1:
                continue
            x, y, bw, bh = cv2.boundingRect(contour)
            if not (lo_px <= bw <= hi_px and lo_px <= bh <= hi_px):
                continue
            x0, y0 = max(x * k - k, 0), max(y * k - k, 0)
            x1, y1 = min((x + bw) * k + k, w), min((y + bh) * k + k, h)
            hsv = cv2.cvtColor(apply_gains(frame[y0:y1, x0:x1], gains), cv2.COLOR_BGR2HSV)
            inside = cv2.inRange(hsv, self._lower, self._upper)
            m = cv2.moments(inside, binaryImage=True)
            if not a_lo <= m["m00"] <= a_hi:
                continue  # also the guard against m00 = 0
            votes = np.bincount(cv2.LUT(hsv[:, :, 0], self._lut)[inside > 0], minlength=self._n_classes)
            votes[0] = 0
            best = int(votes.argmax())
            if votes[best] < 0.6 * m["m00"]:
                continue  # mixed hues: not one tag
            points.append((x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]))
            classes.append(best)
        return np.asarray(points, np.float64).reshape(-1, 2), np.asarray(classes, np.int64)

    def detect(self, frame: np.ndarray, *, obstacles: bool = True) -> Detection:
        gains = floor_gains(frame) if self.calib.tags.white_balance == "floor" else None
        pixels, classes = self.tags(frame, gains)
        floor = self.calib.camera.pixels_to_floor(pixels, self.calib.tags.height_m)
        robots, used = self.pair(floor, classes)
        found_obstacles = self.obstacles.find(frame, gains) if obstacles else ()
        features = tuple((float(u), float(v)) for u, v in pixels[sorted(used)]) if used else ()
        return Detection(tuple(robots), found_obstacles, features)

    def pair(self, floor: np.ndarray, classes: np.ndarray) -> tuple[list[RobotRow], set[int]]:
        """Robots from tags in floor metres.  A candidate pair has the known spacing (within tolerance) and
        a colour pair that names a robot; candidates are taken best spacing first, each tag once, each id
        once, and never with the centre inside the body of a robot already found (footprint).  Bodies that
        do not overlap keep tags of different robots at least 2 r_body - spacing apart, far outside the
        window; a false pair of two robots' tags has its centre within 2 x spacing/2 = 60 mm of both.  One
        radius, not more, so that a calibration with the paper's radius (0.1 m) still finds JetBots of the
        paper's formation, 0.17 m apart."""
        n = len(floor)
        if n < 2:
            return [], set()
        diff = floor[:, None, :] - floor[None, :, :]
        dist = np.hypot(diff[..., 0], diff[..., 1])
        spacing = self.calib.tags.spacing_m
        err = np.abs(dist - spacing)
        ii, jj = np.nonzero(np.triu(err < self._spacing_tol, 1))
        candidates = []
        for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
            ci, cj = int(classes[i]), int(classes[j])
            if (ci, cj) in self._pair_id:
                candidates.append((err[i, j], i, j, self._pair_id[(ci, cj)]))
            elif (cj, ci) in self._pair_id:
                candidates.append((err[i, j], j, i, self._pair_id[(cj, ci)]))
        candidates.sort()
        min_gap = self.calib.robots.body_radius_m
        used: set[int] = set()
        ids: set[int] = set()
        robots: list[RobotRow] = []
        for _, front, rear, rid in candidates:
            if front in used or rear in used or rid in ids:
                continue
            mid = (floor[front] + floor[rear]) / 2
            if any(math.hypot(mid[0] - r[1], mid[1] - r[2]) < min_gap for r in robots):
                continue
            d = floor[front] - floor[rear]
            robots.append((rid, float(mid[0]), float(mid[1]), math.atan2(d[1], d[0])))
            used.update((front, rear))
            ids.add(rid)
        robots.sort()
        return robots, used


SINGLE_PASS_CELL_PX = 3.5
"""Marker cells at least this many pixels wide are found with one adaptive-threshold window."""


class MarkerDetector:
    """One square marker per robot (camera_node.calib.MarkerConfig); marker id = robot id (0 unused).
    Corner refinement stays off: 15-20x slower and it biased the centre (VISION-NOTES.md)."""

    kind = "markers"

    def __init__(self, calib: Calibration) -> None:
        calib.require_pose()
        self.calib = calib
        dictionary = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARIES[calib.markers.dictionary])
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        if self._cell_px(calib, dictionary) >= SINGLE_PASS_CELL_PX:
            # Cells of 3.5 px or more: one 5 px threshold window with a lower constant finds as many
            # markers as the windows 3 and 13 with the default 7, in good, dim, gradient and tungsten
            # light, in less time (docs/CAMERA.md has the figures).
            params.adaptiveThreshWinSizeMin = params.adaptiveThreshWinSizeMax = 5
            params.adaptiveThreshConstant = 4
        else:
            # Smaller cells need the 3 px window and the 13 px one, which find more than the single
            # window does.  The default third window (23 px) finds nothing more on robot-top markers,
            # and costs a third of the time.
            params.adaptiveThreshWinSizeMax = 13
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        self.obstacles = ObstacleFinder(calib)

    @staticmethod
    def _cell_px(calib: Calibration, dictionary: cv2.aruco.Dictionary) -> float:
        """The side of one marker cell (bits and the black border) in pixels, mid-view at marker height."""
        cam, m = calib.camera, calib.markers
        middle = np.array([[cam.resolution[0] / 2, cam.resolution[1] / 2]])
        centre = cam.pixels_to_floor(middle, m.height_m)[0]
        ends = np.array([[centre[0], centre[1], m.height_m], [centre[0] + m.size_m, centre[1], m.height_m]])
        side = cam.project(ends)
        return float(np.linalg.norm(side[1] - side[0])) / (dictionary.markerSize + 2)

    def markers(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(corners (N, 4, 2) pixels, ids (N,)) of the markers in a grey image."""
        corners, ids, _ = self._detector.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            return np.zeros((0, 4, 2)), np.zeros(0, np.int64)
        return np.asarray(corners, np.float64).reshape(-1, 4, 2), ids.ravel().astype(np.int64)

    def detect(self, frame: np.ndarray, *, obstacles: bool = True) -> Detection:
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        corners, ids = self.markers(gray)
        robots: list[RobotRow] = []
        features = []
        if len(ids):
            floor = self.calib.camera.pixels_to_floor(corners.reshape(-1, 2), self.calib.markers.height_m)
            floor = floor.reshape(-1, 4, 2)
            counts = np.bincount(ids)
            for k, rid in enumerate(ids.tolist()):
                if rid == 0 or counts[rid] > 1:
                    continue  # id 0 is no robot; an id seen twice is not trustworthy
                c = floor[k]
                centre = c.mean(axis=0)
                heading = (c[0] + c[1]) / 2 - (c[2] + c[3]) / 2
                robots.append((rid, float(centre[0]), float(centre[1]), math.atan2(heading[1], heading[0])))
                features.append(tuple(float(v) for v in corners[k].mean(axis=0)))
        robots.sort()
        found_obstacles = ()
        if obstacles:
            found_obstacles = self.obstacles.find(frame)
        return Detection(tuple(robots), found_obstacles, tuple(features))


Detector = TagDetector | MarkerDetector
KINDS = ("tags", "markers")


def make_detector(kind: str, calib: Calibration) -> Detector:
    """The detector of `kind` ("tags" or "markers") for a calibration with a camera pose."""
    if kind == "tags":
        return TagDetector(calib)
    if kind == "markers":
        return MarkerDetector(calib)
    raise ValueError(f"detector {kind!r} is not one of {', '.join(KINDS)}")


class BaselineDetector:
    """The benchmark's reference cost: the paper's pipeline as usually written, cvtColor, one inRange per
    hue, and connected components of each mask; no mapping, pairing or obstacles."""

    def __init__(self, calib: Calibration) -> None:
        self._bounds = []
        for hue in calib.tags.hues:
            for lo, hi in hue.ranges:
                lower = np.array([lo, calib.tags.s_min, calib.tags.v_min], np.uint8)
                self._bounds.append((lower, np.array([hi, 255, 255], np.uint8)))

    def detect(self, frame: np.ndarray) -> int:
        hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
        blobs = 0
        for lower, upper in self._bounds:
            n, _, _, _ = cv2.connectedComponentsWithStats(cv2.inRange(hsv, lower, upper), connectivity=8)
            blobs += n - 1
        return blobs


def draw_overlay(frame: np.ndarray, detection: Detection, calib: Calibration) -> np.ndarray:
    """The frame with what was found: features, each robot's id and heading, each obstacle's outline."""
    out = frame.copy()
    cam = calib.camera
    for u, v in detection.features:
        cv2.circle(out, (round(u), round(v)), 4, (255, 255, 255), 1, cv2.LINE_AA)
    for rid, x, y, theta in detection.robots:
        z = calib.tags.height_m
        a, b = cam.project(np.array([[x, y, z], [x + 0.08 * math.cos(theta), y + 0.08 * math.sin(theta), z]]))
        cv2.arrowedLine(out, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)), (0, 0, 255), 2)
        cv2.putText(
            out, str(rid), tuple(np.round(a).astype(int) + [6, -6]), 0, 0.5, (0, 0, 0), 2, cv2.LINE_AA
        )
        cv2.putText(
            out, str(rid), tuple(np.round(a).astype(int) + [6, -6]), 0, 0.5, (255, 255, 255), 1, cv2.LINE_AA
        )
    z = calib.obstacles.height_m
    for x, y, r in detection.obstacles:
        a = np.linspace(0, 2 * math.pi, 48)
        ring = cam.project(np.column_stack([x + r * np.cos(a), y + r * np.sin(a), np.full(48, z)]))
        cv2.polylines(out, [np.round(ring).astype(np.int32)], True, (0, 255, 255), 2, cv2.LINE_AA)
    return out
