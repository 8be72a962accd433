"""`swarm bench vision [--quick] [--json]`: per-frame cost and accuracy of the camera node's detectors on
rendered frames with ground truth (docs/CAMERA.md).

For 3, 10 and 30 robots at 640x480, 1280x720 and 1920x1080 it times, on one core and on the same frames,
the colour-tag detector, the marker detector and a baseline (cvtColor, one inRange per hue, connected
components: the paper's pipeline without mapping or pairing), and the synthetic camera's renderer against
taking the whole frame through its optics.  The per-frame figures leave out obstacle
detection, which the node runs once a second.  Accuracy is measured on the 30-robot frames, and tag and
marker detection under the issue's light conditions at 1280x720.  Then renderer variety, so that the
figures are not only those of the renderer the detector was tuned on: each robot blurred along its own
motion, defocus sweeps (Gaussian and disc), a sensor's colour crosstalk, Bayer demosaicing and JPEG,
beige, blue, green and white floors under neutral and tungsten light, coloured objects on the floor, robots
0.165 m apart, and tags printed in plain named colours.  Each target prints as met or MISSED.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from camera_node.calib import virtual_camera
from camera_node.detect import BaselineDetector, make_detector
from camera_node.render import (
    FLOORS,
    PRINTED_SRGB,
    Renderer,
    RenderOptions,
    close_pairs,
    match_truth,
    random_floor_objects,
    random_scene,
    random_velocities,
    wrong_ids,
)
from shared.control.limit_cycle import Obstacle

BOUNDS = (0.0, 0.0, 2.5, 2.0)
OBSTACLES = (Obstacle(1.25, 1.0, 0.15, 0.1, 0.1),)
RESOLUTIONS = ((640, 480), (1280, 720), (1920, 1080))
ROBOTS = (3, 10, 30)


def _frames(calib, kind: str, robots: int, count: int, light: str, seed: int):
    renderer = Renderer(calib, RenderOptions(light=light, target=kind))
    rng = np.random.default_rng(seed)
    ids = sorted(calib.tags.ids) if kind == "tags" else list(range(1, 50))
    out = []
    for _ in range(count):
        truth = random_scene(rng, robots, BOUNDS, list(rng.permutation(ids)[:robots]), obstacles=OBSTACLES)
        out.append((truth, renderer.render(truth, OBSTACLES, rng)))
    return out


def _render_times(calib, frames) -> tuple[list[float], list[float]]:
    """ms per frame of the live camera's renderer (no JPEG) on `frames`' scenes: as it renders (the still
    scene cached, the optics again only about each robot) and, the baseline, the whole frame through the
    optics each time."""
    renderer = Renderer(calib, RenderOptions(jpeg_quality=None))
    rng = np.random.default_rng(0)
    renderer.render(frames[0][0], OBSTACLES, rng)  # (the still scene, once per camera and scene)
    fast, whole = [], []
    for truth, _ in frames:
        started = time.perf_counter()
        renderer.render(truth, OBSTACLES, rng)
        fast.append((time.perf_counter() - started) * 1000.0)
        started = time.perf_counter()
        renderer.finish(renderer.ideal(truth, OBSTACLES), rng)
        whole.append((time.perf_counter() - started) * 1000.0)
    return fast, whole


def _timed(func, frames) -> tuple[list[float], list]:
    times, results = [], []
    for _, image in frames:
        started = time.perf_counter()
        results.append(func(image))
        times.append((time.perf_counter() - started) * 1000.0)
    return times, results


def _accuracy(frames, detections) -> dict:
    pos, head, truths, false, wrong = [], [], 0, 0, 0
    for (truth, _), found in zip(frames, detections, strict=True):
        truths += len(truth)
        errors_m, errors_rad, f = match_truth(truth, found.robots)
        pos += [e * 1000.0 for e in errors_m]
        head += [math.degrees(e) for e in errors_rad]
        w = wrong_ids(truth, found.robots)
        false += f - w
        wrong += w
    p, h = np.array(pos or [math.nan]), np.array(head or [math.nan])
    return {
        "frames": len(frames),
        "detected": len(pos) / max(truths, 1),
        "false_robots": false,
        "wrong_ids": wrong,
        "pos_mean_mm": float(p.mean()),
        "pos_p95_mm": float(np.percentile(p, 95)),
        "pos_max_mm": float(p.max()),
        "heading_mean_deg": float(h.mean()),
        "heading_p95_deg": float(np.percentile(h, 95)),
    }


def _stats(times: list[float]) -> dict:
    return {"median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95))}


def run(frames: int, light_frames: int) -> dict:
    cv2.setNumThreads(1)  # one core, as the targets are stated
    speed, accuracy = [], {}
    for res in RESOLUTIONS:
        calib = virtual_camera(BOUNDS, res)
        tags, markers, baseline = (
            make_detector("tags", calib),
            make_detector("markers", calib),
            BaselineDetector(calib),
        )
        for robots in ROBOTS:
            tag_frames = _frames(calib, "tags", robots, frames, "good", seed=robots)
            marker_frames = _frames(calib, "markers", robots, frames, "good", seed=robots)
            t_tags, found_tags = _timed(functools.partial(tags.detect, obstacles=False), tag_frames)
            t_base, _ = _timed(baseline.detect, tag_frames)
            t_markers, found_markers = _timed(
                functools.partial(markers.detect, obstacles=False), marker_frames
            )
            t_render, t_whole = _render_times(calib, tag_frames)
            speed.append(
                {
                    "resolution": f"{res[0]}x{res[1]}",
                    "robots": robots,
                    "tags": _stats(t_tags),
                    "markers": _stats(t_markers),
                    "baseline": _stats(t_base),
                    "render": _stats(t_render),
                    "render_whole": _stats(t_whole),
                }
            )
            if robots == 30:
                key = f"{res[0]}x{res[1]}"
                accuracy[f"tags {key}"] = _accuracy(tag_frames, found_tags)
                accuracy[f"markers {key}"] = _accuracy(marker_frames, found_markers)
    calib = virtual_camera(BOUNDS, (1280, 720))
    lights = {}
    for kind, light in [("tags", x) for x in ("wb_warm", "wb_cool", "dim", "gradient")] + [
        ("markers", "tungsten")
    ]:
        detector = make_detector(kind, calib)
        shots = _frames(calib, kind, 30, light_frames, light, seed=99)
        lights[f"{kind} {light}"] = _accuracy(
            shots, [detector.detect(im, obstacles=False) for _, im in shots]
        )
    return {"speed": speed, "accuracy": accuracy, "light": lights}


SENSOR = {"crosstalk": 0.15}
"""A real sensor's overlapping colour filters: a pure red tag reaches saturation 200, not 255."""


