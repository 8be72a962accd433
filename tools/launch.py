"""`swarm launch SCENARIO`: a live swarm on this machine, every robot its own process.

The launcher opens the seed session of a loopback peer mesh (it prints the endpoint so outside tools can
connect), starts the virtual world and one `swarm peer` per robot, waits until every robot's liveliness
token is up and every robot reports a pose of its own, and publishes the scenario's mission (it also
answers mission queries, like every peer). It records every ``swarm/<name>/**`` sample to
``recording.mcap`` and, at the end, writes the same metrics.json and report.png as `swarm sim`, computed
from that recording.

The scenario's operator session (`[[events]]`) is played as it would be in `swarm sim`, timed from the
mission (`tools.player`).  The run ends when the leader has been parked at the goal for `settle_s`
after the last event, at the scenario's duration, or on Ctrl-C; the children (`tools.procs.Children`)
get SIGTERM, then SIGKILL if they hang, by PID.
"""

from __future__ import annotations

import logging
import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import zenoh

from runtime.net import NetOptions, local_endpoint
from runtime.program import Program
from shared.config import Scenario
from shared.events import Operator
from shared.geometry import RobotParams
from shared.missions import Mission, check_mission
from shared.protocol import (
    EstopMsg,
    Keys,
    MissionMsg,
    ObstaclesMsg,
    ProtocolError,
    StateMsg,
    check_not_ahead,
    decode,
    decode_robot,
    supersedes,
)
from tools.player import SessionPlayer, peer_name
from tools.procs import Children

log = logging.getLogger(__name__)

STARTUP_TIMEOUT_S = 20.0
READY_AFTER_S = 0.5
"""Every robot has been publishing states this long before the mission goes out (`_wait_ready`)."""
SETTLE_S = 3.0
ESTOP_SETTLE_S = 0.3
"""After the estop a crash sends, the run goes on this long: every robot takes it (in 100 ms) and the
recording holds it, before the swarm is shut down."""


class LaunchError(RuntimeError):
    pass


@dataclass(slots=True)
class Watch:
    """What the launcher sees of the run, for the progress line and the end condition."""

    states: dict[int, StateMsg] = field(default_factory=dict)
    first_state: dict[int, float] = field(default_factory=dict)  # monotonic time of each robot's first
    live: set[int] = field(default_factory=set)
    arrived_since: float | None = None
    mission: MissionMsg | None = None  # the newest heard, whoever sent it (the session, the dashboard)
    obstacles: ObstaclesMsg | None = None  # the newest floor map heard (the world's or the camera's)


@dataclass(frozen=True, slots=True)
class LaunchOptions:
    swarm: str = "demo"
    port: int = 7447
    out_dir: Path = Path("runs/launch")
    duration_s: float | None = None  # default: the scenario's duration
    settle_s: float = SETTLE_S
    progress: bool = True
    report: bool = True
    dashboard_port: int | None = None  # also serve `swarm dashboard`; the run then lasts until Ctrl-C
    camera: str = "render"  # "render": world truth -> synthetic camera -> tag detector; "truth": the world's
    image_hz: float = 2.0  # the render camera's picture for the dashboard (`swarm camera --image-hz`)
    secure: bool = False  # mutual TLS and access control, keys made into the run folder (`site_keys`)
    on_crash: str = "stop"  # a child that dies unplanned: "stop" estops and ends the run, "continue" goes on
    # without it (a peer only: without the world or the camera nothing can run)


ON_CRASH = ("stop", "continue")


@dataclass(frozen=True, slots=True)
class LaunchResult:
    """The run's metrics (empty without a report) and the children that died unplanned, with their exit
    codes (the command exits non-zero when there are any)."""

    metrics: dict[str, Any]
    crashed: dict[str, int]


