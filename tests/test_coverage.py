"""Coverage checked before driving (`shared.coverage`): `swarm sim` and `swarm launch` say, before the
run, where a mission would take the formation out of the arena (the camera's view): a limit cycle
that reaches past an edge, no route inside the arena, a goal moved or refused."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from runtime.files import bundled_scenarios, load_scenario
from shared.coverage import coverage_warnings

ROOT = Path(__file__).resolve().parents[1]

TIGHT = """description = "a triangle round an obstacle in an arena too small for its cycle"
[sim]
duration_s = 5
[arena]
x = [2.0, 7.0]
y = [5.6, 8.8]
[[robots]]
id = 1
x = 3.0
y = 7.2
theta_deg = 0
[[robots]]
id = 2
[[robots]]
id = 3
[formation]
shape = "triangle"
spacing_m = 0.4
start_in_formation = true
[mission]
goal = [6.2, 7.2]
cruise_speed_mps = 0.1
[control]
avoidance = "AVOIDANCE"
[[obstacles]]
x = 4.6
y = 7.2
radius_m = 0.4
safety_radius_m = 0.5
"""


def _file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "tight.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_a_limit_cycle_past_the_arena_edge_is_named_before_the_run(tmp_path: Path) -> None:
    warnings = coverage_warnings(load_scenario(_file(tmp_path, TIGHT.replace("AVOIDANCE", "cycle"))))
    assert len(warnings) == 1
    assert warnings[0].startswith("the limit cycle about (4.60, 7.20) (R 1.38 m) takes the formation 0.26 m")
    assert warnings[0].endswith("past the arena's south edge, out of the camera's view")


def test_a_route_inside_the_arena_needs_no_warning_and_none_inside_says_so(tmp_path: Path) -> None:
    assert coverage_warnings(load_scenario(_file(tmp_path, TIGHT.replace("AVOIDANCE", "route")))) == []
    narrow = TIGHT.replace("AVOIDANCE", "route").replace("y = [5.6, 8.8]", "y = [6.2, 8.2]")
    warnings = coverage_warnings(load_scenario(_file(tmp_path, narrow)))
    assert warnings[0] == "no route for the formation inside the arena: the leader goes round its cycles"
    assert "past the arena's" in warnings[1]


def test_a_goal_the_check_moves_is_named_with_its_time(tmp_path: Path) -> None:
    warnings = coverage_warnings(load_scenario("goal_in_safety_circle"))
    assert warnings[0].startswith("goal (5.10, 2.60) moved 0.81 m to (5.67, 3.17)")
    assert warnings[1].startswith("t 60 s: goal (8.40, 4.00) moved 0.90 m to (7.50, 4.00): off the floor")


@pytest.mark.parametrize("name", [n for n in bundled_scenarios() if n != "goal_in_safety_circle"])
def test_the_bundled_scenarios_fit_their_arenas(name: str) -> None:
    assert coverage_warnings(load_scenario(name)) == []


def test_swarm_sim_prints_the_warnings_before_it_runs(tmp_path: Path) -> None:
    path = _file(tmp_path, TIGHT.replace("AVOIDANCE", "cycle"))
    result = subprocess.run(
        [sys.executable, "-m", "tools.cli", "sim", str(path), "--no-report", "--out", str(tmp_path / "run")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert result.stderr.startswith("warning: the limit cycle about (4.60, 7.20)")
