"""What the dashboard knows about the swarm: the newest validated message of every kind, from Zenoh.

`SwarmView` subscribes to `swarm/<name>/**` and to the liveliness tokens, decodes every sample with
`shared.protocol.decode` (a bad one is dropped and counted, as in a peer), and keeps the latest state,
pose, truth and wheels of each robot, the obstacles, the mission with the highest `seq`, the estop and
the camera's health.  `snapshot()` turns that into plain JSON data for the page.  It holds no control
logic: the numbers it shows are the ones the robots and the world publish.

Works the same against the virtual world, a replay and hardware because it reads only the wire
protocol.  Without liveliness tokens (a replay has none) a robot counts as present while its states
are fresh.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, replace
from typing import Any

import zenoh

from runtime.clock import SwarmClock
from runtime.files import formation_catalog
from runtime.health import Rejections
from runtime.net import ask_everyone
from shared.config import FormationFile
from shared.control.limit_cycle import Obstacle
from shared.control.tracking import drawn_path
from shared.geometry import RobotParams
from shared.missions import seq_after
from shared.protocol import (
    CameraMsg,
    EstopMsg,
    FrameMsg,
    ImageMsg,
    Keys,
    MissionMsg,
    ObstaclesMsg,
    PoseMsg,
    StateMsg,
    TruthMsg,
    WheelsMsg,
    latch_estop,
    supersedes,
)
from shared.timing import Timing
from tools.dashboard.actions import active_waypoint
from tools.dashboard.alerts import Alerts

log = logging.getLogger(__name__)

FORGET_S = 30.0
"""A robot without a token that has sent nothing for this long leaves the map."""
PRESENT_S = 2.0
"""Without liveliness tokens, a robot counts as present while its last state is this recent."""


@dataclass(slots=True)
class _Robot:
    state: StateMsg | None = None
    state_rx: float = -math.inf  # monotonic receive times
    pose: PoseMsg | None = None
    pose_rx: float = -math.inf
    truth: TruthMsg | None = None
    truth_rx: float = -math.inf
    wheels: WheelsMsg | None = None
    wheels_rx: float = -math.inf

    @property
    def last_rx(self) -> float:
        return max(self.state_rx, self.pose_rx, self.truth_rx, self.wheels_rx)


def _age(rx: float, now: float) -> float | None:
    return None if rx == -math.inf else round(now - rx, 3)


def _count(robots: dict[int, _Robot], alive: set[int] | None, now: float) -> int:
    """Robots taking part: the live tokens, or (`alive` None: the swarm shows no tokens) the robots
    whose states are fresh."""
    if alive is not None:
        return len(alive)
    return sum(1 for r in robots.values() if now - r.state_rx < PRESENT_S)


ACK_TIMEOUT_S = 1.5
"""How long an action waits for the robots to confirm it: a peer answers within a frame or two."""
ALERT_FRESH_S = 0.5
"""Only robots with a state this recent raise alerts: an older position is history."""


@dataclass(frozen=True, slots=True)
class Ack:
    """What the robots confirmed of an action: each confirming robot's delay, and the silent ones."""

    confirmed: dict[int, float]  # robot id -> ms from the action to its confirming message
    silent: tuple[int, ...]

    def describe(self, done: str) -> str:
        """'3/3 robots stopped in 74 ms', '2/3 robots on mission #12 in 90 ms; robot 3 not answering'."""
        n = len(self.confirmed) + len(self.silent)
        if n == 0:
            return "no robots: none is live on this swarm"
        text = f"{len(self.confirmed)}/{n} robots {done}"
        if self.confirmed:
            text += f" in {max(self.confirmed.values()):.0f} ms"
        if self.silent:
            who = ", ".join(str(rid) for rid in self.silent)
            text += f"; robot{'s' if len(self.silent) > 1 else ''} {who} not answering"
        return text

    def to_json(self, done: str) -> dict[str, Any]:
        return {
            "confirmed": {str(k): round(v, 1) for k, v in sorted(self.confirmed.items())},
            "silent": list(self.silent),
            "text": self.describe(done),
        }