class _Observer:
    """What the launcher hears of the run (the states and tokens, for the progress line and the end of
    the run), and the mission it serves to late joiners, like every peer."""

    def __init__(self, program: Program, keys: Keys) -> None:
        self.keys = keys
        self.watch = Watch()
        self.lock = threading.Lock()
        self.mission: MissionMsg | None = None
        s = program.session
        program.declare(s.declare_subscriber(keys.all_robots("state"), self._on_state))
        program.declare(s.declare_subscriber(keys.mission, self._on_held))
        program.declare(s.declare_subscriber(keys.obstacles, self._on_held))
        program.declare(s.liveliness().declare_subscriber(keys.all_alive, self._on_alive, history=True))
        program.declare(s.declare_queryable(keys.mission, self._serve_mission))

    def _on_state(self, sample: zenoh.Sample) -> None:
        found = self.keys.topic_of(str(sample.key_expr))
        if found is None or found[1] is None:
            return
        try:
            msg = check_not_ahead(decode_robot("state", sample.payload.to_bytes(), found[1]), time.time())
        except ProtocolError:
            return
        if isinstance(msg, StateMsg):
            with self.lock:
                self.watch.states[found[1]] = msg
                self.watch.first_state.setdefault(found[1], time.monotonic())

    def _on_held(self, sample: zenoh.Sample) -> None:
        """The newest mission (by seq) and floor map (by time) on the bus, for the progress line."""
        topic = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            msg = decode(topic, sample.payload.to_bytes())
        except ProtocolError:
            return
        with self.lock:
            if isinstance(msg, MissionMsg) and supersedes(msg, self.watch.mission):
                self.watch.mission = msg
            elif isinstance(msg, ObstaclesMsg) and (
                self.watch.obstacles is None or msg.t > self.watch.obstacles.t
            ):
                self.watch.obstacles = msg

    def _on_alive(self, sample: zenoh.Sample) -> None:
        found = self.keys.topic_of(str(sample.key_expr))
        if found is not None and found[1] is not None:
            with self.lock:
                (self.watch.live.add if sample.kind == zenoh.SampleKind.PUT else self.watch.live.discard)(
                    found[1]
                )

    def _serve_mission(self, query: zenoh.Query) -> None:
        if self.mission is not None:
            query.reply(self.keys.mission, self.mission.encode())


def launch(scenario: Scenario, scenario_path: str, options: LaunchOptions) -> LaunchResult:
    """Run the scenario live and return the metrics computed from its recording, and what crashed.

    SIGTERM ends the run like Ctrl-C (the children run in sessions of their own, so nothing else would
    stop them), and Ctrl-C works even where the launcher was started with SIGINT ignored (`cmd &`)."""
    from tools.recording import Recorder, RecordingError, SampleTap, recording_metadata
    from tools.run_output import write_report_from_recording

    check_camera(scenario, options.camera)
    out = options.out_dir
    out.mkdir(parents=True, exist_ok=True)
    seed = local_endpoint(options.port, "tls" if options.secure else "tcp")
    net = NetOptions("peer", listen=(seed,))
    if options.secure:
        net = replace(
            net, config_file=site_keys(scenario, options, out / KEYS_DIR) / "operator-launcher.json5"
        )
    recording = out / "recording.mcap"
    stopped_by_user = False
    crashed: dict[str, int] = {}
    with Program(net, interrupt=True) as program:
        hint = (
            f"secured: a client needs a certificate from {out / KEYS_DIR}/ca.pem, docs/PROTOCOL.md"
            if options.secure
            else f"e.g. zenoh --mode client --connect {seed} --cfg scouting/multicast/enabled:false "
            "subscribe -k 'swarm/**' --decoder msgpack"
        )
        print(f"zenoh endpoint: {seed}  (swarm {options.swarm!r}; {hint})", flush=True)
        recorder = Recorder(recording, recording_metadata(scenario, options.swarm, "launch"))
        program.defer(recorder.close)
        tap = SampleTap(recorder)
        program.defer(tap.close)
        keys = Keys(options.swarm)
        program.declare(program.session.declare_subscriber(keys.everything, tap))
        observer = _Observer(program, keys)
        children = Children(out)
        try:
            crashed = _run(program, observer, children, scenario, str(Path(scenario_path).resolve()), options)
        except KeyboardInterrupt:
            stopped_by_user = True
            print("\ninterrupted: stopping the swarm", flush=True)
        finally:
            # The recording is the run: it ends where the run ends, before the swarm shuts down (as
            # the peers go, one by one, the next would take the lead for its last ticks).
            tap.close()
            codes = children.stop(timeout_s=3.0)
    # A child that outlasted its SIGTERM was killed (and said so): slow, not crashed.
    bad = {name: code for name, code in codes.items() if code not in (0, -signal.SIGTERM, -signal.SIGKILL)}
    if bad.keys() - crashed.keys():
        log.warning("children exited badly: %s (see the logs in %s)", bad, out)
    crashed = {**bad, **crashed}
    if not options.report:
        return LaunchResult({}, crashed)
    try:
        return LaunchResult(write_report_from_recording(recording, out), crashed)
    except RecordingError as exc:
        if not (stopped_by_user or crashed):
            raise
        print(f"no report: {exc}", flush=True)  # stopped before a control step
        return LaunchResult({}, crashed)


