"""The camera node's `swarm` subcommands: `camera`, `calibrate {intrinsics,floor,colors}`, `detect` and
`targets`.

`register(subparsers)` adds them to the swarm CLI.  Each command returns its exit code; bad input (a
missing or mismatched calibration, an unreadable image, a video that cannot be opened, an output that
cannot be written, a board that does not match --board) prints one line, ``swarm: error: ...``, and
returns 2, before any long work where it can be known before.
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
    coverage,
    load_calibration,
    save_calibration,
    virtual_camera,
)
from runtime.args import image_width, rate, swarm_name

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


def writable(path: Path) -> Path:
    """`path` if a file can be written there (it is tried, and left as it was), else a CameraError: an
    output that cannot be written is said before the work, not as a traceback after it."""
    existed = path.exists()
    if path.is_dir():
        raise CameraError(f"{path}: is a folder, not a file to write")
    try:
        with path.open("a"):
            pass
    except OSError as exc:
        raise CameraError(f"{path}: cannot write here ({exc.strerror})") from None
    if not existed:
        path.unlink()
    return path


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
    from camera_node.calibrate import calibrate_intrinsics, check_board

    check_board(args.board, args.square)
    out = writable(Path(args.out))
    base = load_calibration(out) if out.exists() and out.stat().st_size else None
    images = [read_image(Path(p)) for p in args.images]

    def rejected(name: str, reason: str) -> None:
        print(f"{name}: {reason}", flush=True)

    result = calibrate_intrinsics(
        images, args.board, args.square, f"{len(images)} views", list(args.images), rejected
    )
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
    out = writable(Path(args.out or args.calib))
    image = read_image(Path(args.image))
    calib.check_image(image, args.image)
    survey = load_floor_markers(Path(args.markers))
    result = calibrate_floor(image, calib.camera, survey, args.image)
    posed = replace(calib, camera=replace(calib.camera, rvec=result.rvec, tvec=result.tvec))
    save_calibration(posed, out)
    for marker_id, mm in sorted(result.residuals_mm.items()):
        print(
            f"marker {marker_id}: residual {mm:.2f} mm, cells {result.cell_px[marker_id]:.1f} px, "
            f"top edge towards {result.facing_deg[marker_id]:.1f} deg"
        )
    if result.missing:
        print(f"not seen: {', '.join(map(str, result.missing))}")
    centre = posed.camera.centre
    values = np.array(list(result.residuals_mm.values()))
    print(
        f"camera at ({centre[0]:.3f}, {centre[1]:.3f}, {centre[2]:.3f}) m; "
        f"residual mean {values.mean():.2f} mm, "
        f"max {values.max():.2f} mm; written {out}"
    )
    seen = coverage(posed)
    print(f"coverage at the far corner of the floor it sees: {seen.summary()}")
    for kind in ("tags", "markers"):
        if problem := seen.problem(kind):
            print(f"warning: with --detector {kind}, {problem}")
    return 0


@_errors_exit_2
def cmd_colors(args: argparse.Namespace) -> int:
    from camera_node.calibrate import color_centres, hue_offset, hues_from_centres

    calib = load_calibration(args.calib)
    calib.require_pose()
    out = writable(Path(args.out or args.calib))
    image = read_image(Path(args.image))
    calib.check_image(image, args.image)
    centres = color_centres(image, calib, args.image)
    hues = hues_from_centres(calib.tags.hues, centres)
    save_calibration(replace(calib, tags=replace(calib.tags, hues=hues)), out)
    print("colour   measured  middle of its range  off          learned ranges")
    outside = []
    for old, new in zip(calib.tags.hues, hues, strict=True):
        off = hue_offset(centres[old.name], old.centre)
        half = sum(hi - lo + 1 for lo, hi in old.ranges) / 2
        mark = "outside" if abs(off) > half else ""
        outside += [old.name] if mark else []
        ranges = " ".join(f"[{lo}, {hi}]" for lo, hi in new.ranges)
        where = f"{centres[old.name]:8.1f}  {old.centre:19.1f}  {off:+5.1f} of {half:<3g}{mark:8s}"
        print(f"{old.name:8s} {where} {ranges}")
    if outside:
        print(f"outside their range: {', '.join(outside)}, read as other colours without the learned ranges")
    print(f"written {out}")
    return 0


def _ids(text: str) -> list[int]:
    """Robot ids: "1-12", "3,5,9" or both ("1-6,9")."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            ids += range(int(lo), int(hi or lo) + 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected robot ids such as 1-12 or 3,5,9") from None
    if not ids or min(ids) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected robot ids 1 or more, such as 1-12")
    return sorted(set(ids))