Confirms = Callable[[_Robot, float], float | None]
"""Whether a robot's messages since an action (monotonic time) confirm it: the confirming message's
receive time, or None."""


def estop_confirmed(active: bool) -> Confirms:
    """A state or wheels message after the action that is stopped by the estop (or, on release, not)."""

    def check(robot: _Robot, since: float) -> float | None:
        for message, rx in ((robot.wheels, robot.wheels_rx), (robot.state, robot.state_rx)):
            if message is not None and rx > since and message.reason.startswith("estop") == active:
                return rx
        return None

    return check


def mission_confirmed(seq: int) -> Confirms:
    """A state after the action that flies mission `seq` (or a later one)."""

    def check(robot: _Robot, since: float) -> float | None:
        s = robot.state
        if (
            s is not None
            and robot.state_rx > since
            and (s.mission_seq == seq or seq_after(s.mission_seq, seq))
        ):
            return robot.state_rx
        return None

    return check


def _picture_row(image: ImageMsg, age_s: float | None) -> dict[str, Any]:
    """A picture's marks for the page; the page fetches the JPEG itself when `frame` changes."""
    marks = {name: getattr(image, name) for name in image.__struct_fields__ if name != "jpeg"}
    return {**marks, "age_s": age_s}


def path_points(mission: MissionMsg) -> list[list[float]]:
    """Points along a time-parameterised path, for the map (`drawn_path`)."""
    path = mission.to_mission().path
    if path is None:
        return []
    return [[round(x, 4), round(y, 4)] for x, y in drawn_path(path).tolist()]


