"""The detectors on renderer variety (issue 15): markers in motion under every light, colour tags through
defocus and motion sweeps, beige, blue and green floors, coloured objects on the floor and robots 0.165 m
apart.  Each case renders a handful of 30-robot frames and asserts the figures; where a case was failing,
a test shows that the previous setting fails the same frames.  Timings are the bench's business
(`swarm bench vision`), not these tests'."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from camera_node.calib import (
    Calibration,
    CalibrationError,
    calibration_of,
    calibration_to_json,
    virtual_camera,
)
from camera_node.detect import MarkerDetector, TagDetector, make_detector
from camera_node.render import (
    FLOORS,
    PRINTED_SRGB,
    Renderer,
    RenderOptions,
    close_pairs,
    demosaiced,
    disc_kernel,
    match_truth,
    random_floor_objects,
    random_scene,
    random_velocities,
    wrong_ids,
)
from shared.control.limit_cycle import Obstacle

BOUNDS = (0.0, 0.0, 2.5, 2.0)
OBSTACLES = (Obstacle(1.25, 1.0, 0.15, 0.1, 0.1),)
SENSOR = {"crosstalk": 0.15}  # a sensor's colour crosstalk: pure red reaches saturation 200, not 255
CALIB = {res: virtual_camera(BOUNDS, res) for res in ((640, 480), (1280, 720))}


def scenes(calib: Calibration, kind: str, frames: int, seed: int, *, speed=0.0, scene="random", **options):
    """`frames` (truth, image) pairs of 30 robots, each moving at `speed` m/s (15 ms exposure)."""
    drawn = calib
    if scene == "close":  # the scenarios' footprint (0.08 m), which fits 0.165 m apart
        drawn = replace(calib, robots=replace(calib.robots, body_radius_m=0.08))
    renderer = Renderer(drawn, RenderOptions(target=kind, **options))
    rng = np.random.default_rng(seed)
    ids = sorted(calib.tags.ids) if kind == "tags" else list(range(1, 50))
    out = []
    for _ in range(frames):
        chosen = list(rng.permutation(ids)[:30])
        if scene == "close":
            truth = close_pairs(rng, BOUNDS, chosen)
        else:
            truth = random_scene(rng, 30, BOUNDS, chosen, obstacles=OBSTACLES)
        velocities = random_velocities(rng, truth, speed) if speed else None
        objects = random_floor_objects(rng, 25, BOUNDS) if scene == "distractors" else ()
        out.append(
            (truth, renderer.render(truth, OBSTACLES, rng, velocities=velocities, floor_objects=objects))
        )
    return out


def figures(detector, shots) -> tuple[float, int, int, float]:
    """(detected fraction, false robots, wrong ids, mean position error mm) of a detector on the shots."""
    truths = matched = false = wrong = 0
    errors: list[float] = []
    for truth, image in shots:
        found = detector.detect(image, obstacles=False).robots
        pos, _, f = match_truth(truth, found)
        w = wrong_ids(truth, found)
        truths += len(truth)
        matched += len(pos)
        false += f - w
        wrong += w
        errors += pos
    return matched / truths, false, wrong, 1000.0 * float(np.mean(errors or [math.nan]))


# ---------------------------------------------------------------------------------------------------
# Markers


def previous_marker_detector(calib: Calibration) -> MarkerDetector:
    """The marker settings before issue 15: default bit sampling (4 px per cell, 13 % margin), error
    correction rate 0.6, no corner refinement, one 5 px threshold window with constant 4."""
    detector = MarkerDetector(calib)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    params.adaptiveThreshWinSizeMin = params.adaptiveThreshWinSizeMax = 5
    params.adaptiveThreshConstant = 4
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    detector._detector = cv2.aruco.ArucoDetector(dictionary, params)
    return detector


MARKER_LIGHTS = ["good", "dim", "gradient", "tungsten", "wb_warm", "wb_cool"]


@pytest.mark.parametrize(
    "options",
    [{"light": light} for light in MARKER_LIGHTS]
    + [{"blur_sigma_px": 1.0}, {**SENSOR, "bayer": True, "jpeg_quality": 70}],
    ids=[*MARKER_LIGHTS, "defocus-1.0", "sensor-bayer-jpeg70"],
)
def test_markers_moving_at_0_3_m_s_are_found_at_1280x720_in_every_light(options):
    shots = scenes(CALIB[(1280, 720)], "markers", 3, seed=21, speed=0.3, **options)
    detected, false, wrong, mm = figures(make_detector("markers", CALIB[(1280, 720)]), shots)
    assert detected >= 0.995 and false == 0 and wrong == 0
    assert mm <= 1.0  # contour corner refinement: 0.8 mm, where it was 1.05 without


def test_the_previous_marker_settings_lose_markers_the_new_ones_find():
    """Defocus plus motion at 1280x720, and the small cells of 640x480: the old settings drop markers."""
    calib = CALIB[(1280, 720)]
    shots = scenes(calib, "markers", 4, seed=22, speed=0.3, blur_sigma_px=1.2)
    old, *_ = figures(previous_marker_detector(calib), shots)
    new, false, wrong, _ = figures(make_detector("markers", calib), shots)
    assert old < 0.97 and new >= 0.995 and false == wrong == 0
    small = CALIB[(640, 480)]
    shots = scenes(small, "markers", 3, seed=23, speed=0.3)
    old, *_ = figures(previous_marker_detector(small), shots)
    new, false, wrong, _ = figures(make_detector("markers", small), shots)
    assert old < 0.95 and new > old + 0.04 and false == wrong == 0


@pytest.mark.parametrize("light", ["good", "tungsten", "gradient"])
def test_markers_at_640x480_reach_the_stated_limit(light):
    """Cells of 2.5 px at 640x480, below the 3.5 px that read reliably: docs/CAMERA.md states 95 %."""
    shots = scenes(CALIB[(640, 480)], "markers", 3, seed=24, speed=0.3, light=light)
    detected, false, wrong, _ = figures(make_detector("markers", CALIB[(640, 480)]), shots)
    assert detected >= 0.95 and false == 0 and wrong == 0


# ---------------------------------------------------------------------------------------------------
# Colour tags: no blur cliff


class FixedThresholdTags(TagDetector):
    """The tag measurement before issue 15: one fixed saturation threshold (s_min) in each window,
    binary moments, majority hue over the whole blob."""

    def _grow(self, frame, gains, seed):
        from camera_node.detect import apply_gains

        h, w = frame.shape[:2]
        k = self._step
        x0, y0, x1, y1 = max(seed[0] - k, 0), max(seed[1] - k, 0), min(seed[2] + k, w), min(seed[3] + k, h)
        hsv = cv2.cvtColor(apply_gains(frame[y0:y1, x0:x1], gains), cv2.COLOR_BGR2HSV)
        inside = cv2.inRange(hsv, self._lower, self._upper)
        m = cv2.moments(inside, binaryImage=True)
        if not self._area[0] <= m["m00"] <= self._area[1]:
            return None
        votes = np.bincount(cv2.LUT(hsv[:, :, 0], self._lut)[inside > 0], minlength=self._n_classes)
        votes[0] = 0
        best = int(votes.argmax())
        if votes[best] < 0.6 * m["m00"]:
            return None
        return x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"], best


BLUR_SWEEP = {
    "defocus-1.0": {**SENSOR, "blur_sigma_px": 1.0},
    "defocus-1.5": {**SENSOR, "blur_sigma_px": 1.5},
    "disc-2px": {**SENSOR, "blur_sigma_px": 0.0, "defocus_px": 2.0},
    "motion-1m/s": {**SENSOR, "speed": 1.0},
    "motion-1m/s+defocus-1.5": {**SENSOR, "speed": 1.0, "blur_sigma_px": 1.5},
    "crosstalk-0.2+defocus-1.5": {"crosstalk": 0.2, "blur_sigma_px": 1.5},
}


@pytest.mark.parametrize("res", [(640, 480), (1280, 720)], ids=["640x480", "1280x720"])
@pytest.mark.parametrize("case", list(BLUR_SWEEP))
def test_tags_hold_through_defocus_and_motion(res, case):
    shots = scenes(CALIB[res], "tags", 3, seed=31, **BLUR_SWEEP[case])
    detected, false, wrong, mm = figures(make_detector("tags", CALIB[res]), shots)
    assert detected >= 0.995 and false == 0 and wrong == 0
    assert mm <= (1.0 if res == (640, 480) else 0.5)


def test_a_fixed_saturation_threshold_is_the_blur_cliff():
    """The same frames through one fixed threshold: s_min 140 (the old default) loses most tags at
    640x480 with 1.5 px defocus; seeds grown at half their own contrast lose none, also at s_min 140."""
    calib = CALIB[(640, 480)]
    shots = scenes(calib, "tags", 3, seed=32, **BLUR_SWEEP["motion-1m/s+defocus-1.5"])
    old = replace(calib, tags=replace(calib.tags, s_min=140, white_balance="floor"))
    fixed, *_ = figures(FixedThresholdTags(old), shots)
    grown, false, wrong, _ = figures(TagDetector(replace(calib, tags=replace(calib.tags, s_min=140))), shots)
    assert fixed < 0.8
    assert grown >= 0.995 and false == wrong == 0


@pytest.mark.parametrize("res", [(640, 480), (1280, 720)], ids=["640x480", "1280x720"])
@pytest.mark.parametrize("scene", ["distractors", "close"])
def test_coloured_objects_and_close_robots_give_no_false_robot_through_blur(res, scene):
    shots = scenes(CALIB[res], "tags", 3, seed=33, scene=scene, **BLUR_SWEEP["defocus-1.5"])
    detected, false, wrong, _ = figures(make_detector("tags", CALIB[res]), shots)
    assert detected >= 0.995 and false == 0 and wrong == 0


def test_two_tag_like_discs_on_the_floor_are_no_robot():
    """Colour and spacing cannot tell two tag-coloured discs lying on the floor 60 mm apart from a robot;
    the white top can.  Without the top check (tops_seen) every such pair is a false robot."""
    calib = CALIB[(1280, 720)]
    renderer = Renderer(calib, RenderOptions(**SENSOR))
    tag_bgr = renderer._tag_bgr
    rng = np.random.default_rng(34)
    ids = sorted(calib.tags.ids)
    truth = random_scene(rng, 10, (0.0, 0.0, 2.5, 0.9), ids[:10])
    objects, fakes = [], []
    for k, rid in enumerate(ids[10:20]):
        x, y, theta = 0.2 + 0.23 * k, 1.5 + 0.25 * (k % 2), rng.uniform(-math.pi, math.pi)
        front, rear = calib.tags.ids[rid]
        for sign, name in ((1, front), (-1, rear)):
            objects.append(
                (x + sign * 0.03 * math.cos(theta), y + sign * 0.03 * math.sin(theta), 0.018, tag_bgr[name])
            )
        fakes.append(rid)
    image = renderer.render(truth, (), rng, floor_objects=objects)

    class NoTopCheck(TagDetector):
        def tops_seen(self, frame, gains, centres, headings):
            return np.ones(len(centres), bool)

    with_check = [r[0] for r in make_detector("tags", calib).detect(image).robots]
    without = [r[0] for r in NoTopCheck(calib).detect(image).robots]
    assert sorted(with_check) == sorted(r[0] for r in truth)
    assert set(fakes) <= set(without)


# ---------------------------------------------------------------------------------------------------
# Any floor: white balance on the robots' white tops


FLOOR_CASES = {
    "beige": {"floor_bgr": FLOORS["beige"]},
    "beige-tungsten": {"floor_bgr": FLOORS["beige"], "light": "tungsten"},
    "blue": {"floor_bgr": FLOORS["blue"]},
    "blue-tungsten": {"floor_bgr": FLOORS["blue"], "light": "tungsten"},
    "green": {"floor_bgr": FLOORS["green"]},
    "white": {"floor_bgr": FLOORS["white"]},
    "white-tungsten": {"floor_bgr": FLOORS["white"], "light": "tungsten"},
}


@pytest.mark.parametrize("res", [(640, 480), (1280, 720)], ids=["640x480", "1280x720"])
@pytest.mark.parametrize("case", list(FLOOR_CASES))
def test_tags_hold_on_any_floor_with_white_balance_on_the_robots(res, case):
    shots = scenes(CALIB[res], "tags", 3, seed=41, **FLOOR_CASES[case])
    detected, false, wrong, _ = figures(make_detector("tags", CALIB[res]), shots)
    assert detected >= 0.995 and false == 0 and wrong == 0


def test_grey_world_white_balance_fails_on_a_blue_floor_and_the_robot_tops_do_not():
    calib = CALIB[(1280, 720)]
    shots = scenes(calib, "tags", 3, seed=42, **FLOOR_CASES["blue"])
    floor = replace(calib, tags=replace(calib.tags, white_balance="floor"))
    grey_world, *_ = figures(make_detector("tags", floor), shots)
    tops, false, wrong, _ = figures(make_detector("tags", calib), shots)
    assert grey_world < 0.7  # (it found 25 % with 37 wrong ids before the tag check on the tops)
    assert tops >= 0.995 and false == wrong == 0


def test_one_frame_on_its_own_is_balanced_from_its_robots():
    """A fresh detector (a single `swarm detect` image) starts from the whitest pixels and then measures
    the tops it found: under tungsten on a blue floor its gains match the light's inverse."""
    calib = CALIB[(1280, 720)]
    ((truth, image),) = scenes(calib, "tags", 1, seed=43, **FLOOR_CASES["blue-tungsten"])
    detector = make_detector("tags", calib)
    found = detector.detect(image, obstacles=False).robots
    assert len(found) == len(truth)
    light = np.array([0.55, 0.85, 1.25])  # the renderer's tungsten channel gains (B, G, R)
    expected = (1.0 / light) / (1.0 / light).mean()
    got = detector.gains / detector.gains.mean()
    assert np.allclose(got[:2], expected[:2], rtol=0.08)  # (red clips on the tops: less sure)


