"""Calibration steps behind `swarm calibrate`: intrinsics from chessboard views, the camera's floor pose
from surveyed floor markers, and the tag hue ranges from a calibration frame."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from camera_node.calib import MARKER_DICTIONARIES, Calibration, CalibrationError, CameraModel, HueClass
from camera_node.detect import TagDetector, balance_to_floor

MIN_VIEWS = 10
_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 1e-4)


@dataclass(frozen=True, slots=True)
class IntrinsicsResult:
    camera: CameraModel
    rms_px: float
    used: tuple[int, ...]  # indices of the views whose board was found


def calibrate_intrinsics(
    images: list[np.ndarray], pattern: tuple[int, int], square_m: float, what: str = "views"
) -> IntrinsicsResult:
    """cv2.calibrateCamera on the views in which the whole chessboard (`pattern` inner corners) is found.
    Fewer than MIN_VIEWS usable views constrain the distortion too weakly: refused."""
    if not images:
        raise CalibrationError(f"{what}: no images")
    size = images[0].shape[1::-1]
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square_m
    object_points, image_points, used = [], [], []
    for i, image in enumerate(images):
        if image.shape[1::-1] != size:
            raise CalibrationError(
                f"{what}: view {i + 1} is {image.shape[1]}x{image.shape[0]}, not {size[0]}x{size[1]}"
            )
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        found, corners = cv2.findChessboardCorners(
            gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not found:
            continue
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), _SUBPIX)
        object_points.append(obj)
        image_points.append(corners)
        used.append(i)
    if len(used) < MIN_VIEWS:
        raise CalibrationError(
            f"{what}: the {pattern[0]}x{pattern[1]} chessboard was found in {len(used)} of {len(images)} "
            f"views; at least {MIN_VIEWS} are needed (check --board, vary the board's pose)"
        )
    rms, matrix, dist, _, _ = cv2.calibrateCamera(object_points, image_points, size, None, None)
    camera = CameraModel(matrix, dist.ravel(), (int(size[0]), int(size[1])))
    return IntrinsicsResult(camera, float(rms), tuple(used))


@dataclass(frozen=True, slots=True)
class FloorMarkers:
    """Surveyed markers lying on the floor (docs/CAMERA.md): their centres in floor metres."""

    dictionary: str
    size_m: float
    centres: dict[int, tuple[float, float, float]]


def load_floor_markers(path: Path) -> FloorMarkers:
    def fail(field: str, problem: str) -> CalibrationError:
        return CalibrationError(f"{path}: {field}: {problem}")

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such marker survey file") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read the marker survey: {exc}") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a JSON object")
    dictionary = data.get("dictionary", "DICT_4X4_50")
    if dictionary not in MARKER_DICTIONARIES:
        raise fail("dictionary", f"{dictionary!r} is not one of {', '.join(MARKER_DICTIONARIES)}")
    size = data.get("size_m")
    if not isinstance(size, int | float) or not 0.005 <= size <= 5.0:
        raise fail("size_m", "expected the marker side in metres")
    markers = data.get("markers")
    if not isinstance(markers, list):
        raise fail("markers", 'expected a list of {"id": N, "x": m, "y": m[, "z": m]}')
    centres: dict[int, tuple[float, float, float]] = {}
    for i, m in enumerate(markers):
        where = f"markers[{i}]"
        if not isinstance(m, dict) or not isinstance(m.get("id"), int) or m["id"] in centres:
            raise fail(where, "expected a unique integer id")
        try:
            centres[m["id"]] = (float(m["x"]), float(m["y"]), float(m.get("z", 0.0)))
        except (KeyError, TypeError, ValueError):
            raise fail(where, "expected numbers x and y (metres)") from None
    if len(centres) < 4:
        raise fail("markers", f"{len(centres)} surveyed markers; the floor pose needs at least 4")
    return FloorMarkers(dictionary, float(size), centres)


@dataclass(frozen=True, slots=True)
class FloorResult:
    rvec: np.ndarray
    tvec: np.ndarray
    residuals_mm: dict[int, float]  # per marker: |mapped centre - surveyed centre|
    missing: tuple[int, ...]  # surveyed markers not seen


def _marker_centres(camera: CameraModel, corners: np.ndarray) -> np.ndarray:
    """Projective centres (diagonal intersections) of markers, in normalised image coordinates: the mean
    of four corners is not the centre of a square seen in perspective."""
    norm = camera.undistort(corners.reshape(-1, 2)).reshape(-1, 4, 2)
    h = np.concatenate([norm, np.ones((*norm.shape[:2], 1))], axis=2)
    d1 = np.cross(h[:, 0], h[:, 2])
    d2 = np.cross(h[:, 1], h[:, 3])
    p = np.cross(d1, d2)
    return p[:, :2] / p[:, 2:3]


def calibrate_floor(image: np.ndarray, camera: CameraModel, survey: FloorMarkers, what: str) -> FloorResult:
    """The camera pose from 4 or more surveyed floor markers: solvePnP on their centres (IPPE for a
    planar survey, then Levenberg-Marquardt), and each marker's residual on the floor in mm."""
    dictionary = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARIES[survey.dictionary])
    detector = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters())
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    corners, ids, _ = detector.detectMarkers(gray)
    seen = (
        {}
        if ids is None
        else {
            int(i): np.asarray(c, np.float64).reshape(4, 2) for c, i in zip(corners, ids.ravel(), strict=True)
        }
    )
    common = sorted(set(seen) & set(survey.centres))
    if len(common) < 4:
        raise CalibrationError(
            f"{what}: found {len(common)} of the surveyed markers "
            f"({', '.join(map(str, sorted(survey.centres)))}); "
            "at least 4 are needed"
        )
    obj = np.array([survey.centres[i] for i in common], np.float64)
    img = _marker_centres(camera, np.array([seen[i] for i in common]))
    eye = np.eye(3)
    planar = np.ptp(obj[:, 2]) < 1e-9
    flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    ok, rvec, tvec = cv2.solvePnP(obj, img.reshape(-1, 1, 2), eye, None, flags=flag)
    if not ok:
        raise CalibrationError(f"{what}: solvePnP found no camera pose for the markers")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img.reshape(-1, 1, 2), eye, None, rvec, tvec)
    posed = replace(camera, rvec=rvec.ravel(), tvec=tvec.ravel())
    residuals = {}
    for k, marker_id in enumerate(common):
        seen_px = _normalised_to_pixels(camera, img[k : k + 1])
        floor = posed.pixels_to_floor(seen_px, obj[k, 2])[0]
        residuals[marker_id] = float(np.hypot(*(floor - obj[k, :2])) * 1000.0)
    missing = tuple(sorted(set(survey.centres) - set(seen)))
    return FloorResult(rvec.ravel(), tvec.ravel(), residuals, missing)


