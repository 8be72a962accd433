"""`swarm soak --minutes M`: a live swarm that keeps going, with an operator and faults at random.

Three robots fly laps of a circle while a seeded operator session switches formations, presses and
releases the estop, and freezes or kills peers now and then (`soak_scenario`).  The run is
`swarm launch` (every program its own process); the soak samples each process's memory as it runs,
and from the recording reports:

* deliveries: the states heard from each robot against one per frame while its program ran;
* overruns: control steps that took longer than a frame, per robot;
* stops: each time a robot's mode turned `stopped`, and whether an event explains it (the estop, or a
  robot killed or frozen, within the time it takes to come back); the rest are unexplained;
* lost missions: a mission some robot whose program ran never took within 3 s;
* memory: each process's resident size over time, and its growth after the first 30 s;
* the formation's link error per lap (RMS), leaving out the 10 s after each event.

It passes when no mission is lost, no stop is unexplained, no process died unplanned and no process
grew by more than 5 MB.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.args import port
from shared.metrics import link_errors, slot_columns
from shared.protocol import MissionMsg, StateMsg
from tools.procs import ROOT, child_env
from tools.recording import read_recording, record_from_recording

MEMORY_PERIOD_S = 5.0
WARM_UP_S = 30.0
MAX_GROWTH_MB = 5.0
MISSION_WITHIN_S = 3.0
SETTLE_AFTER_EVENT_S = 10.0
CIRCLE = (2.0, 2.0, 0.6)  # centre x, y and radius, m
SPEED_MPS = 0.06
FORMATIONS = ("triangle", "column", "wedge", "diamond", "paper_triangle")
"""The catalogue's formations that fit the circle: a line abreast puts a robot 0.2 m from the centre of a
0.6 m turn and one at 1.0 m, which cannot hold their slots."""
EARLY_S = 0.5
"""An event's effect may show this much before its time: the session is timed from the launcher's clock
when it sent the first mission, the judgement from the mission's log time a few ms later."""


@dataclass(frozen=True, slots=True)
class SoakEvent:
    t_s: float
    kind: str  # formation, estop, release, freeze, kill
    robot: int | None = None
    for_s: float | None = None
    formation: str | None = None

    def toml(self) -> str:
        lines = ["[[events]]", f"t_s = {self.t_s:.1f}", f'kind = "{self.kind}"']
        if self.robot is not None:
            lines += [f"robot = {self.robot}", f"for_s = {self.for_s}"]
        if self.formation is not None:
            lines.append(f'formation = "{self.formation}"')
        return "\n".join(lines)

    def explains(self) -> tuple[float, float] | None:
        """The time window (s, from the mission) in which a robot may stand stopped because of this (a
        frozen or killed robot's followers stop too)."""
        if self.kind == "estop":
            return self.t_s - EARLY_S, self.t_s + 3.0  # (its release comes 2 s later)
        if self.kind in ("freeze", "kill") and self.for_s is not None:  # the robot, and its followers
            return self.t_s - EARLY_S, self.t_s + self.for_s + 3.0
        return None


def soak_events(minutes: float, seed: int) -> list[SoakEvent]:
    """An operator session for `minutes`: one event every 25 s or so from 15 s, none in the last 15 s."""
    rng = random.Random(seed)
    events: list[SoakEvent] = []
    t, end = 15.0, minutes * 60.0 - 15.0
    while t < end:
        kind = rng.choice(("formation", "formation", "estop", "freeze", "kill"))
        if kind == "formation":
            events.append(SoakEvent(t, "formation", formation=rng.choice(FORMATIONS)))
        elif kind == "estop":
            events += [SoakEvent(t, "estop"), SoakEvent(t + 2.0, "release")]
        else:
            events.append(SoakEvent(t, kind, robot=rng.randint(1, 3), for_s=1.0 if kind == "freeze" else 3.0))
        t += rng.uniform(18.0, 32.0)
    return events


