"""`swarm detect` and `swarm camera` as a user runs them, the frame sources, and bad input."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from camera_node.calib import save_calibration, virtual_camera
from camera_node.render import Renderer
from camera_node.sources import Frame, FrameSource, LatestSlot, open_source
from runtime.net import NetOptions, local_endpoint, open_session
from shared.control.limit_cycle import Obstacle
from shared.geometry import wrap
from shared.protocol import CameraMsg, FrameMsg, Keys, PoseMsg, decode

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = (0.0, 0.0, 2.5, 2.0)
OBSTACLES = (Obstacle(1.25, 1.0, 0.15, 0.1, 0.1),)
SCENES = [
    [(1, 0.5, 0.5, 0.0), (7, 1.8, 1.5, 2.0), (20, 2.0, 0.4, -1.0)],
    [(1, 0.6, 0.5, 0.1), (7, 1.7, 1.5, 2.1)],
    [],  # no robots: nothing may be published for this frame
]


def swarm(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def calib():
    return virtual_camera(BOUNDS, (640, 480))


@pytest.fixture
def scene_files(tmp_path, calib):
    """calibration file and one PNG per scene."""
    save_calibration(calib, tmp_path / "cam.json")
    renderer = Renderer(calib)
    rng = np.random.default_rng(1)
    paths = []
    for i, scene in enumerate(SCENES):
        path = tmp_path / "frames" / f"f{i:03d}.png"
        path.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(path), renderer.render(scene, OBSTACLES, rng))
        paths.append(path)
    return tmp_path / "cam.json", paths


def one_error_line(result: subprocess.CompletedProcess[str], *words: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("swarm: error: ")
    for word in words:
        assert word in lines[0]


# ---------------------------------------------------------------------------------------------------
# swarm detect


def test_detect_prints_robots_and_obstacles_in_metres_and_writes_an_overlay(tmp_path, scene_files):
    cal, paths = scene_files
    overlay = tmp_path / "overlay.png"
    result = swarm("detect", *map(str, paths), "--calib", str(cal), "--json", "--overlay", str(overlay))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert [r["image"] for r in report] == [str(p) for p in paths]
    for entry, scene in zip(report, SCENES, strict=True):
        assert [r["id"] for r in entry["robots"]] == sorted(s[0] for s in scene)
        truth = {s[0]: s for s in scene}
        for robot in entry["robots"]:
            _, x, y, theta = truth[robot["id"]]
            assert math.hypot(robot["x"] - x, robot["y"] - y) < 0.004
            assert abs(wrap(math.radians(robot["theta_deg"]) - theta)) < 0.05
        ((ob),) = entry["obstacles"]
        assert math.hypot(ob["x"] - 1.25, ob["y"] - 1.0) < 0.01 and abs(ob["r"] - 0.15) < 0.01
    for k in (1, 2, 3):
        written = cv2.imread(str(tmp_path / f"overlay_{k:04d}.png"))
        assert written is not None and written.shape == (480, 640, 3)


def test_detect_reads_every_frame_of_a_video(tmp_path, scene_files):
    cal, paths = scene_files
    video = tmp_path / "run.mkv"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (640, 480))
    for path in paths:
        writer.write(cv2.imread(str(path)))
    writer.release()
    result = swarm("detect", str(video), "--calib", str(cal), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert [len(r["robots"]) for r in report] == [len(s) for s in SCENES]


def test_detect_bad_input_gets_one_line_and_exit_code_2(tmp_path, scene_files):
    cal, paths = scene_files
    one_error_line(swarm("detect", str(paths[0]), "--calib", str(tmp_path / "none.json")), "none.json")
    big = virtual_camera(BOUNDS, (1280, 720))
    save_calibration(big, tmp_path / "big.json")
    one_error_line(
        swarm("detect", str(paths[0]), "--calib", str(tmp_path / "big.json")), "1280x720", "640x480"
    )
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    one_error_line(swarm("detect", str(tmp_path / "broken.png"), "--calib", str(cal)), "broken.png")
    one_error_line(swarm("detect", str(tmp_path / "absent.png"), "--calib", str(cal)), "absent.png")
    (tmp_path / "junk.mkv").write_bytes(b"not a video at all")
    one_error_line(swarm("detect", str(tmp_path / "junk.mkv"), "--calib", str(cal)), "junk.mkv")


# ---------------------------------------------------------------------------------------------------
# Frame sources


class CountingSource(FrameSource):
    """A source that produces frames as fast as it can (for the latest-frame semantics)."""

    name = "count"

    def __init__(self) -> None:
        self.produced = 0
        super().__init__(period_s=0.002)

    def _grab(self):
        self.produced += 1
        return time.time(), np.full((2, 2, 3), self.produced % 256, np.uint8)


def test_a_slow_consumer_gets_the_latest_frame_and_the_rest_are_counted_as_dropped():
    source = CountingSource().start()
    try:
        seen = []
        for _ in range(5):
            time.sleep(0.05)
            frame = source.read(timeout_s=1.0)
            assert frame is not None
            seen.append(frame.number)
        produced = source.produced
    finally:
        source.close()
    assert seen == sorted(seen) and len(set(seen)) == 5
    assert source.dropped >= produced - 10  # all but the few that were read (or in flight)
    assert source.dropped > 20


def test_latest_slot_never_delivers_a_frame_twice():
    slot = LatestSlot()
    slot.put(Frame(1, 0.0, np.zeros(1)))
    slot.put(Frame(2, 0.0, np.zeros(1)))
    assert slot.take(0.1).number == 2
    assert slot.take(0.05) is None
    assert slot.dropped == 1


def test_image_folder_and_video_file_sources_read_back(tmp_path, scene_files, calib):
    _, paths = scene_files
    source = open_source(f"images:{paths[0].parent}", calib, fps=0)
    try:
        frames = [source.read(timeout_s=2.0) for _ in range(3)]
        assert source.read(timeout_s=0.3) is None and source.finished
    finally:
        source.close()
    assert [f.number for f in frames] == [1, 2, 3]
    assert np.array_equal(frames[1].image, cv2.imread(str(paths[1])))
    video = tmp_path / "lossless.mkv"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (640, 480))
    for path in paths:
        writer.write(cv2.imread(str(path)))
    writer.release()
    source = open_source(f"video:{video}", calib, fps=0)
    try:
        frames = [source.read(timeout_s=2.0) for _ in range(3)]
    finally:
        source.close()
    assert all(np.array_equal(f.image, cv2.imread(str(p))) for f, p in zip(frames, paths, strict=True))


def test_sources_that_cannot_work_say_so(tmp_path, calib):
    from camera_node.calib import CameraError

    with pytest.raises(CameraError, match="cannot open the video"):
        open_source(f"video:{tmp_path / 'nope.mkv'}", calib)
    with pytest.raises(CameraError, match="no images"):
        open_source(f"images:{tmp_path}", calib)
    with pytest.raises(CameraError, match="expected usb:N"):
        open_source("webcam", calib)


# ---------------------------------------------------------------------------------------------------
# swarm camera on a real Zenoh session


class Observer:
    """A loopback Zenoh peer that collects what the camera publishes."""

    def __init__(self, port: int, swarm_name: str) -> None:
        self.session = open_session(NetOptions("peer", listen=(local_endpoint(port),)))
        self.lock = threading.Lock()
        self.seen: dict[str, list] = {"pose": [], "frame": [], "camera": [], "obstacles": [], "image": []}
        keys = Keys(swarm_name)
        self.subs = [
            self.session.declare_subscriber(keys.all_robots("pose"), self._collect("pose")),
            self.session.declare_subscriber(keys.frame, self._collect("frame")),
            self.session.declare_subscriber(keys.camera, self._collect("camera")),
            self.session.declare_subscriber(keys.obstacles, self._collect("obstacles")),
            self.session.declare_subscriber(keys.image, self._collect("image")),
        ]

    def _collect(self, topic: str):
        def callback(sample) -> None:
            msg = decode(topic, sample.payload.to_bytes())
            with self.lock:
                self.seen[topic].append(msg)

        return callback

    def get(self, topic: str) -> list:
        with self.lock:
            return list(self.seen[topic])

    def wait(self, condition, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


def start_camera(port: int, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "camera", "--swarm", "camtest", *args,
         "--listen", local_endpoint(port + 1), "--connect", local_endpoint(port)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def stop_camera(proc: subprocess.Popen[str]) -> str:
    """SIGTERM by PID; it must exit promptly (it closes its session and exits, as the peers do)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        started = time.monotonic()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)
            raise AssertionError("swarm camera did not stop on SIGTERM") from None
        assert time.monotonic() - started < 3.0  # generous: the suite runs two workers on two cores
    _, err = proc.communicate()  # (the rest of its output, and the pipes closed)
    return err or ""


