"""`swarm bench latency`: how long a real peer takes from a camera pose to its state, against the raw
Zenoh round trip measured in the same run.

One real peer process (`swarm peer`, the robot of a one-robot scenario by default) runs its normal
control loop.  This process plays the camera and the world: at `--rate` Hz it puts a PoseMsg for that
robot, integrating the robot's pose from the (v, omega) the peer reports in its states, so the robot
really drives its mission (and the control step does its real work), and it listens to the robot's
state key.  The peer stamps every state with ``pose_t``, the capture time of the pose that clocked the
step, so each state is matched to its pose exactly; the figure is the wall time (perf_counter, one
clock) from just before the pose `put` to the state's arrival here:

    pose put -> Zenoh -> peer callback (decode, validate) -> control thread wakes -> filter, agent step
    -> state encode -> state put -> Zenoh -> our callback

It is split in two with the state's own ``t`` (the time the peer's control step started, on the same
wall clock): "pose -> step start" (delivery, decode and wake-up) and "step start -> state rx" (the step
itself and the way back).

The baseline is a tiny echo process (`tools.bench.echo`: a callback subscriber that republishes the
payload on another key) driven at the same rate with a payload of the same size, half a period out of
phase with the poses, so that both see the same machine at the same time.  The difference between the
two is what the peer adds to Zenoh.

Targets (issue): p50 <= 1 ms and p99 <= 5 ms for pose put -> state.  Exit code 0 on PASS, 1 on FAIL,
2 if the bench could not run.  Loopback only, explicit ports from `--port` (below 32768), multicast off.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import zenoh

from runtime.files import load_scenario, resolve
from runtime.net import NetError, NetOptions, local_endpoint
from runtime.program import Program
from shared.config import ConfigError, Scenario
from shared.geometry import Pose, unicycle_step
from shared.protocol import Keys, MissionMsg, ObstaclesMsg, PoseMsg, ProtocolError, StateMsg, decode
from tools.bench.procs import (
    BenchError,
    CpuWindow,
    check_port_block,
    percentile,
)
from tools.procs import ChildError, Children

TARGET_P50_MS = 1.0
TARGET_P99_MS = 5.0
STARTUP_TIMEOUT_S = 20.0


@dataclass(frozen=True, slots=True)
class LatencyOptions:
    scenario: str = "track_single"
    robot: int | None = None  # default: the scenario's lowest id
    seconds: float = 20.0
    warmup_s: float = 2.0
    rate_hz: float = 30.0
    port: int = 17500
    motors: str = "virtual"
    swarm: str = ""
    log_dir: Path | None = None


@dataclass
class Series:
    """Latencies of one path, in ms, and how many requests got no answer."""

    name: str
    sent: int = 0
    values_ms: list[float] = field(default_factory=list)

    @property
    def lost(self) -> int:
        return self.sent - len(self.values_ms)

    def p(self, q: float) -> float:
        return percentile(self.values_ms, q)

    def row(self) -> str:
        peak = max(self.values_ms) if self.values_ms else math.nan
        return (
            f"  {self.name:<28s} {len(self.values_ms):6d} {self.p(50):8.3f} {self.p(90):8.3f} "
            f"{self.p(99):8.3f} {peak:8.3f} {self.lost:6d}"
        )


@dataclass
class LatencyResult:
    options: LatencyOptions
    robot: int
    pose: Series
    wake: Series
    back: Series
    echo: Series
    modes: Counter[str]
    cpu_percent: dict[str, float]
    machine_percent: float
    overruns: int
    duplicates: int

    @property
    def passed(self) -> bool:
        """The issue's targets: p50 and p99 of pose put -> state.  Lost frames are reported beside."""
        return self.pose.p(50) <= TARGET_P50_MS and self.pose.p(99) <= TARGET_P99_MS


