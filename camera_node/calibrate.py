"""Calibration steps behind `swarm calibrate`: intrinsics from chessboard views, the camera's floor pose
from surveyed floor markers, and the tag hue ranges from a calibration frame."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from camera_node.calib import (
    MARKER_DICTIONARIES,
    MIN_SURVEY_CELL_PX,
    Calibration,
    CalibrationError,
    CameraModel,
    HueClass,
    flat_scale,
    hue_overlap,
    marker_cells,
)
from camera_node.detect import TagDetector, apply_gains, floor_gains, white_patch_gains

MIN_VIEWS = 10
_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 1e-4)
_BOARD_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE


@dataclass(frozen=True, slots=True)
class IntrinsicsResult:
    camera: CameraModel
    rms_px: float
    used: tuple[int, ...]  # indices of the views whose board was found
    rejected: dict[str, str]  # view name -> why it was not used


def calibrate_intrinsics(
    images: list[np.ndarray],
    pattern: tuple[int, int],
    square_m: float,
    what: str = "views",
    names: list[str] | None = None,
    on_reject: Callable[[str, str], None] | None = None,
) -> IntrinsicsResult:
    """cv2.calibrateCamera on the views in which the whole chessboard (`pattern` inner corners) is found.
    Fewer than MIN_VIEWS usable views constrain the distortion too weakly: refused.  A view in which the
    board goes on past the pattern (a 9x6 board given as 8x6) is refused, naming the size it shows: a
    part of a board is found at different places in different views.  Each view not used is reported to
    `on_reject(name, reason)` as it is met, and named in the result."""
    check_board(pattern, square_m)
    if not images:
        raise CalibrationError(f"{what}: no images")
    names = names or [f"view {i + 1}" for i in range(len(images))]
    size = images[0].shape[1::-1]
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : pattern[0], 0 : pattern[1]].T.reshape(-1, 2) * square_m
    image_points, used, rejected = [], [], {}
    first_rejected: np.ndarray | None = None
    for i, image in enumerate(images):
        if image.shape[1::-1] != size:
            raise CalibrationError(
                f"{names[i]}: {image.shape[1]}x{image.shape[0]}, not {size[0]}x{size[1]} like the first view"
            )
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        corners = _board_corners(gray, pattern, names[i])
        if corners is None:
            rejected[names[i]] = f"no {pattern[0]}x{pattern[1]} chessboard found"
            if on_reject is not None:
                on_reject(names[i], rejected[names[i]])
            first_rejected = gray if first_rejected is None else first_rejected
            continue
        image_points.append(corners)
        used.append(i)
    if len(used) < MIN_VIEWS:
        shown = None if first_rejected is None else other_board(first_rejected, pattern)
        hint = f": they show a {shown[0]}x{shown[1]} one, give --board {shown[0]}x{shown[1]}" if shown else ""
        raise CalibrationError(
            f"{what}: the {pattern[0]}x{pattern[1]} chessboard was found in {len(used)} of {len(images)} "
            f"views; at least {MIN_VIEWS} are needed{hint or ' (check --board, vary the board pose)'}"
        )
    rms, matrix, dist, _, _ = cv2.calibrateCamera([obj] * len(used), image_points, size, None, None)
    camera = CameraModel(matrix, dist.ravel(), (int(size[0]), int(size[1])))
    return IntrinsicsResult(camera, float(rms), tuple(used), rejected)


def check_board(pattern: tuple[int, int], square_m: float) -> None:
    """The chessboard's description, checked before any work."""
    if not (math.isfinite(square_m) and square_m > 0):
        raise CalibrationError(f"--square {square_m:g}: expected the side of a square in metres, > 0")
    if min(pattern) < 3:
        raise CalibrationError(f"--board {pattern[0]}x{pattern[1]}: expected at least 3x3 inner corners")


