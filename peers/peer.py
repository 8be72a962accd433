"""`swarm peer`: one robot's program, the Zenoh shell around `shared.agent.agent_step`.

Threads: Zenoh callbacks decode, validate and store the newest value (under one lock).  The callback
that delivers the robot's own pose then runs the control step itself, at once: handing it to another
thread cost a wake-up (measured with `swarm bench latency`: 0.52 -> 0.16 ms from pose put to step
start, and half the peer's CPU); a follower's step first waits up to 5 ms for its formation parents'
states of the same frame, whose commands its formation law feeds forward.  A fallback loop runs the
watchdogs when poses stop.  A tick filters, decides and drives:

1. new poses go into the estimators of the robots this one needs (itself, its leader and formation
   parents, robots near enough to matter); the commands other robots broadcast in their states drive
   the EKF predictions;
2. watchdogs: an estop, a stale own pose (> 0.3 s), no mission, a stale leader (> 0.5 s) stop the
   motors; any exception in the step stops them too, and the peer carries on when it is safe again;
3. `agent_step` on the estimates predicted to now; wheels out to the motors and the state on Zenoh.

Roles come from the liveliness tokens: the lowest live id leads, the others fill the slots in id
order.  No process is in charge; a late joiner asks the others for the current mission and estop.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from peers.health import RateMeter, Rejections
from peers.motors import Motors
from peers.net import SIGNAL_POLL_S
from shared.agent import (
    STATIC_SPEED_MPS,
    STATIC_TURN_RPS,
    AgentMemory,
    AgentOutput,
    AgentView,
    Mission,
    agent_step,
    robot_barrier_reach_m,
)
from shared.config import RobotConfig
from shared.control.limit_cycle import Obstacle
from shared.estimation import make_estimator
from shared.formations import Roles, assign_roles
from shared.geometry import Pose, body_to_wheels
from shared.protocol import (
    EstopMsg,
    FrameMsg,
    Keys,
    MissionMsg,
    ObstaclesMsg,
    PoseMsg,
    ProtocolError,
    StateMsg,
    WheelsMsg,
    decode,
    decode_robot,
)
from shared.strays import stray_obstacles

log = logging.getLogger(__name__)

FALLBACK_AFTER_PERIODS_POSE = 1.5
"""After a pose-clocked step the fallback loop waits at least this many control periods (and until a
watchdog could fire, if the robot drives): a frame that comes a little late (jitter) must not find it
ticking in between."""
FALLBACK_AFTER_PERIODS_IDLE = 1.0
WATCH_MARGIN_S = 0.002
"""The fallback loop wakes this long after a watchdog's deadline, so that the watchdog then fires."""
NEAR_MARGIN_M = 0.2
"""Frame rows within barrier reach + slack + this of the robot are kept (it moves between steps)."""
FRAMES_BEFORE_POSE_KEY_DROP = 30
"""Frames holding the own pose before the own pose key's subscription goes (a second, at 30 Hz)."""


@dataclass(frozen=True, slots=True)
class PeerOptions:
    robot_id: int
    swarm: str
    config: RobotConfig
    pose_timeout_s: float = 0.3
    leader_timeout_s: float = 0.5
    track_slack_m: float = 0.05  # a robot this far beyond barrier reach already gets a filter (and keeps
    # it until twice as far): it may close in before the next frame
    query_timeout_s: float = 0.5
    seen_timeout_s: float = 1.0  # a pose this old no longer makes a stray robot an obstacle
    parents_wait_s: float = 0.005  # a follower's step waits this long at most for its formation
    # parents' states of the same frame (their commands, which its formation law feeds forward)


@dataclass(slots=True)
class _Stop:
    mode: str
    reason: str