class SwarmView:
    """The newest validated messages of one swarm, updated by Zenoh callbacks (which only decode and
    store, under one lock: a slow callback would stall the session's other subscribers)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        robot: RobotParams,
        default_cruise_mps: float,
        timing: Timing | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.robot = robot
        self.default_cruise_mps = default_cruise_mps
        self.timing = timing or Timing()
        # The camera host's clock, as the peers keep it: what the page's actions are dated by and
        # what "from the future" means here (this machine's clock may be seconds off; runtime/clock.py).
        self.clock = SwarmClock(session, keys, logger=log)
        self.rejections = Rejections(log, clock=self.clock.now)
        self.alerts: Alerts | None = None  # (the server's, which knows the arena)
        self.action_lock = threading.Lock()
        """Held while an action picks its `seq` and publishes, so two clicks never share a seq."""
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # (notified on every message kept)
        self._robots: dict[int, _Robot] = {}
        self._alive: set[int] = set()
        self._tokens_seen = False
        self._replays = 0  # replay tokens up (`swarm replay` playing onto this swarm)
        self._mission: MissionMsg | None = None
        self._mission_rx = -math.inf
        self._max_state_seq = -1
        self._estop: EstopMsg | None = None
        self._estop_rx = -math.inf
        self._obstacles: tuple[Obstacle, ...] = ()
        self._obstacles_rx = -math.inf
        self._camera: CameraMsg | None = None
        self._camera_rx = -math.inf
        self._image: ImageMsg | None = None
        self._image_rx = -math.inf
        self._catalogs: dict[int, dict[str, FormationFile]] = {}
        self._path_cache: tuple[int, list[list[float]]] | None = None
        self._entities = ExitStack()

    # Zenoh side ------------------------------------------------------------------------------------

    def start(self) -> None:
        """Subscribe, then ask the peers (and the world) for what they hold: the mission, estop and
        obstacles are published only on change or once a second, and the page needs them now."""
        s, k, declare = self.session, self.keys, self._entities.enter_context
        self.clock.start()
        self._entities.callback(self.clock.close)
        declare(s.declare_subscriber(f"{k.root}/**", self._on_sample))
        declare(s.liveliness().declare_subscriber(k.all_alive, self._on_alive, history=True))
        declare(s.liveliness().declare_subscriber(k.replaying, self._on_replay, history=True))
        for sample in ask_everyone(s, k.held, self.timing.query_timeout_s, self.timing.join_wait_s):
            self._on_sample(sample)

    def close(self) -> None:
        self._entities.close()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        found = self.keys.topic_of(key)
        if found is None or found[0] == "alive":
            self.rejections.reject("unknown", key, "not a key of this swarm")
            return
        topic, robot_id = found
        message = self.rejections.decode(sample, topic, robot_id)
        if message is not None:
            self.ingest(message, time.monotonic())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        found = self.keys.topic_of(str(sample.key_expr))
        if found is None or found[1] is None:
            return
        with self._lock:
            self._tokens_seen = True
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(found[1])
            else:
                self._alive.discard(found[1])

    def _on_replay(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._replays = max(0, self._replays + (1 if sample.kind == zenoh.SampleKind.PUT else -1))

    @property
    def replaying(self) -> bool:
        """Whether a recording is being replayed onto this swarm: what the page shows is then recorded."""
        with self._lock:
            return self._replays > 0

    def ingest(self, message: Any, rx: float) -> None:
        """Keep `message` if it is the newest of its kind (also used for what the dashboard itself
        publishes, so its own action shows at once)."""
        with self._changed:
            if isinstance(message, StateMsg | PoseMsg | FrameMsg | TruthMsg | WheelsMsg):
                self._ingest_robot(message, rx)
            else:
                self._ingest_swarm(message, rx)
            self._changed.notify_all()

    def confirm(self, since: float, confirms: Confirms, timeout_s: float = ACK_TIMEOUT_S) -> Ack:
        """Wait until every robot taking part (the live tokens, or the robots with fresh states) has
        confirmed an action taken at monotonic time `since`, or for `timeout_s`."""
        deadline = since + timeout_s
        confirmed: dict[int, float] = {}
        with self._changed:
            now = time.monotonic()
            expected = sorted(
                self._alive
                if self._tokens_seen
                else {rid for rid, r in self._robots.items() if now - r.state_rx < PRESENT_S}
            )
            while True:
                for rid in expected:
                    robot = self._robots.get(rid)
                    rx = None if rid in confirmed or robot is None else confirms(robot, since)
                    if rx is not None:
                        confirmed[rid] = 1000.0 * (rx - since)
                left = deadline - time.monotonic()
                if len(confirmed) == len(expected) or left <= 0:
                    break
                self._changed.wait(left)
        return Ack(confirmed, tuple(rid for rid in expected if rid not in confirmed))

    def _ingest_robot(self, message: StateMsg | PoseMsg | FrameMsg | TruthMsg | WheelsMsg, rx: float) -> None:
        if isinstance(message, PoseMsg):
            self._take_pose(message, rx)
        elif isinstance(message, FrameMsg):
            for pose in message.pose_msgs():
                self._take_pose(pose, rx)
        else:
            robot = self._robots.setdefault(message.id, _Robot())
            if isinstance(message, StateMsg):
                robot.state, robot.state_rx = message, rx
                if seq_after(message.mission_seq, self._max_state_seq):
                    self._max_state_seq = message.mission_seq
            elif isinstance(message, TruthMsg):
                robot.truth, robot.truth_rx = message, rx
            else:
                robot.wheels, robot.wheels_rx = message, rx

    def _ingest_swarm(self, message: Any, rx: float) -> None:
        if isinstance(message, MissionMsg):
            if supersedes(message, self._mission):
                self._mission, self._mission_rx = message, rx
        elif isinstance(message, EstopMsg):
            latched = latch_estop(self._estop, message)
            if latched is not self._estop:
                self._estop, self._estop_rx = latched, rx
        elif isinstance(message, ObstaclesMsg):
            self._obstacles, self._obstacles_rx = message.to_obstacles(), rx
        elif isinstance(message, CameraMsg):
            self._camera, self._camera_rx = message, rx
        elif isinstance(message, ImageMsg) and (self._image is None or message.t >= self._image.t):
            self._image, self._image_rx = message, rx

    def _take_pose(self, pose: PoseMsg, rx: float) -> None:
        robot = self._robots.setdefault(pose.id, _Robot())
        if robot.pose is None or pose.t > robot.pose.t:
            robot.pose, robot.pose_rx = pose, rx

    def publish(self, key: str, message: MissionMsg | EstopMsg) -> None:
        self.session.put(key, message.encode())
        self.ingest(message, time.monotonic())

    # Queries for the actions -----------------------------------------------------------------------

    def highest_seq(self) -> int:
        """The newest mission `seq` anyone is known to hold (`seq_after`): the missions seen, and the
        peers' states (a mission published before the dashboard started may only show there)."""
        with self._lock:
            seen = self._mission.seq if self._mission is not None else -1
            return self._max_state_seq if seq_after(self._max_state_seq, seen) else seen

    def mission(self) -> MissionMsg | None:
        with self._lock:
            return self._mission

    def obstacles(self) -> tuple[Obstacle, ...]:
        with self._lock:
            return self._obstacles

    def cruise_speed_mps(self) -> float:
        mission = self.mission()
        return mission.cruise_speed_mps if mission is not None else self.default_cruise_mps

    def robot_count(self) -> int:
        """Robots taking part: the live tokens, or without tokens the robots with fresh states."""
        with self._lock:
            return _count(self._robots, self._alive if self._tokens_seen else None, time.monotonic())

    def catalog(self, count: int) -> dict[str, FormationFile]:
        """The formations an operator may choose for `count` robots (read once per count)."""
        count = max(count, 1)
        with self._lock:
            cached = self._catalogs.get(count)
        if cached is None:
            cached = formation_catalog(count, self.robot)
            with self._lock:
                self._catalogs[count] = cached
        return cached

    # The page's view -------------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything the page draws, as JSON-ready data.  Ages are measured here, on one clock, so a
        browser with a wrong clock still sees correct staleness."""
        now = time.monotonic()
        with self._lock:
            for rid in [rid for rid, r in self._robots.items() if rid not in self._alive]:
                if now - self._robots[rid].last_rx > FORGET_S:
                    del self._robots[rid]
            robots = {rid: replace(r) for rid, r in self._robots.items()}
            alive = set(self._alive)
            tokens_seen = self._tokens_seen
            mission, mission_rx = self._mission, self._mission_rx
            estop, estop_rx = self._estop, self._estop_rx
            obstacles, obstacles_rx = self._obstacles, self._obstacles_rx
            camera, camera_rx = self._camera, self._camera_rx
            image, image_rx = self._image, self._image_rx
        rows = [
            self._robot_row(
                rid, r, (rid in alive) if tokens_seen else None, now, self.timing.leader_timeout_s
            )
            for rid, r in sorted(robots.items())
        ]
        t = self.clock.now()
        alerts: list[dict[str, Any]] = []
        if self.alerts is not None:
            fresh = [
                r
                for r in rows
                if r is not None and r["state_age_s"] is not None and r["state_age_s"] < ALERT_FRESH_S
            ]
            self.alerts.update(fresh, t)
            alerts = self.alerts.recent()
        return {
            "t": t,
            "alerts": alerts,
            "replay": self.replaying,
            "swarm": self.keys.swarm,
            "robot_count": _count(robots, alive if tokens_seen else None, now),
            "robots": [row for row in rows if row is not None],
            "obstacles": [
                {
                    "x": o.x,
                    "y": o.y,
                    "radius_m": o.radius_m,
                    "safety_radius_m": o.safety_radius_m,
                    "robot_radius_m": o.robot_radius_m,
                    "cycle_radius_m": o.cycle_radius_m,
                }
                for o in obstacles
            ],
            "obstacles_age_s": _age(obstacles_rx, now),
            "mission": self._mission_row(mission, mission_rx, now),
            "estop": None
            if estop is None
            else {"active": estop.active, "source": estop.source, "age_s": _age(estop_rx, now)},
            "camera": None if camera is None else {**camera.to_wire(), "age_s": _age(camera_rx, now)},
            "image": None if image is None else _picture_row(image, _age(image_rx, now)),
            "dropped": self.rejections.total,
            "last_dropped": self.rejections.last[:200],
        }

    @staticmethod
    def _robot_row(
        rid: int, r: _Robot, alive: bool | None, now: float, fresh_s: float
    ) -> dict[str, Any] | None:
        """One robot: where it is (its own filtered belief while its states are fresh, that is younger
        than the leader timeout a follower would stop at, else the camera's pose, else the world's
        truth) and what its peer reports."""
        candidates = [
            ("state", r.state, r.state_rx),
            ("pose", r.pose, r.pose_rx),
            ("truth", r.truth, r.truth_rx),
        ]
        present = [(name, msg, rx) for name, msg, rx in candidates if msg is not None]
        if not present:
            return None
        fresh = [c for c in present if now - c[2] < fresh_s]
        source, where, _ = (fresh or sorted(present, key=lambda c: -c[2]))[0]
        row: dict[str, Any] = {
            "id": rid,
            "alive": alive,
            "source": source,
            "x": round(where.x, 4),
            "y": round(where.y, 4),
            "theta": round(where.theta, 4),
            "state_age_s": _age(r.state_rx, now),
            "pose_rx_age_s": _age(r.pose_rx, now),
            "wheels": None if r.wheels is None else [round(r.wheels.left, 4), round(r.wheels.right, 4)],
            "wheels_reason": None if r.wheels is None else r.wheels.reason,
        }
        s = r.state
        if s is not None:
            row.update(
                mode=s.mode,
                role=s.role,
                leader=s.leader,
                slot=s.slot,
                mission_seq=s.mission_seq,
                v=round(s.v, 4),
                omega=round(s.omega, 4),
                saturated=s.saturated,
                safety=s.safety,
                reason=s.reason,
                reference=None if s.reference is None else [round(v, 4) for v in s.reference[:3]],
                health={k: round(v, 4) if isinstance(v, float) else v for k, v in s.health.items()},
            )
        return row

    def replay_command(self, op: str, value: float | None = None) -> dict[str, Any] | None:
        """Send `swarm replay` a command (or ask its status); its answer, or None if none answered.
        After a seek, what is held (mission, estop, obstacles) is forgotten: the replay publishes
        what is in force at its new position, which may be an older mission than the one shown."""
        body = json.dumps({"op": op, "value": value}).encode()
        for reply in self.session.get(self.keys.replay_control, payload=body, timeout=1.0):
            if reply.ok is None:
                continue
            try:
                answer = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            if isinstance(answer, dict):
                if op == "seek" and answer.get("ok"):
                    with self._lock:
                        self._mission, self._estop, self._max_state_seq = None, None, -1
                        self._mission_rx = self._estop_rx = -math.inf
                return answer
        return None

    def picture(self) -> ImageMsg | None:
        """The newest camera picture heard (its JPEG is served on its own, not in every snapshot)."""
        with self._lock:
            return self._image

    def active_waypoint(self, mission: MissionMsg) -> int:
        """The route index the leader heads for, from its reference point (its pose without one)."""
        with self._lock:
            states = [r.state for r in self._robots.values() if r.state is not None]
        leader = next((s for s in states if s.role == "leader" and s.mission_seq == mission.seq), None)
        if leader is None:
            return 0
        at = (leader.reference[0], leader.reference[1]) if leader.reference else (leader.x, leader.y)
        return active_waypoint(mission.route, at)

    def _mission_row(self, mission: MissionMsg | None, rx: float, now: float) -> dict[str, Any] | None:
        if mission is None:
            return None
        cached = self._path_cache
        if cached is None or cached[0] != mission.seq:
            cached = (mission.seq, path_points(mission))
            self._path_cache = cached
        return {
            "seq": mission.seq,
            "running": mission.running,
            "formation": {"name": mission.formation["name"], "offsets": mission.formation["offsets"]},
            "route": mission.route,
            "active_waypoint": self.active_waypoint(mission) if mission.route else None,
            "goal_heading": mission.goal_heading,
            "path_kind": None if mission.path is None else mission.path["kind"],
            "path_points": cached[1],
            "cruise_speed_mps": mission.cruise_speed_mps,
            "age_s": _age(rx, now),
        }
