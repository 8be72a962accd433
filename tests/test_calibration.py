"""Calibration: the file's validation, and `swarm calibrate intrinsics | floor | colors` run as a user
runs them, on views rendered through a known camera."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from camera_node.calib import (
    Calibration,
    CalibrationError,
    CameraModel,
    calibration_to_json,
    load_calibration,
    save_calibration,
    virtual_camera,
)
from camera_node.detect import make_detector
from camera_node.render import Renderer, RenderOptions, random_scene

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = (0.0, 0.0, 2.5, 2.0)


def swarm(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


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
    out = tmp_path / "camera.json"
    result = swarm("calibrate", "intrinsics", *paths, "--board", "9x6", "--square", "0.03", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "reprojection" in result.stdout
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


def test_floor_calibration_finds_the_camera_pose_and_reports_residuals_in_mm(tmp_path):
    truth = virtual_camera(BOUNDS, (1280, 720))
    markers = [(1, 0.2, 0.2), (2, 2.3, 0.2), (3, 2.3, 1.8), (4, 0.2, 1.8), (5, 1.25, 0.3), (6, 1.0, 1.6)]
    frame = Renderer(truth).render([], (), np.random.default_rng(3), floor_markers=markers)
    cv2.imwrite(str(tmp_path / "floor.png"), frame)
    survey = {
        "dictionary": "DICT_4X4_50",
        "size_m": 0.1,
        "markers": [{"id": i, "x": x, "y": y} for i, x, y in markers],
    }
    (tmp_path / "survey.json").write_text(json.dumps(survey))
    intrinsics_only = replace(truth, camera=replace(truth.camera, rvec=None, tvec=None))
    save_calibration(intrinsics_only, tmp_path / "cam.json")
    result = swarm(
        "calibrate", "floor", str(tmp_path / "floor.png"), "--markers", str(tmp_path / "survey.json"),
        "--calib", str(tmp_path / "cam.json"),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    residuals = [float(line.split("residual ")[1].split(" mm")[0]) for line in result.stdout.splitlines()
                 if line.startswith("marker ")]  # fmt: skip
    assert len(residuals) == 6
    assert max(residuals) < 2.0
    posed = load_calibration(tmp_path / "cam.json").camera
    assert np.linalg.norm(posed.centre - truth.camera.centre) < 0.01
    # and the solved pose detects robots where they are
    robots = [(1, 1.0, 1.0, 0.5), (2, 2.0, 0.6, -2.0)]
    found = make_detector("tags", load_calibration(tmp_path / "cam.json")).detect(
        Renderer(truth).render(robots, (), np.random.default_rng(4))
    )
    for (_, x, y, _), (_, tx, ty, _) in zip(found.robots, robots, strict=True):
        assert math.hypot(x - tx, y - ty) < 0.003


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
