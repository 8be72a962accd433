"""`swarm bench scale`: how many live peers this machine holds at 30 Hz, in a peer mesh and behind a
router.

For every configuration (``--mesh 3 10 20 30 --router 10 30 50``) it writes a scenario with N robots
that start in a formation (the built-in `triangle`, 0.4 m apart by default, so every robot has
neighbours to filter and to keep clear of, as in a real swarm) and drive towards a goal far away, so
that every peer runs its full control step for the whole window.  It then starts the virtual world
and N `swarm peer` processes (`--motors virtual`), either all in one loopback peer mesh (each peer
listens on its own port and connects to this process's seed session; gossip completes the mesh) or as
clients of one `swarm router`; it waits for every liveliness token, publishes the mission, lets the
swarm settle for `--warmup` s and measures for `--seconds` s:

* **CPU per peer**: utime + stime from ``/proc/PID/stat`` over the window (all threads), as % of one
  core, mean and max over the peers; the world's, the router's and this process's too, and the
  machine's busy share (from /proc/stat: other work on the machine shows up there).  The peers' CPU
  is also split by thread: the Python main thread (the control loop), the Python threads that run the
  Zenoh callbacks (decode and validate every pose and state), and the Rust runtime of the session.
* **Delivery**: per robot, the camera frames of the window whose pose came back as that robot's state
  (matched by ``state.pose_t``, the capture time of the clocking pose, which the world stamps on every
  pose of a frame) over the frames the world published (counted on one robot's pose key).  A missed
  frame means the pose was lost or late, or the peer folded two frames into one step.
* **Overruns**: the peers' own health counter (control steps longer than one period), over the window.
* **Latency**: pose capture -> state received here, p50 / p99 (one Zenoh hop more than a peer's
  neighbours see, on the same wall clock).

Targets (issue): 20 peers in a mesh and 50 behind the router at 30 Hz with 100 % delivery and no
overruns; on 2 cores that means under 4 % of a core per peer.  Every process it starts is stopped by
PID (SIGTERM, then SIGKILL), also on Ctrl-C or an error.  Exit code 0 when every target configuration
that ran met its targets, 1 otherwise, 2 if the bench could not run.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TypeVar

import zenoh

from runtime.files import load_scenario
from runtime.net import NetError, NetOptions, local_endpoint
from runtime.program import Program
from shared.config import ConfigError
from shared.protocol import Keys, MissionMsg, PoseMsg, ProtocolError, StateMsg, decode
from tools.bench.procs import (
    CORES,
    BenchError,
    CpuWindow,
    check_port_block,
    percentile,
)
from tools.procs import ChildError, Children

_M = TypeVar("_M")
PORT_BLOCK = 100  # ports per configuration: seed, world, router, then one per peer
TARGETS = {("mesh", 20), ("router", 50)}
TARGET_CPU_PER_PEER = 100.0 * CORES / 50  # 50 peers on the machine's cores: 4 % of a core on 2 cores


@dataclass(frozen=True, slots=True)
class ScaleOptions:
    mesh: tuple[int, ...] = (3, 10, 20, 30)
    router: tuple[int, ...] = (10, 30, 50)
    seconds: float = 12.0
    warmup_s: float = 4.0
    port: int = 18000
    formation: str = "triangle"
    spacing_m: float = 0.4
    startup_s_per_peer: float = 1.0
    log_dir: Path | None = None
    threads: bool = True
    world_nice: int = -10


@dataclass
class ScaleResult:
    """The figures of one configuration."""

    mode: str
    peers: int
    window_s: float = 0.0
    peer_cpu: list[float] = field(default_factory=list)
    other_cpu: dict[str, float] = field(default_factory=dict)  # world, router, bench
    thread_cpu: dict[str, float] = field(default_factory=dict)  # mean % of a core per peer and kind
    machine_percent: float = 0.0
    frames: int = 0
    delivered: dict[int, int] = field(default_factory=dict)
    overruns: int = 0
    rejected: int = 0
    errors: int = 0
    stopped_fraction: float = 0.0
    stop_reasons: dict[str, int] = field(default_factory=dict)
    pose_hz_min: float = 0.0
    latencies_ms: list[float] = field(default_factory=list)
    failure: str = ""

    @property
    def delivery_percent(self) -> float:
        if not self.frames or not self.peers:
            return 0.0
        return 100.0 * sum(self.delivered.values()) / (self.frames * self.peers)

    @property
    def missed(self) -> int:
        return self.frames * self.peers - sum(self.delivered.values())

    @property
    def world_fps(self) -> float:
        return self.frames / self.window_s if self.window_s else 0.0

    @property
    def cpu_mean(self) -> float:
        return sum(self.peer_cpu) / len(self.peer_cpu) if self.peer_cpu else 0.0

    @property
    def cpu_max(self) -> float:
        return max(self.peer_cpu, default=0.0)

    @property
    def total_cpu(self) -> float:
        return sum(self.peer_cpu) + sum(self.other_cpu.values())

    @property
    def ok(self) -> bool:
        """100 % delivery and no overruns (the issue's criteria; CPU per peer is reported beside)."""
        return not self.failure and self.frames > 0 and self.missed == 0 and self.overruns == 0

    @property
    def is_target(self) -> bool:
        return (self.mode, self.peers) in TARGETS


# ---------------------------------------------------------------------------------------------------
# One configuration


def write_scenario(path: Path, robots: int, formation: str, spacing_m: float) -> Path:
    """N robots in a built-in formation, the leader at the origin heading for a goal 100 m away."""
    lines = [
        f'description = "bench scale: {robots} robots in a {formation}, {spacing_m:g} m apart"',
        "[sim]",
        "duration_s = 3600",
        "[[robots]]",
        "id = 1",
        "x = 0.0",
        "y = 0.0",
        "theta_deg = 0",
    ]
    for rid in range(2, robots + 1):
        lines += ["[[robots]]", f"id = {rid}"]
    lines += [
        "[formation]",
        f'shape = "{formation}"',
        f"spacing_m = {spacing_m}",
        "start_in_formation = true",
        "[mission]",
        "goal = [100.0, 0.0]",
        "cruise_speed_mps = 0.1",
    ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    load_scenario(path)  # fail here, with the config error, rather than in 50 children
    return path


class _Collector:
    """What this process hears during a run; the callbacks only append (the GIL makes that safe)."""

    def __init__(self, keys: Keys, reference_robot: int) -> None:
        self.keys = keys
        self.states: list[tuple[float, bytes]] = []
        self.frames: list[bytes] = []
        self.live: set[int] = set()
        self.reference_pose_key = keys.pose(reference_robot)
        self._lock = threading.Lock()

    def on_state(self, sample: zenoh.Sample) -> None:
        self.states.append((time.time(), sample.payload.to_bytes()))

    def on_pose(self, sample: zenoh.Sample) -> None:
        self.frames.append(sample.payload.to_bytes())

    def on_alive(self, sample: zenoh.Sample) -> None:
        found = self.keys.topic_of(str(sample.key_expr))
        if found is None or found[1] is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.live.add(found[1])
            else:
                self.live.discard(found[1])

    def live_count(self, ids: set[int]) -> int:
        with self._lock:
            return len(self.live & ids)


def run_config(mode: str, peers: int, port: int, options: ScaleOptions, log_root: Path) -> ScaleResult:
    """Start the router (router mode), the world and `peers` peers; measure; stop them all."""
    result = ScaleResult(mode, peers)
    name = f"{mode}{peers}"
    log_dir = log_root / name
    log_dir.mkdir(parents=True, exist_ok=True)
    scenario_path = write_scenario(log_dir / "scenario.toml", peers, options.formation, options.spacing_m)
    scenario = load_scenario(scenario_path)
    swarm = f"benchscale{os.getpid()}{name}"
    keys = Keys(swarm)
    ids = set(scenario.robot_ids)
    collector = _Collector(keys, min(ids))
    seed, router_ep = local_endpoint(port), local_endpoint(port + 2)
    if mode == "mesh":
        net = ["--connect", seed]
        session_opts = NetOptions("peer", listen=(seed,))
    else:
        net = ["--mode", "client", "--connect", router_ep]
        session_opts = NetOptions("client", connect=(router_ep,))
    with Children(log_dir) as children:
        if mode == "router":
            children.spawn("router", ["router", "--listen", router_ep])
            _wait_for_log(children, "router", "listening", 15.0)
        with Program(session_opts, signals=False) as program:
            mission_box: list[MissionMsg] = []

            def serve_mission(query: zenoh.Query) -> None:
                if mission_box:
                    query.reply(keys.mission, mission_box[0].encode())

            s = program.session
            program.declare(s.declare_subscriber(keys.all_robots("state"), collector.on_state))
            program.declare(s.declare_subscriber(collector.reference_pose_key, collector.on_pose))
            program.declare(
                s.liveliness().declare_subscriber(keys.all_alive, collector.on_alive, history=True)
            )
            program.declare(s.declare_queryable(keys.mission, serve_mission))
            _spawn_swarm(children, mode, sorted(ids), str(scenario_path), swarm, net, port, options)
            _wait_alive(children, collector, ids, 20.0 + options.startup_s_per_peer * peers)
            now = time.time()
            mission_box.append(MissionMsg.of(replace(scenario.mission, seq=1, start_time_s=now), now))
            s.put(keys.mission, mission_box[0].encode())
            _watch(children, options.warmup_s)
            cpu = CpuWindow(_pids(children, mode, sorted(ids)), threads=options.threads)
            cpu.start()
            t_start = time.time()
            _watch(children, options.seconds)
            t_end = time.time()
            cpu.stop()
            time.sleep(0.3)  # the states of the window's last frames
    _analyse(result, collector, ids, cpu, t_start, t_end)
    return result


def _spawn_swarm(
    children: Children,
    mode: str,
    ids: list[int],
    scenario_path: str,
    swarm: str,
    net: list[str],
    port: int,
    options: ScaleOptions,
) -> None:
    """The world (at a higher priority: it is the camera) and one peer per robot."""
    world_net = [*net, "--listen", local_endpoint(port + 1)] if mode == "mesh" else net
    children.spawn("world", ["world", scenario_path, "--swarm", swarm, *world_net], nice=options.world_nice)
    for i, rid in enumerate(ids):
        listen = ["--listen", local_endpoint(port + 3 + i)] if mode == "mesh" else []
        peer = [
            "peer",
            "--id",
            str(rid),
            "--swarm",
            swarm,
            "--scenario",
            scenario_path,
            "--motors",
            "virtual",
        ]
        children.spawn(f"peer {rid}", [*peer, *net, *listen])


def _pids(children: Children, mode: str, ids: list[int]) -> dict[str, int]:
    pids = {f"peer {rid}": children.pid(f"peer {rid}") for rid in ids}
    pids["world"] = children.pid("world")
    if mode == "router":
        pids["router"] = children.pid("router")
    pids["bench"] = os.getpid()
    return pids


def _wait_for_log(children: Children, name: str, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        children.check()
        try:
            if text in children.log_path(name).read_text(encoding="utf-8", errors="replace"):
                return
        except OSError:
            pass
        time.sleep(0.05)
    raise BenchError(f"{name} did not say {text!r} within {timeout_s:.0f} s; see {children.log_path(name)}")


def _wait_alive(children: Children, collector: _Collector, ids: set[int], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        children.check()
        if collector.live_count(ids) == len(ids):
            return
        time.sleep(0.1)
    raise BenchError(
        f"only {collector.live_count(ids)} of {len(ids)} peers came up within {timeout_s:.0f} s; "
        f"logs in {children.log_dir}"
    )


def _watch(children: Children, seconds: float) -> None:
    """Sleep `seconds`, checking twice a second that no child has died."""
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        time.sleep(min(0.5, left))
        children.check()


def _analyse(
    result: ScaleResult, collector: _Collector, ids: set[int], cpu: CpuWindow, t_start: float, t_end: float
) -> None:
    result.window_s = t_end - t_start
    result.machine_percent = cpu.machine_percent
    result.peer_cpu = [cpu.percent[f"peer {rid}"] for rid in sorted(ids)]
    result.other_cpu = {k: v for k, v in cpu.percent.items() if not k.startswith("peer ")}
    kinds: dict[str, float] = {}
    for name, split in cpu.thread_percent.items():
        if name.startswith("peer "):
            for kind, pct in split.items():
                kinds[kind] = kinds.get(kind, 0.0) + pct / len(ids)
    result.thread_cpu = kinds
    poses = [_decode_as(payload, "pose", PoseMsg) for payload in collector.frames]
    frame_times = {pose.t for pose in poses if pose is not None and t_start <= pose.t < t_end}
    result.frames = len(frame_times)
    _analyse_states(result, collector, ids, frame_times, t_start, t_end)


def _decode_as(payload: bytes, topic: str, kind: type[_M]) -> _M | None:
    """The message of `payload` if it decodes as `kind`, else None."""
    try:
        message = decode(topic, payload)
    except ProtocolError:
        return None
    return message if isinstance(message, kind) else None


def _analyse_states(
    result: ScaleResult,
    collector: _Collector,
    ids: set[int],
    frame_times: set[float],
    t_start: float,
    t_end: float,
) -> None:
    """Delivery, latency, stops and the health counters, from the states of the window's frames."""
    answered: dict[int, set[float]] = {rid: set() for rid in ids}
    first: dict[int, dict[str, int]] = {}
    last: dict[int, dict[str, int]] = {}
    pose_hz: dict[int, list[float]] = {rid: [] for rid in ids}
    window_states = stopped = 0
    reasons: dict[str, int] = {}
    for rx, payload in collector.states:
        state = _decode_as(payload, "state", StateMsg)
        if state is None or state.id not in answered or not t_start <= state.pose_t < t_end:
            continue
        window_states += 1
        if state.mode == "stopped":
            stopped += 1
            reason = state.reason.split(" (")[0]
            reasons[reason] = reasons.get(reason, 0) + 1
        first.setdefault(state.id, state.health)
        last[state.id] = state.health
        pose_hz[state.id].append(state.health["pose_hz"])
        if state.pose_t in frame_times and state.pose_t not in answered[state.id]:
            answered[state.id].add(state.pose_t)
            result.latencies_ms.append(1e3 * (rx - state.pose_t))
    result.delivered = {rid: len(times) for rid, times in answered.items()}
    for key in ("overruns", "rejected", "errors"):
        setattr(result, key, sum(last[rid][key] - first[rid][key] for rid in last))
    result.stopped_fraction = stopped / window_states if window_states else 0.0
    result.stop_reasons = reasons
    result.pose_hz_min = min((percentile(v, 50) for v in pose_hz.values() if v), default=0.0)


# ---------------------------------------------------------------------------------------------------
# Report


HEADER = (
    f"{'peers':>5} {'mode':>6} {'CPU/peer %':>11} {'max %':>6} {'total %':>8} {'machine':>8} "
    f"{'world %':>8} {'router %':>8} {'fps':>5} {'deliv %':>8} {'missed':>7} {'overrun':>7} "
    f"{'p50 ms':>7} {'p99 ms':>7}  verdict"
)


def row(r: ScaleResult) -> str:
    if r.failure:
        return f"{r.peers:5d} {r.mode:>6}  did not run: {r.failure}"
    verdict = "ok" if r.ok else "FAIL"
    if r.is_target:
        verdict += " (target)"
    router = r.other_cpu.get("router")
    return (
        f"{r.peers:5d} {r.mode:>6} {r.cpu_mean:11.1f} {r.cpu_max:6.1f} {r.total_cpu:8.0f} "
        f"{r.machine_percent:7.0f}% {r.other_cpu.get('world', 0.0):8.1f} "
        f"{'-' if router is None else f'{router:.1f}':>8} {r.world_fps:5.1f} {r.delivery_percent:8.2f} "
        f"{r.missed:7d} {r.overruns:7d} {percentile(r.latencies_ms, 50):7.1f} "
        f"{percentile(r.latencies_ms, 99):7.1f}  {verdict}"
    )


def details(r: ScaleResult) -> str:
    """The second line of a configuration: where a peer's CPU goes, and what the robots were doing."""
    if r.failure:
        return ""
    split = ", ".join(
        f"{kind} {pct:.1f}" for kind, pct in sorted(r.thread_cpu.items(), key=lambda kv: -kv[1])
    )
    parts = [f"      per peer: {split or 'n/a'} (% of a core by thread)"]
    parts.append(f"bench {r.other_cpu.get('bench', 0.0):.1f} %")
    parts.append(f"pose Hz at peers >= {r.pose_hz_min:.0f}")
    if r.stopped_fraction:
        why = ", ".join(f"{k} {v}" for k, v in sorted(r.stop_reasons.items(), key=lambda kv: -kv[1]))
        parts.append(f"stopped {100 * r.stopped_fraction:.1f} % of steps ({why})")
    if r.rejected or r.errors:
        parts.append(f"rejected {r.rejected}, errors {r.errors}")
    return "; ".join(parts)


def diagnosis(r: ScaleResult) -> str:
    """One line on what limits a configuration that missed its targets (or is close to)."""
    if r.failure or (r.ok and r.machine_percent < 80 and r.cpu_mean <= TARGET_CPU_PER_PEER):
        return ""
    causes = []
    if r.machine_percent >= 90:
        causes.append(f"the machine is CPU-bound ({r.machine_percent:.0f} % of {CORES} cores busy)")
    if r.cpu_mean > TARGET_CPU_PER_PEER:
        top = max(r.thread_cpu.items(), key=lambda kv: kv[1], default=("?", 0.0))
        verb = "got (less than it needs: the machine is full)" if r.machine_percent >= 90 else "needs"
        causes.append(
            f"a peer {verb} {r.cpu_mean:.1f} % of a core (budget {TARGET_CPU_PER_PEER:.0f} %), most in its "
            f"{top[0]} threads ({top[1]:.1f} %)"
        )
    if r.world_fps < 29.5:
        causes.append(f"the world publishes only {r.world_fps:.1f} frames/s")
    if r.overruns:
        causes.append(f"{r.overruns} control steps overran their period")
    if r.missed and not causes:
        causes.append("frames are lost or folded although CPU is left: see the peers' logs")
    return f"      limit: {'; '.join(causes)}" if causes else ""


def build_parser() -> argparse.ArgumentParser:
    d = ScaleOptions()
    parser = argparse.ArgumentParser(
        prog="swarm bench scale", description="CPU, delivery and overruns of N live peers, mesh and router"
    )
    parser.add_argument("--mesh", type=int, nargs="*", default=list(d.mesh), help="peer-mesh sizes")
    parser.add_argument("--router", type=int, nargs="*", default=list(d.router), help="sizes behind a router")
    parser.add_argument("--seconds", type=float, default=d.seconds, help="measured s per size (%(default)s)")
    parser.add_argument("--warmup", type=float, default=d.warmup_s, help="s after the mission (%(default)s)")
    parser.add_argument(
        "--port",
        type=int,
        default=d.port,
        help=f"first loopback port; each size takes a block of {PORT_BLOCK} (default %(default)s)",
    )
    parser.add_argument("--formation", default=d.formation, help="built-in shape (default %(default)s)")
    parser.add_argument("--spacing", type=float, default=d.spacing_m, help="slot spacing, m (%(default)s)")
    parser.add_argument(
        "--world-nice",
        type=int,
        default=d.world_nice,
        help="nice value of the world process (default %(default)s): the stand-in camera, which on a site "
        "is another machine, must not be starved by the peers it serves (negative needs root)",
    )
    parser.add_argument("--log-dir", type=Path, help="child logs (default: a new temporary folder)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configs = [("mesh", n) for n in args.mesh] + [("router", n) for n in args.router]
    if not configs or any(n < 1 or n > PORT_BLOCK - 3 for _, n in configs) or args.seconds <= 0:
        print(f"swarm bench scale: sizes must be 1..{PORT_BLOCK - 3} and --seconds > 0", file=sys.stderr)
        return 2
    options = ScaleOptions(
        mesh=tuple(args.mesh),
        router=tuple(args.router),
        seconds=args.seconds,
        warmup_s=args.warmup,
        port=args.port,
        formation=args.formation,
        spacing_m=args.spacing,
        log_dir=args.log_dir,
        world_nice=args.world_nice,
    )
    log_root = options.log_dir or Path(tempfile.mkdtemp(prefix="swarm-bench-scale-"))
    try:
        check_port_block(options.port, PORT_BLOCK * len(configs))
        log_root.mkdir(parents=True, exist_ok=True)
        write_scenario(log_root / "check.toml", 3, options.formation, options.spacing_m)
    except (ChildError, ConfigError, OSError) as exc:
        print(f"swarm bench scale: {exc}", file=sys.stderr)
        return 2
    print(
        f"scale: live peers at 30 Hz ({options.formation}, {options.spacing_m:g} m apart, --motors virtual), "
        f"{options.warmup_s:g} s warm-up + {options.seconds:g} s measured per size, {CORES} cores, "
        f"logs in {log_root}/"
    )
    print(
        "  CPU in % of one core; machine = busy share of all cores (anything running); fps = world frames/s"
    )
    print(HEADER, flush=True)
    results = []
    with Program(interrupt=True):
        for index, (mode, peers) in enumerate(configs):
            try:
                result = run_config(mode, peers, options.port + PORT_BLOCK * index, options, log_root)
            except (ChildError, NetError, ConfigError) as exc:
                result = ScaleResult(mode, peers, failure=str(exc).splitlines()[0])
                print(f"      {exc}", file=sys.stderr)
            except KeyboardInterrupt:
                print("swarm bench scale: interrupted; every child is stopped", file=sys.stderr)
                return 130
            results.append(result)
            print(row(result), flush=True)
            for line in (details(result), diagnosis(result)):
                if line:
                    print(line, flush=True)
    targets = [r for r in results if r.is_target]
    passed = all(r.ok for r in targets)
    print(
        f"targets: 20 peers in a mesh and 50 behind the router with 100 % delivery and no overruns "
        f"(< {TARGET_CPU_PER_PEER:.0f} % of a core per peer): "
        + (("PASS" if passed else "FAIL") if targets else "not run (add --mesh 20 --router 50)")
    )
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
