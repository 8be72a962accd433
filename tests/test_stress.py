"""`swarm stress`: random arenas and operator sessions in lockstep (issue 12's acceptance).  The suite
runs 200 sessions as a user would, in a real process on every core, and holds every one to the
promises: no collision, no body in a safety circle, no robot off the arena, every infeasible goal
refused or moved, no false `arrived` (at the goal, and facing its heading).  The judge is shown to
catch a swarm that breaks them."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest

from runtime.files import load_scenario
from tools.sim import Sim
from tools.stress import _arrivals, judge, session

ROOT = Path(__file__).resolve().parents[1]


def swarm(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.xdist_group("heavy")  # (it takes both cores: the live runs must not share them with it)
def test_two_hundred_random_operator_sessions_keep_every_promise(tmp_path: Path) -> None:
    out = tmp_path / "stress"
    result = swarm("stress", "--sessions", "200", "--seed", "1", "--workers", "2", "--out", str(out))
    summary = json.loads((out / "summary.json").read_text())
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert summary["sessions"] == 200 and summary["failed"] == 0
    assert summary["collisions"] == 0 and summary["safety_entries"] == 0 and summary["arena_exits"] == 0
    assert summary["closest_robots_m"] >= 0.16 and summary["smallest_safety_clearance_m"] >= 0.0
    assert summary["infeasible_goals_refused_or_moved"] >= 20  # the operator sends them on purpose
    assert summary["robots"] == [2, 10] and summary["events"] >= 1000
    worst = sorted(out.glob("stress_*.toml"))
    assert len(worst) == 10 and "0 of 200 sessions failed" in result.stdout
    rerun = swarm("sim", str(worst[0]), "--no-report", "--out", str(tmp_path / "rerun"))
    assert rerun.returncode == 0, rerun.stderr  # each worst case is a scenario `swarm sim` runs


def test_the_judge_catches_a_swarm_without_its_barrier() -> None:
    text, infeasible = session(6, (6, 8))
    unguarded = text.replace("[arena]", "[control]\nsafety_filter = false\n\n[arena]", 1)
    outcome = judge(6, unguarded, infeasible)
    assert outcome.collisions > 0 and outcome.min_gap_m < 0.16
    assert any("collisions" in p for p in outcome.problems)
    assert any("inside a safety circle" in p for p in outcome.problems)


def test_the_judge_catches_a_goal_that_should_have_been_refused() -> None:
    text, _ = session(2, (3, 3))
    data = tomllib.loads(text)
    fine = tuple(data["mission"]["goal"])  # a goal in the open, claimed infeasible: it is not refused
    outcome = judge(2, text, [(0.0, fine, "claimed to be infeasible")])
    assert outcome.problems[-1].endswith("claimed to be infeasible, was accepted as it was")


def test_the_judge_catches_an_arrival_facing_away_from_the_goal_heading() -> None:
    """The run flies a heading of 90 degrees and parks facing it; judged as if 0 had been asked, its
    `arrived` is a false claim, and judged against what it flew, none."""
    flown = load_scenario("swarm_obstacle")
    flown = replace(flown, mission=replace(flown.mission, goal_heading=math.radians(90.0)))
    record = Sim(replace(flown, sim=replace(flown.sim, duration_s=flown.sim.duration_s + 30.0))).run()
    assert _arrivals(record, flown) == []
    asked = replace(flown, mission=replace(flown.mission, goal_heading=0.0))
    problems = _arrivals(record, asked)
    assert (
        problems
        and problems[0].startswith("robot 1 reported arrived 9")
        and "off its goal heading" in problems[0]
    )


def test_a_session_is_drawn_from_its_seed_alone() -> None:
    a, _ = session(7, (4, 6))
    assert session(7, (4, 6))[0] == a and session(8, (4, 6))[0] != a
    data = tomllib.loads(a)
    assert 4 <= len(data["robots"]) <= 6 and data["sim"]["seed"] == 7
    width, height = data["arena"]["x"][1], data["arena"]["y"][1]
    assert all(0.3 <= r["x"] <= width - 0.3 and 0.3 <= r["y"] <= height - 0.3 for r in data["robots"])
    kinds = {e["kind"] for e in data.get("events", [])}
    assert "formation" in kinds


def test_a_bad_robot_range_is_one_line_and_exit_2() -> None:
    result = swarm("stress", "--robots", "5-2", timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].endswith("'5-2': give A-B with 1 <= A <= B <= 30")