@dataclass(frozen=True)
class Case:
    """One renderer-variety condition: RenderOptions `options`, every robot moving at `speed` m/s (15 ms
    exposure), a `scene` (random robots, robots in `close` pairs 0.165 m apart, or random robots among
    25 coloured `distractors` on the floor), and the detection it must reach (None: reported only)."""

    kind: str
    name: str
    options: dict = field(default_factory=dict)
    speed: float = 0.0
    scene: str = "random"
    need: float | None = 0.995


_BLUR = {**SENSOR, "blur_sigma_px": 1.5}
TAG_CASES = (
    Case("tags", "defocus sigma 1.0 px, sensor", {**SENSOR, "blur_sigma_px": 1.0}),
    Case("tags", "defocus sigma 1.5 px, sensor", _BLUR),
    Case("tags", "defocus disc r 2 px, sensor", {**SENSOR, "blur_sigma_px": 0.0, "defocus_px": 2.0}),
    Case("tags", "motion 1 m/s, sensor", SENSOR, speed=1.0),
    Case("tags", "motion 1 m/s, defocus 1.5, sensor", _BLUR, speed=1.0),
    Case("tags", "distractors, defocus 1.5, sensor", _BLUR, scene="distractors"),
    Case("tags", "0.165 m apart, defocus 1.5, sensor", _BLUR, scene="close"),
    Case("tags", "crosstalk 0.2, defocus 1.5", {"crosstalk": 0.2, "blur_sigma_px": 1.5}),
    Case("tags", "beige floor", {"floor_bgr": FLOORS["beige"]}),
    Case("tags", "beige floor, tungsten", {"floor_bgr": FLOORS["beige"], "light": "tungsten"}),
    Case("tags", "blue floor", {"floor_bgr": FLOORS["blue"]}),
    Case("tags", "blue floor, tungsten", {"floor_bgr": FLOORS["blue"], "light": "tungsten"}),
    Case("tags", "green floor", {"floor_bgr": FLOORS["green"]}),
    Case("tags", "white floor", {"floor_bgr": FLOORS["white"]}),
    Case("tags", "Bayer, JPEG 50, sensor", {**SENSOR, "bayer": True, "jpeg_quality": 50}),
    Case("tags", "printed named colours", {"tag_rgb": PRINTED_SRGB}, need=None),
)
MARKER_CASES = tuple(
    Case("markers", f"{light}, 0.3 m/s", {"light": light}, speed=0.3)
    for light in ("good", "dim", "gradient", "tungsten", "wb_warm", "wb_cool")
) + (
    Case("markers", "defocus sigma 1.0 px, 0.3 m/s", {"blur_sigma_px": 1.0}, speed=0.3),
    Case(
        "markers", "sensor, Bayer, JPEG 70, 0.3 m/s", {**SENSOR, "bayer": True, "jpeg_quality": 70}, speed=0.3
    ),
)
MARKER_NEED_SMALL_CELLS = 0.95
"""Markers at 640x480 (cells of 2.5 px, below the 3.5 px that reads reliably): the target stated."""