def _run(
    program: Program,
    observer: _Observer,
    children: Children,
    scenario: Scenario,
    scenario_path: str,
    options: LaunchOptions,
) -> dict[str, int]:
    """Start the children, wait until every robot is ready, publish the mission and watch the run; the
    children that died unplanned, with their exit codes."""
    _spawn(children, scenario, scenario_path, options)
    ids = scenario.robot_ids
    _wait_ready(observer.watch, observer.lock, set(ids), children.procs)
    start = time.time()
    first = Operator.start(replace(scenario.mission, seq=1), scenario.obstacles)

    def send(message: MissionMsg | EstopMsg) -> None:
        if isinstance(message, MissionMsg):
            observer.mission = message  # (served to late joiners: a restarted peer asks)
        program.session.put(
            observer.keys.estop if isinstance(message, EstopMsg) else observer.keys.mission, message.encode()
        )

    player = SessionPlayer(first, scenario.events, start, send, children)
    send(player.mission_msg(start))
    parts = "the world and the camera" if options.camera == "render" else "the world"
    print(f"{len(ids)} peers and {parts} are up; mission published (logs in {children.log_dir}/)", flush=True)
    duration = options.duration_s if options.duration_s is not None else scenario.sim.duration_s
    if options.dashboard_port is not None:
        print(
            f"dashboard: http://127.0.0.1:{options.dashboard_port}/  (the run lasts until Ctrl-C)", flush=True
        )
        duration = math.inf
    crashes = Crashes(children, options.on_crash, lambda: send(EstopMsg(time.time(), True, "launcher")))
    _watch_run(observer.watch, observer.lock, ids, player, duration, options, crashes, scenario.agent.robot)
    return crashes.crashed


def _spawn(children: Children, scenario: Scenario, scenario_path: str, options: LaunchOptions) -> None:
    """The world, the camera (with --camera render), one peer per robot and the dashboard (if asked),
    each on its own loopback port after the launcher's seed."""
    port, ids, scheme = options.port, scenario.robot_ids, "tls" if options.secure else "tcp"
    common = ["--swarm", options.swarm, "--connect", local_endpoint(port, scheme)]

    def listen(offset: int, who: str) -> list[str]:
        keys = ["--zenoh-config", str((children.log_dir / KEYS_DIR / f"{who}.json5").resolve())]
        return ["--listen", local_endpoint(port + offset, scheme), *(keys if options.secure else [])]

    world_camera = "truth" if options.camera == "truth" else "none"
    children.spawn("world", ["world", scenario_path, *common, "--camera", world_camera, *listen(1, "world")])
    if options.camera == "render":
        calib = str(scenario_camera(scenario, children.log_dir).resolve())
        # The obstacles are the world's surveyed map: the renderer draws them from it, so a camera
        # publishing them too would feed its own detections back into the picture.
        camera = [
            "camera",
            "--source",
            "render",
            "--calib",
            calib,
            "--detector",
            "tags",
            "--obstacles",
            "off",
            "--image-hz",
            str(options.image_hz),
        ]
        children.spawn("camera", [*camera, *common, *listen(2 + len(ids) + 1, "camera")])
    for i, rid in enumerate(ids):
        peer = ["peer", "--id", str(rid), "--scenario", scenario_path]
        children.spawn(peer_name(rid), [*peer, *common, *listen(2 + i, f"robot-{rid}")])
    if options.dashboard_port is not None:
        dashboard = ["dashboard", "--port", str(options.dashboard_port), "--scenario", scenario_path]
        children.spawn("dashboard", [*dashboard, *common, *listen(2 + len(ids), "operator-dashboard")])


CAMERA_RESOLUTIONS = ((1280, 720), (1600, 900), (1920, 1080))
"""The virtual camera's sizes, smallest first: a scenario gets the smallest that resolves its tags over
its arena (a bigger frame costs the render camera and the detector more per frame)."""


KEYS_DIR = "keys"


def site_keys(scenario: Scenario, options: LaunchOptions, folder: Path) -> Path:
    """A new certificate authority in `folder` and an identity for each program of the run: every
    robot, the world, the camera, the launcher and the dashboard (`tools.keys`)."""
    from tools import keys

    if folder.exists():  # (a run folder used again: its old site is no use)
        for old in folder.iterdir():
            old.unlink()
    keys.init(folder)
    names = [keys.identity(robot=rid) for rid in scenario.robot_ids]
    names += [keys.identity(world=True), keys.identity(operator="launcher")]
    if options.camera == "render":
        names.append(keys.identity(camera=True))
    if options.dashboard_port is not None:
        names.append(keys.identity(operator="dashboard"))
    keys.issue_all(folder, names)
    return folder


