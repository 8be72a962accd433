"""`swarm launch` end to end: the paper's swarm obstacle case, live, with camera noise (issue 3's live
acceptance), judged from its own recording by the same report code as `swarm sim`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import simulated
from rig import ROOT

from runtime.files import load_scenario
from shared.agent import REFERENCE_CATCHUP_S
from shared.record import MODES
from tools.recording import read_recording, record_from_recording


@pytest.mark.xdist_group("heavy")  # (not beside the stress run: a live camera needs its core)
@pytest.mark.parametrize("secure", [False, True], ids=["open", "secure"])
def test_live_swarm_obstacle_with_noise_meets_the_acceptance(
    tmp_path: Path, port_block: int, secure: bool
) -> None:
    """The demo's acceptance, on the open swarm and on the secured one (mutual TLS and access control
    on every link, keys made for the run)."""
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "launch",
            "swarm_obstacle_noisy",
            "--port",
            str(port_block),
            "--swarm",
            "accept",
            "--out",
            str(out),
            *(["--secure"] if secure else []),
        ],
        capture_output=True,
        text=True,
        timeout=170,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert f"{'tls' if secure else 'tcp'}/127.0.0.1:{port_block}" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    print(json.dumps(metrics, indent=1))
    assert metrics["robots"] == 3
    assert metrics["collisions"] == 0
    assert metrics["min_safety_clearance_m"] >= 0.0
    assert metrics["reached_goal"] and metrics["goal_error_m"] <= 0.01
    assert metrics["formation_rms_error_m"] <= 0.005
    # The leader's reference keeps to the clock, frames dropped or not, and the run's time starts with
    # the mission: the live run takes as long as the lockstep one, but for the time the reference waited
    # for a leader that had no fresh pose (a camera starved on a loaded machine delivers its poses over
    # the pose timeout late, and the watchdog stops the robot; a reference that kept to the frames instead
    # would lose time on every dropped frame).
    lockstep = simulated("swarm_obstacle_noisy")[1]["time_to_goal_s"]
    waited = reference_waits(out / "recording.mcap", leader=1)
    took = (metrics["time_to_goal_s"], lockstep, waited)
    assert abs(metrics["time_to_goal_s"] - lockstep - waited) < 1.0, took
    # The camera found every robot in (nearly) every frame it published, the formation's closest
    # approach (0.17 m) included.
    frames, seen = 0, Counter()
    for sample in read_recording(out / "recording.mcap"):
        if sample.key.endswith("/frame"):
            frames += 1
        elif sample.key.endswith("/pose"):
            seen[sample.message.id] += 1
    assert frames > 500 and all(seen[rid] >= 0.99 * frames for rid in (1, 2, 3)), (frames, seen)
    assert (out / "report.png").stat().st_size > 10_000
    assert (out / "recording.mcap").stat().st_size > 10_000
    assert "goal reached" in proc.stdout


def reference_waits(recording: Path, leader: int) -> float:
    """Seconds the leader's goal reference stood still: it catches up on the periods between two control
    steps up to `REFERENCE_CATCHUP_S` and waits out a longer gap (the watchdog stopped the robot, or
    the peer stalled), all but the one period it then steps."""
    steps = sorted(
        s.message.pose_t
        for s in read_recording(recording)
        if s.key.endswith(f"/{leader}/state")
        and s.message.mission_seq >= 0
        and not s.message.reason.startswith("own pose stale")
    )
    period = load_scenario("swarm_obstacle_noisy").agent.control_period_s
    gaps = np.diff(steps) - period
    return float(gaps[gaps > REFERENCE_CATCHUP_S].sum())


SESSION = """
name = "live_session"
[sim]
duration_s = 14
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
goal = [2.6, 1.0]
[[events]]
t_s = 2.0
kind = "formation"
formation = "line"
[[events]]
t_s = 4.0
kind = "estop"
[[events]]
t_s = 5.0
kind = "release"
[[events]]
t_s = 6.0
kind = "obstacle_add"
x = 2.0
y = 2.0
radius_m = 0.1
safety_radius_m = 0.2
[[events]]
t_s = 7.0
kind = "kill"
robot = 3
for_s = 2.0
[[events]]
t_s = 10.0
kind = "freeze"
robot = 2
for_s = 1.5
"""


def test_swarm_launch_plays_the_operator_session_of_the_file(tmp_path: Path, port_block: int) -> None:
    scenario_file = tmp_path / "session.toml"
    scenario_file.write_text(SESSION, encoding="utf-8")
    out = tmp_path / "run"
    argv = ["launch", str(scenario_file), "--camera", "truth", "--port", str(port_block), "--swarm", "lv"]
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", *argv, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    for what in (
        "formation line",
        "estop",
        "release",
        "add obstacle",
        "kill robot 3 for 2 s",
        "end of freeze",
    ):
        assert what in proc.stdout, what
    # The recording saw the missions, the estop and the world's new obstacle when they were due.
    record = record_from_recording(out / "recording.mcap")
    got = [(e.kind, e.t_s) for e in record.events]
    assert [kind for kind, _ in got] == ["formation", "estop", "release", "obstacle_add"], got
    for (_, t), want in zip(got, (2.0, 4.0, 5.0, 6.0), strict=True):
        assert want - 0.05 <= t <= want + 0.3, got
    # The killed peer published nothing until it was started again, the frozen one nothing while frozen.
    first = next(s.log_time_ns for s in read_recording(out / "recording.mcap") if s.key.endswith("/mission"))
    states: dict[int, list[float]] = {2: [], 3: []}
    for sample in read_recording(out / "recording.mcap"):
        if sample.key.endswith("/state") and sample.message.id in states:
            states[sample.message.id].append((sample.log_time_ns - first) * 1e-9)
    assert not [t for t in states[3] if 7.1 < t < 8.9] and [t for t in states[3] if t > 10.0]
    assert not [t for t in states[2] if 10.1 < t < 11.4] and [t for t in states[2] if t > 12.0]
    stopped = record.mode[(record.t > 4.2) & (record.t < 4.9)]
    assert stopped.size and (stopped == MODES.index("stopped")).all()
    again = load_scenario(out / "session.toml")  # swarm report's session of it runs in lockstep
    assert [e.kind for e in again.events] == ["formation", "estop", "release", "obstacle_add"]


FAILOVER = (ROOT / "configs/scenarios/swarm_obstacle_noisy.toml").read_text(encoding="utf-8").replace(
    "duration_s = 60", "duration_s = 75"
) + (
    # The leader's program dies mid-run and comes back 4 s later; then robot 2, one of robot 3's two
    # formation parents (robot 3 keeps l-l to robots 1 and 2), freezes for 1.5 s.
    "\n[[events]]\nt_s = 8.0\nkind = 'kill'\nrobot = 1\nfor_s = 4.0\n"
    "\n[[events]]\nt_s = 22.0\nkind = 'freeze'\nrobot = 2\nfor_s = 1.5\n"
)


def _launch(argv: list[str], out: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", "launch", *argv, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )


@pytest.mark.xdist_group("heavy")  # (not beside the stress run: a live camera needs its core)
def test_live_leader_killed_and_back_and_a_frozen_parent_keep_the_bodies_apart(
    tmp_path: Path, port_block: int
) -> None:
    scenario_file = tmp_path / "failover.toml"
    scenario_file.write_text(FAILOVER, encoding="utf-8")
    out = tmp_path / "run"
    argv = [str(scenario_file), "--camera", "truth", "--port", str(port_block), "--swarm", "failover"]
    proc = _launch(argv, out, 150)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "kill robot 1 for 4 s" in proc.stdout and "end of freeze" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    print(json.dumps(metrics, indent=1))
    assert metrics["collisions"] == 0 and metrics["min_inter_robot_distance_m"] >= 0.16
    assert metrics["min_safety_clearance_m"] >= 0.0 and metrics["max_arena_exit_m"] == 0.0
    assert metrics["reached_goal"] and metrics["goal_error_m"] <= 0.01
    # Robot 2 led while robot 1 was dead, and robot 1 led again once it was back.
    record = record_from_recording(out / "recording.mcap")
    lead = {rid: record.t[record.slot[:, record.robot_ids.index(rid)] == 0] for rid in (1, 2)}
    assert ((lead[2] > 8.0) & (lead[2] < 12.5)).any() and (lead[1] > 13.0).any()


@pytest.mark.xdist_group("heavy")  # (not beside the stress run: a live camera needs its core)
def test_live_formation_switches_through_the_catalogue_with_the_camera(
    tmp_path: Path, port_block: int
) -> None:
    out = tmp_path / "run"
    argv = ["formation_switches", "--port", str(port_block), "--swarm", "switches", "--duration", "85"]
    proc = _launch(argv, out, 200)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    print(json.dumps(metrics, indent=1))
    assert metrics["collisions"] == 0 and metrics["min_inter_robot_distance_m"] >= 0.16
    assert metrics["max_arena_exit_m"] == 0.0  # (no obstacles: no safety circle to keep out of)
    details = json.loads((out / "details.json").read_text())
    switched = [p for p in details["phases"] if p["events"]]
    assert len(switched) == 7, details["phases"]
    formed = [(p["events"], p["time_to_form_s"], p["max_formation_error_m"]) for p in switched]
    print(formed)
    assert all(t is not None and t <= 10.0 for _, t, _ in formed), formed
    # (the bound leaves room for the suite's other worker on the second core)
    assert metrics["formation_rms_error_m"] <= 0.01 and all(e < 0.05 for _, _, e in formed), formed


def _children_of(pid: int) -> dict[int, str]:
    """The processes whose parent is `pid`, with their command lines (from /proc)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found[int(entry.name)] = cmdline
    return found