def _variety_frames(calib, case: Case, count: int, seed: int):
    """(truth, frame) pairs of one case, drawn as the case says."""
    drawn = calib
    if case.scene == "close":  # robots of the scenarios' footprint (0.08 m), which fit 0.165 m apart
        drawn = replace(calib, robots=replace(calib.robots, body_radius_m=0.08))
    renderer = Renderer(drawn, RenderOptions(target=case.kind, **case.options))
    rng = np.random.default_rng(seed)
    ids = sorted(calib.tags.ids) if case.kind == "tags" else list(range(1, 50))
    out = []
    for _ in range(count):
        chosen = list(rng.permutation(ids)[:30])
        if case.scene == "close":
            truth = close_pairs(rng, BOUNDS, chosen)
        else:
            truth = random_scene(rng, 30, BOUNDS, chosen, obstacles=OBSTACLES)
        velocities = random_velocities(rng, truth, case.speed) if case.speed else None
        objects = random_floor_objects(rng, 25, BOUNDS) if case.scene == "distractors" else ()
        image = renderer.render(truth, OBSTACLES, rng, velocities=velocities, floor_objects=objects)
        out.append((truth, image))
    return out


def run_variety(frames: int) -> dict:
    """The renderer-variety cases at 640x480 and 1280x720, 30 robots, `frames` frames each."""
    cv2.setNumThreads(1)
    out = {}
    for res in RESOLUTIONS[:2]:
        calib = virtual_camera(BOUNDS, res)
        for n, case in enumerate(TAG_CASES + MARKER_CASES):
            shots = _variety_frames(calib, case, frames, seed=1000 + n)
            detector = make_detector(case.kind, calib)
            times, found = _timed(functools.partial(detector.detect, obstacles=False), shots)
            need = case.need
            if case.kind == "markers" and res == (640, 480):
                need = MARKER_NEED_SMALL_CELLS
            out[f"{case.kind} {res[0]}x{res[1]}: {case.name}"] = {
                **_accuracy(shots, found),
                **_stats(times),
                "need": need,
            }
    return out