def scenario_camera(scenario: Scenario, out: Path) -> Path:
    """The calibration of a virtual overhead camera over the scenario's arena, for `swarm camera`.  Its
    robots have the scenario's footprint, so that the renderer draws the robots the world simulates
    (bodies of the camera default 0.1 m, 0.17 m apart in the paper's formation, would overlap)."""
    from camera_node import save_calibration, virtual_camera

    calib = virtual_camera(scenario.arena.bounds, camera_resolution(scenario))
    robots = replace(calib.robots, body_radius_m=scenario.agent.robot.body_radius_m)
    path = out / "camera.json"
    save_calibration(replace(calib, robots=robots), path)
    return path


def camera_resolution(scenario: Scenario) -> tuple[int, int]:
    """The smallest of CAMERA_RESOLUTIONS whose virtual camera over the scenario's arena sees the tags
    at least camera_node.calib.MIN_TAG_PX wide everywhere (the largest when none does)."""
    from camera_node import virtual_camera
    from camera_node.calib import MIN_TAG_PX, coverage

    bounds = scenario.arena.bounds
    for size in CAMERA_RESOLUTIONS:
        if coverage(virtual_camera(bounds, size), bounds).tag_px >= MIN_TAG_PX:
            return size
    return CAMERA_RESOLUTIONS[-1]


def check_camera(scenario: Scenario, camera: str = "render") -> None:
    """With the `camera` "render", refuse before anything starts a virtual camera that cannot resolve
    the tags over the scenario's arena, even at its largest size: where its tags are narrower than
    camera_node.calib.MIN_TAG_PX the camera loses robots, and a robot without poses holds still (a
    large arena at 1280x720: 2 px tags, robots never found)."""
    if camera != "render":
        return
    from camera_node import virtual_camera
    from camera_node.calib import MIN_TAG_PX, coverage

    bounds = scenario.arena.bounds
    w, h = camera_resolution(scenario)
    seen = coverage(virtual_camera(bounds, (w, h)), bounds)
    if seen.tag_px < MIN_TAG_PX:
        x0, y0, x1, y1 = bounds
        raise LaunchError(
            f"the virtual {w}x{h} camera over the arena ({x0:.2f}, {y0:.2f})-({x1:.2f}, {y1:.2f}) sees the "
            f"tags {seen.tag_px:.1f} px wide at its far corner ({seen.tag_at[0]:.2f}, {seen.tag_at[1]:.2f}), "
            f"below the {MIN_TAG_PX:g} px they need to be found: use --camera truth, or a smaller arena"
        )