def _board_corners(gray: np.ndarray, pattern: tuple[int, int], name: str) -> np.ndarray | None:
    """The refined inner corners of the `pattern` chessboard in a view, or None when it is not found."""
    found, corners = cv2.findChessboardCorners(gray, pattern, flags=_BOARD_FLAGS)
    if not found:
        return None
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), _SUBPIX)
    if larger := larger_board(gray, corners, pattern):
        raise CalibrationError(
            f"{name}: the chessboard goes on past {pattern[0]}x{pattern[1]} inner corners (it has at "
            f"least {larger[0]}x{larger[1]}): give --board with all its inner corners"
        )
    return np.asarray(corners)


def other_board(gray: np.ndarray, pattern: tuple[int, int]) -> tuple[int, int] | None:
    """The board size, one corner more or fewer than `pattern` in a direction, that a view in which
    `pattern` was not found shows, or None (a wrong --board is the usual reason nothing is found)."""
    cols, rows = pattern
    for other in ((cols + 1, rows), (cols, rows + 1), (cols - 1, rows), (cols, rows - 1)):
        if min(other) >= 3 and cv2.findChessboardCorners(gray, other, flags=_BOARD_FLAGS)[0]:
            return other
    return None


def _quadrants(gray: np.ndarray, points: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(4, N) mean grey levels of the four squares around each of `points` (N, 2), whose grid steps are
    u and v (N, 2): the squares' centres, each averaged over a 3 x 3 grid of samples."""
    offsets = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * 0.5
    spread = np.array([-0.15, 0.0, 0.15])
    out = []
    for a, b in offsets:
        centres = points + a * u + b * v
        samples = [centres + s * u + t * v for s in spread for t in spread]
        xy = np.stack(samples, axis=1).astype(np.float32)  # (N, 9, 2)
        values = cv2.remap(gray.astype(np.float32), xy[..., 0], xy[..., 1], cv2.INTER_LINEAR)
        out.append(values.mean(axis=1))
    return np.array(out)


def _saddles(gray: np.ndarray, points: np.ndarray, u: np.ndarray, v: np.ndarray, ref: float) -> np.ndarray:
    """Which of `points` look like inner chessboard corners: diagonally opposite squares alike, the
    two diagonals as different as at the board's own corners (`ref`).  NaN where a square is outside."""
    h, w = gray.shape[:2]
    reach = 0.7 * (np.abs(u) + np.abs(v))  # the farthest sample: 0.65 of a step each way
    inside = np.all((points - reach >= 0) & (points + reach <= [w - 1, h - 1]), axis=1)
    q = _quadrants(gray, points, u, v)
    alternation = np.abs((q[0] + q[2]) - (q[1] + q[3])) / 2
    mismatch = np.maximum(np.abs(q[0] - q[2]), np.abs(q[1] - q[3]))
    return np.where(inside, (alternation >= 0.6 * ref) & (mismatch <= 0.35 * ref), np.nan)


def larger_board(gray: np.ndarray, corners: np.ndarray, pattern: tuple[int, int]) -> tuple[int, int] | None:
    """The size the board shows when it goes on past the `pattern` corners found in a view (a row or
    column of inner corners one square further out, on some side), or None.  Past the board's real edge
    the squares beyond are its white border: one diagonal of the four squares differs there."""
    cols, rows = pattern
    grid = np.asarray(corners, np.float64).reshape(rows, cols, 2)
    step_u, step_v = np.gradient(grid, axis=1), np.gradient(grid, axis=0)
    inner = _quadrants(gray, grid.reshape(-1, 2), step_u.reshape(-1, 2), step_v.reshape(-1, 2))
    ref = float(np.median(np.abs((inner[0] + inner[2]) - (inner[1] + inner[3])) / 2))
    if ref < 10.0:
        return None  # too little contrast to tell
    sides = {
        (1, 0): (grid[:, -1], grid[:, -2], step_v[:, -1]),
        (-1, 0): (grid[:, 0], grid[:, 1], step_v[:, 0]),
        (0, 1): (grid[-1], grid[-2], step_u[-1]),
        (0, -1): (grid[0], grid[1], step_u[0]),
    }
    extra = [0, 0]
    for (dc, _), (edge, before, along) in sides.items():
        found = _saddles(gray, 2 * edge - before, edge - before, along, ref)
        valid = found[~np.isnan(found)]
        if len(valid) >= 2 and valid.mean() >= 0.6:
            extra[0 if dc else 1] += 1
    return None if extra == [0, 0] else (cols + extra[0], rows + extra[1])


# ---------------------------------------------------------------------------------------------------
# Floor survey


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
    residuals_mm: dict[int, float]  # per marker seen: |mapped centre - surveyed centre|
    missing: tuple[int, ...]  # surveyed markers not seen
    cell_px: dict[int, float]  # per surveyed marker: its cells' width in pixels where it lies
    facing_deg: dict[int, float]  # per marker seen: where its top edge faces, degrees from +x


def survey_detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    """ArUco's detector as a survey needs it: the bits read at 8 px per cell (small markers are found
    far more often: 4 px, the default, misreads 3-4 px cells), no corner refinement (`edge_corners`
    refines them better)."""
    params = cv2.aruco.DetectorParameters()
    params.perspectiveRemovePixelPerCell = 8
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARIES[dictionary]), params)