def soak_scenario(minutes: float, events: list[SoakEvent]) -> str:
    cx, cy, radius = CIRCLE
    head = f"""name = "soak"
description = "three robots fly laps of a circle under a random operator session (swarm soak)"
[sim]
duration_s = {minutes * 60.0 + 2.0:.1f}
[arena]
x = [0.0, 4.0]
y = [0.0, 4.0]
[[robots]]
id = 1
x = {cx + radius}
y = {cy}
theta_deg = 90
[[robots]]
id = 2
[[robots]]
id = 3
[formation]
shape = "triangle"
spacing_m = 0.3
start_in_formation = true
[mission.path]
kind = "circle"
cx = {cx}
cy = {cy}
radius_m = {radius}
speed_mps = {SPEED_MPS}
"""
    return head + "\n" + "\n\n".join(e.toml() for e in events) + "\n"


# ---------------------------------------------------------------------------------------------------
# Memory


def _children(pid: int) -> dict[int, str]:
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            args = [a.decode(errors="replace") for a in cmdline]
            name = args[3] if len(args) > 3 else "?"
            if name == "peer" and "--id" in args:
                name = f"peer {args[args.index('--id') + 1]}"
            found[int(entry.name)] = name
    return found


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _sample_memory(
    launcher: subprocess.Popen[bytes], started: float, into: dict[str, list[tuple[float, float]]]
) -> None:
    """Each process's resident size (MB), one series per process (a restarted peer is a new one)."""
    for pid, name in {launcher.pid: "launcher", **_children(launcher.pid)}.items():
        rss = _rss_mb(pid)
        if rss is not None:
            into.setdefault(f"{name} [{pid}]", []).append((time.monotonic() - started, rss))


# ---------------------------------------------------------------------------------------------------
# The run and its judgement


@dataclass(frozen=True, slots=True)
class SoakOptions:
    minutes: float = 2.0
    seed: int = 1
    out: Path = Path("runs/soak")
    port: int = 7600