@pytest.mark.parametrize("on_crash", ["stop", "continue"])
def test_a_crashed_peer_is_reported_and_the_launch_exits_1(
    tmp_path: Path, port_block: int, on_crash: str
) -> None:
    """kill -9 of one peer (by the test, not the session): the launcher says so with the end of its
    log; "stop" estops the swarm and ends the run, "continue" flies the mission without it; both write
    the report and exit 1."""
    from rig import short_scenario_file

    scenario = short_scenario_file(tmp_path, duration_s=40.0)
    out = tmp_path / "run"
    argv = [
        str(scenario),
        "--camera",
        "truth",
        "--port",
        str(port_block),
        "--on-crash",
        on_crash,
        "--out",
        str(out),
    ]
    launcher = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "launch", *argv],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )  # fmt: skip
    try:
        assert launcher.stdout is not None
        for line in launcher.stdout:  # until the mission is out
            if "mission published" in line:
                break
        victim = next(pid for pid, cmd in _children_of(launcher.pid).items() if "peer --id 3" in cmd)
        os.kill(victim, 9)
        stdout, stderr = launcher.communicate(timeout=90)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    assert launcher.returncode == 1, stdout[-2000:] + stderr[-2000:]
    then = "estop sent, stopping the run" if on_crash == "stop" else "the swarm goes on without it"
    assert f"peer 3 crashed (signal SIGKILL); {then}" in stdout, stdout
    assert "swarm: crashed during the run: peer 3 (-9)" in stderr
    metrics = json.loads((out / "metrics.json").read_text())
    estops = [s.message for s in read_recording(out / "recording.mcap") if s.key.endswith("/estop")]
    if on_crash == "stop":
        assert [e.source for e in estops] == ["launcher"] and estops[0].active
        assert metrics["reached_goal"] is False
    else:
        assert not estops and metrics["reached_goal"] is True