def find_markers(gray: np.ndarray, dictionary: str) -> dict[int, np.ndarray]:
    """id -> corners (4, 2) in pixels (top-left, top-right, bottom-right, bottom-left) of the markers
    seen once in a grey image."""
    corners, ids, _ = survey_detector(dictionary).detectMarkers(gray)
    if ids is None:
        return {}
    flat = ids.ravel().tolist()
    return {
        int(i): np.asarray(c, np.float64).reshape(4, 2)
        for c, i in zip(corners, flat, strict=True)
        if flat.count(i) == 1
    }


def edge_corners(gray: np.ndarray, corners: np.ndarray, camera: CameraModel, cells: int) -> np.ndarray | None:
    """A marker's four corners in normalised image coordinates, where straight lines fitted to its four
    outer edges meet, or None when an edge cannot be measured.  Each edge is sampled 24 times along its
    middle three quarters, at the point of a profile across it (from its black border cell out into the
    white margin) that is half-way between the two; the points are undistorted and a line is fitted to
    them.  A blurred edge keeps its half-way point, and the edges are straight once undistorted, where
    a corner detector's L-shaped corners move inwards with blur (0.9 px at 5 px cells, here 0.25)."""
    image = gray.astype(np.float32)
    centre = corners.mean(axis=0)
    lines = []
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        side = float(np.linalg.norm(b - a))
        if side < 4.0:
            return None
        along = (b - a) / side
        normal = np.array([along[1], -along[0]])
        normal = normal if normal @ ((a + b) / 2 - centre) > 0 else -normal
        points = a + np.linspace(0.12, 0.88, 24)[:, None] * (b - a)
        offsets = np.linspace(-0.7, 0.7, 29) * side / cells
        xy = (points[:, None, :] + offsets[None, :, None] * normal).astype(np.float32)
        profiles = cv2.remap(
            image, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0
        )
        edge = [
            points[i] + crossing * normal
            for i in range(len(points))
            if (crossing := _half_way(profiles[i], offsets)) is not None
        ]
        if len(edge) < 8:
            return None
        lines.append(_fit_line(camera.undistort(np.array(edge))))
    meets = [np.cross(lines[k - 1], lines[k]) for k in range(4)]
    return np.array([p[:2] / p[2] for p in meets])


def _half_way(profile: np.ndarray, offsets: np.ndarray) -> float | None:
    """Where a profile from dark to light crosses half-way between its ends (sub-sample), or None when
    it leaves the image, has too little contrast, or crosses more than once near its middle."""
    if np.any(profile < 0):
        return None
    dark, light = float(profile[:5].mean()), float(profile[-5:].mean())
    if light - dark < 15.0:
        return None
    mid = (dark + light) / 2
    up = np.nonzero((profile[:-1] < mid) & (profile[1:] >= mid))[0]
    if len(up) != 1:
        return None
    i = int(up[0])
    f = (mid - profile[i]) / (profile[i + 1] - profile[i])
    return float(offsets[i] + f * (offsets[i + 1] - offsets[i]))