def test_camera_publishes_poses_frames_and_health_with_frame_numbers(port_block, scene_files):
    cal, paths = scene_files
    observer = Observer(port_block, "camtest")
    proc = start_camera(
        port_block, "--source", f"images:{paths[0].parent}", "--calib", str(cal), "--fps", "10", "--loop",
        "--image-hz", "5", "--image-width", "320",
    )  # fmt: skip
    try:
        got_all = observer.wait(
            lambda: (
                len(observer.get("frame")) >= 6 and observer.get("camera") and len(observer.get("image")) >= 3
            ),
            20.0,
        )
        poses, frames, health = observer.get("pose"), observer.get("frame"), observer.get("camera")
        assert got_all, (len(frames), len(health), proc.stderr.read() if proc.poll() is not None else "")
    finally:
        stderr = stop_camera(proc)
        observer.close()
    assert proc.returncode == 0, stderr
    n = len(SCENES)
    for frame in frames:
        assert isinstance(frame, FrameMsg) and frame.source.startswith("images:")
        scene = SCENES[(frame.frame - 1) % n]  # replay frames count from 1 and the folder loops
        assert scene, f"frame {frame.frame} shows no robots but was published"
        assert [p[0] for p in frame.poses] == sorted(s[0] for s in scene)
        truth = {s[0]: s for s in scene}
        for rid, x, y, _ in frame.poses:
            assert math.hypot(x - truth[rid][1], y - truth[rid][2]) < 0.004
    numbers = [f.frame for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)  # never republished
    for pose in poses:
        assert isinstance(pose, PoseMsg)
        scene = SCENES[(pose.frame - 1) % n]
        assert pose.id in {s[0] for s in scene}
    by_frame = {f.frame: f for f in frames}
    for pose in poses:
        if pose.frame in by_frame:
            assert pose.t == by_frame[pose.frame].t
    assert any(isinstance(h, CameraMsg) and h.status == "ok" and h.frame > 0 for h in health)
    obstacles = observer.get("obstacles")
    assert obstacles and len(obstacles[-1].obstacles) == 1
    # The floor the peers may use is the floor the calibrated camera sees whole, at tag height.
    floor = obstacles[-1].floor
    camera = virtual_camera(BOUNDS, (640, 480)).camera
    assert floor is not None and floor == pytest.approx(camera.visible_floor(0.071, 0.015 * 640), abs=2e-3)
    assert floor[0] <= BOUNDS[0] and floor[1] <= BOUNDS[1] and floor[2] >= BOUNDS[2] and floor[3] >= BOUNDS[3]
    _check_pictures(observer.get("image"), camera)