class _Inbox:
    """Samples of one key with their arrival time; the callback only appends (list.append holds the GIL)."""

    def __init__(self) -> None:
        self.items: list[tuple[float, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.items.append((time.perf_counter(), sample.payload.to_bytes()))


class _Plant:
    """The robot's pose, driven by the (v, omega) of its newest state (zero-order hold, like the world)."""

    def __init__(self, pose: Pose) -> None:
        self.pose = pose
        self.command = (0.0, 0.0)
        self._seen = 0

    def advance(self, states: _Inbox, dt: float) -> None:
        if len(states.items) > self._seen:
            self._seen = len(states.items)
            try:
                msg = decode("state", states.items[-1][1])
            except ProtocolError:
                pass
            else:
                assert isinstance(msg, StateMsg)
                self.command = (msg.v, msg.omega)
        v, omega = self.command
        if v or omega:
            self.pose = Pose(*unicycle_step(self.pose.x, self.pose.y, self.pose.theta, v, omega, dt))


@dataclass
class _Bench:
    """The bench's side of the run: its Zenoh entities and what it hears."""

    keys: Keys
    rid: int
    scenario: Scenario
    states: _Inbox = field(default_factory=lambda: _Inbox())
    pongs: _Inbox = field(default_factory=lambda: _Inbox())
    alive: threading.Event = field(default_factory=threading.Event)
    mission: MissionMsg | None = None

    def declare(
        self, program: Program, ping_key: str, pong_key: str
    ) -> tuple[zenoh.Publisher, zenoh.Publisher]:
        """Subscribe to the robot's states, the echo's pongs and the robot's token; serve the mission and
        obstacles; return the pose and ping publishers."""
        s, keys = program.session, self.keys
        program.declare(s.declare_subscriber(keys.state(self.rid), self.states))
        program.declare(s.declare_subscriber(pong_key, self.pongs))
        program.declare(s.liveliness().declare_subscriber(keys.alive(self.rid), self._on_alive, history=True))
        program.declare(s.declare_queryable(keys.mission, self._serve_mission))
        if self.scenario.obstacles:
            program.declare(s.declare_queryable(keys.obstacles, self._serve_obstacles))
        pose_pub = program.declare(s.declare_publisher(keys.pose(self.rid), express=True))
        return pose_pub, program.declare(s.declare_publisher(ping_key, express=True))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.set()

    def _serve_mission(self, query: zenoh.Query) -> None:
        if self.mission is not None:
            query.reply(self.keys.mission, self.mission.encode())

    def _serve_obstacles(self, query: zenoh.Query) -> None:
        query.reply(self.keys.obstacles, ObstaclesMsg.of(time.time(), self.scenario.obstacles).encode())


def run(options: LatencyOptions) -> LatencyResult:
    """Start the peer and the echo, drive both for warm-up + `seconds`, and measure."""
    scenario = load_scenario(options.scenario)
    rid = options.robot if options.robot is not None else min(scenario.robot_ids)
    starts = dict(scenario.robots)
    if rid not in starts:
        raise BenchError(f"robot {rid} is not in {options.scenario} (ids {scenario.robot_ids})")
    check_port_block(options.port, 3)
    swarm = options.swarm or f"benchlat{os.getpid()}"
    ping_key, pong_key = f"bench/{swarm}/ping", f"bench/{swarm}/pong"
    seed = local_endpoint(options.port)
    log_dir = options.log_dir or Path(tempfile.mkdtemp(prefix="swarm-bench-latency-"))
    bench = _Bench(Keys(swarm), rid, scenario)
    with Program(NetOptions("peer", listen=(seed,)), signals=False) as program, Children(log_dir) as children:
        pose_pub, ping_pub = bench.declare(program, ping_key, pong_key)
        peer = ["peer", "--id", str(rid), "--swarm", swarm, "--scenario", str(resolve(options.scenario))]
        net = ["--listen", local_endpoint(options.port + 1), "--connect", seed]
        children.spawn("peer", [*peer, "--motors", options.motors, *net])
        echo = ["--key-in", ping_key, "--key-out", pong_key, "--connect", seed]
        children.spawn(
            "echo", [*echo, "--listen", local_endpoint(options.port + 2)], module="tools.bench.echo"
        )
        _wait_up(children, bench.alive, ping_pub, bench.pongs)
        bench.pongs.items.clear()
        now = time.time()
        bench.mission = MissionMsg.of(replace(scenario.mission, seq=1, start_time_s=now), now)
        program.session.put(bench.keys.mission, bench.mission.encode())
        pids = {"peer": children.pid("peer"), "echo": children.pid("echo"), "bench": os.getpid()}
        driver = _Driver(options, bench, starts[rid], pose_pub, ping_pub, program.session, children)
        poses_sent, pings_sent, cpu = driver.drive(pids)
    return _analyse(options, rid, poses_sent, pings_sent, bench.states, bench.pongs, cpu)


def _wait_up(children: Children, alive: threading.Event, ping_pub: zenoh.Publisher, pongs: _Inbox) -> None:
    """Until the peer's liveliness token is up and the echo answers a ping."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        children.check()
        if not pongs.items:
            ping_pub.put(b"hello")
        if alive.is_set() and pongs.items:
            return
        time.sleep(0.05)
    what = [name for name, up in (("peer", alive.is_set()), ("echo", bool(pongs.items))) if not up]
    raise BenchError(
        f"{' and '.join(what)} did not come up within {STARTUP_TIMEOUT_S:.0f} s; logs in {children.log_dir}"
    )


@dataclass
class _Driver:
    """The camera loop: a pose every period, a ping half a period later, obstacles once a second."""

    options: LatencyOptions
    bench: _Bench
    start: Pose
    pose_pub: zenoh.Publisher
    ping_pub: zenoh.Publisher
    session: zenoh.Session
    children: Children

    def drive(self, pids: dict[str, int]) -> tuple[dict[float, float], dict[bytes, float], dict[str, float]]:
        """Returns the perf_counter time of every pose put (by capture time) and ping put (by payload)
        after the warm-up, and the CPU use over the measured window."""
        options, bench = self.options, self.bench
        period = 1.0 / options.rate_hz
        plant = _Plant(self.start)
        poses_sent: dict[float, float] = {}
        pings_sent: dict[bytes, float] = {}
        t0 = last_frame = next_obstacles = time.perf_counter()
        measure_from = t0 + options.warmup_s
        end = measure_from + options.seconds
        cpu = CpuWindow(pids)
        measuring = False
        frame = 0
        while (frame_at := t0 + frame * period) < end:
            _sleep_until(frame_at)
            now = time.perf_counter()
            plant.advance(bench.states, now - last_frame)
            last_frame = now
            p = plant.pose
            msg = PoseMsg(bench.rid, time.time(), frame, p.x, p.y, p.theta)
            payload = msg.encode()
            sent_at = time.perf_counter()
            self.pose_pub.put(payload)
            if sent_at >= measure_from:
                poses_sent[msg.t] = sent_at
                if not measuring:
                    cpu.start()
                    measuring = True
            _sleep_until(frame_at + 0.5 * period)  # the baseline: a payload of the same size
            ping = PoseMsg(bench.rid, time.time(), frame, p.x, p.y, p.theta).encode()
            sent_at = time.perf_counter()
            self.ping_pub.put(ping)
            if sent_at >= measure_from:
                pings_sent[ping] = sent_at
            if bench.scenario.obstacles and sent_at >= next_obstacles:
                self.session.put(
                    bench.keys.obstacles, ObstaclesMsg.of(time.time(), bench.scenario.obstacles).encode()
                )
                next_obstacles += 1.0
            if frame % 30 == 0:
                self.children.check()
            frame += 1
        _sleep_until(time.perf_counter() + 0.2)  # the last answers
        if not measuring:
            raise BenchError("nothing was measured: --seconds is too short")
        cpu.stop()
        return poses_sent, pings_sent, cpu.percent | {"machine": cpu.machine_percent}


def _sleep_until(when: float) -> None:
    delay = when - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


def _analyse(
    options: LatencyOptions,
    rid: int,
    poses_sent: dict[float, float],
    pings_sent: dict[bytes, float],
    states: _Inbox,
    pongs: _Inbox,
    cpu: dict[str, float],
) -> LatencyResult:
    pose = Series("pose put -> state rx", len(poses_sent))
    wake = Series("  pose put -> step start", len(poses_sent))
    back = Series("  step start -> state rx", len(poses_sent))
    echo = Series("zenoh echo (baseline)", len(pings_sent))
    modes: Counter[str] = Counter()
    answered: set[float] = set()
    duplicates = 0
    overruns: list[int] = []
    for rx, payload in states.items:
        try:
            msg = decode("state", payload)
        except ProtocolError:
            continue
        assert isinstance(msg, StateMsg)
        sent = poses_sent.get(msg.pose_t)
        if sent is None:
            continue  # warm-up, or a tick not clocked by a pose (a watchdog stop)
        if msg.pose_t in answered:
            duplicates += 1
            continue
        answered.add(msg.pose_t)
        modes[msg.mode] += 1
        overruns.append(msg.health["overruns"])
        rx_wall = msg.pose_t + (rx - sent)  # the arrival on the wall clock the peer stamps with
        pose.values_ms.append(1e3 * (rx - sent))
        wake.values_ms.append(1e3 * (msg.t - msg.pose_t))
        back.values_ms.append(1e3 * (rx_wall - msg.t))
    for rx, payload in pongs.items:
        sent = pings_sent.pop(payload, None)
        if sent is not None:
            echo.values_ms.append(1e3 * (rx - sent))
    return LatencyResult(
        options,
        rid,
        pose,
        wake,
        back,
        echo,
        modes,
        {k: v for k, v in cpu.items() if k != "machine"},
        cpu["machine"],
        (max(overruns) - min(overruns)) if overruns else 0,
        duplicates,
    )


def report(result: LatencyResult) -> str:
    o = result.options
    lines = [
        f"latency: pose put -> state received, one peer (robot {result.robot} of {o.scenario}, "
        f"--motors {o.motors}), {o.rate_hz:g} Hz for {o.seconds:g} s after {o.warmup_s:g} s warm-up, "
        f"{os.cpu_count()} cores, loopback",
        "  {:<28s} {:>6s} {:>8s} {:>8s} {:>8s} {:>8s} {:>6s}".format(
            "path", "count", "p50 ms", "p90 ms", "p99 ms", "max ms", "lost"
        ),
        result.echo.row(),
        result.pose.row(),
        result.wake.row(),
        result.back.row(),
    ]
    added50 = result.pose.p(50) - result.echo.p(50)
    added99 = result.pose.p(99) - result.echo.p(99)
    lines.append(
        f"  the peer adds {added50:.3f} ms at p50 and {added99:.3f} ms at p99 to the Zenoh round trip"
    )
    modes = ", ".join(f"{m} {n}" for m, n in result.modes.most_common())
    cpu = ", ".join(f"{name} {pct:.1f} %" for name, pct in result.cpu_percent.items())
    lines.append(
        f"  robot modes: {modes or 'none'}; control overruns {result.overruns}; "
        f"duplicate states {result.duplicates}"
    )
    lines.append(f"  CPU (% of one core): {cpu}; machine {result.machine_percent:.0f} % busy (all cores)")
    verdict = "PASS" if result.passed else "FAIL"
    lines.append(
        f"  target p50 <= {TARGET_P50_MS:g} ms, p99 <= {TARGET_P99_MS:g} ms: {verdict} "
        f"(p50 {result.pose.p(50):.3f} ms, p99 {result.pose.p(99):.3f} ms; "
        f"{result.pose.lost} of {result.pose.sent} poses got no state)"
    )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm bench latency", description="pose put -> state latency of one peer, against a Zenoh echo"
    )
    d = LatencyOptions()
    parser.add_argument("--scenario", default=d.scenario, help=f"scenario of the peer (default {d.scenario})")
    parser.add_argument("--robot", type=int, help="robot id to run (default: the scenario's lowest)")
    parser.add_argument(
        "--seconds", type=float, default=d.seconds, help="measured seconds (default %(default)s)"
    )
    parser.add_argument(
        "--warmup", type=float, default=d.warmup_s, help="unmeasured start, s (default %(default)s)"
    )
    parser.add_argument("--rate", type=float, default=d.rate_hz, help="camera rate, Hz (default %(default)s)")
    parser.add_argument(
        "--port",
        type=int,
        default=d.port,
        help="first of the 3 loopback ports it listens on (default %(default)s)",
    )
    parser.add_argument(
        "--motors", choices=("virtual", "none"), default=d.motors, help="the peer's motor backend"
    )
    parser.add_argument("--swarm", default="", help="swarm name (default: benchlat<pid>)")
    parser.add_argument("--log-dir", type=Path, help="child logs (default: a new temporary folder)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.seconds <= 0 or args.rate <= 0 or args.warmup < 0:
        print("swarm bench latency: --seconds and --rate must be > 0, --warmup >= 0", file=sys.stderr)
        return 2
    options = LatencyOptions(
        scenario=args.scenario,
        robot=args.robot,
        seconds=args.seconds,
        warmup_s=args.warmup,
        rate_hz=args.rate,
        port=args.port,
        motors=args.motors,
        swarm=args.swarm,
        log_dir=args.log_dir,
    )
    try:
        with Program(interrupt=True):
            result = run(options)
    except (ChildError, ConfigError, NetError) as exc:
        print(f"swarm bench latency: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("swarm bench latency: interrupted; every child is stopped", file=sys.stderr)
        return 130
    print(report(result), flush=True)
    return 0 if result.passed else 1


if __name__ == "__main__":
    sys.exit(main())
