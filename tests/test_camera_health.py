"""A camera that says what it cannot do (issue 15): the health names the live robots it does not find and
how large the targets look at the far corner of its floor, and says `degraded` for either; `swarm launch`
refuses a virtual camera that cannot resolve the tags over its arena."""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from camera_node.calib import MIN_TAG_PX, coverage, flat_scale, save_calibration, virtual_camera
from camera_node.detect import make_detector
from camera_node.node import MISSING_GRACE_S, CameraNode
from camera_node.render import Renderer
from camera_node.sources import Frame
from runtime.files import load_scenario
from runtime.net import NetOptions, local_endpoint, open_session
from shared.protocol import CameraMsg, Keys, decode
from tools.launch import camera_resolution, check_camera

ROOT = Path(__file__).resolve().parents[1]
BOUNDS = (0.0, 0.0, 2.5, 2.0)
SWARM = "camhealth"
# Robot 7 is missing from one frame in three (0.1 s at 10 fps): a miss, not a missing robot.
SCENES = [
    [(1, 0.6, 0.5, 0.0), (7, 1.8, 1.5, 2.0)],
    [(1, 0.65, 0.5, 0.1)],
    [(1, 0.7, 0.5, 0.2), (7, 1.8, 1.4, 2.1)],
]


def run_camera(port: int, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "camera", "--swarm", SWARM, *args,
         "--listen", local_endpoint(port + 1), "--connect", local_endpoint(port)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


class Health:
    """The camera messages a loopback peer hears, with their arrival times."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.seen: list[tuple[float, CameraMsg]] = []
        self.sub = session.declare_subscriber(Keys(SWARM).camera, self._on)

    def _on(self, sample) -> None:
        msg = decode("camera", sample.payload.to_bytes())
        with self.lock:
            self.seen.append((time.monotonic(), msg))

    def wait(self, condition, timeout_s: float) -> tuple[float, CameraMsg] | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                hit = next(((t, m) for t, m in self.seen if condition(m)), None)
            if hit is not None:
                return hit
            time.sleep(0.05)
        return None

    def since(self, t: float) -> list[CameraMsg]:
        with self.lock:
            return [m for rx, m in self.seen if rx >= t]


def test_health_names_the_live_robots_it_does_not_find_and_says_degraded(port_block, tmp_path):
    calib = virtual_camera(BOUNDS, (640, 480))
    save_calibration(calib, tmp_path / "cam.json")
    renderer, rng = Renderer(calib), np.random.default_rng(1)
    (tmp_path / "frames").mkdir()
    for i, scene in enumerate(SCENES):
        cv2.imwrite(str(tmp_path / "frames" / f"f{i}.png"), renderer.render(scene, (), rng))
    session = open_session(NetOptions("peer", listen=(local_endpoint(port_block),)))
    health = Health(session)
    keys = Keys(SWARM)
    tokens = {rid: session.liveliness().declare_token(keys.alive(rid)) for rid in (1, 5, 7)}  # 5: not in view
    proc = run_camera(
        port_block, "--source", f"images:{tmp_path / 'frames'}", "--fps", "10", "--loop",
        "--calib", str(tmp_path / "cam.json"), "--obstacles", "off",
    )  # fmt: skip
    try:
        degraded = health.wait(lambda m: m.status == "degraded", 20.0)
        assert degraded is not None, (health.since(0), proc.poll())
        _, msg = degraded
        assert msg.missing == (5,) and msg.expected == 3 and msg.robots in (1, 2)
        assert "robot 5 is live but not found" in msg.detail
        seen = coverage(calib, None)
        assert msg.tag_px == pytest.approx(seen.tag_px, abs=0.01) and msg.cell_px == pytest.approx(
            seen.cell_px, abs=0.01
        )
        # Not at once: the node said ok on its first frames, and degraded a grace later.
        first_ok = next((m for m in health.since(0) if m.status == "ok"), None)
        assert first_ok is not None and msg.t - first_ok.t >= MISSING_GRACE_S - 0.2
        tokens.pop(5).undeclare()  # robot 5 goes: nobody is missing any more
        back = health.wait(lambda m: m.t > msg.t and m.status == "ok", 10.0)
        assert back is not None and back[1].missing == () and back[1].expected == 2
        time.sleep(2.0)  # robot 7, missing from every third frame, never counts as missing
        later = health.since(back[0])
        assert later and all(m.status == "ok" and m.missing == () for m in later), later
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
        for token in tokens.values():
            token.undeclare()
        health.sub.undeclare()
        session.close()
    assert proc.returncode == 0, err


class StillSource:
    """A source that is never read (the test hands frames to the node itself)."""

    name = "still"
    dropped = errors = 0
    failure = ""
    finished = False


def test_a_camera_whose_tags_are_too_small_on_its_floor_is_degraded_and_says_why(port_block):
    """Over a 6.5 x 5 m floor at 1280x720 the focal length falls to 330 px: tags of 3.6 px where the
    camera sees the floor smallest.  Frames arrive and a robot in the middle is found, yet the camera
    cannot find robots everywhere on the floor it publishes."""
    calib = virtual_camera((0.0, 0.0, 6.5, 5.0), (1280, 720))
    session = open_session(NetOptions("peer", listen=(local_endpoint(port_block),)))
    try:
        node = CameraNode(session, StillSource(), make_detector("tags", calib), calib)
        image = Renderer(calib).render([(1, 3.25, 2.5, 0.0)], (), np.random.default_rng(2))
        node.process(Frame(1, time.time(), image))
        node._update_status()
        msg = node.health()
        node.close()
    finally:
        session.close()
    assert msg.status == "degraded" and msg.robots == 1
    assert msg.tag_px is not None and msg.tag_px < MIN_TAG_PX and msg.missing == ()
    assert f"tags are {msg.tag_px:.1f} px wide" in msg.detail and f"below the {MIN_TAG_PX:g} px" in msg.detail


@pytest.mark.parametrize(("bounds", "found"), [((0.0, 0.0, 4.0, 3.2), True), ((0.0, 0.0, 9.0, 7.0), False)])
def test_the_coverage_figure_tells_where_tags_are_found(bounds, found):
    """Robots where the camera sees the floor smallest are found when the figure says the tags are
    large enough there (4 x 3.2 m at 1280x720: 5.5 px), and lost where it says they are not (9 x 7 m:
    1.6 px).  The figure is the smallest over the floor the camera publishes: no point of it is smaller."""
    calib = virtual_camera(bounds, (1280, 720))
    seen = coverage(calib)
    x0, y0, x1, y1 = calib.camera.visible_floor(calib.robots.height_m, 0.015 * 1280)
    grid = np.array(
        [[x, y, calib.tags.height_m] for x in np.linspace(x0, x1, 31) for y in np.linspace(y0, y1, 31)]
    )
    assert (flat_scale(calib.camera, grid) * calib.tags.diameter_m).min() >= seen.tag_px - 0.15
    assert (seen.tag_px >= MIN_TAG_PX + 1.0) == found and (seen.tag_px < MIN_TAG_PX - 1.0) != found
    # Four robots 0.25 m apart by that point, towards the middle of the floor, in five frames.
    sx = -math.copysign(1, seen.tag_at[0] - (x0 + x1) / 2)
    sy = -math.copysign(1, seen.tag_at[1] - (y0 + y1) / 2)
    robots = [
        (
            i + 1,
            seen.tag_at[0] + sx * (0.13 + 0.25 * (i % 2)),
            seen.tag_at[1] + sy * (0.13 + 0.25 * (i // 2)),
            i,
        )
        for i in range(4)
    ]
    local = flat_scale(calib.camera, np.array([[x, y, calib.tags.height_m] for _, x, y, _ in robots]))
    assert np.all((local * calib.tags.diameter_m >= MIN_TAG_PX) == found)
    renderer, detector, rng = Renderer(calib), make_detector("tags", calib), np.random.default_rng(3)
    hits = sum(len(detector.detect(renderer.render(robots, (), rng)).robots) for _ in range(5))
    assert hits == 20 if found else hits <= 4


def test_launch_refuses_an_arena_too_large_for_its_virtual_camera(port_block, tmp_path):
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "tools.cli", "launch", "n5_two_obstacles", "--port", str(port_block),
         "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    lines = result.stderr.strip().splitlines()
    # (even the largest virtual camera, 1920x1080: a smaller arena gets the smallest that resolves it)
    assert len(lines) == 1 and lines[0].startswith("swarm: error: the virtual 1920x1080 camera"), lines
    assert re.search(r"tags 1\.\d px wide", lines[0]) and "--camera truth" in lines[0], lines[0]
    assert not out.exists() and result.stdout == ""  # nothing started
    # The demo's arena, and the one the live formation test flies, are resolved.
    for name in ("swarm_obstacle_noisy", "formation_switches"):
        check_camera(load_scenario(name))
    assert camera_resolution(load_scenario("swarm_obstacle_noisy")) == (1280, 720)
    assert camera_resolution(load_scenario("swarm_triangle_track")) == (1600, 900)  # 3.98 px at 1280x720
