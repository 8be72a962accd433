"""`swarm launch` end to end: the paper's swarm obstacle case, live, with camera noise (issue 3's live
acceptance), judged from its own recording by the same report code as `swarm sim`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

from conftest import simulated
from rig import ROOT

from tools.recording import read_recording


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
    # The leader's reference keeps to the clock, frames dropped or not, and the run's time starts with
    # the mission: the live run takes as long as the lockstep one.
    lockstep = simulated("swarm_obstacle_noisy")[1]["time_to_goal_s"]
    assert abs(metrics["time_to_goal_s"] - lockstep) < 1.0, (metrics["time_to_goal_s"], lockstep)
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
