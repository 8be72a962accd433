"""The swarm command as a user runs it: a real process writing a real run folder."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

from shared.metrics import METRIC_KEYS

ROOT = Path(__file__).resolve().parents[1]


def swarm(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def test_sim_writes_metrics_trajectory_and_report(tmp_path):
    out = tmp_path / "run"
    result = swarm("sim", "obstacle_single", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "goal reached" in result.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert tuple(metrics) == METRIC_KEYS
    assert metrics["reached_goal"] is True
    with (out / "trajectory.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["t", "id", "x", "y", "theta", "v", "omega", "mode"]
    assert len(rows) == 1801
    assert {row["mode"] for row in rows} >= {"avoid", "arrived"}
    assert (out / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sim_seed_changes_a_noisy_run(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert swarm("sim", "swarm_obstacle_noisy", "--seed", "1", "--no-report", "--out", str(a)).returncode == 0
    assert swarm("sim", "swarm_obstacle_noisy", "--seed", "2", "--no-report", "--out", str(b)).returncode == 0
    assert (a / "trajectory.csv").read_text() != (b / "trajectory.csv").read_text()


def test_bench_sim_prints_the_real_time_factor():
    result = swarm("bench", "sim", "--robots", "3", "--seconds", "2")
    assert result.returncode == 0, result.stderr
    rows = [line.split() for line in result.stdout.splitlines() if line.strip().startswith("3 ")]
    assert {row[1] for row in rows} == {"ekf", "none"}
    assert all(float(row[4]) > 1.0 for row in rows)


def test_scenarios_lists_the_bundled_files():
    result = swarm("scenarios")
    assert result.returncode == 0
    for name in ("track_single", "swarm_obstacle", "n10_wedge", "exp_obstacle_paper"):
        assert name in result.stdout
