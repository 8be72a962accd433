"""`swarm soak` in its CI length (issue 16, item 6): two minutes of a live swarm flying laps under a seeded
operator session with faults (formation switches, an estop, frozen and killed peers).  The 30-minute
acceptance is `swarm soak --minutes 30`; its figures are in docs/PROTOCOL.md."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tools.soak import MAX_GROWTH_MB

ROOT = Path(__file__).resolve().parents[1]


def test_a_two_minute_soak_loses_no_mission_and_leaks_nothing(tmp_path: Path, port_block: int) -> None:
    out = tmp_path / "soak"
    argv = ["soak", "--minutes", "2", "--seed", "3", "--out", str(out), "--port", str(port_block)]
    result = subprocess.run(
        [sys.executable, "-m", "tools.cli", *argv], capture_output=True, text=True, timeout=400, cwd=ROOT
    )
    report = json.loads((out / "soak.json").read_text())
    print(result.stdout)
    assert result.returncode == 0 and report["passed"], result.stdout + result.stderr[-2000:]
    assert report["events"] >= 3 and report["missions"] >= 2
    assert report["lost_missions"] == [] and report["unexplained_stops"] == []
    assert all(share >= 0.95 for share in report["deliveries"].values()), report["deliveries"]
    assert all(g is None or g < MAX_GROWTH_MB for g in report["memory_growth_mb"].values())
    assert len(report["memory_growth_mb"]) >= 5  # the launcher, the world and three peers were sampled
    assert any(rms is not None for rms in report["formation_rms_mm_per_lap"])