def _fit_line(points: np.ndarray) -> np.ndarray:
    """The homogeneous line (a, b, c), a x + b y + c = 0, fitted to points (N, 2) by total least squares."""
    mean = points.mean(axis=0)
    direction = np.linalg.svd(points - mean)[2][0]
    normal = np.array([-direction[1], direction[0]])
    return np.array([normal[0], normal[1], -normal @ mean])


def _on_plane(rvec: np.ndarray, tvec: np.ndarray, norm: np.ndarray, z: float) -> np.ndarray:
    """Normalised image points (N, 2) -> where their rays meet the floor plane at height z, (N, 2)."""
    rot = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    centre = -rot.T @ np.asarray(tvec, np.float64).reshape(3)
    rays = np.column_stack([norm, np.ones(len(norm))]) @ rot
    s = (z - centre[2]) / rays[:, 2]
    return centre[:2] + s[:, None] * rays[:, :2]


def _square(centre: tuple[float, float, float], half: float, facing: float) -> np.ndarray:
    """The corners (4, 3) of a marker lying flat, top-left first, its top edge facing `facing` (rad)."""
    f = np.array([math.cos(facing), math.sin(facing)]) * half
    left = np.array([-math.sin(facing), math.cos(facing)]) * half
    c = np.array(centre[:2])
    return np.column_stack(
        [np.array([c + f + left, c + f - left, c - f - left, c - f + left]), [centre[2]] * 4]
    )


def _facing(flat: np.ndarray, centre: tuple[float, float, float], half: float) -> float:
    """The direction (rad) a marker's top edge faces, from its corners seen on the floor (4, 2) and its
    surveyed centre: the rotation that best lays the square's corners onto them."""
    seen = flat - np.array(centre[:2])
    ref = _square((0.0, 0.0, 0.0), half, 0.0)[:, :2]
    return math.atan2(
        float(np.sum(ref[:, 0] * seen[:, 1] - ref[:, 1] * seen[:, 0])),
        float(np.sum(ref[:, 0] * seen[:, 0] + ref[:, 1] * seen[:, 1])),
    )


