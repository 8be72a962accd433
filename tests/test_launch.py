"""`swarm launch` end to end: the paper's swarm obstacle case, live, with camera noise (issue 3's live
acceptance), judged from its own recording by the same report code as `swarm sim`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from conftest import simulated
from rig import ROOT


def test_live_swarm_obstacle_with_noise_meets_the_acceptance(tmp_path: Path, port_block: int) -> None:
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
        ],
        capture_output=True,
        text=True,
        timeout=170,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert f"tcp/127.0.0.1:{port_block}" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    print(json.dumps(metrics, indent=1))
    assert metrics["robots"] == 3
    assert metrics["collisions"] == 0
    assert metrics["min_safety_clearance_m"] >= 0.0
    assert metrics["reached_goal"] and metrics["goal_error_m"] <= 0.01
    assert metrics["formation_rms_error_m"] <= 0.005
    # One control step per camera frame: the leader's reference moves at the cruise speed, so the live
    # run takes as long as the lockstep one (a double-stepping peer would arrive far too early).
    lockstep = simulated("swarm_obstacle_noisy")[1]["time_to_goal_s"]
    assert abs(metrics["time_to_goal_s"] - lockstep) < 2.0, (metrics["time_to_goal_s"], lockstep)
    assert (out / "report.png").stat().st_size > 10_000
    assert (out / "recording.mcap").stat().st_size > 10_000
    assert "goal reached" in proc.stdout
