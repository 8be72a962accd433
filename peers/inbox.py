"""What a peer receives: its Zenoh subscriptions and queryables, and the newest value of each kind.

Each callback decodes and validates its sample (a bad one is counted and logged, never raised) and
stores the newest value under one lock; callbacks stay tiny, since a slow one stalls the session's
other subscribers.  `snapshot()` hands a tick what came since the last one.  The inbox also answers
the queries of late joiners (mission, estop, obstacles), and follows the states of exactly the robots
its loop needs.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Collection
from contextlib import ExitStack
from dataclasses import dataclass

import zenoh

from runtime.health import Rejections
from runtime.net import ask_everyone
from shared.control.limit_cycle import Obstacle
from shared.geometry import Pose
from shared.loop import Heard, Interest, Sighting, keep_rows
from shared.protocol import EstopMsg, Keys, MissionMsg, ObstaclesMsg, latch_estop, supersedes
from shared.timing import Timing

log = logging.getLogger("peers.peer")

FRAMES_BEFORE_POSE_KEY_DROP = 30
"""Frames holding the own pose before the own pose key's subscription goes (a second, at 30 Hz)."""


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What a tick reads: the sightings since the last one, and the newest of everything else."""

    sightings: dict[int, Sighting]
    heard: dict[int, Heard]
    live: frozenset[int]
    mission: MissionMsg | None
    estop: EstopMsg | None
    obstacles: tuple[Obstacle, ...]
    floor: tuple[float, float, float, float] | None


class Inbox:
    """The receiving side of robot `me` on `session` (see the module docstring).  `on_own_pose(t)` is
    called, in the callback's thread, when an own pose newer than any before arrives; `wake` is set
    on a mission, estop or liveliness change.  `clock` is the swarm's time (the peer's estimate of the
    camera's clock): what the inbox dates and judges messages by."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        me: int,
        timing: Timing,
        interest: Callable[[], Interest | None],
        on_own_pose: Callable[[float], None],
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.session, self.keys, self.me, self.timing = session, keys, me, timing
        self.interest, self.on_own_pose = interest, on_own_pose
        self.rejections = Rejections(log, clock=clock)  # (nothing may be dated ahead of the swarm's time)
        self.wake = threading.Event()
        self.lock = threading.Lock()
        self.state_arrived = threading.Condition(self.lock)
        self._new: dict[int, Sighting] = {}
        self._own_latest_t = -math.inf
        self._own_framed = 0  # frame messages that held the own pose
        self._heard: dict[int, Heard] = {}
        self.live: frozenset[int] = frozenset((me,))  # replaced, never mutated
        self.mission: MissionMsg | None = None
        self._estop: EstopMsg | None = None
        self._obstacles: tuple[Obstacle, ...] = ()
        self._floor: tuple[float, float, float, float] | None = None
        self._entities = ExitStack()
        self._state_subs: dict[int, zenoh.Subscriber[None]] = {}
        self._pose_sub: zenoh.Subscriber[None] | None = None

    def start(self) -> None:
        """Subscribe, serve, and ask the others for what a late joiner missed."""
        k, s, declare = self.keys, self.session, self._entities.enter_context
        self._pose_sub = s.declare_subscriber(k.pose(self.me), self._on_pose)
        declare(s.declare_subscriber(k.frame, self._on_frame))
        declare(s.liveliness().declare_subscriber(k.all_alive, self._on_alive, history=True))
        shared: list[tuple[str, Callable[[zenoh.Sample], None], Callable[[], bytes | None]]] = [
            (k.mission, self._on_mission, lambda: None if self.mission is None else self.mission.encode()),
            (k.estop, self._on_estop, lambda: None if self._estop is None else self._estop.encode()),
            (k.obstacles, self._on_obstacles, self._obstacles_payload),
        ]
        for key, handler, held in shared:
            declare(s.declare_subscriber(key, handler))
            declare(s.declare_queryable(key, _server(key, held)))
        handlers = {key: handler for key, handler, _ in shared}
        for sample in ask_everyone(s, list(handlers), self.timing.query_timeout_s, self.timing.join_wait_s):
            handlers[str(sample.key_expr)](sample)  # (every peer answers: the newest wins)

    def close(self) -> None:
        for sub in [*self._state_subs.values(), *([self._pose_sub] if self._pose_sub else [])]:
            sub.undeclare()
        self._state_subs.clear()
        self._pose_sub = None
        self._entities.close()

    def snapshot(self) -> Snapshot:
        with self.lock:
            new, self._new = self._new, {}
            return Snapshot(
                new, dict(self._heard), self.live, self.mission, self._estop, self._obstacles, self._floor
            )

    def wait_for(self, parents: Collection[int], frame_t: float) -> None:
        """Until the states of `parents` for the frame captured at `frame_t` are in, at most
        `parents_wait_s`: a parent steps on the same frame and its state comes a millisecond later."""
        deadline = time.monotonic() + self.timing.parents_wait_s
        heard = self._heard
        with self.state_arrived:
            while parents and not all(
                (h := heard.get(p)) is not None and h.pose_t >= frame_t for p in parents
            ):
                remaining = deadline - time.monotonic()
                if remaining <= 0.0 or not self.state_arrived.wait(remaining):
                    return

    def follow(self, needed: frozenset[int], own_pose_t: float | None, now: float) -> None:
        """Subscribe to the states of exactly the robots needed (each message costs tens of
        microseconds: following everyone would cost a swarm of N N^2).  While the camera's frames bring
        the own pose, drop the own pose key (it delivered every pose twice); take it up again when the
        own pose goes stale, for a localiser that serves only that key."""
        wanted = needed - {self.me}
        for rid in [r for r in self._state_subs if r not in wanted]:
            self._state_subs.pop(rid).undeclare()
            with self.lock:
                self._heard.pop(rid, None)
        for rid in wanted - self._state_subs.keys():
            self._state_subs[rid] = self.session.declare_subscriber(self.keys.state(rid), self._on_state(rid))
        stale = own_pose_t is None or now - own_pose_t > self.timing.pose_timeout_s
        if self._pose_sub is not None and not stale and self._own_framed >= FRAMES_BEFORE_POSE_KEY_DROP:
            self._pose_sub.undeclare()
            self._pose_sub = None
        elif self._pose_sub is None and stale:
            self._pose_sub = self.session.declare_subscriber(self.keys.pose(self.me), self._on_pose)
            self._own_framed = 0

    # Callbacks -------------------------------------------------------------------------------------

    def _obstacles_payload(self) -> bytes | None:
        obstacles, floor = self._obstacles, self._floor
        t = self.rejections.clock()
        return ObstaclesMsg.of(t, obstacles, floor).encode() if obstacles or floor else None

    def _on_pose(self, sample: zenoh.Sample) -> None:
        msg = self.rejections.decode(sample, "pose", self.me)
        if msg is not None:
            self._take({msg.id: Sighting(self._arrived(msg.t), msg.pose)}, framed=False)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        frame = self.rejections.decode(sample, "frame")
        if frame is not None:  # only the rows a step can use: far robots cost every peer every frame
            t = self._arrived(frame.t)
            rows = keep_rows(frame.poses, self.interest())
            self._take({rid: Sighting(t, Pose(x, y, th)) for rid, x, y, th in rows}, framed=True)

    def _arrived(self, t: float) -> float:
        """A capture time no later than now: one dated ahead (within the tolerance the decoder allows)
        counts as captured on arrival, so that it neither outranks the real poses that follow nor
        holds off the stale-pose watchdog."""
        return min(t, self.rejections.clock())

    def _take(self, sightings: dict[int, Sighting], framed: bool) -> None:
        """Keep the newest sighting of each robot; an own pose newer than any before clocks a step (one
        per camera frame, whichever key delivers it first)."""
        own = sightings.get(self.me)
        with self.lock:
            fresh = own is not None and own.t > self._own_latest_t
            if own is not None:
                self._own_framed += framed
                self._own_latest_t = max(self._own_latest_t, own.t)
            new = self._new
            for rid, s in sightings.items():
                if (previous := new.get(rid)) is None or s.t > previous.t:
                    new[rid] = s
        if fresh:
            assert own is not None
            self.on_own_pose(own.t)

    def _on_state(self, robot_id: int) -> Callable[[zenoh.Sample], None]:
        def on_state(sample: zenoh.Sample) -> None:
            msg = self.rejections.decode(sample, "state", robot_id)
            if msg is not None:
                heard = Heard(
                    msg.t,
                    msg.pose_t,
                    msg.v,
                    msg.omega,
                    msg.mission_seq,
                    time.monotonic(),
                    msg.x,
                    msg.y,
                    msg.order,
                )
                with self.lock:
                    self._heard[robot_id] = heard
                    self.state_arrived.notify_all()

        return on_state

    def _on_mission(self, sample: zenoh.Sample) -> None:
        msg = self.rejections.decode(sample, "mission")
        with self.lock:
            if msg is not None and supersedes(msg, self.mission):
                self.mission = msg
        self.wake.set()

    def _on_estop(self, sample: zenoh.Sample) -> None:
        msg = self.rejections.decode(sample, "estop")
        with self.lock:
            if msg is not None:
                self._estop = latch_estop(self._estop, msg)
        self.wake.set()

    def _on_obstacles(self, sample: zenoh.Sample) -> None:
        msg = self.rejections.decode(sample, "obstacles")
        if msg is not None:
            obstacles = msg.to_obstacles()
            with self.lock:
                self._obstacles, self._floor = obstacles, msg.floor

    def _on_alive(self, sample: zenoh.Sample) -> None:
        found = self.keys.topic_of(str(sample.key_expr))
        if found is None or found[0] != "alive" or found[1] is None:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.live = self.live | {found[1]}
            elif found[1] != self.me:
                self.live = self.live - {found[1]}
                self._heard.pop(found[1], None)
        self.wake.set()


def _server(key: str, held: Callable[[], bytes | None]) -> Callable[[zenoh.Query], None]:
    """A queryable's callback that answers with what `held()` gives, if anything."""

    def serve(query: zenoh.Query) -> None:
        payload = held()
        if payload is not None:
            query.reply(key, payload)

    return serve
