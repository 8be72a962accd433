"""`swarm launch SCENARIO`: a live swarm on this machine, every robot its own process.

The launcher opens the seed session of a loopback peer mesh (it prints the endpoint so outside tools can
connect), starts the virtual world and one `swarm peer` per robot, waits until every robot's liveliness
token is up and every robot reports a pose of its own, and publishes the scenario's mission (it also
answers mission queries, like every peer). It records every ``swarm/<name>/**`` sample to
``recording.mcap`` and, at the end, writes the same metrics.json and report.png as `swarm sim`, computed
from that recording.

The run ends when the leader has been parked at the goal for `settle_s`, at the scenario's duration, or
on Ctrl-C; the children (`tools.procs.Children`) get SIGTERM, then SIGKILL if they hang, by PID.
"""

from __future__ import annotations

import logging
import math
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import zenoh

from peers.net import NetOptions, local_endpoint, open_session
from shared.config import Scenario
from shared.protocol import Keys, MissionMsg, ProtocolError, StateMsg, decode
from tools.procs import Children

log = logging.getLogger(__name__)

STARTUP_TIMEOUT_S = 20.0
READY_AFTER_S = 0.5
"""Every robot has been publishing states this long before the mission goes out (`_wait_ready`)."""
SETTLE_S = 3.0


class LaunchError(RuntimeError):
    pass


@dataclass(slots=True)
class Watch:
    """What the launcher sees of the run, for the progress line and the end condition."""

    states: dict[int, StateMsg] = field(default_factory=dict)
    first_state: dict[int, float] = field(default_factory=dict)  # monotonic time of each robot's first
    live: set[int] = field(default_factory=set)
    arrived_since: float | None = None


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


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def launch(scenario: Scenario, scenario_path: str, options: LaunchOptions) -> dict:
    """Run the scenario live and return the metrics computed from its recording.

    SIGTERM ends the run like Ctrl-C (the children run in sessions of their own, so nothing else would
    stop them), and Ctrl-C works even where the launcher was started with SIGINT ignored (`cmd &`)."""
    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _launch(scenario, scenario_path, options)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _launch(scenario: Scenario, scenario_path: str, options: LaunchOptions) -> dict:
    from tools.recording import Recorder, RecordingError, SampleTap, recording_metadata
    from tools.run_output import write_report_from_recording

    out = options.out_dir
    out.mkdir(parents=True, exist_ok=True)
    keys = Keys(options.swarm)
    seed = local_endpoint(options.port)
    ids = scenario.robot_ids
    duration = options.duration_s if options.duration_s is not None else scenario.sim.duration_s
    common = ["--swarm", options.swarm, "--connect", seed]
    session = open_session(NetOptions("peer", listen=(seed,)))
    print(
        f"zenoh endpoint: {seed}  (swarm {options.swarm!r}; e.g. zenoh --mode client --connect {seed} "
        f"--cfg scouting/multicast/enabled:false subscribe -k 'swarm/**' --decoder msgpack)",
        flush=True,
    )
    metadata = recording_metadata(scenario, options.swarm, "launch")
    recording = out / "recording.mcap"
    recorder = Recorder(recording, metadata)
    tap = SampleTap(recorder)
    watch = Watch()
    lock = threading.Lock()
    declared: list[object] = [session.declare_subscriber(keys.everything, tap)]

    def on_state(sample: zenoh.Sample) -> None:
        found = keys.topic_of(str(sample.key_expr))
        try:
            msg = decode("state", sample.payload.to_bytes())
        except ProtocolError:
            return
        if found is not None:
            with lock:
                watch.states[found[1]] = msg  # type: ignore[index]
                watch.first_state.setdefault(found[1], time.monotonic())  # type: ignore[arg-type]

    def on_alive(sample: zenoh.Sample) -> None:
        found = keys.topic_of(str(sample.key_expr))
        if found is not None and found[1] is not None:
            with lock:
                (watch.live.add if sample.kind == zenoh.SampleKind.PUT else watch.live.discard)(found[1])

    mission_msg: list[MissionMsg] = []

    def serve_mission(query: zenoh.Query) -> None:
        if mission_msg:
            query.reply(keys.mission, mission_msg[0].encode())

    declared += [
        session.declare_subscriber(keys.all_robots("state"), on_state),
        session.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True),
        session.declare_queryable(keys.mission, serve_mission),
    ]
    children = Children(out)
    scenario_path = str(Path(scenario_path).resolve())  # the children run from the project root
    stopped_by_user = False
    try:
        world_camera = "truth" if options.camera == "truth" else "none"
        children.spawn(
            "world",
            [
                "world",
                scenario_path,
                *common,
                "--camera",
                world_camera,
                "--listen",
                local_endpoint(options.port + 1),
            ],
        )
        if options.camera == "render":
            children.spawn(
                "camera",
                [
                    "camera",
                    "--source",
                    "render",
                    "--calib",
                    str(scenario_camera(scenario, out).resolve()),
                    "--detector",
                    "tags",
                    # The obstacles are the world's surveyed map: the renderer draws them from it, so a
                    # camera publishing them too would feed its own detections back into the picture.
                    "--obstacles",
                    "off",
                    *common,
                    "--listen",
                    local_endpoint(options.port + 2 + len(ids) + 1),
                ],
            )
        for i, rid in enumerate(ids):
            children.spawn(
                f"peer {rid}",
                [
                    "peer",
                    "--id",
                    str(rid),
                    "--scenario",
                    scenario_path,
                    *common,
                    "--listen",
                    local_endpoint(options.port + 2 + i),
                ],
            )
        if options.dashboard_port is not None:
            children.spawn(
                "dashboard",
                [
                    "dashboard",
                    "--port",
                    str(options.dashboard_port),
                    "--swarm",
                    options.swarm,
                    "--scenario",
                    scenario_path,
                    "--connect",
                    seed,
                    "--listen",
                    local_endpoint(options.port + 2 + len(ids)),
                ],
            )
        _wait_ready(watch, lock, set(ids), children.procs)
        start = time.time()
        mission = replace(scenario.mission, seq=1, start_time_s=start)
        mission_msg.append(MissionMsg.of(mission, start))
        session.put(keys.mission, mission_msg[0].encode())
        parts = "the world and the camera" if options.camera == "render" else "the world"
        print(f"{len(ids)} peers and {parts} are up; mission published (logs in {out}/)", flush=True)
        if options.dashboard_port is not None:
            print(
                f"dashboard: http://127.0.0.1:{options.dashboard_port}/  (the run lasts until Ctrl-C)",
                flush=True,
            )
            duration = math.inf
        _watch_run(watch, lock, ids, mission.goal, duration, options, children.procs)
    except KeyboardInterrupt:
        stopped_by_user = True
        print("\ninterrupted: stopping the swarm", flush=True)
    finally:
        codes = children.stop(timeout_s=3.0)
        for entity in declared:
            entity.undeclare()  # type: ignore[attr-defined]
        tap.close()
        recorder.close()
        session.close()
    bad = {name: code for name, code in codes.items() if code not in (0, -signal.SIGTERM)}
    if bad:
        log.warning("children exited badly: %s (see the logs in %s)", bad, out)
    if not options.report:
        return {}
    if stopped_by_user:  # the run so far, if it got as far as a control step
        try:
            return write_report_from_recording(recording, out)
        except RecordingError as exc:
            print(f"no report: {exc}", flush=True)
            return {}
    return write_report_from_recording(recording, out)