@_errors_exit_2
def cmd_targets(args: argparse.Namespace) -> int:
    from camera_node.targets import SURVEY_IDS, straight_down, tag_srgb

    if not (math.isfinite(args.camera_height) and args.camera_height > 0):
        raise CameraError(f"--camera-height {args.camera_height:g}: expected metres above the floor, > 0")
    out = writable(Path(args.out))
    calib = load_calibration(args.calib) if args.calib else virtual_camera()
    ids = args.ids or sorted(calib.tags.ids)
    unknown = [i for i in ids if i not in calib.tags.ids]
    if unknown:
        raise CameraError(
            f"--ids: robot {unknown[0]} has no colour pair (the calibration's tags.ids hold "
            f"{len(calib.tags.ids)} robots, {min(calib.tags.ids)}-{max(calib.tags.ids)})"
        )
    survey_camera = None
    if args.calib:
        cam = calib.camera
        survey_camera = cam if cam.has_pose else straight_down(cam, args.camera_height)
    try:
        from camera_node.targets import write_targets
    except ModuleNotFoundError as missing:
        raise CameraError(
            f"swarm targets needs {missing.name} (pip install 'zenoh-swarm[station]')"
        ) from None
    done = write_targets(out, calib, ids, args.paper, survey_camera)
    tags = calib.tags
    print(
        f"written {out}: {sum(done.pages.values())} pages, {args.paper}, at true size (check the scale bar)"
    )
    print(
        f"  tags     robots {ids[0]}-{ids[-1]}, {done.pages['tags']} pages: discs "
        f"{tags.diameter_m * 1000:g} mm, {tags.spacing_m * 1000:g} mm apart, printed in (sRGB):"
    )
    for hue in tags.hues:
        r, g, b = tag_srgb(hue)
        print(f"           {hue.name:8s} #{r:02X}{g:02X}{b:02X}  ({r}, {g}, {b})  hue {hue.centre:.1f}")
    m = calib.markers
    print(f"  markers  {m.dictionary}, {m.size_m * 1000:g} mm, {done.pages['markers']} pages")
    if done.survey is None:
        print("  survey   none: give --calib with the camera's intrinsics to size the survey markers for it")
    else:
        sv = done.survey
        print(
            f"  survey   ids {SURVEY_IDS[0]}-{SURVEY_IDS[-1]}, {sv.size_mm:g} mm (size_m "
            f"{sv.size_mm / 1000:g}): cells {sv.cell_px:.1f} px wide at the far corner "
            f"({sv.at[0]:.2f}, {sv.at[1]:.2f}), {done.pages['survey']} pages"
        )
    print("next: print at 100 %; then `swarm calibrate colors FRAME --calib FILE` on a frame of the tags")
    return 0


@_errors_exit_2
def cmd_camera(args: argparse.Namespace) -> int:
    from camera_node.node import run_camera

    return run_camera(args)


def register(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> argparse._SubParsersAction[argparse.ArgumentParser]:
    """Add `camera`, `calibrate`, `detect`, `targets`; returns the calibration steps (for `wheels`)."""
    _add_camera(sub)
    steps = _add_calibrate(sub)
    detect = sub.add_parser("detect", help="offline detection on images or videos, for debugging")
    detect.add_argument("images", nargs="+", help="image files, or video files (every frame)")
    detect.add_argument("--calib", required=True)
    detect.add_argument("--detector", choices=("tags", "markers"), default="tags")
    detect.add_argument("--json", action="store_true", help="print JSON")
    detect.add_argument("--overlay", help="write an overlay image (OUT_0001.png, ... for several)")
    detect.set_defaults(func=cmd_detect)
    _add_targets(sub)
    return steps


def _add_camera(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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
    camera.add_argument(
        "--image-hz",
        type=rate,
        default=0.0,
        help="publish the picture with its detections this often, for the dashboard and Foxglove "
        "(default 0: off; about 12 KB each at 640 px)",
    )
    camera.add_argument(
        "--image-width", type=image_width, default=640, help="the picture's width, px (default 640)"
    )
    camera.add_argument("--exposure", type=float, help="USB: lock the exposure at this driver value")
    camera.add_argument("--wb-kelvin", type=float, help="USB: lock the white balance at this temperature")
    add_net_args(camera)
    camera.set_defaults(func=cmd_camera, fast_exit=True)


def _add_calibrate(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
) -> argparse._SubParsersAction[argparse.ArgumentParser]:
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
    return steps


def _add_targets(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    targets = sub.add_parser("targets", help="the tags, markers and survey markers to print, in a PDF")
    targets.add_argument("--out", required=True, help="the PDF to write")
    targets.add_argument("--ids", type=_ids, help="robots, e.g. 1-12 or 1,4,7 (default: every tag pair)")
    targets.add_argument("--calib", help="calibration: its targets, and its camera sizes the survey markers")
    targets.add_argument("--paper", choices=("a4", "letter", "a3", "tabloid"), default="a4")
    targets.add_argument(
        "--camera-height",
        type=float,
        default=2.5,
        help="m above the floor, to size the survey markers when --calib has no pose yet (default 2.5)",
    )
    targets.set_defaults(func=cmd_targets)