def test_old_calibration_files_still_load_with_their_settings():
    calib = CALIB[(640, 480)]
    data = calibration_to_json(calib)
    data["tags"].update({"s_min": 140, "white_balance": "floor"})
    old = calibration_of(data, "old.json")
    assert old.tags.s_min == 140 and old.tags.white_balance == "floor"
    assert calib.tags.s_min == 100 and calib.tags.white_balance == "robots"


# ---------------------------------------------------------------------------------------------------
# The renderer's variety


def test_a_moving_robot_is_smeared_along_its_own_velocity():
    calib = CALIB[(1280, 720)]
    renderer = Renderer(calib, RenderOptions(noise_sigma=0.0, blur_sigma_px=0.0, jpeg_quality=None))
    rid = sorted(calib.tags.ids)[0]
    still = renderer.render([(rid, 1.2, 1.0, 0.0)], ())
    moving = renderer.render(
        [(rid, 1.2, 1.0, 0.0), (rid + 1, 0.6, 1.0, 0.0)], (), velocities={rid: (1.0, 0.0, 0.0)}
    )
    u, v = np.round(calib.camera.project(np.array([[1.2, 1.0, 0.07]]))[0]).astype(int)
    window = (slice(v - 40, v + 40), slice(u - 60, u + 60))

    def extent(image, axis):
        coloured = cv2.cvtColor(image[window], cv2.COLOR_BGR2HSV)[:, :, 1] > 60
        return int(np.any(coloured, axis=axis).sum())

    # 1 m/s for 15 ms is 15 mm, about 5 px here: wider along x (image columns), no taller along y.
    assert extent(moving, 0) >= extent(still, 0) + 3
    assert extent(moving, 1) <= extent(still, 1) + 1