CAMERA_RESOLUTION = (1280, 720)


def scenario_camera(scenario: Scenario, out: Path) -> Path:
    """The calibration of a virtual overhead camera over the scenario's arena, for `swarm camera`.  Its
    robots have the scenario's footprint, so that the renderer draws the robots the world simulates
    (bodies of the camera default 0.1 m, 0.17 m apart in the paper's formation, would overlap)."""
    from camera_node import save_calibration, virtual_camera

    calib = virtual_camera(scenario.arena.bounds, CAMERA_RESOLUTION)
    robots = replace(calib.robots, body_radius_m=scenario.agent.robot.body_radius_m)
    path = out / "camera.json"
    save_calibration(replace(calib, robots=robots), path)
    return path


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


def _watch_run(
    watch: Watch,
    lock: threading.Lock,
    ids: list[int],
    goal: tuple[float, float] | None,
    duration: float,
    options: LaunchOptions,
    children: dict[str, subprocess.Popen[bytes]],
) -> None:
    start = time.monotonic()
    next_print = start
    tty = sys.stdout.isatty()
    while (elapsed := time.monotonic() - start) < duration:
        with lock:
            states = dict(watch.states)
            alive = len(watch.live & set(ids))
        leader = next((s for s in states.values() if s.role == "leader"), None)
        if leader is not None and leader.mode == "arrived" and options.dashboard_port is None:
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
        dead = [name for name, proc in children.items() if proc.poll() is not None]
        if dead:
            log.warning("%s exited early; stopping the run", ", ".join(dead))
            break
        time.sleep(0.05)
    if options.progress and tty:
        print()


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
