"""A live swarm for tests: real processes (world, peers) on a loopback Zenoh mesh, started and stopped by
PID, and an observer session that records every state and wheels message with its arrival time."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import zenoh

from runtime.net import NetError, NetOptions, local_endpoint, open_session
from shared.config import Scenario
from shared.protocol import EstopMsg, Keys, MissionMsg, ProtocolError, StateMsg, TruthMsg, WheelsMsg, decode

ROOT = Path(__file__).resolve().parents[1]

SHORT = """
name = "short"
description = "three robots in a triangle drive 1.2 m to a goal on an empty floor"
[sim]
duration_s = {duration_s}
[[robots]]
id = 1
x = 1.0
y = 1.0
theta_deg = 0
[[robots]]
id = 2
[[robots]]
id = 3
[formation]
shape = "triangle"
spacing_m = 0.3
start_in_formation = true
[mission]
goal = [2.2, 1.0]
cruise_speed_mps = 0.1
"""


def short_scenario_file(folder: Path, extra: str = "", duration_s: float = 40.0) -> Path:
    """The short triangle scenario the runtime and fault tests share, with `extra` TOML appended."""
    path = folder / "short.toml"
    path.write_text(SHORT.format(duration_s=duration_s) + extra, encoding="utf-8")
    return path


@dataclass(frozen=True, slots=True)
class Seen:
    rx: float  # monotonic arrival time
    msg: object


class Rig:
    def __init__(
        self,
        tmp_path: Path,
        port: int,
        scenario: Scenario,
        scenario_path: str,
        swarm: str = "t",
        router: bool = False,
    ) -> None:
        self.tmp = tmp_path
        self.port = port
        self.scenario = scenario
        self.scenario_path = scenario_path
        self.keys = Keys(swarm)
        self.seed = local_endpoint(port)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.lock = threading.Lock()
        self.states: list[Seen] = []
        self.wheels: list[Seen] = []
        self.truth: list[Seen] = []
        self.alive_events: list[tuple[float, str, int]] = []
        self.router = router
        if router:  # everything, this observer too, is a client of one `swarm router` process
            self.spawn("router", ["router", "--listen", self.seed])
            self.session = self._open_client()
        else:
            self.session = open_session(NetOptions("peer", listen=(self.seed,)))
        k = self.keys
        self._subs = [
            self.session.declare_subscriber(k.all_robots("state"), self._collect("state", self.states)),
            self.session.declare_subscriber(k.all_robots("wheels"), self._collect("wheels", self.wheels)),
            self.session.declare_subscriber(k.all_robots("truth"), self._collect("truth", self.truth)),
            self.session.liveliness().declare_subscriber(k.all_alive, self._on_alive, history=True),
        ]

    def _open_client(self) -> zenoh.Session:
        deadline = time.monotonic() + 10.0
        while True:
            try:
                return open_session(NetOptions("client", connect=(self.seed,)))
            except NetError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def _net(self, offset: int) -> list[str]:
        if self.router:
            return ["--mode", "client", "--connect", self.seed]
        return ["--listen", local_endpoint(self.port + offset), "--connect", self.seed]

    def _collect(self, topic: str, into: list[Seen]) -> Callable[[zenoh.Sample], None]:
        def callback(sample: zenoh.Sample) -> None:
            try:
                msg = decode(topic, sample.payload.to_bytes())
            except ProtocolError:
                return
            with self.lock:
                into.append(Seen(time.monotonic(), msg))

        return callback

    def _on_alive(self, sample: zenoh.Sample) -> None:
        rid = int(str(sample.key_expr).rsplit("/", 1)[1])
        kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
        with self.lock:
            self.alive_events.append((time.monotonic(), kind, rid))

    # processes -------------------------------------------------------------------------------------

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        log = (self.tmp / f"{name.replace(' ', '_')}.log").open("wb")
        proc = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", *argv],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=ROOT,
        )
        log.close()
        self.procs[name] = proc
        return proc

    def start_world(self, camera: str = "truth") -> None:
        """`swarm world`; with `camera` "none" it leaves the poses to a camera (`start_camera`)."""
        argv = ["world", self.scenario_path, "--swarm", self.keys.swarm, "--camera", camera, *self._net(1)]
        self.spawn("world", argv)

    def start_camera(self, image_hz: float = 0.0) -> None:
        """`swarm camera --source render` over the scenario's arena, as `swarm launch` starts it."""
        from tools.launch import scenario_camera

        calib = scenario_camera(self.scenario, self.tmp)
        argv = ["camera", "--source", "render", "--calib", str(calib), "--obstacles", "off"]
        self.spawn("camera", [*argv, "--image-hz", str(image_hz), "--swarm", self.keys.swarm, *self._net(15)])

    def start_peer(self, rid: int, *extra: str, via: int | None = None) -> subprocess.Popen[bytes]:
        """Robot `rid`'s peer; with `via`, a client of the router through 127.0.0.1:`via` (a relay)."""
        net = self._net(1 + rid)
        if via is not None:
            assert self.router, "a relayed peer is a client of the rig's router"
            net = ["--mode", "client", "--connect", local_endpoint(via)]
        return self.spawn(
            f"peer {rid}",
            [
                "peer",
                "--id",
                str(rid),
                "--swarm",
                self.keys.swarm,
                "--scenario",
                self.scenario_path,
                *net,
                *extra,
            ],
        )

    def start_all(self) -> None:
        self.start_world()
        for rid in self.scenario.robot_ids:
            self.start_peer(rid)
        self.wait_for(lambda: set(self.scenario.robot_ids) <= self.live(), 20.0, "every peer's token")

    def signal(self, name: str, sig: int) -> None:
        self.procs[name].send_signal(sig)

    def close(self) -> dict[str, int | None]:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)  # a SIGSTOPped peer cannot handle SIGTERM
                proc.send_signal(signal.SIGTERM)
        codes: dict[str, int | None] = {}
        for name, proc in self.procs.items():
            try:
                codes[name] = proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = proc.wait()
        for sub in self._subs:
            sub.undeclare()
        self.session.close()
        return codes

    def log(self, name: str) -> str:
        return (self.tmp / f"{name.replace(' ', '_')}.log").read_text(errors="replace")

    # swarm -----------------------------------------------------------------------------------------

    def publish_mission(self, seq: int = 1, **changes: object) -> MissionMsg:
        now = time.time()
        mission = replace(self.scenario.mission, seq=seq, start_time_s=now, **changes)
        msg = MissionMsg.of(mission, now)
        self.session.put(self.keys.mission, msg.encode())
        return msg

    def estop(self, active: bool) -> None:
        self.session.put(self.keys.estop, EstopMsg(time.time(), active, "test").encode())

    def live(self) -> set[int]:
        with self.lock:
            events = list(self.alive_events)
        alive: set[int] = set()
        for _, kind, rid in events:
            (alive.add if kind == "put" else alive.discard)(rid)
        return alive

    def latest_states(self) -> dict[int, StateMsg]:
        with self.lock:
            out: dict[int, StateMsg] = {}
            for seen in self.states:
                out[seen.msg.id] = seen.msg
            return out

    def latest_truth(self) -> dict[int, TruthMsg]:
        with self.lock:
            return {s.msg.id: s.msg for s in self.truth}

    def last_wheels(self, rid: int) -> WheelsMsg | None:
        with self.lock:
            found = [s.msg for s in self.wheels if s.msg.id == rid]
        return found[-1] if found else None

    def driving(self, ids: tuple[int, ...]) -> bool:
        """Every one of `ids` has sent a wheels message with a wheel turning."""
        for rid in ids:
            w = self.last_wheels(rid)
            if w is None or abs(w.left) + abs(w.right) <= 0.01:
                return False
        return True

    def wait_driving(self, ids: tuple[int, ...], timeout_s: float = 10.0, what: str = "driving") -> float:
        return self.wait_for(lambda: self.driving(ids), timeout_s, f"robots {ids} {what}")

    def wait_for(self, condition: Callable[[], bool], timeout_s: float, what: str) -> float:
        """Poll until `condition()`; returns the monotonic time it became true, or fails naming `what`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                return time.monotonic()
            for name, proc in self.procs.items():
                if proc.poll() is not None and name in self.expected_running:
                    raise AssertionError(
                        f"{name} exited ({proc.returncode}) waiting for {what}:\n{self.log(name)[-2000:]}"
                    )
            time.sleep(0.02)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")

    @property
    def expected_running(self) -> set[str]:
        return {name for name in self.procs if not name.startswith("dead ")}

    def forget(self, name: str) -> None:
        """A process the test ends on purpose is no longer expected to run."""
        self.procs[f"dead {name}"] = self.procs.pop(name)

    def min_truth_gap(self, since: float = 0.0) -> float:
        """Closest approach of two robot centres over the truth received after monotonic `since`."""
        with self.lock:
            frames: dict[float, dict[int, TruthMsg]] = {}
            for s in self.truth:
                if s.rx >= since:
                    frames.setdefault(s.msg.t, {})[s.msg.id] = s.msg
        best = math.inf
        for frame in frames.values():
            items = list(frame.values())
            for i, a in enumerate(items):
                for b in items[:i]:
                    best = min(best, math.hypot(a.x - b.x, a.y - b.y))
        return best