def _solve(
    obj_centres: np.ndarray, corners: np.ndarray, half: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rvec, tvec, facing per marker) from the markers' surveyed centres (N, 3) and their corners in
    normalised image coordinates (N, 4, 2).  First the pose from the centres alone (IPPE for a planar
    survey, SQPnP otherwise, then Levenberg-Marquardt), then on all four corners of every marker, each
    marker's rotation on the floor taken from the last pose (a survey gives the centres, and a marker
    laid a degree off would move its corners by 2 mm): three rounds."""
    eye = np.eye(3)
    h = np.concatenate([corners, np.ones((*corners.shape[:2], 1))], axis=2)
    middle = np.cross(np.cross(h[:, 0], h[:, 2]), np.cross(h[:, 1], h[:, 3]))
    img = (middle[:, :2] / middle[:, 2:3]).reshape(-1, 1, 2)
    planar = np.ptp(obj_centres[:, 2]) < 1e-9
    ok, rvec, tvec = cv2.solvePnP(
        obj_centres, img, eye, None, flags=cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    )
    if not ok:
        raise CalibrationError("solvePnP found no camera pose for the markers")
    rvec, tvec = cv2.solvePnPRefineLM(obj_centres, img, eye, None, rvec, tvec)
    facing = np.zeros(len(obj_centres))
    for _ in range(3):
        for k, c in enumerate(obj_centres):
            facing[k] = _facing(_on_plane(rvec, tvec, corners[k], c[2]), tuple(c), half)
        obj = np.concatenate([_square(tuple(c), half, f) for c, f in zip(obj_centres, facing, strict=True)])
        rvec, tvec = cv2.solvePnPRefineLM(obj, corners.reshape(-1, 1, 2), eye, None, rvec, tvec)
    return rvec.ravel(), tvec.ravel(), facing


def calibrate_floor(image: np.ndarray, camera: CameraModel, survey: FloorMarkers, what: str) -> FloorResult:
    """The camera pose from 4 or more surveyed floor markers (see `_solve`), each marker's residual on
    the floor in mm and its cells' width in pixels.  Markers whose cells are narrower than
    MIN_SURVEY_CELL_PX are not found reliably: refused, with the size to print instead."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    cells = marker_cells(survey.dictionary)
    seen = {i: c for i, c in find_markers(gray, survey.dictionary).items() if i in survey.centres}
    refined = {i: edge_corners(gray, c, camera, cells) for i, c in seen.items()}
    common = sorted(i for i, c in refined.items() if c is not None)
    if len(common) < 4:
        sides = [np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).min() / cells for c in seen.values()]
        if not sides:
            why = " (none in view: check the dictionary, the light and that they lie in the picture)"
        elif min(sides) < MIN_SURVEY_CELL_PX * 1.1:
            why = f"; the ones found have cells {min(sides):.1f} px wide" + _print_larger(survey, min(sides))
        else:
            why = ""
        raise CalibrationError(
            f"{what}: found {len(common)} of the surveyed markers "
            f"({', '.join(map(str, sorted(survey.centres)))}); at least 4 are needed{why}"
        )
    obj = np.array([survey.centres[i] for i in common], np.float64)
    corners = np.array([refined[i] for i in common])
    try:
        rvec, tvec, facing = _solve(obj, corners, survey.size_m / 2)
    except CalibrationError as exc:
        raise CalibrationError(f"{what}: {exc}") from None
    residuals = {}
    for k, marker_id in enumerate(common):
        h = np.concatenate([corners[k], np.ones((4, 1))], axis=1)
        p = np.cross(np.cross(h[0], h[2]), np.cross(h[1], h[3]))
        floor = _on_plane(rvec, tvec, p[None, :2] / p[2], obj[k, 2])[0]
        residuals[marker_id] = float(np.hypot(*(floor - obj[k, :2])) * 1000.0)
    posed = replace(camera, rvec=rvec, tvec=tvec)
    ids = sorted(survey.centres)
    scale = flat_scale(posed, np.array([survey.centres[i] for i in ids]))
    cell_px = {i: float(s * survey.size_m / cells) for i, s in zip(ids, scale, strict=True)}
    worst = min(cell_px, key=cell_px.__getitem__)
    if cell_px[worst] < MIN_SURVEY_CELL_PX:
        x, y, _ = survey.centres[worst]
        raise CalibrationError(
            f"{what}: marker {worst} at ({x:.2f}, {y:.2f}) has cells {cell_px[worst]:.2f} px wide, below the "
            f"{MIN_SURVEY_CELL_PX:g} px survey markers need to be found reliably"
            + _print_larger(survey, cell_px[worst])
        )
    facing_deg = {i: math.degrees(f) % 360.0 for i, f in zip(common, facing, strict=True)}
    missing = tuple(i for i in ids if i not in residuals)
    return FloorResult(rvec, tvec, residuals, missing, cell_px, facing_deg)


def _print_larger(survey: FloorMarkers, cell_px: float) -> str:
    """The fix for survey markers too small: how large to print them."""
    need = math.ceil(survey.size_m * MIN_SURVEY_CELL_PX * 1.1 / cell_px * 100.0) * 10
    return f": print them at least {need} mm wide (`swarm targets --calib FILE` sizes them for the camera)"


# ---------------------------------------------------------------------------------------------------
# Hue ranges


def _balanced(image: np.ndarray, calib: Calibration) -> np.ndarray:
    """The frame white-balanced as the tag detector balances it (camera_node.detect)."""
    mode = calib.tags.white_balance
    if mode == "floor":
        return apply_gains(image, floor_gains(image))
    if mode == "robots":
        return apply_gains(image, white_patch_gains(image))
    return image


def _circular_mean(hues: np.ndarray) -> float:
    angle = np.asarray(hues, np.float64) * math.pi / 90.0
    return (math.atan2(float(np.sin(angle).mean()), float(np.cos(angle).mean())) * 90.0 / math.pi) % 180.0