def _normalised_to_pixels(camera: CameraModel, norm: np.ndarray) -> np.ndarray:
    pts = np.column_stack([norm, np.ones(len(norm))])
    px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.matrix, camera.dist)
    return px.reshape(-1, 2)


def learn_colors(image: np.ndarray, calib: Calibration, what: str) -> tuple[HueClass, ...]:
    """Hue ranges of the tag colours from a frame that shows every colour at least once.

    The tag-sized saturated blobs' mean hues are split into as many clusters as there are colours (at the
    largest gaps around the hue circle), the clusters are matched to the configured colours in circular
    order (the rotation with the least total offset), and each colour gets the hues nearer its learned
    centre than its neighbours' (Voronoi cells), so no saturated pixel falls between classes."""
    hues = calib.tags.hues
    frame = balance_to_floor(image) if calib.tags.white_balance == "floor" else image
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    any_hue = replace(calib.tags, hues=(HueClass("any", ((0, 179),)),), ids={})
    detector = TagDetector(replace(calib, tags=any_hue))
    pixels, _ = detector.tags(frame)
    blob_hues = []
    for u, v in pixels:
        x, y = round(u), round(v)
        patch = hsv[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2, 0].astype(np.float64).ravel()
        angle = patch * math.pi / 90.0
        blob_hues.append((math.atan2(np.sin(angle).mean(), np.cos(angle).mean()) * 90.0 / math.pi) % 180.0)
    k = len(hues)
    if len(blob_hues) < k:
        raise CalibrationError(f"{what}: found {len(blob_hues)} tags; every one of the {k} colours must show")
    order = np.sort(np.asarray(blob_hues))
    gaps = np.diff(np.concatenate([order, [order[0] + 180.0]]))
    cuts = np.sort(np.argsort(gaps)[-k:])
    clusters = []
    for a, b in zip(cuts, np.roll(cuts, -1), strict=True):
        members = order[a + 1 : b + 1] if b > a else np.concatenate([order[a + 1 :], order[: b + 1]])
        angle = members * math.pi / 90.0
        clusters.append((math.atan2(np.sin(angle).mean(), np.cos(angle).mean()) * 90.0 / math.pi) % 180.0)
    if min(gaps[cuts]) < 4.0:
        raise CalibrationError(
            f"{what}: the tag hues do not form {k} separate groups (is every colour in view?)"
        )
    learned = sorted(clusters)
    nominal = sorted(hues, key=lambda h: h.centre)

    def circ(a: float, b: float) -> float:
        return abs((a - b + 90.0) % 180.0 - 90.0)

    shift = min(range(k), key=lambda r: sum(circ(learned[(i + r) % k], nominal[i].centre) for i in range(k)))
    centres = {nominal[i].name: learned[(i + shift) % k] for i in range(k)}
    ring = sorted(centres.items(), key=lambda item: item[1])
    out = {}
    for i, (name, centre) in enumerate(ring):
        prev_c, next_c = ring[i - 1][1], ring[(i + 1) % k][1]
        lo = centre - ((centre - prev_c) % 180.0) / 2.0
        hi = centre + ((next_c - centre) % 180.0) / 2.0
        out[name] = _ranges(lo, hi)
    return tuple(HueClass(h.name, out[h.name]) for h in hues)


def _ranges(lo: float, hi: float) -> tuple[tuple[int, int], ...]:
    """Integer hue ranges covering [lo, hi) on the 0-180 circle, split in two where it wraps."""
    a, b = math.ceil(lo - 1e-9), math.ceil(hi - 1e-9) - 1
    if a < 0:
        return ((a % 180, 179), (0, b))
    if b > 179:
        return ((a, 179), (0, b - 180))
    return ((a, b),)