def _check_pictures(pictures: list, camera) -> None:
    """The operator's picture: a 320 px JPEG of the frame, and each robot's mark where its tags are."""
    assert any(p.obstacles for p in pictures)  # (obstacles are detected once a second, and kept)
    for picture in pictures:
        assert picture.width == 320 and picture.height == 240 and picture.scale == 0.5
        image = cv2.imdecode(np.frombuffer(picture.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (240, 320, 3)
        scene = {s[0]: s for s in SCENES[(picture.frame - 1) % len(SCENES)]}
        assert sorted(r[0] for r in picture.robots) == sorted(scene)
        for rid, u, v, hu, hv, x, y, theta in picture.robots:
            _, tx, ty, tth = scene[rid]
            (pu, pv), (qu, qv) = camera.project(np.array([[tx, ty, 0.071], [tx + 0.08 * math.cos(tth),
                                                ty + 0.08 * math.sin(tth), 0.071]])) * 0.5  # fmt: skip
            assert math.hypot(u - pu, v - pv) < 1.5 and math.hypot(hu - qu, hv - qv) < 1.5
            assert math.hypot(x - tx, y - ty) < 0.004 and abs(wrap(theta - tth)) < 0.05
        assert len(picture.features) >= 2 * len(scene)
        if picture.obstacles:
            u, v, r = picture.obstacles[0]
            (ou, ov), (eu, ev) = camera.project(np.array([[1.25, 1.0, 0.0], [1.4, 1.0, 0.0]])) * 0.5
            assert math.hypot(u - ou, v - ov) < 3.0 and abs(r - math.hypot(eu - ou, ev - ov)) < 3.0


def test_the_visible_floor_is_the_rectangle_the_camera_sees_whole() -> None:
    for bounds, tilt in (((0.0, 0.0, 4.0, 3.0), (1.2, -0.8)), ((0.0, 0.0, 8.0, 5.0), (8.0, -5.0))):
        camera = virtual_camera(bounds, tilt_deg=tilt).camera
        x0, y0, x1, y1 = camera.visible_floor(0.071, 12.0)
        grid = [[x, y, 0.071] for x in np.linspace(x0, x1, 9) for y in np.linspace(y0, y1, 9)]
        assert camera.sees(np.array(grid), 11.5)  # all of it, 12 px inside the picture
        xs, ys = np.linspace(x0 - 0.05, x1 + 0.05, 41), np.linspace(y0 - 0.05, y1 + 0.05, 41)
        grown = [[x, y, 0.071] for x in xs for y in ys]
        assert not camera.sees(np.array(grown), 12.0)  # and 5 cm more on every side is not
        assert (x1 - x0) * (y1 - y0) > (bounds[2] - bounds[0]) * (bounds[3] - bounds[1])
    # A camera looking (nearly) straight down, fitted to an arena, sees all of it.
    x0, y0, x1, y1 = virtual_camera((0.0, 0.0, 4.0, 3.0)).camera.visible_floor(0.071, 12.0)
    assert x0 <= 0.0 and y0 <= 0.0 and x1 >= 4.0 and y1 >= 3.0


def test_camera_reports_retrying_on_corrupt_frames_and_publishes_no_pose_for_them(
    port_block, tmp_path, calib
):
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / "a.png").write_bytes(b"corrupt frame")
    (folder / "b.png").write_bytes(b"also corrupt")
    save_calibration(calib, tmp_path / "cam.json")
    observer = Observer(port_block, "camtest")
    proc = start_camera(
        port_block, "--source", f"images:{folder}", "--calib", str(tmp_path / "cam.json"), "--loop"
    )
    try:
        retrying = observer.wait(
            lambda: any(h.status == "retrying" and h.errors > 0 for h in observer.get("camera")), 20.0
        )
        assert retrying, [(h.status, h.detail) for h in observer.get("camera")]
        detail = next(h.detail for h in observer.get("camera") if h.status == "retrying")
        assert "corrupt" in detail
    finally:
        stop_camera(proc)
        observer.close()
    assert observer.get("pose") == [] and observer.get("frame") == []


def test_camera_exits_with_code_2_on_a_video_that_cannot_be_opened(port_block, tmp_path, calib):
    save_calibration(calib, tmp_path / "cam.json")
    proc = start_camera(
        port_block, "--source", f"video:{tmp_path / 'gone.mkv'}", "--calib", str(tmp_path / "cam.json")
    )
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
    assert proc.returncode == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "gone.mkv" in lines[0]