def hue_offset(a: float, b: float) -> float:
    """a - b on the hue circle (OpenCV units, 0-180), in [-90, 90)."""
    return (a - b + 90.0) % 180.0 - 90.0


def color_centres(image: np.ndarray, calib: Calibration, what: str) -> dict[str, float]:
    """The hue each tag colour shows in a frame that shows every colour at least once (printed targets
    under the working light): colour name -> its tags' mean hue (OpenCV units).

    The tag-sized saturated blobs' mean hues are split into as many clusters as there are colours (at the
    largest gaps around the hue circle), and the clusters are matched to the configured colours in
    circular order (the rotation with the least total offset)."""
    hues = calib.tags.hues
    frame = _balanced(image, calib)
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    any_hue = replace(calib.tags, hues=(HueClass("any", ((0, 179),)),), ids={})
    pixels, _ = TagDetector(replace(calib, tags=any_hue)).tags(frame)
    blob_hues = []
    for u, v in pixels:
        x, y = round(u), round(v)
        blob_hues.append(_circular_mean(hsv[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2, 0].ravel()))
    k = len(hues)
    if len(blob_hues) < k:
        raise CalibrationError(f"{what}: found {len(blob_hues)} tags; every one of the {k} colours must show")
    order = np.sort(np.asarray(blob_hues))
    gaps = np.diff(np.concatenate([order, [order[0] + 180.0]]))
    cuts = np.sort(np.argsort(gaps)[-k:])
    if min(gaps[cuts]) < 4.0:
        raise CalibrationError(
            f"{what}: the tag hues do not form {k} separate groups (is every colour in view?)"
        )
    clusters = []
    for a, b in zip(cuts, np.roll(cuts, -1), strict=True):
        members = order[a + 1 : b + 1] if b > a else np.concatenate([order[a + 1 :], order[: b + 1]])
        clusters.append(_circular_mean(members))
    learned = sorted(clusters)
    nominal = sorted(hues, key=lambda h: h.centre)
    shift = min(
        range(k),
        key=lambda r: sum(abs(hue_offset(learned[(i + r) % k], nominal[i].centre)) for i in range(k)),
    )
    return {nominal[i].name: learned[(i + shift) % k] for i in range(k)}


def hues_from_centres(hues: tuple[HueClass, ...], centres: dict[str, float]) -> tuple[HueClass, ...]:
    """Hue ranges around learned colour centres: each colour gets the hues nearer its centre than its
    neighbours' (Voronoi cells), so no saturated pixel falls between classes and none is in two."""
    k = len(hues)
    ring = sorted(centres.items(), key=lambda item: item[1])
    out = {}
    for i, (name, centre) in enumerate(ring):
        prev_c, next_c = ring[i - 1][1], ring[(i + 1) % k][1]
        lo = centre - ((centre - prev_c) % 180.0) / 2.0
        hi = centre + ((next_c - centre) % 180.0) / 2.0
        out[name] = _ranges(lo, hi)
    learned = tuple(HueClass(h.name, out[h.name]) for h in hues)
    if overlap := hue_overlap(learned):
        raise CalibrationError(f"learned hues.{overlap[0]}: {overlap[1]}")
    return learned


def learn_colors(image: np.ndarray, calib: Calibration, what: str) -> tuple[HueClass, ...]:
    """Hue ranges of the tag colours from a frame that shows every colour at least once
    (`color_centres`, then `hues_from_centres`)."""
    return hues_from_centres(calib.tags.hues, color_centres(image, calib, what))


def _ranges(lo: float, hi: float) -> tuple[tuple[int, int], ...]:
    """Integer hue ranges covering [lo, hi) on the 0-180 circle, split in two where it wraps."""
    a, b = math.ceil(lo - 1e-9), math.ceil(hi - 1e-9) - 1
    if a < 0:
        return ((a % 180, 179), (0, b))
    if b > 179:
        return ((a, 179), (0, b - 180))
    return ((a, b),)
