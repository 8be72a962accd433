"""`swarm world SCENARIO`: the virtual floor the peers drive on.

It integrates every robot from the wheel speeds its peer publishes, exactly: the speeds are constant
between two commands (zero-order hold), so each robot moves on the S-4 arc from one event to the next
(a new command, a camera frame, the stale-command halt) with no physics rate at all.  A fixed rate
applied a command up to a step late and sampled the truth up to a step old (1 mm at 0.2 m/s and
200 Hz), and cost a wake-up per step.  It halts a robot whose wheel commands go stale (as a real motor
driver's timeout does), at the moment they do, and publishes:

* ``robot/<id>/truth`` for every robot at each camera frame (what a report measures against);
* ``obstacles`` once a second, and on request (a queryable) for late joiners;
* ``robot/<id>/pose`` through a camera model (the `TruthCamera` adds the scenario's pose noise and
  latency), and the same poses of all robots as one ``frame`` message.  `camera="none"` leaves the
  poses to a separate camera process (the synthetic renderer and detector of camera_node read the
  truth), which is the seam for the full vision path.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import zenoh

from peers.health import Rejections
from shared.config import Scenario
from shared.geometry import Pose, unicycle_step, wheels_to_body
from shared.protocol import (
    FrameMsg,
    Keys,
    ObstaclesMsg,
    PoseMsg,
    ProtocolError,
    TruthMsg,
    WheelsMsg,
    decode_robot,
)

log = logging.getLogger(__name__)

CAMERAS = ("truth", "none")


@dataclass(slots=True)
class _Robot:
    pose: Pose
    left_gain: float = 1.0
    right_gain: float = 1.0
    left: float = 0.0
    right: float = 0.0
    wheels_rx: float = -math.inf  # monotonic time of the last wheels message
    t: float = -math.inf  # monotonic time `pose` is at (-inf: not started)


class TruthCamera:
    """Camera-like poses from the truth: Gaussian noise, and a latency of whole frames."""

    def __init__(self, scenario: Scenario, rng: np.random.Generator) -> None:
        self._sigma = (scenario.sim.position_sigma_m, scenario.sim.heading_sigma_rad)
        self._rng = rng
        self._queue: deque[list[PoseMsg]] = deque()
        self._latency = scenario.sim.latency_ticks

    def frame(self, frame: int, t: float, truth: dict[int, Pose]) -> list[PoseMsg]:
        """The poses of the frame captured at `t`; with latency, those of an earlier frame."""
        sp, sh = self._sigma
        noise = self._rng.normal(0.0, 1.0, size=(len(truth), 3)) if sp > 0 or sh > 0 else None
        msgs = []
        for i, (rid, p) in enumerate(truth.items()):
            x, y, th = p.x, p.y, p.theta
            if noise is not None:
                x, y = x + sp * noise[i, 0], y + sp * noise[i, 1]
                th = (th + sh * noise[i, 2] + math.pi) % (2.0 * math.pi) - math.pi
            msgs.append(PoseMsg(rid, t, frame, x, y, th))
        self._queue.append(msgs)
        if len(self._queue) <= self._latency:
            return []
        return self._queue.popleft()


class World:
    def __init__(
        self,
        session: zenoh.Session,
        scenario: Scenario,
        swarm: str,
        *,
        camera_hz: float = 30.0,
        camera: str = "truth",
        wheel_timeout_s: float = 0.25,
        seed: int | None = None,
    ) -> None:
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {', '.join(CAMERAS)}")
        self.session = session
        self.scenario = scenario
        self.keys = Keys(swarm)
        self.camera_dt = 1.0 / camera_hz
        self.wheel_timeout_s = wheel_timeout_s
        rng = np.random.default_rng(scenario.sim.seed if seed is None else seed)
        sigma = scenario.sim.wheel_gain_sigma
        self.robots = {
            rid: _Robot(pose, 1.0 + rng.normal(0.0, sigma), 1.0 + rng.normal(0.0, sigma))
            if sigma > 0
            else _Robot(pose)
            for rid, pose in scenario.robots
        }
        self.camera = TruthCamera(scenario, rng) if camera == "truth" else None
        self.wheel_base = scenario.agent.robot.wheel_base_m
        self.rejections = Rejections(log)
        self.frames = 0
        self.halts = 0  # robots halted for stale wheel commands (counted once per stall)
        self._lock = threading.Lock()
        self._declared: list[object] = []

    def start(self) -> None:
        k, s = self.keys, self.session
        # Not express: the poses of one frame go out together, batched (ZENOH-NOTES.md: batching is what
        # keeps a big swarm's receive cost down).
        self._pub_pose = {rid: s.declare_publisher(k.pose(rid)) for rid in self.robots}
        self._pub_truth = {rid: s.declare_publisher(k.truth(rid)) for rid in self.robots}
        self._pub_frame = s.declare_publisher(k.frame)
        self._declared += [
            s.declare_subscriber(k.all_robots("wheels"), self._on_wheels),
            s.declare_queryable(k.obstacles, self._serve_obstacles),
        ]

    def close(self) -> None:
        for entity in self._declared:
            entity.undeclare()  # type: ignore[attr-defined]
        self._declared.clear()

    def _obstacles_msg(self) -> ObstaclesMsg:
        return ObstaclesMsg.of(time.time(), self.scenario.obstacles)

    def _serve_obstacles(self, query: zenoh.Query) -> None:
        query.reply(self.keys.obstacles, self._obstacles_msg().encode())

    def _on_wheels(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        found = self.keys.topic_of(key)
        if found is None or found[1] not in self.robots:
            self.rejections.reject("wheels", key, "no such robot in this world")
            return
        try:
            msg = decode_robot("wheels", sample.payload.to_bytes(), found[1])
        except ProtocolError as exc:
            self.rejections.reject("wheels", key, str(exc))
            return
        assert isinstance(msg, WheelsMsg)
        with self._lock:
            robot = self.robots[msg.id]
            now = time.monotonic()
            self._advance(robot, now)  # the old command up to now, the new one from now on
            robot.left, robot.right, robot.wheels_rx = msg.left, msg.right, now

    def _advance(self, robot: _Robot, t: float) -> None:
        """Move `robot` to monotonic time t with the wheel speeds in force, halting it when its last
        command turns stale on the way (hold `_lock`)."""
        start = robot.t
        if t <= start:
            return  # never back in time
        robot.t = t
        if start == -math.inf or not (robot.left or robot.right):  # not started, or standing
            return
        stale_at = robot.wheels_rx + self.wheel_timeout_s
        end = min(t, stale_at)
        if end > start:
            v, omega = wheels_to_body(
                robot.left * robot.left_gain, robot.right * robot.right_gain, self.wheel_base
            )
            p = robot.pose
            robot.pose = Pose(*unicycle_step(p.x, p.y, p.theta, v, omega, end - start))
        if t >= stale_at:
            self.halts += 1
            robot.left = robot.right = 0.0

    def truth(self) -> dict[int, Pose]:
        """Every robot's pose now (the clock is read under the lock, so time only goes forward)."""
        with self._lock:
            now = time.monotonic()
            for robot in self.robots.values():
                self._advance(robot, now)
            return {rid: r.pose for rid, r in self.robots.items()}

    def publish_frame(self) -> None:
        t = time.time()
        truth = self.truth()
        self.frames += 1
        # Encoding costs more than asking whether anyone listens (5 us against 1.4): the truth is for
        # recorders, and a peer that reads its pose from the frame drops its pose key.
        for rid, p in truth.items():
            pub = self._pub_truth[rid]
            if pub.matching_status.matching:
                pub.put(TruthMsg(rid, t, p.x, p.y, p.theta).encode())
        if self.camera is not None:
            poses = self.camera.frame(self.frames, t, truth)
            for msg in poses:
                pub = self._pub_pose[msg.id]
                if pub.matching_status.matching:
                    pub.put(msg.encode())
            if poses:
                self._pub_frame.put(FrameMsg.of("world", poses[0].t, poses[0].frame, poses).encode())

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """A camera frame every `camera_dt` and obstacles once a second, on an absolute schedule so
        that the rate holds on average even when a frame is late."""
        self.truth()  # the robots start moving now
        start = time.monotonic()
        next_frame = next_obstacles = start
        while not stop.is_set() and (duration_s is None or time.monotonic() - start < duration_s):
            now = time.monotonic()
            if now >= next_frame:
                self.publish_frame()
                next_frame += self.camera_dt
                if next_frame < now - 0.1:
                    next_frame = now + self.camera_dt
            if now >= next_obstacles:
                self.session.put(self.keys.obstacles, self._obstacles_msg().encode())
                next_obstacles += 1.0
            stop.wait(max(0.0, min(next_frame, next_obstacles) - time.monotonic()))


def run_world(args: argparse.Namespace) -> int:
    """`swarm world SCENARIO`: until a signal, or --duration seconds."""
    from peers.net import close_session, net_options, open_session, stop_on_signals
    from tools.scenarios import load_scenario

    scenario = load_scenario(args.scenario)
    stop = stop_on_signals()
    session = open_session(net_options(args))
    try:
        world = World(
            session,
            scenario,
            args.swarm,
            camera=args.camera,
            seed=args.seed,
        )
        world.start()
        log.info(
            "world %r: %d robots, %d obstacles", scenario.name, len(world.robots), len(scenario.obstacles)
        )
        world.run(stop, args.duration)
        world.close()
    finally:
        close_session(session)
    return 0