def _wait_ready(
    watch: Watch, lock: threading.Lock, ids: set[int], children: dict[str, subprocess.Popen[bytes]]
) -> None:
    """Until every robot holds its token and has published states for `READY_AFTER_S` (a peer does so
    only once it has a pose of its own).  A mission published before any state started its clock (a
    path's time origin) while the camera was still starting, 0.7 s before any robot could move; one
    published on the first frame found followers that had not yet heard their leader, which then
    started a frame late, behind a leader already turning hard (11 mm off the slot)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        with lock:
            now = time.monotonic()
            if ids <= watch.live and all(now - watch.first_state.get(r, now) >= READY_AFTER_S for r in ids):
                return
        for name, proc in children.items():
            if proc.poll() is not None:
                raise LaunchError(f"{name} exited with code {proc.returncode} during start-up; see its log")
        time.sleep(0.02)
    with lock:
        missing = sorted(ids - watch.live)
        blind = sorted(ids - watch.states.keys() - set(missing))
    if missing:
        raise LaunchError(f"robots {missing} did not come up within {STARTUP_TIMEOUT_S:.0f} s; see the logs")
    raise LaunchError(
        f"robots {blind} are up but saw no pose of their own within {STARTUP_TIMEOUT_S:.0f} s "
        "(is the camera or the world publishing? see its log)"
    )


def flown_goal(
    mission: Mission, floor_map: ObstaclesMsg | None, robots: int, robot: RobotParams
) -> tuple[float, float] | None:
    """The goal the leader flies: the mission's, moved where the formation does not fit it among the
    obstacles and on the floor it knows (`shared.missions.check_mission`); None when it is refused."""
    obstacles = () if floor_map is None else floor_map.to_obstacles()
    floor = None if floor_map is None else floor_map.floor
    flown = check_mission(mission, obstacles, floor, min(robots, mission.formation.size), robot)
    return None if flown.refused else flown.mission.goal


def _watch_run(
    watch: Watch,
    lock: threading.Lock,
    ids: list[int],
    player: SessionPlayer,
    duration: float,
    options: LaunchOptions,
    crashes: Crashes,
    robot: RobotParams,
) -> None:
    start = time.monotonic()
    next_print = start
    tty = sys.stdout.isatty()
    checked: tuple[object, ...] = ()
    goal: tuple[float, float] | None = None
    while (elapsed := time.monotonic() - start) < duration:
        played = len(player.played)
        player.poll(time.time())
        for what in player.played[played:]:
            print(f"  t {elapsed:5.1f} s: {what}" + " " * 20, flush=True)
        with lock:
            states = dict(watch.states)
            alive = len(watch.live & set(ids))
            heard, floor_map = watch.mission, watch.obstacles
        leader = next((s for s in states.values() if s.role == "leader"), None)
        if checked != (heard, floor_map, player.state.mission):  # the goal in force, wherever it came from
            checked = (heard, floor_map, player.state.mission)
            mission = player.state.mission if heard is None else heard.to_mission()
            goal = flown_goal(mission, floor_map, len(ids), robot)
        if leader is not None and leader.mode == "arrived" and options.dashboard_port is None and player.done:
            watch.arrived_since = watch.arrived_since or time.monotonic()
            if time.monotonic() - watch.arrived_since >= options.settle_s:
                break
        else:
            watch.arrived_since = None
        if options.progress and time.monotonic() >= next_print:
            print(
                _progress(elapsed, duration, states, alive, len(ids), goal, leader),
                end="\r" if tty else "\n",
                flush=True,
            )
            next_print += 1.0 if tty else 5.0
        if crashes.end_run(elapsed):
            break
        time.sleep(0.05)
    if options.progress and tty:
        print()


class Crashes:
    """The children that die while the run goes on (a kill the session plays is no crash: the player
    takes that child out of `children` first).  Each is reported with the end of its log; with
    ``on_crash = "stop"``, or when the world or the camera dies, `estop()` stops every robot at once
    and the run ends, and with "continue" the swarm goes on without the dead peer."""

    def __init__(self, children: Children, on_crash: str, estop: Callable[[], None]) -> None:
        self.children, self.on_crash, self.estop = children, on_crash, estop
        self.crashed: dict[str, int] = {}

    def end_run(self, elapsed: float) -> bool:
        """Report what died since the last call; whether the run must end."""
        end = False
        for name, proc in self.children.procs.items():
            code = proc.poll()
            if code is None or name in self.crashed:
                continue
            self.crashed[name] = code
            how = f"signal {-code}" if code < 0 else f"code {code}"
            with suppress(ValueError):
                how = f"signal {signal.Signals(-code).name}" if code < 0 else how
            must_stop = self.on_crash == "stop" or not name.startswith("peer ")
            then = "estop sent, stopping the run" if must_stop else "the swarm goes on without it"
            print(f"  t {elapsed:5.1f} s: {name} crashed ({how}); {then}. Its log ends:", flush=True)
            print(self.children.log_tail(name), flush=True)
            end |= must_stop
        if end:
            self.estop()
            time.sleep(ESTOP_SETTLE_S)
        return end


def _progress(
    elapsed: float,
    duration: float,
    states: dict[int, StateMsg],
    alive: int,
    count: int,
    goal: tuple[float, float] | None,
    leader: StateMsg | None,
) -> str:
    clock = f"{elapsed:5.1f}/{duration:.0f} s" if math.isfinite(duration) else f"{elapsed:5.1f} s"
    parts = [f"  t {clock}", f"{alive}/{count} robots alive"]
    if leader is not None:
        parts.append(f"leader {leader.id} {leader.mode}")
        if goal is not None:
            parts.append(f"{((goal[0] - leader.x) ** 2 + (goal[1] - leader.y) ** 2) ** 0.5:.2f} m to goal")
    stopped = [s.id for s in states.values() if s.reason and s.mode == "stopped"]
    if stopped:
        parts.append(f"stopped: {stopped}")
    return ", ".join(parts) + "   "
