"""Safety in the transitions an operator causes (issue 12): the leader yields to the robots round it
and never reverses into them, every robot keeps its body on the arena's floor, a robot the barrier
holds back says so (mode `blocked`), and a follower whose formation parent goes silent stops as it does
for its leader.  Each is played in lockstep from the demo's own scenario, with an operator event."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from runtime.files import SCENARIO_DIR, load_scenario
from shared.config import Scenario
from shared.control.limit_cycle import build_cycles
from shared.metrics import compute_metrics
from shared.record import MODES
from tools.sim import Sim, run

DEMO = (SCENARIO_DIR / "swarm_obstacle_noisy.toml").read_text(encoding="utf-8")


def _demo_with(tmp_path: Path, extra: str) -> Scenario:
    path = tmp_path / "demo.toml"
    path.write_text(DEMO + "\n" + extra, encoding="utf-8")
    return load_scenario(path)


def test_a_new_leader_takes_over_without_running_into_its_follower(tmp_path: Path) -> None:
    for session in ("kill", "kill_and_return"):
        back = "for_s = 5\n" if session == "kill_and_return" else ""
        scenario = _demo_with(tmp_path, f"[[events]]\nt_s = 10\nkind = 'kill'\nrobot = 1\n{back}")
        record = run(scenario)
        metrics, _ = compute_metrics(record)
        print(
            session, f"closest {metrics['min_inter_robot_distance_m'] * 1000:.1f} mm", metrics["goal_error_m"]
        )
        assert metrics["collisions"] == 0, session
        assert metrics["min_inter_robot_distance_m"] >= 2 * scenario.agent.robot.body_radius_m, session
        assert metrics["reached_goal"], session


def test_a_follower_stops_when_a_formation_parent_goes_silent(tmp_path: Path) -> None:
    # Robot 3 holds an l-l link to robots 1 and 2 in the paper's triangle: robot 2 freezes.
    sim = Sim(_demo_with(tmp_path, "[[events]]\nt_s = 10\nkind = 'freeze'\nrobot = 2\n"))
    stopped_at = None
    for k in range(round(11.0 / sim.period)):
        sim.tick(k)
        if stopped_at is None and sim.last[3].reason == "formation parent 2 state stale":
            stopped_at = k * sim.period
    assert stopped_at is not None and 10.45 <= stopped_at <= 10.6, stopped_at


def test_every_robot_keeps_its_body_on_the_floor_and_says_what_holds_it_back(tmp_path: Path) -> None:
    # A wide line driven along the arena's south edge: the right-hand slot lies off the floor.
    scenario = load_scenario(_floor_file(tmp_path))
    record = run(scenario)
    body = scenario.agent.robot.body_radius_m
    lowest = float(np.min(record.fine_pose[:, :, 1]))
    assert lowest >= scenario.arena.ymin + body - 1e-3, lowest
    column = record.robot_ids.index(2)
    modes = [MODES[m] for m in record.mode[:, column]]
    assert modes.count("blocked") > len(modes) // 2, "the follower off the floor was not held back"
    sim = Sim(scenario)
    for k in range(round(10.0 / sim.period)):
        sim.tick(k)
    assert sim.last[2].mode == "blocked" and sim.last[2].reason == "held back by the arena's south edge"
    assert sim.last[1].mode == "goal"  # the leader, on the floor, drives on


def _floor_file(tmp_path: Path) -> Path:
    path = tmp_path / "edge.toml"
    path.write_text(
        """
[arena]
x = [0.0, 4.0]
y = [0.0, 2.0]
[[robots]]
id = 1
x = 0.6
y = 0.55
theta_deg = 0
[[robots]]
id = 2
x = 0.6
y = 0.2
theta_deg = 0
[[robots]]
id = 3
x = 0.6
y = 1.05
theta_deg = 0
[formation]
shape = "line"
spacing_m = 0.5
[mission]
goal = [3.5, 0.55]
""",
        encoding="utf-8",
    )
    return path


def test_a_fitted_arena_holds_the_floor_the_leader_takes_the_formation_over() -> None:
    scenario = load_scenario("n5_two_obstacles")
    mission, n = scenario.mission, len(scenario.robots)
    radius = mission.formation.radius_m(n)
    reach = radius + scenario.agent.robot.body_radius_m
    arena = scenario.arena
    for c in build_cycles(scenario.obstacles, radius, mission.route):
        assert arena.xmin <= c.x - c.radius_m - reach and c.x + c.radius_m + reach <= arena.xmax
        assert arena.ymin <= c.y - c.radius_m - reach and c.y + c.radius_m + reach <= arena.ymax
    assert math.isfinite(arena.xmin)