def run_soak(options: SoakOptions) -> dict[str, Any]:
    options.out.mkdir(parents=True, exist_ok=True)
    events = soak_events(options.minutes, options.seed)
    scenario = options.out / "soak.toml"
    scenario.write_text(soak_scenario(options.minutes, events), encoding="utf-8")
    run = options.out / "run"
    argv = ["launch", str(scenario), "--camera", "truth", "--port", str(options.port), "--swarm", "soak"]
    argv += ["--out", str(run), "--no-report", "--on-crash", "continue"]
    memory: dict[str, list[tuple[float, float]]] = {}
    started = time.monotonic()
    with (options.out / "launch.log").open("w") as log:
        launcher = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", *argv],
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            env=child_env(),
        )
        try:
            while launcher.poll() is None:
                _sample_memory(launcher, started, memory)
                time.sleep(MEMORY_PERIOD_S)
        except KeyboardInterrupt:
            launcher.send_signal(2)
            launcher.wait()
            raise
    report = judge(run / "recording.mcap", events, memory, launcher.returncode)
    (options.out / "soak.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    return report


def _growth(samples: list[tuple[float, float]]) -> float | None:
    """Growth from WARM_UP_S into the process's life to its last sample (None: too short to say)."""
    after = [rss for t, rss in samples if t >= samples[0][0] + WARM_UP_S]
    return None if len(after) < 2 else after[-1] - after[0]


def _stops(states: dict[int, list[tuple[float, StateMsg]]], events: list[SoakEvent]) -> tuple[int, list[str]]:
    """(stops, the unexplained ones described): each turn of a robot's mode to `stopped`."""
    count, unexplained = 0, []
    windows = [w for e in events if (w := e.explains()) is not None]
    for rid, rows in states.items():
        was = None
        for t, state in rows:
            if state.mode == "stopped" and was not in (None, "stopped"):
                count += 1
                handover = "not heard yet" in state.reason or "not yet on mission" in state.reason
                if not handover and not any(a <= t <= b for a, b in windows):
                    unexplained.append(f"robot {rid} at {t:.1f} s: {state.reason}")
            was = state.mode
    return count, unexplained


def judge(
    recording: Path, events: list[SoakEvent], memory: dict[str, list[tuple[float, float]]], code: int | None
) -> dict[str, Any]:
    """The soak's figures from its recording and memory samples (see the module docstring)."""
    states: dict[int, list[tuple[float, StateMsg]]] = {}
    missions: list[tuple[float, int]] = []
    start: float | None = None
    for sample in read_recording(recording):
        at = sample.log_time_ns * 1e-9
        if isinstance(sample.message, MissionMsg):
            start = at if start is None else start
            missions.append((at, sample.message.seq))
        elif isinstance(sample.message, StateMsg) and start is not None:
            states.setdefault(sample.message.id, []).append((at - start, sample.message))
    assert start is not None, "the launcher published no mission"
    missions = [(t - start, seq) for t, seq in missions]
    end = max(rows[-1][0] for rows in states.values())
    lost = []
    for t, seq in missions:
        for rid, rows in states.items():
            down = any(
                e.kind == "kill"
                and e.robot == rid
                and e.t_s <= t + MISSION_WITHIN_S <= e.t_s + (e.for_s or 0) + 3.0
                for e in events
            )
            if (
                t + MISSION_WITHIN_S < end
                and not down
                and not any(t <= s <= t + MISSION_WITHIN_S and st.mission_seq == seq for s, st in rows)
            ):
                lost.append(f"robot {rid} did not take mission {seq} (sent at {t:.1f} s)")
    stops, unexplained = _stops(states, events)
    killed = {
        rid: sum(e.for_s or 0.0 for e in events if e.kind in ("kill", "freeze") and e.robot == rid)
        for rid in states
    }
    growth = {name: _growth(samples) for name, samples in memory.items()}
    return {
        "minutes": round(end / 60.0, 2),
        "launcher_exit": code,
        "events": len(events),
        "missions": len(missions),
        "deliveries": {
            rid: round(len(rows) / ((end - killed[rid]) * 30.0), 3) for rid, rows in sorted(states.items())
        },
        "overruns": {rid: rows[-1][1].health["overruns"] for rid, rows in sorted(states.items())},
        "stops": stops,
        "unexplained_stops": unexplained,
        "lost_missions": lost,
        "memory_mb": {name: [round(s[1], 1) for s in samples] for name, samples in memory.items()},
        "memory_growth_mb": {name: None if g is None else round(g, 2) for name, g in growth.items()},
        "formation_rms_mm_per_lap": _laps(recording, events),
        "passed": code == 0
        and not lost
        and not unexplained
        and all(g is None or g < MAX_GROWTH_MB for g in growth.values()),
    }


def _laps(recording: Path, events: list[SoakEvent]) -> list[float | None]:
    """RMS link error per lap (mm), leaving out SETTLE_AFTER_EVENT_S after each event."""
    record = record_from_recording(recording)
    lap_s = 2.0 * math.pi * CIRCLE[2] / SPEED_MPS
    laps: dict[int, list[float]] = {}
    for piece in record.segments():
        if not piece.links:
            continue
        distances, _ = link_errors(piece, slot_columns(piece))
        errors = np.stack(distances, axis=1)
        for k, t in enumerate(piece.t):
            if any(e.t_s <= t <= e.t_s + (e.for_s or 2.0) + SETTLE_AFTER_EVENT_S for e in events):
                continue
            row = errors[k][np.isfinite(errors[k])]
            laps.setdefault(int(t // lap_s), []).extend(float(v) for v in row)
    count = int(record.t[-1] // lap_s) + 1 if len(record.t) else 0
    return [
        round(1e3 * math.sqrt(sum(v * v for v in laps[n]) / len(laps[n])), 2) if laps.get(n) else None
        for n in range(count)
    ]


def add_soak_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=2.0, help="how long (default 2)")
    parser.add_argument("--seed", type=int, default=1, help="the operator session's seed")
    parser.add_argument(
        "--out", type=Path, default=Path("runs/soak"), help="folder for soak.json and the run"
    )
    parser.add_argument("--port", type=port, default=7600, help="first loopback port (N + 6)")


def main(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.minutes) and 0.5 <= args.minutes <= 24 * 60):
        print("swarm soak: error: --minutes: give 0.5 to 1440", file=sys.stderr)
        return 2
    report = run_soak(SoakOptions(args.minutes, args.seed, args.out, args.port))
    keys = ("minutes", "events", "missions", "deliveries", "overruns", "stops", "memory_growth_mb")
    for key in (*keys, "formation_rms_mm_per_lap"):
        print(f"  {key}: {report[key]}")
    for problem in (*report["lost_missions"], *report["unexplained_stops"]):
        print(f"  PROBLEM: {problem}")
    print(f"soak {'passed' if report['passed'] else 'FAILED'}: {args.out / 'soak.json'}")
    return 0 if report["passed"] else 1