def targets(result: dict) -> list[tuple[str, bool]]:
    a720, a480 = result["accuracy"]["tags 1280x720"], result["accuracy"]["tags 640x480"]
    at = {(s["resolution"], s["robots"]): s for s in result["speed"]}
    checks = [
        ("tags 1280x720: position mean <= 1 mm", a720["pos_mean_mm"] <= 1.0),
        ("tags 1280x720: position p95 <= 2 mm", a720["pos_p95_mm"] <= 2.0),
        ("tags 1280x720: position max <= 3 mm", a720["pos_max_mm"] <= 3.0),
        ("tags 1280x720: heading mean <= 0.8 deg", a720["heading_mean_deg"] <= 0.8),
        ("tags 1280x720: heading p95 <= 2 deg", a720["heading_p95_deg"] <= 2.0),
        ("tags 1280x720: detection >= 99.5 %", a720["detected"] >= 0.995),
        ("tags 1280x720: no false robots", a720["false_robots"] == 0),
        ("tags 640x480: position mean <= 1.5 mm", a480["pos_mean_mm"] <= 1.5),
        ("tags 640x480: position p95 <= 3 mm", a480["pos_p95_mm"] <= 3.0),
    ]
    for name, acc in result["light"].items():
        need = 0.98 if name.startswith("markers") else 0.99
        checks.append((f"{name}: detection >= {need:.0%}", acc["detected"] >= need))
    checks.append(
        ("tags 1280x720, 30 robots: median <= 8 ms", at[("1280x720", 30)]["tags"]["median_ms"] <= 8.0)
    )
    checks.append(
        ("markers 1280x720, 30 robots: median <= 6 ms", at[("1280x720", 30)]["markers"]["median_ms"] <= 6.0)
    )
    for name, a in result.get("variety", {}).items():
        if a["need"] is not None:
            ok = a["detected"] >= a["need"] and a["false_robots"] == 0 and a["wrong_ids"] == 0
            checks.append((f"{name}: detection >= {a['need']:.1%}, no false robots or wrong ids", ok))
    return checks


def _print_variety(variety: dict, frames: int) -> None:
    print(f"\nrenderer variety, 30 robots, {frames} frames each (sensor = colour crosstalk 0.15)")
    print(f"{'':58s} {'detected':>8s} {'false':>5s} {'wrong':>5s} {'pos mean/p95 mm':>15s} {'ms':>5s}")
    for name, a in variety.items():
        print(
            f"{name:58s} {a['detected']:8.2%} {a['false_robots']:5d} {a['wrong_ids']:5d} "
            f"{a['pos_mean_mm']:7.2f}/{a['pos_p95_mm']:5.2f}   {a['median_ms']:5.2f}"
        )


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="swarm bench vision", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames (about 30 s)")
    parser.add_argument("--frames", type=int, help="frames per size (default 40, quick 10)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args(argv)
    frames = args.frames or (10 if args.quick else 40)
    result = run(frames, light_frames=4 if args.quick else 15)
    variety_frames = 2 if args.quick else 6
    result["variety"] = run_variety(variety_frames)
    checks = targets(result)
    result["targets"] = {name: ok for name, ok in checks}
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"per-frame detection, ms on one core (median / p95), {frames} frames each; obstacles excluded")
    print("(render: the live camera's synthetic frames, no JPEG; whole: the whole frame through the optics)")
    columns = ("tags", "markers", "baseline", "render", "render_whole")
    print(
        f"{'resolution':>10s} {'robots':>6s} " + " ".join(f"{c.replace('render_', ''):>13s}" for c in columns)
    )
    for s in result["speed"]:
        cells = " ".join(f"{s[k]['median_ms']:6.2f}/{s[k]['p95_ms']:6.2f}" for k in columns)
        print(f"{s['resolution']:>10s} {s['robots']:6d} {cells}")
    print("\naccuracy, 30 robots")
    print(
        f"{'':24s} {'detected':>8s} {'false':>5s} {'pos mean/p95/max mm':>20s} {'heading mean/p95 deg':>21s}"
    )
    for name, a in {**result["accuracy"], **result["light"]}.items():
        print(
            f"{name:24s} {a['detected']:8.2%} {a['false_robots']:5d} "
            f"{a['pos_mean_mm']:6.2f}/{a['pos_p95_mm']:5.2f}/{a['pos_max_mm']:5.2f}     "
            f"{a['heading_mean_deg']:6.2f}/{a['heading_p95_deg']:5.2f}"
        )
    _print_variety(result["variety"], variety_frames)
    print()
    for name, ok in checks:
        print(f"{'met   ' if ok else 'MISSED'} {name}")
    return 0