def test_defocus_kernel_and_bayer_mosaic():
    kernel = disc_kernel(1.5)
    assert kernel.shape == (5, 5) and abs(kernel.sum() - 1.0) < 1e-6 and kernel[2, 2] == kernel.max()
    flat = np.zeros((8, 8, 3), np.uint8)
    flat[:] = (10, 120, 230)
    assert np.abs(demosaiced(flat).astype(int) - flat).max() <= 1


# ---------------------------------------------------------------------------------------------------
# Printed targets: `swarm targets`' colours through a printer's error, and plain named colours


def printer(rgb: tuple[int, int, int], hue_error_deg: float) -> tuple[int, int, int]:
    """What a printer makes of an sRGB colour: its hue off by `hue_error_deg`, 20 % less saturated."""
    import colorsys

    h, lightness, s = colorsys.rgb_to_hls(*(c / 255 for c in rgb))
    r, g, b = colorsys.hls_to_rgb((h + hue_error_deg / 360) % 1.0, lightness, 0.8 * s)
    return round(255 * r), round(255 * g), round(255 * b)


def test_printed_targets_detect_before_and_after_calibrate_colors_and_named_colours_are_refused():
    """The targets' colours (the middle of each hue range) printed 12 degrees off, neighbours in
    opposite directions, 20 % paler: every robot found without `calibrate colors`, and after it.  CSS
    named colours share hues (lime and green, violet and magenta): `calibrate colors` refuses them
    rather than learn ranges that mix them up."""
    from camera_node.calibrate import learn_colors
    from camera_node.targets import tag_srgb

    calib = CALIB[(1280, 720)]
    printed = {h.name: printer(tag_srgb(h), 12.0 if k % 2 else -12.0) for k, h in enumerate(calib.tags.hues)}
    shots = scenes(calib, "tags", 3, seed=5, tag_rgb=printed)
    detected, false, wrong, _ = figures(make_detector("tags", calib), shots)
    assert detected >= 0.995 and false == 0 and wrong == 0
    learned = replace(calib, tags=replace(calib.tags, hues=learn_colors(shots[0][1], calib, "printed.png")))
    detected, false, wrong, _ = figures(make_detector("tags", learned), shots[1:])
    assert detected >= 0.995 and false == 0 and wrong == 0
    named = scenes(calib, "tags", 1, seed=6, tag_rgb=PRINTED_SRGB)
    detected, _, wrong, _ = figures(make_detector("tags", calib), named)
    assert wrong > 0 or detected < 0.9  # what printing named colours costs
    with pytest.raises(CalibrationError, match="do not form 9 separate groups"):
        learn_colors(named[0][1], calib, "named.png")