class Peer:
    def __init__(self, session: zenoh.Session, options: PeerOptions, motors: Motors) -> None:
        self.session = session
        self.options = options
        self.motors = motors
        self.keys = Keys(options.swarm)
        self.me = options.robot_id
        self.agent_config = options.config.agent
        self.period_s = self.agent_config.control_period_s
        self.rejections = Rejections(log)

        # Written by callbacks, read by the control thread: guarded by _lock.
        self._lock = threading.Lock()
        self._state_arrived = threading.Condition(self._lock)
        self._new_poses: dict[int, PoseMsg] = {}
        self._own_latest_t = -math.inf  # capture time of the newest own pose received
        self._states: dict[int, StateMsg] = {}
        self._state_rx: dict[int, float] = {}  # monotonic receive time
        self._live: frozenset[int] = frozenset((self.me,))  # replaced (not mutated) on every change
        self._mission_msg: MissionMsg | None = None
        self._estop: EstopMsg | None = None
        self._obstacles: tuple[Obstacle, ...] = ()
        self.wake = threading.Event()
        self._tick_lock = threading.Lock()  # the pose callbacks and the fallback loop both tick
        self._running = False
        self._fallback_due = -math.inf  # monotonic time the fallback loop ticks unless a pose does first
        self._watch_due: float | None = None  # set by a tick: when a watchdog can next fire (monotonic)
        self.pose_rate = RateMeter()
        self.state_rate = RateMeter()

        # Tick state: only touched by a tick, and ticks hold _tick_lock.
        self._estimators: dict[int, Any] = {}
        self._fed_state_t: dict[int, float] = {}
        self._at_rest: set[int] = set()  # robots without a token, predicted with a zero command
        self._seen: dict[int, PoseMsg] = {}  # newest pose of every robot the camera reports
        # What the frame callback keeps, set by each step: (x, y, radius^2, robots needed, live robots).
        # A step uses the poses of the robots it needs, of robots near enough to become needed, and of
        # robots that are not live (strays are obstacles); the rest of a frame is skipped.
        self._near: tuple[float, float, float, frozenset[int], frozenset[int]] | None = None
        self._memory = AgentMemory()
        self._mission: Mission | None = None
        self._roles_key: tuple[frozenset[int], Any] | None = None
        self._roles_value: Roles | None = None
        self._mission_seq = -1
        self._own_pose_t: float | None = None  # capture time of the newest own pose
        self.steps = self.overruns = self.errors = 0
        self._declared: list[Any] = []
        self._state_subs: dict[int, Any] = {}  # robot id -> subscriber to its state
        self._pose_sub: Any = None  # the own pose key's subscriber, while frames do not bring it
        self._own_framed = 0  # frame messages that held the own pose

    # ----------------------------------------------------------------------------------------------
    # Zenoh side

    def start(self) -> None:
        k, s = self.keys, self.session
        self._publishers = {
            "state": s.declare_publisher(k.state(self.me)),
            "wheels": s.declare_publisher(k.wheels(self.me)),
        }
        # Its own pose on its own key (a per-robot localiser may serve it), and everyone's in the
        # camera's frame message: one reception per frame however big the swarm.
        self._pose_sub = s.declare_subscriber(k.pose(self.me), self._on_pose)
        self._declared += [
            s.declare_subscriber(k.frame, self._on_frame),
            s.declare_subscriber(k.mission, self._on_mission),
            s.declare_subscriber(k.estop, self._on_estop),
            s.declare_subscriber(k.obstacles, self._on_obstacles),
            s.liveliness().declare_subscriber(k.all_alive, self._on_alive, history=True),
            s.declare_queryable(k.mission, self._serve_mission),
            s.declare_queryable(k.estop, self._serve_estop),
            s.declare_queryable(k.obstacles, self._serve_obstacles),
        ]
        # Late joiner: the others (or the launcher) hold the current mission, estop and obstacles.
        # Every peer answers, so ask for all the replies (no consolidation): the highest seq wins.
        for key, handler in (
            (k.mission, self._on_mission),
            (k.estop, self._on_estop),
            (k.obstacles, self._on_obstacles),
        ):
            replies = s.get(
                key, timeout=self.options.query_timeout_s, consolidation=zenoh.ConsolidationMode.NONE
            )
            for reply in replies:
                if reply.ok is not None:
                    handler(reply.ok)
        self._token = s.liveliness().declare_token(k.alive(self.me))
        log.info("robot %d up on swarm %r", self.me, self.options.swarm)

    def close(self) -> None:
        if self._pose_sub is not None:
            self._declared.append(self._pose_sub)
            self._pose_sub = None
        for entity in [*self._declared, *self._state_subs.values()]:
            entity.undeclare()
        self._declared.clear()
        self._state_subs.clear()

    def _follow_states(self, needed: set[int]) -> None:
        """Subscribe to the states of exactly the robots this one needs (never all of them: every
        received message costs tens of microseconds, and a swarm of N would cost N^2)."""
        wanted = needed - {self.me}
        for rid in list(self._state_subs):
            if rid not in wanted:
                self._state_subs.pop(rid).undeclare()
                with self._lock:
                    self._states.pop(rid, None)
                    self._state_rx.pop(rid, None)
        for rid in wanted - self._state_subs.keys():
            self._state_subs[rid] = self.session.declare_subscriber(
                self.keys.state(rid), self._state_callback(rid)
            )

    def _follow_own_pose_key(self, now: float) -> None:
        """While the camera's frames bring the own pose, drop the subscription to the own pose key: it
        delivered every pose a second time (at 50 robots behind a router, 6 % of a peer's CPU).  When
        the own pose goes stale, subscribe again, for a localiser that serves only that key."""
        stale = self._own_pose_t is None or now - self._own_pose_t > self.options.pose_timeout_s
        if self._pose_sub is not None and not stale and self._own_framed >= FRAMES_BEFORE_POSE_KEY_DROP:
            self._pose_sub.undeclare()
            self._pose_sub = None
            log.info("robot %d: own pose from the camera's frames; pose key dropped", self.me)
        elif self._pose_sub is None and stale:
            self._pose_sub = self.session.declare_subscriber(self.keys.pose(self.me), self._on_pose)
            self._own_framed = 0

    def _decode(self, sample: zenoh.Sample, topic: str, robot_id: int | None = None) -> Any | None:
        """The message of a sample on one of this peer's exact keys (its topic and robot are known from
        the subscription), or None when it is malformed: counted and logged, never raised."""
        try:
            payload = sample.payload.to_bytes()
            return decode(topic, payload) if robot_id is None else decode_robot(topic, payload, robot_id)
        except ProtocolError as exc:
            self.rejections.reject(topic, str(sample.key_expr), str(exc))
            return None

    def _on_pose(self, sample: zenoh.Sample) -> None:
        message = self._decode(sample, "pose", self.me)
        if message is not None:
            self._take_poses([message])

    def _on_frame(self, sample: zenoh.Sample) -> None:
        frame: FrameMsg | None = self._decode(sample, "frame")
        if frame is None:
            return
        rows = frame.poses
        near = self._near
        if near is not None:  # only the rows a step can use; far robots cost every peer every frame
            x0, y0, r2, interest, live = near
            rows = tuple(
                row
                for row in rows
                if row[0] in interest or row[0] not in live or (row[1] - x0) ** 2 + (row[2] - y0) ** 2 < r2
            )
        t, number = frame.t, frame.frame
        self._take_poses([PoseMsg(rid, t, number, x, y, th) for rid, x, y, th in rows], framed=True)

    def _take_poses(self, poses: list[PoseMsg], framed: bool = False) -> None:
        """Keep the newest pose of each robot.  An own pose newer than any before runs the control step:
        exactly one step per camera frame, whichever key delivers it first (a second step would move
        the leader's reference twice as fast)."""
        own_is_new = False
        with self._lock:
            for msg in poses:
                if msg.id == self.me:
                    self._own_framed += framed
                    if msg.t <= self._own_latest_t:
                        continue
                    self._own_latest_t = msg.t
                    own_is_new = True
                previous = self._new_poses.get(msg.id)
                if previous is None or msg.t > previous.t:
                    self._new_poses[msg.id] = msg
        if own_is_new:
            self.pose_rate.tick()
            self._guarded_tick(frame_t=self._own_latest_t)

    def _wait_for_parents(self, frame_t: float) -> None:
        """Give the formation parents' states of this frame (captured at `frame_t`) up to
        `parents_wait_s` to arrive.  A parent steps on the same frame and its state comes a
        millisecond or two later; a follower stepping first would feed forward the parent's command
        of the frame before, which at a start from rest is standing still beside a leader already
        turning hard: R2 then ended 11-15 mm off its slot (the lockstep simulation shows the same
        with `feedforward = "previous"`, and 2.6 mm with "current", the order of ALGORITHMS 4.6)."""
        self._take_mission()  # a mission that came with this frame already names the parents
        with self._lock:
            live = self._live
        parents = self._parents_of(self._roles(live))
        if not parents:
            return
        deadline = time.monotonic() + self.options.parents_wait_s
        with self._state_arrived:
            while True:
                states = self._states
                if all((st := states.get(p)) is not None and st.pose_t >= frame_t for p in parents):
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0.0 or not self._state_arrived.wait(remaining):
                    return

    def _state_callback(self, robot_id: int) -> Any:
        def on_state(sample: zenoh.Sample) -> None:
            message = self._decode(sample, "state", robot_id)
            if message is not None:
                with self._lock:
                    self._states[robot_id] = message
                    self._state_rx[robot_id] = time.monotonic()
                    self._state_arrived.notify_all()

        return on_state

    def _on_mission(self, sample: zenoh.Sample) -> None:
        message: MissionMsg | None = self._decode(sample, "mission")
        if message is None:
            return
        with self._lock:
            if self._mission_msg is None or message.seq > self._mission_msg.seq:
                self._mission_msg = message
        self.wake.set()

    def _on_estop(self, sample: zenoh.Sample) -> None:
        message: EstopMsg | None = self._decode(sample, "estop")
        if message is None:
            return
        with self._lock:
            current = self._estop
            if current is None or message.t >= current.t:
                self._estop = message
        self.wake.set()

    def _on_obstacles(self, sample: zenoh.Sample) -> None:
        message: ObstaclesMsg | None = self._decode(sample, "obstacles")
        if message is not None:
            obstacles = message.to_obstacles()
            with self._lock:
                self._obstacles = obstacles

    def _on_alive(self, sample: zenoh.Sample) -> None:
        found = self.keys.topic_of(str(sample.key_expr))
        if found is None or found[0] != "alive" or found[1] is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live = self._live | {found[1]}
            elif found[1] != self.me:
                self._live = self._live - {found[1]}
                self._states.pop(found[1], None)
                self._state_rx.pop(found[1], None)
        self.wake.set()

    def _serve_mission(self, query: zenoh.Query) -> None:
        with self._lock:
            message = self._mission_msg
        if message is not None:
            query.reply(self.keys.mission, message.encode())

    def _serve_estop(self, query: zenoh.Query) -> None:
        with self._lock:
            message = self._estop
        if message is not None:
            query.reply(self.keys.estop, message.encode())

    def _serve_obstacles(self, query: zenoh.Query) -> None:
        with self._lock:
            obstacles = self._obstacles
        if obstacles:
            query.reply(self.keys.obstacles, ObstaclesMsg.of(time.time(), obstacles).encode())

    # ----------------------------------------------------------------------------------------------
    # Control thread

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        """Until `stop` is set (or `duration_s` passes): each own pose runs a control step at once, in
        the Zenoh callback that delivered it (no hand-over to another thread, so no wake-up delay);
        this loop is the fallback that runs the watchdogs when no pose comes, and reacts to mission,
        estop and liveliness changes (and `stop`) through `wake`.  Motors stop on the way out."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        self._running = True
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                # While poses clock the steps this loop never ticks (a tick per period on top of the
                # pose-clocked ones doubled the bookkeeping): it sleeps until a watchdog could fire,
                # and while the robot is stopped it runs them every period.  It looks at `stop` at
                # least every SIGNAL_POLL_S (a signal taken by a Zenoh thread sets it late).
                timeout = min(self._fallback_due - time.monotonic(), SIGNAL_POLL_S)
                woke = self.wake.wait(max(0.0, timeout))
                self.wake.clear()
                if woke or time.monotonic() >= self._fallback_due:
                    self._guarded_tick(FALLBACK_AFTER_PERIODS_IDLE)
        finally:
            with self._tick_lock:
                self._running = False
                self.shutdown("shutdown")

    def _guarded_tick(
        self, fallback_after: float = FALLBACK_AFTER_PERIODS_POSE, frame_t: float | None = None
    ) -> None:
        """One tick, never two at once, never after shutdown; an exception stops the motors.  Unless a
        pose does first, the fallback loop ticks next `fallback_after` periods from now, or, while the
        robot drives, when a watchdog could next fire (whichever is later)."""
        with self._tick_lock:
            if not self._running:
                return
            self._watch_due = None
            started = time.perf_counter()
            try:
                if frame_t is not None:  # a step clocked by the own pose of the frame captured then
                    self._wait_for_parents(frame_t)
                    started = time.perf_counter()  # waiting is not computing: not an overrun
                self.tick(time.time())
            except Exception as exc:
                self._watch_due = None
                self.errors += 1
                log.exception("robot %d: control step failed; motors stopped", self.me)
                self._apply(time.time(), None, _Stop("stopped", f"exception: {type(exc).__name__}"))
            if time.perf_counter() - started > self.period_s:
                self.overruns += 1
            # While the robot drives, nothing needs the fallback loop before a watchdog can fire (a
            # wake-up every frame cost 0.2 % of a core per peer); while it is stopped, it ticks every
            # period, publishing why.
            due = time.monotonic() + fallback_after * self.period_s
            self._fallback_due = due if self._watch_due is None else max(due, self._watch_due)

    def shutdown(self, reason: str) -> None:
        """Zero the wheels (and say so on Zenoh) before the session goes."""
        try:
            self.motors.stop()
        finally:
            if self.motors.publishes_wheels:
                self._publishers["wheels"].put(WheelsMsg(self.me, time.time(), 0.0, 0.0, reason).encode())

    def tick(self, now: float) -> None:
        """One pass: a full control step if a new own pose came in, otherwise only the watchdogs."""
        with self._lock:
            poses, self._new_poses = self._new_poses, {}
            states = dict(self._states)
            state_rx = dict(self._state_rx)
            live = self._live
            estop = self._estop
            obstacles = self._obstacles
        self._take_mission()
        self._seen.update(poses)
        own = poses.get(self.me)
        if own is not None:
            self._own_pose_t = own.t if self._own_pose_t is None else max(self._own_pose_t, own.t)
        roles = self._roles(live)
        me = self._estimate(self.me, None)
        needed = self._needed(roles, poses, me)
        if me is not None:
            reach = robot_barrier_reach_m(self.agent_config)
            radius = reach + 2.0 * self.options.track_slack_m + NEAR_MARGIN_M
            self._near = (me.x, me.y, radius * radius, frozenset(needed), live)
        self._follow_states(needed)
        self._follow_own_pose_key(now)
        self._feed(now, poses, states, needed, live)

        stop = self._watchdog(now, roles, states, state_rx, estop)
        if stop is not None:
            self._apply(now, None, stop)
            return
        self._watch_due = self._watchdog_due(now, roles, state_rx)
        if own is None:
            return  # between camera frames: keep the command, which the next frame renews
        estimates = {rid: p for rid in needed if (p := self._estimate(rid, now)) is not None}
        assert self._mission is not None
        recent = {  # seen but not live: the strays (only they become obstacles)
            rid: msg.pose
            for rid, msg in self._seen.items()
            if rid not in live and now - msg.t < self.options.seen_timeout_s
        }
        strays = stray_obstacles(recent, live, self.agent_config.robot)
        view = AgentView(
            self.me,
            now,
            estimates,
            {rid: (s.v, s.omega) for rid, s in states.items() if rid in live},
            obstacles + strays,
            self._mission,
            live,
            [rid for rid in estimates if rid != self.me],
            own.t,
        )
        out = agent_step(self._memory, view, self.agent_config)
        self._memory = out.memory
        self._apply(now, out, None)

    def _roles(self, live: frozenset[int]) -> Roles | None:
        """The roles of the live set in the mission's formation, worked out again only when either
        changes (the agent step caches its own the same way)."""
        if self._mission is None:
            return None
        key = (live, self._mission.formation)
        if self._roles_key is None or self._roles_key[0] is not live or self._roles_key[1] is not key[1]:
            self._roles_key, self._roles_value = key, assign_roles(live, self._mission.formation)
        return self._roles_value

    def _take_mission(self) -> None:
        """Adopt the newest mission received (tick state: the caller holds `_tick_lock`)."""
        with self._lock:
            mission_msg = self._mission_msg
        if mission_msg is not None and mission_msg.seq != self._mission_seq:
            self._mission, self._mission_seq = mission_msg.to_mission(), mission_msg.seq
            log.info("robot %d: mission %d (%s)", self.me, mission_msg.seq, self._mission.formation.name)

    def _parents_of(self, roles: Roles | None) -> tuple[int, ...]:
        """The robots in this one's formation parent slots (none for the leader or without a mission)."""
        if roles is None or self._mission is None:
            return ()
        slot = roles.slot_of.get(self.me, -1)
        if slot <= 0:
            return ()
        robot_in = roles.robot_in
        return tuple(robot_in[p] for p in self._mission.formation.parents[slot] if p in robot_in)

    def _needed(self, roles: Roles | None, poses: dict[int, PoseMsg], me: Pose | None) -> set[int]:
        """Robots this one filters: itself, its leader and formation parents, and robots close to its
        own estimate `me`."""
        needed = {self.me, *self._parents_of(roles)}
        if roles is not None and roles.leader is not None and self._mission is not None:
            needed.add(roles.leader)
        if me is not None:
            enter = robot_barrier_reach_m(self.agent_config) + self.options.track_slack_m
            keep = enter + self.options.track_slack_m
            for rid, est in self._estimators.items():
                p = est.estimate(est.time_s) if est.initialised else None
                if p is not None and math.hypot(p.x - me.x, p.y - me.y) < keep:
                    needed.add(rid)
            for rid, msg in poses.items():
                if math.hypot(msg.x - me.x, msg.y - me.y) < enter:
                    needed.add(rid)
        return needed

    def _feed(
        self,
        now: float,
        poses: dict[int, PoseMsg],
        states: dict[int, StateMsg],
        needed: set[int],
        live: frozenset[int],
    ) -> None:
        config = self.options.config
        for rid in list(self._estimators):
            if rid not in needed:
                del self._estimators[rid]
                self._fed_state_t.pop(rid, None)
        for rid in needed:
            est = self._estimators.get(rid)
            if est is None:
                est = self._estimators[rid] = make_estimator(config.estimator, config.estimator_params)
            state = states.get(rid)
            if rid != self.me and rid not in live:
                if rid not in self._at_rest:  # gone: its motor driver halts it, so predict it at rest
                    est.command(now, 0.0, 0.0)
                    self._at_rest.add(rid)
                broadcast = None
            else:
                self._at_rest.discard(rid)
                broadcast = state
            if broadcast is not None and broadcast.t > self._fed_state_t.get(rid, -math.inf):
                est.command(broadcast.t, broadcast.v, broadcast.omega)
                self._fed_state_t[rid] = broadcast.t
            msg = poses.get(rid)
            if msg is not None and (est.time_s is None or msg.t > est.time_s):  # each frame once
                est.update(msg.pose, msg.t)

    def _estimate(self, rid: int, now: float | None) -> Pose | None:
        est = self._estimators.get(rid)
        if est is None or not est.initialised:
            return None
        return est.estimate(est.time_s if now is None else max(now, est.time_s))

    def _watchdog(
        self,
        now: float,
        roles: Roles | None,
        states: dict[int, StateMsg],
        state_rx: dict[int, float],
        estop: EstopMsg | None,
    ) -> _Stop | None:
        if estop is not None and estop.active:
            return _Stop("stopped", f"estop ({estop.source})")
        if self._own_pose_t is None:
            return _Stop("stopped", "no pose of my own yet")
        if now - self._own_pose_t > self.options.pose_timeout_s:
            return _Stop("stopped", f"own pose stale ({now - self._own_pose_t:.2f} s)")
        if roles is None:
            return _Stop("idle", "no mission")
        leader = roles.leader
        if leader is not None and leader != self.me:
            seen = state_rx.get(leader)
            if seen is None or time.monotonic() - seen > self.options.leader_timeout_s:
                return _Stop("stopped", f"leader {leader} state stale")
            state = states.get(leader)
            if (
                state is not None
                and state.mission_seq < self._mission_seq
                and abs(state.v) < STATIC_SPEED_MPS
                and abs(state.omega) < STATIC_TURN_RPS
            ):  # a start from rest: its standing-still command says nothing of the turn it is taking
                return _Stop("stopped", f"leader {leader} not yet on mission {self._mission_seq}")
        return None

    def _watchdog_due(self, now: float, roles: Roles | None, state_rx: dict[int, float]) -> float:
        """Monotonic time at which, with no new data, `_watchdog` would next stop the motors: the own
        pose turning stale, or the leader's state (it has just passed both)."""
        mono = time.monotonic()
        assert self._own_pose_t is not None and roles is not None
        due = mono + (self._own_pose_t + self.options.pose_timeout_s - now)
        leader = roles.leader
        if leader is not None and leader != self.me:
            due = min(due, state_rx[leader] + self.options.leader_timeout_s)
        return due + WATCH_MARGIN_S

    def _stale(self, now: float, state_rx: dict[int, float]) -> list[str]:
        out = []
        if self._own_pose_t is None or now - self._own_pose_t > self.options.pose_timeout_s:
            out.append("own pose")
        mono = time.monotonic()
        out += [f"state {rid}" for rid, seen in sorted(state_rx.items()) if mono - seen > 1.0]
        return out[:16]

    def _apply(self, now: float, out: AgentOutput | None, stop: _Stop | None) -> None:
        """Drive the motors with the step's command (zero when stopped) and publish wheels and state."""
        if out is None:
            v = omega = 0.0
            self.motors.stop()
        else:
            v, omega = out.v, out.omega
        left, right = body_to_wheels(v, omega, self.agent_config.robot.wheel_base_m)
        if out is not None:
            self.motors.drive(left, right)
        self.steps += 1
        reason = stop.reason if stop is not None else (out.reason if out is not None else "")
        if self.motors.publishes_wheels:
            self._publishers["wheels"].put(WheelsMsg(self.me, now, left, right, reason).encode())
        own_est = self._estimators.get(self.me)
        if own_est is not None:
            own_est.command(now, v, omega)
        me = self._estimate(self.me, now)
        if me is None:
            return  # nothing to report until the first pose
        with self._lock:
            state_rx = dict(self._state_rx)
        ref = out.reference if out is not None else None
        state = StateMsg(
            id=self.me,
            t=now,
            pose_t=self._own_pose_t or now,
            x=me.x,
            y=me.y,
            theta=me.theta,
            v=v,
            omega=omega,
            mode=stop.mode if stop is not None else out.mode,  # type: ignore[union-attr]
            role=out.role if out is not None else "none",
            leader=out.leader_id if out is not None else None,
            slot=out.slot if out is not None else -1,
            mission_seq=self._mission_seq,
            saturated=bool(out.saturated) if out is not None else False,
            safety=bool(out.safety_active) if out is not None else False,
            reason=reason,
            reference=None if ref is None else (ref.x, ref.y, ref.theta, ref.v, ref.omega),
            health={
                "pose_age_s": None if self._own_pose_t is None else max(0.0, now - self._own_pose_t),
                "pose_hz": self.pose_rate.rate(),
                "state_hz": self.state_rate.rate(),
                "steps": self.steps,
                "rejected": self.rejections.total,
                "overruns": self.overruns,
                "errors": self.errors,
                "stale": tuple(self._stale(now, state_rx)),
            },
        )
        self._publishers["state"].put(state.encode())
        self.state_rate.tick()
