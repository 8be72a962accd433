"""Calibration: the file's validation, and `swarm calibrate intrinsics | floor | colors` run as a user
runs them, on views rendered through a known camera."""

from __future__ import annotations

import io
import json
import math
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from camera_node.calib import (
    MIN_SURVEY_CELL_PX,
    Calibration,
    CalibrationError,
    CameraError,
    CameraModel,
    calibration_to_json,
    coverage,
    load_calibration,
    nominal_hues,
    save_calibration,
    virtual_camera,
)
from camera_node.calibrate import (
    FloorMarkers,
    calibrate_floor,
    find_markers,
    larger_board,
    learn_colors,
    other_board,
)
from camera_node.cli import writable
from camera_node.detect import make_detector
from camera_node.render import Renderer, RenderOptions, match_truth, random_scene
from camera_node.targets import (
    SURVEY_IDS,
    marker_pages,
    max_survey_mm,
    survey_pages,
    survey_size,
    tag_pages,
    tag_srgb,
    write_targets,
)

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = (0.0, 0.0, 2.5, 2.0)


def swarm(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def one_error_line(result: subprocess.CompletedProcess[str], *words: str) -> str:
    assert result.returncode == 2, (result.returncode, result.stdout[-2000:], result.stderr[-2000:])
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarm: error: "), result.stderr
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def board_views(calib: Calibration, count: int, seed: int) -> list[np.ndarray]:
    """Chessboard views (9x6 inner corners, 30 mm squares) at random poses across the whole image."""
    renderer = Renderer(calib)
    cam = calib.camera
    rng = np.random.default_rng(seed)
    w, h = cam.resolution
    f, cx, cy = cam.matrix[0, 0], cam.matrix[0, 2], cam.matrix[1, 2]
    views = []
    for _ in range(count):
        z = rng.uniform(0.65, 1.0)
        u, v = rng.uniform(0.15 * w, 0.85 * w), rng.uniform(0.2 * h, 0.8 * h)
        rvec = np.array([rng.uniform(-0.45, 0.45), rng.uniform(-0.45, 0.45), rng.uniform(-0.3, 0.3)])
        tvec = np.array([(u - cx) / f * z - 0.12, (v - cy) / f * z - 0.075, z])
        views.append(renderer.render_board(rvec, tvec, (9, 6), 0.03, rng))
    return views


def write_views(tmp_path: Path, views: list[np.ndarray]) -> list[str]:
    paths = []
    for i, view in enumerate(views):
        path = tmp_path / f"board_{i:02d}.png"
        cv2.imwrite(str(path), view)
        paths.append(str(path))
    return paths


def test_intrinsics_round_trip_lands_close_to_the_true_camera(tmp_path):
    truth = virtual_camera(BOUNDS, (1280, 720))
    paths = write_views(tmp_path, board_views(truth, 18, seed=1))
    blank = tmp_path / "blank.png"  # a view without the board: named, with the reason
    cv2.imwrite(str(blank), Renderer(truth).render([], (), np.random.default_rng(0)))
    out = tmp_path / "camera.json"
    result = swarm(
        "calibrate", "intrinsics", *paths[:9], str(blank), *paths[9:], "--board", "9x6", "--square", "0.03",
        "--out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert f"{blank}: no 9x6 chessboard found" in result.stdout.splitlines()
    assert "intrinsics from 18 of 19 views" in result.stdout and "reprojection" in result.stdout
    rms = float(result.stdout.split("reprojection ")[1].split(" px")[0])
    assert rms < 0.5
    got, want = load_calibration(out).camera, truth.camera
    assert abs(got.matrix[0, 0] / want.matrix[0, 0] - 1) < 0.01
    assert abs(got.matrix[1, 1] / want.matrix[1, 1] - 1) < 0.01
    assert abs(got.matrix[0, 2] - want.matrix[0, 2]) < 4.0
    assert abs(got.matrix[1, 2] - want.matrix[1, 2]) < 4.0
    # The distortion coefficients trade off against each other; what matters is where pixels land.
    grid = np.stack(np.meshgrid(np.linspace(64, 1216, 12), np.linspace(36, 684, 8)), -1).reshape(-1, 2)
    diff = np.hypot(*(got.undistort(grid) - want.undistort(grid)).T) * want.matrix[0, 0]
    assert diff.max() < 1.5
    assert not load_calibration(out).camera.has_pose


def test_intrinsics_refuses_fewer_than_ten_usable_views(tmp_path):
    truth = virtual_camera(BOUNDS, (1280, 720))
    paths = write_views(tmp_path, board_views(truth, 6, seed=2))
    result = swarm("calibrate", "intrinsics", *paths, "--out", str(tmp_path / "c.json"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarm: error:") and "at least 10" in lines[0]
    assert not (tmp_path / "c.json").exists()


class TrueRenderer(Renderer):
    """The renderer with its markers' texture edges on their corners: render.py maps the centres of the
    texture's first and last texels there, which draws every marker half a texel (up to 0.5 px) up and
    left, a shift no survey can tell from a moved camera (issue 15).  The markers are drawn through the
    calibration's projection as render.py draws them, otherwise."""

    @staticmethod
    def warp_to_pixels(img: np.ndarray, texture: np.ndarray, dst: np.ndarray) -> None:
        th, tw = texture.shape[:2]
        x0, y0 = np.maximum(np.floor(dst.min(axis=0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(dst.max(axis=0)).astype(int) + 2, img.shape[1::-1])
        if x1 <= x0 or y1 <= y0:
            return
        edges = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], np.float32) - 0.5
        homography = cv2.getPerspectiveTransform(edges, (dst - [x0, y0]).astype(np.float32))
        cv2.warpPerspective(
            texture, homography, (x1 - x0, y1 - y0), dst=img[y0:y1, x0:x1], flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )  # fmt: skip


def documented_survey(bounds=BOUNDS, inset=0.2) -> list[tuple[int, float, float]]:
    """docs/CAMERA.md's survey layout: 9 markers (ids 41-49), the arena's corners `inset` in, the middle
    of each side and the centre."""
    x0, y0, x1, y1 = bounds
    xs, ys = (x0 + inset, (x0 + x1) / 2, x1 - inset), (y0 + inset, (y0 + y1) / 2, y1 - inset)
    return [(SURVEY_IDS[3 * j + i], x, y) for j, y in enumerate(ys) for i, x in enumerate(xs)]


def survey_frame(truth: Calibration, size_m: float, seed: int, **options) -> np.ndarray:
    return TrueRenderer(truth, RenderOptions(**options)).render(
        [], (), np.random.default_rng(seed), floor_markers=documented_survey(), floor_marker_size_m=size_m
    )


def survey_of(size_m: float) -> FloorMarkers:
    return FloorMarkers("DICT_4X4_50", size_m, {i: (x, y, 0.0) for i, x, y in documented_survey()})


def tag_errors_mm(truth: Calibration, solved: Calibration, seed: int, frames: int = 3) -> np.ndarray:
    """Position errors of 30 robots a frame, rendered through the true camera and detected through the
    solved one."""
    renderer, detector, rng = Renderer(truth), make_detector("tags", solved), np.random.default_rng(seed)
    errors: list[float] = []
    for _ in range(frames):
        scene = random_scene(rng, 30, BOUNDS, sorted(truth.tags.ids)[:30])
        found, _, false = match_truth(scene, detector.detect(renderer.render(scene, (), rng)).robots)
        assert false == 0 and len(found) == 30
        errors += found
    return np.array(errors) * 1000.0


def test_floor_calibration_finds_the_camera_pose_and_reports_residuals_in_mm(tmp_path):
    truth = virtual_camera(BOUNDS, (1280, 720))
    size = survey_size(truth.camera, 150.0).size_mm / 1000.0
    cv2.imwrite(str(tmp_path / "floor.png"), survey_frame(truth, size, seed=3))
    survey = {"size_m": size, "markers": [{"id": i, "x": x, "y": y} for i, x, y in documented_survey()]}
    (tmp_path / "survey.json").write_text(json.dumps(survey))
    intrinsics_only = replace(truth, camera=replace(truth.camera, rvec=None, tvec=None))
    save_calibration(intrinsics_only, tmp_path / "cam.json")
    result = swarm(
        "calibrate", "floor", str(tmp_path / "floor.png"), "--markers", str(tmp_path / "survey.json"),
        "--calib", str(tmp_path / "cam.json"),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stdout.splitlines() if line.startswith("marker ")]
    residuals = [float(line.split("residual ")[1].split(" mm")[0]) for line in lines]
    cells = [float(line.split("cells ")[1].split(" px")[0]) for line in lines]
    assert len(residuals) == 9 and max(residuals) < 2.0
    assert min(cells) >= MIN_SURVEY_CELL_PX
    posed = load_calibration(tmp_path / "cam.json")
    assert np.linalg.norm(posed.camera.centre - truth.camera.centre) < 0.01
    # the same coverage figure as the camera node's health
    assert f"coverage at the far corner of the floor it sees: {coverage(posed).summary()}" in result.stdout
    # and the solved pose detects robots where they are
    assert np.percentile(tag_errors_mm(truth, posed, seed=4, frames=1), 95) < 2.0


@pytest.mark.parametrize("resolution", [(640, 480), (1280, 720)])
def test_the_survey_solved_pose_keeps_the_tags_within_2_mm_p95(resolution):
    """Issue 15: the pose from the documented survey (9 markers, sized for the camera) costs the tags
    little: p95 at most 2 mm over the frames detected through it, where the centres-only solve of the
    6-marker survey doubled the error.  Three survey frames, one with 1.5 px blur."""
    truth = virtual_camera(BOUNDS, resolution)
    bare = replace(truth.camera, rvec=None, tvec=None)
    size = survey_size(truth.camera, max_survey_mm("a3")).size_mm / 1000.0
    reference = tag_errors_mm(truth, truth, seed=20)
    for seed, blur in ((11, 0.6), (12, 0.6), (13, 1.5)):
        solved = calibrate_floor(
            survey_frame(truth, size, seed, blur_sigma_px=blur), bare, survey_of(size), "f"
        )
        assert not solved.missing and min(solved.cell_px.values()) >= MIN_SURVEY_CELL_PX
        posed = replace(truth, camera=replace(truth.camera, rvec=solved.rvec, tvec=solved.tvec))
        errors = tag_errors_mm(truth, posed, seed=20)
        print(resolution, size, blur, np.percentile(reference, 95), np.percentile(errors, 95))
        assert np.percentile(errors, 95) <= 2.0
        assert errors.mean() <= reference.mean() + 0.6


@pytest.mark.parametrize("resolution", [(640, 480), (1280, 720)])
def test_the_documented_survey_markers_are_all_found(resolution):
    """Sized by `swarm targets` for the camera, every survey marker is found, blurred, dim or noisy."""
    truth = virtual_camera(BOUNDS, resolution)
    size = survey_size(truth.camera, max_survey_mm("a3")).size_mm / 1000.0
    ids = {m[0] for m in documented_survey()}
    for seed, options in enumerate(
        [
            {"blur_sigma_px": 1.5},
            {"light": "dim"},
            {"noise_sigma": 4.0, "blur_sigma_px": 1.2, "jpeg_quality": 70},
        ]
    ):
        gray = cv2.cvtColor(survey_frame(truth, size, seed, **options), cv2.COLOR_BGR2GRAY)
        assert set(find_markers(gray, "DICT_4X4_50")) == ids, (resolution, options)


def test_survey_markers_too_small_for_the_camera_are_refused_with_the_size_to_print(tmp_path):
    """The 0.1 m markers the docs used to give, at 640x480: cells of 3.5 px are not found reliably."""
    truth = virtual_camera(BOUNDS, (640, 480))
    cv2.imwrite(str(tmp_path / "floor.png"), survey_frame(truth, 0.1, seed=5))
    survey = {"size_m": 0.1, "markers": [{"id": i, "x": x, "y": y} for i, x, y in documented_survey()]}
    (tmp_path / "survey.json").write_text(json.dumps(survey))
    save_calibration(truth, tmp_path / "cam.json")
    result = swarm(
        "calibrate", "floor", str(tmp_path / "floor.png"), "--markers", str(tmp_path / "survey.json"),
        "--calib", str(tmp_path / "cam.json"),
    )  # fmt: skip
    one_error_line(result, "px", "mm wide", "swarm targets")
    wanted = int(result.stderr.split("at least ")[-1].split(" mm")[0])
    assert 150 <= wanted <= 220
    assert load_calibration(tmp_path / "cam.json").camera.rvec == pytest.approx(truth.camera.rvec)


def test_floor_calibration_needs_four_markers(tmp_path):
    truth = virtual_camera(BOUNDS, (1280, 720))
    save_calibration(truth, tmp_path / "cam.json")
    survey = {"size_m": 0.1, "markers": [{"id": 1, "x": 0, "y": 0}, {"id": 2, "x": 1, "y": 0}]}
    (tmp_path / "survey.json").write_text(json.dumps(survey))
    cv2.imwrite(str(tmp_path / "floor.png"), Renderer(truth).render([], (), np.random.default_rng(5)))
    result = swarm(
        "calibrate", "floor", str(tmp_path / "floor.png"), "--markers", str(tmp_path / "survey.json"),
        "--calib", str(tmp_path / "cam.json"),
    )  # fmt: skip
    assert result.returncode == 2
    assert "at least 4" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_colors_learns_hue_ranges_that_then_detect_under_a_colour_cast(tmp_path):
    """With software white balance off and a warm cast, the nominal hue cells misclassify tags; ranges
    learned from one calibration frame under the same light detect again."""
    truth = virtual_camera(BOUNDS, (1280, 720))
    raw = replace(truth, tags=replace(truth.tags, white_balance="none"))
    save_calibration(raw, tmp_path / "cam.json")
    renderer = Renderer(truth, RenderOptions(light="wb_warm"))
    rng = np.random.default_rng(6)
    ids = sorted(truth.tags.ids)
    cv2.imwrite(
        str(tmp_path / "colors.png"), renderer.render(random_scene(rng, 30, BOUNDS, ids[:30]), (), rng)
    )
    result = swarm("calibrate", "colors", str(tmp_path / "colors.png"), "--calib", str(tmp_path / "cam.json"))
    assert result.returncode == 0, result.stderr
    learned = load_calibration(tmp_path / "cam.json")
    assert learned.tags.hues != raw.tags.hues

    def detection_rate(calib: Calibration) -> float:
        detector, scene_rng = make_detector("tags", calib), np.random.default_rng(7)
        hits = total = 0
        for _ in range(5):
            scene = random_scene(scene_rng, 30, BOUNDS, list(scene_rng.permutation(ids)[:30]))
            by_id = {r[0]: r for r in scene}
            for rid, x, y, _ in detector.detect(renderer.render(scene, (), scene_rng)).robots:
                hits += rid in by_id and math.hypot(x - by_id[rid][1], y - by_id[rid][2]) < 0.01
            total += len(scene)
        return hits / total

    assert detection_rate(raw) < 0.9
    assert detection_rate(learned) >= 0.99


def test_calibration_file_round_trips_and_bad_fields_are_named(tmp_path):
    calib = virtual_camera(BOUNDS, (640, 480))
    path = tmp_path / "cam.json"
    save_calibration(calib, path)
    loaded = load_calibration(path)
    assert np.allclose(loaded.camera.matrix, calib.camera.matrix)
    assert loaded.camera.resolution == (640, 480)
    assert loaded.tags.ids == calib.tags.ids and len(loaded.tags.ids) == 36
    cases = {
        "camera.matrix": lambda d: d["camera"].update(matrix=[[1, 0], [0, 1]]),
        "camera.dist": lambda d: d["camera"].update(dist=[0.1, 0.2, 0.3]),
        "camera.resolution": lambda d: d["camera"].pop("resolution"),
        "camera.tvec": lambda d: d["camera"].update(tvec=None),
        "tags.ids.2": lambda d: d["tags"]["ids"].update({"2": d["tags"]["ids"]["1"][::-1]}),
        "tags.hues.red": lambda d: d["tags"]["hues"].update(red=[[170, 190]]),
        "tags.spacing_m": lambda d: d["tags"].update(spacing_m=0.01),
        "markers.dictionary": lambda d: d["markers"].update(dictionary="DICT_9X9"),
        "obstacles.v_max": lambda d: d["obstacles"].update(v_max="dark"),
        "robots.body_radius_m": lambda d: d["robots"].update(body_radius_m=-1),
        "camera.colour": lambda d: d["camera"].update(colour=1),
    }
    for field, spoil in cases.items():
        data = calibration_to_json(calib)
        spoil(data)
        path.write_text(json.dumps(data))
        with pytest.raises(CalibrationError, match=rf"cam.json: {field.replace('.', '[.]')}"):
            load_calibration(path)
    path.write_text("{not json")
    with pytest.raises(CalibrationError, match="not JSON"):
        load_calibration(path)
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_calibration(tmp_path / "missing.json")


def test_a_calibration_without_a_pose_cannot_detect():
    calib = virtual_camera(BOUNDS, (640, 480))
    bare = Calibration(CameraModel(calib.camera.matrix, calib.camera.dist, (640, 480)))
    with pytest.raises(CalibrationError, match="swarm calibrate floor"):
        make_detector("tags", bare)


def test_calibration_errors_are_one_line_and_exit_2_before_the_work(tmp_path):
    truth = virtual_camera(BOUNDS, (640, 480))
    save_calibration(truth, tmp_path / "cam.json")
    cam, image, gone = str(tmp_path / "cam.json"), str(tmp_path / "absent.png"), tmp_path / "no" / "cam.json"
    # An output that cannot be written is found before anything is read (the image named does not exist).
    one_error_line(swarm("calibrate", "intrinsics", image, "--out", str(gone)), str(gone), "cannot write")
    floor = ("calibrate", "floor", image, "--markers", str(tmp_path / "s.json"), "--calib", cam)
    one_error_line(swarm(*floor, "--out", str(gone)), str(gone), "cannot write")
    one_error_line(swarm("calibrate", "colors", image, "--calib", cam, "--out", str(gone)), str(gone))
    one_error_line(swarm("targets", "--out", str(tmp_path / "no" / "t.pdf")), "t.pdf", "cannot write")
    assert not gone.parent.exists()
    # A square that is no length.
    out = str(tmp_path / "c.json")
    one_error_line(
        swarm("calibrate", "intrinsics", image, "--square", "-1", "--out", out), "--square -1", "> 0"
    )
    # Hue ranges that share hues: refused when the file is read (by every command).
    data = calibration_to_json(truth)
    data["tags"]["hues"]["orange"] = [[5, 29]]
    (tmp_path / "overlap.json").write_text(json.dumps(data))
    cv2.imwrite(image, Renderer(truth).render([], (), np.random.default_rng(1)))
    line = one_error_line(swarm("calibrate", "colors", image, "--calib", str(tmp_path / "overlap.json")))
    assert "tags.hues.orange: overlaps red at hues 5-9" in line


def test_a_board_given_with_the_wrong_size_is_refused_naming_the_size_it_shows(tmp_path):
    """Where OpenCV finds the 8x6 part of the 9x6 board (the first view: the board's edge at the
    picture's), the view is named with the size it shows; where it finds nothing, every view is named
    and the size the views show is given."""
    truth = virtual_camera(BOUNDS, (640, 480))
    paths = write_views(tmp_path, board_views(truth, 11, seed=8))
    out = str(tmp_path / "c.json")
    result = swarm("calibrate", "intrinsics", *paths, "--board", "8x6", "--out", out)
    one_error_line(result, f"{paths[0]}: the chessboard goes on past 8x6", "at least 9x6")
    result = swarm("calibrate", "intrinsics", *paths[1:], "--board", "8x6", "--out", out)
    one_error_line(result, "8x6 chessboard was found in 0 of 10", "9x6 one, give --board 9x6")
    assert result.stdout.count("no 8x6 chessboard found") == 10  # every view named, with the reason
    assert not (tmp_path / "c.json").exists()


def test_a_part_of_a_larger_board_is_told_from_the_whole_board():
    """OpenCV can find an 8x6 part of a 9x6 board (in 12 of 13 of its own samples): the squares past
    the part's edge then still alternate like inner corners, past the board's edge they do not."""
    view = board_views(virtual_camera(BOUNDS, (640, 480)), 1, seed=9)[0]
    gray = cv2.cvtColor(view, cv2.COLOR_BGR2GRAY)
    found, corners = cv2.findChessboardCorners(gray, (9, 6))
    assert found
    grid = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), (3, 40, 1e-4)).reshape(6, 9, 2)

    def part(rows: slice, cols: slice) -> np.ndarray:
        return np.ascontiguousarray(grid[rows, cols]).reshape(-1, 1, 2)

    assert larger_board(gray, part(slice(None), slice(None)), (9, 6)) is None
    assert larger_board(gray, part(slice(None), slice(0, 8)), (8, 6)) == (9, 6)
    assert larger_board(gray, part(slice(None), slice(1, 9)), (8, 6)) == (9, 6)
    assert larger_board(gray, part(slice(0, 5), slice(None)), (9, 5)) == (9, 6)
    assert larger_board(gray, part(slice(1, 5), slice(1, 8)), (7, 4)) == (9, 6)
    assert other_board(gray, (8, 6)) == (9, 6) and other_board(gray, (7, 3)) is None


def test_colors_reports_how_far_each_printed_colour_sits_from_its_range_middle(tmp_path):
    """Tags printed in the sRGB colours `swarm targets` uses land at the middle of their ranges."""
    truth = virtual_camera(BOUNDS, (1280, 720))
    save_calibration(truth, tmp_path / "cam.json")
    rng = np.random.default_rng(6)
    scene = random_scene(rng, 30, BOUNDS, sorted(truth.tags.ids)[:30])
    cv2.imwrite(str(tmp_path / "tags.png"), Renderer(truth).render(scene, (), rng))
    result = swarm("calibrate", "colors", str(tmp_path / "tags.png"), "--calib", str(tmp_path / "cam.json"))
    assert result.returncode == 0, result.stderr
    rows = {line.split()[0]: line.split() for line in result.stdout.splitlines()[1:-1]}
    assert set(rows) == {h.name for h in truth.tags.hues}
    learned = load_calibration(tmp_path / "cam.json").tags.hues
    assert learned == learn_colors(cv2.imread(str(tmp_path / "tags.png")), truth, "tags.png")
    for hue in truth.tags.hues:
        measured, middle, off = (float(v) for v in rows[hue.name][1:4])
        assert middle == pytest.approx(hue.centre, abs=0.05)
        assert abs(off) < 3.0 and abs(off - ((measured - middle + 90) % 180 - 90)) < 0.11
        assert "outside" not in rows[hue.name]


def test_an_output_that_is_a_folder_is_refused():
    with pytest.raises(CameraError, match="is a folder"):
        writable(ROOT)


def rasterised(fig) -> np.ndarray:
    """A page drawn at 10 px per mm (254 dpi), BGR."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=254)
    return cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_COLOR)


def blob_boxes(mask: np.ndarray) -> list[tuple[int, int, int, int, float, float]]:
    """(x, y, w, h, cx, cy) of the connected parts of a mask, largest first."""
    n, _, stats, centres = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    order = sorted(range(1, n), key=lambda i: -stats[i, cv2.CC_STAT_AREA])
    return [(*stats[i, :4].tolist(), *centres[i].tolist()) for i in order]


def test_targets_writes_the_pages_at_true_size(tmp_path):
    truth = virtual_camera(BOUNDS, (1280, 720))
    save_calibration(truth, tmp_path / "cam.json")
    pdf = tmp_path / "targets.pdf"
    result = swarm("targets", "--out", str(pdf), "--ids", "1-8", "--calib", str(tmp_path / "cam.json"))
    assert result.returncode == 0, result.stderr
    survey = survey_size(truth.camera, max_survey_mm("a4"))
    assert f"{survey.size_mm:g} mm (size_m {survey.size_mm / 1000:g})" in result.stdout
    data = pdf.read_bytes()
    assert data.startswith(b"%PDF-") and b"%%EOF" in data[-32:]
    assert len(re.findall(rb"/Type /Page\b(?!s)", data)) == 2 + 2 + 9  # tags, markers, survey
    boxes = {
        tuple(round(float(v), 2) for v in box.split()) for box in re.findall(rb"/MediaBox \[([^\]]*)\]", data)
    }
    assert boxes == {(0.0, 0.0, round(210 / 25.4 * 72, 2), round(297 / 25.4 * 72, 2))}  # A4, in points
    write_targets(tmp_path / "letter.pdf", truth, [1], "letter")
    letter = re.findall(rb"/MediaBox \[([^\]]*)\]", (tmp_path / "letter.pdf").read_bytes())
    assert {tuple(float(v) for v in box.split()) for box in letter} == {(0.0, 0.0, 612.0, 792.0)}
    # The pages as drawn, at 10 px per mm: the tags, the marker, the survey marker and the scale bar.
    tags = truth.tags
    page = rasterised(next(tag_pages(truth, [1], "a4")))
    front, rear = (np.array(tag_srgb(h)[::-1]) for h in tags.hues if h.name in tags.ids[1])
    discs = [blob_boxes(np.all(np.abs(page.astype(int) - bgr) <= 2, axis=2))[0] for bgr in (front, rear)]
    for _, _, w, h, _, _ in discs:
        assert abs(w - tags.diameter_m * 1e4) <= 3 and abs(h - tags.diameter_m * 1e4) <= 3
    assert math.hypot(discs[0][4] - discs[1][4], discs[0][5] - discs[1][5]) == pytest.approx(
        tags.spacing_m * 1e4, abs=1.5
    )
    assert discs[0][5] < discs[1][5]  # the front tag at the top, where the arrow points
    black = blob_boxes(rasterised(next(marker_pages(truth, [1], "a4"))).max(axis=2) < 100)
    assert abs(black[0][2] - truth.markers.size_m * 1e4) <= 3 and abs(black[0][3] - black[0][2]) <= 3
    page = rasterised(next(survey_pages(survey, "a4")))
    black = blob_boxes(page.max(axis=2) < 100)
    assert abs(black[0][2] - survey.size_mm * 10) <= 3
    bar = [b for b in black if b[3] < 80 and b[2] > 900]  # 100 mm long, 6 mm high with its ticks
    assert len(bar) == 1 and abs(bar[0][2] - 1000) <= 5
    marker = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    _, ids, _ = marker.detectMarkers(cv2.resize(page, None, fx=0.25, fy=0.25))
    assert ids is not None and ids.ravel().tolist() == [SURVEY_IDS[0]]


def test_the_docs_give_the_colours_targets_prints():
    text = (ROOT / "docs" / "CAMERA.md").read_text(encoding="utf-8")
    for hue in nominal_hues():
        r, g, b = tag_srgb(hue)
        assert f"`#{r:02X}{g:02X}{b:02X}`" in text, hue.name
