"""The camera node's `swarm` subcommands: `camera`, `calibrate {intrinsics,floor,colors}` and `detect`.

`register(subparsers)` adds them to the swarm CLI.  Each command returns its exit code; bad input (a
missing or mismatched calibration, an unreadable image, a video that cannot be opened) prints one line,
``swarm: error: ...``, and returns 2.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from camera_node.calib import (
    Calibration,
    CameraError,
    load_calibration,
    save_calibration,
)
from runtime.args import swarm_name

VIDEO_SUFFIXES = (".mkv", ".avi", ".mp4", ".mov", ".webm", ".mjpg", ".mjpeg")


def _quiet_codecs() -> None:
    """OpenCV and FFmpeg print their own warnings on a bad file; our one-line error says it better."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # read when FFmpeg is first used
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


def _errors_exit_2(func: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    @functools.wraps(func)
    def wrapper(args: argparse.Namespace) -> int:
        _quiet_codecs()
        try:
            return func(args)
        except CameraError as exc:
            print(f"swarm: error: {exc}", file=sys.stderr)
            return 2

    return wrapper


def _size(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected COLSxROWS, e.g. 9x6") from None
    return cols, rows


def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        what = "no such file" if not path.exists() else "not a readable image"
        raise CameraError(f"{path}: {what}")
    return image


def iter_frames(paths: list[Path]) -> Iterator[tuple[str, np.ndarray]]:
    """(name, image) of image files, and of every frame of video files (name#N)."""
    for path in paths:
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            yield str(path), read_image(path)
            continue
        cap = cv2.VideoCapture(str(path))
        try:
            if not cap.isOpened():
                raise CameraError(f"{path}: cannot open the video (missing, or a codec this OpenCV lacks)")
            index = 0
            while True:
                ok, image = cap.read()
                if not ok:
                    break
                index += 1
                yield f"{path}#{index}", image
            if index == 0:
                raise CameraError(f"{path}: the video has no readable frames")
        finally:
            cap.release()


# ---------------------------------------------------------------------------------------------------


@_errors_exit_2
def cmd_detect(args: argparse.Namespace) -> int:
    from camera_node.detect import draw_overlay, make_detector

    calib = load_calibration(args.calib)
    detector = make_detector(args.detector, calib)
    results = []
    frames = list(iter_frames([Path(p) for p in args.images]))
    for k, (name, image) in enumerate(frames):
        calib.check_image(image, name)
        found = detector.detect(image)
        results.append(
            {
                "image": name,
                "robots": [
                    {"id": rid, "x": round(x, 5), "y": round(y, 5), "theta_deg": round(math.degrees(th), 3)}
                    for rid, x, y, th in found.robots
                ],
                "obstacles": [
                    {"x": round(x, 5), "y": round(y, 5), "r": round(r, 5)} for x, y, r in found.obstacles
                ],
            }
        )
        if args.overlay:
            out = Path(args.overlay)
            if len(frames) > 1:
                out = out.with_name(f"{out.stem}_{k + 1:04d}{out.suffix}")
            if not cv2.imwrite(str(out), draw_overlay(image, found, calib)):
                raise CameraError(f"{out}: cannot write the overlay")
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        for r in results:
            robots = " ".join(
                f"{b['id']}@({b['x']:.3f},{b['y']:.3f},{b['theta_deg']:.1f}deg)" for b in r["robots"]
            )
            print(f"{r['image']}: {len(r['robots'])} robots {robots}; {len(r['obstacles'])} obstacles")
    return 0


@_errors_exit_2
def cmd_intrinsics(args: argparse.Namespace) -> int:
    from camera_node.calibrate import calibrate_intrinsics

    images = [read_image(Path(p)) for p in args.images]
    result = calibrate_intrinsics(images, args.board, args.square, what=f"{len(images)} views")
    out = Path(args.out)
    base = load_calibration(out) if out.exists() else None
    # New intrinsics invalidate any floor pose solved with the old ones.
    calib = Calibration(result.camera) if base is None else replace(base, camera=result.camera)
    save_calibration(calib, out)
    cam = result.camera
    print(
        f"intrinsics from {len(result.used)} of {len(images)} views: reprojection {result.rms_px:.3f} px; "
        f"fx {cam.matrix[0, 0]:.2f} fy {cam.matrix[1, 1]:.2f} "
        f"cx {cam.matrix[0, 2]:.2f} cy {cam.matrix[1, 2]:.2f}; "
        f"dist {' '.join(f'{d:.5f}' for d in cam.dist)}"
    )
    print(f"written {out}; next: swarm calibrate floor IMAGE --markers FILE --calib {out}")
    return 0


@_errors_exit_2
def cmd_floor(args: argparse.Namespace) -> int:
    from camera_node.calibrate import calibrate_floor, load_floor_markers

    calib = load_calibration(args.calib)
    image = read_image(Path(args.image))
    calib.check_image(image, args.image)
    survey = load_floor_markers(Path(args.markers))
    result = calibrate_floor(image, calib.camera, survey, args.image)
    posed = replace(calib, camera=replace(calib.camera, rvec=result.rvec, tvec=result.tvec))
    out = Path(args.out or args.calib)
    save_calibration(posed, out)
    for marker_id, mm in sorted(result.residuals_mm.items()):
        print(f"marker {marker_id}: residual {mm:.2f} mm")
    if result.missing:
        print(f"not seen: {', '.join(map(str, result.missing))}")
    centre = posed.camera.centre
    values = np.array(list(result.residuals_mm.values()))
    print(
        f"camera at ({centre[0]:.3f}, {centre[1]:.3f}, {centre[2]:.3f}) m; "
        f"residual mean {values.mean():.2f} mm, "
        f"max {values.max():.2f} mm; written {out}"
    )
    return 0


@_errors_exit_2
def cmd_colors(args: argparse.Namespace) -> int:
    from camera_node.calibrate import learn_colors

    calib = load_calibration(args.calib)
    calib.require_pose()
    image = read_image(Path(args.image))
    calib.check_image(image, args.image)
    hues = learn_colors(image, calib, args.image)
    out = Path(args.out or args.calib)
    save_calibration(replace(calib, tags=replace(calib.tags, hues=hues)), out)
    for hue in hues:
        print(f"{hue.name:8s} {' '.join(f'[{lo}, {hi}]' for lo, hi in hue.ranges)}")
    print(f"written {out}")
    return 0


@_errors_exit_2
def cmd_camera(args: argparse.Namespace) -> int:
    from camera_node.node import run_camera

    return run_camera(args)


def register(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> argparse._SubParsersAction[argparse.ArgumentParser]:
    """Add `camera`, `calibrate` and `detect` to the swarm CLI's subparsers; returns the calibration
    steps, for the steps that are not the camera's (`swarm calibrate wheels`)."""
    from runtime.net import add_net_args

    camera = sub.add_parser("camera", help="the camera node: frames -> robot poses and obstacles on Zenoh")
    camera.add_argument(
        "--source", required=True, help="usb:N, usb:/dev/videoN, video:PATH, images:DIR_OR_GLOB or render"
    )
    camera.add_argument("--calib", required=True, help="calibration file (docs/CAMERA.md)")
    camera.add_argument("--detector", choices=("tags", "markers"), default="tags")
    camera.add_argument(
        "--swarm", type=swarm_name, default="demo", help="swarm name (the key prefix swarm/NAME)"
    )
    camera.add_argument("--fps", type=float, help="camera rate, or replay rate (0: as fast as processed)")
    camera.add_argument("--loop", action="store_true", help="replay a video or image folder forever")
    camera.add_argument("--obstacles", choices=("publish", "off"), default="publish")
    camera.add_argument(
        "--safety-margin",
        type=float,
        help="an obstacle's safety circle is its detected radius plus this, m (default: calibration)",
    )
    camera.add_argument(
        "--robot-radius", type=float, help="robot radius for obstacles, m (default: calibration)"
    )
    camera.add_argument("--exposure", type=float, help="USB: lock the exposure at this driver value")
    camera.add_argument("--wb-kelvin", type=float, help="USB: lock the white balance at this temperature")
    add_net_args(camera)
    camera.set_defaults(func=cmd_camera, fast_exit=True)

    calibrate = sub.add_parser("calibrate", help="camera calibration steps, saved in one file")
    steps = calibrate.add_subparsers(dest="step", required=True)
    intr = steps.add_parser("intrinsics", help="camera matrix and distortion from chessboard views")
    intr.add_argument("images", nargs="+", help="10 or more chessboard views")
    intr.add_argument("--board", type=_size, default=(9, 6), help="inner corners COLSxROWS (default 9x6)")
    intr.add_argument("--square", type=float, default=0.03, help="square side, m (default 0.03)")
    intr.add_argument("--out", required=True, help="calibration file to write (its targets are kept)")
    intr.set_defaults(func=cmd_intrinsics)
    floor = steps.add_parser("floor", help="the camera pose from 4+ surveyed floor markers (solvePnP)")
    floor.add_argument("image")
    floor.add_argument("--markers", required=True, help="marker survey JSON (docs/CAMERA.md)")
    floor.add_argument("--calib", required=True, help="calibration file with intrinsics")
    floor.add_argument("--out", help="write here instead of updating --calib")
    floor.set_defaults(func=cmd_floor)
    colors = steps.add_parser("colors", help="learn the tag hue ranges from a frame showing every colour")
    colors.add_argument("image")
    colors.add_argument("--calib", required=True)
    colors.add_argument("--out", help="write here instead of updating --calib")
    colors.set_defaults(func=cmd_colors)

    detect = sub.add_parser("detect", help="offline detection on images or videos, for debugging")
    detect.add_argument("images", nargs="+", help="image files, or video files (every frame)")
    detect.add_argument("--calib", required=True)
    detect.add_argument("--detector", choices=("tags", "markers"), default="tags")
    detect.add_argument("--json", action="store_true", help="print JSON")
    detect.add_argument("--overlay", help="write an overlay image (OUT_0001.png, ... for several)")
    detect.set_defaults(func=cmd_detect)
    return steps
