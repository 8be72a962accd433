"""Missions are checked once, in the core (`shared.missions`), whatever sent them: a goal where the
formation's footprint would overlap a safety circle or leave the floor is moved to the nearest place
it fits, with a note, or refused when none is near; the leader flies the checked mission and reports
`arrived` only within 1 cm of it."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from runtime.files import SCENARIO_DIR, load_scenario
from shared.control.limit_cycle import Obstacle
from shared.formations import builtin
from shared.geometry import RobotParams
from shared.metrics import compute_metrics
from shared.missions import MARGIN_M, Mission, check_mission
from shared.record import MODES
from tools.bench.heading import slot_errors
from tools.sim import Sim

ROBOT = RobotParams()
ROCK = Obstacle(2.0, 2.0, 0.2, 0.3, 0.08)
FLOOR = (0.0, 0.0, 4.0, 4.0)
LINE = Mission(builtin("line", 3, 0.4), route=((1.0, 1.0),))


def _extent(mission: Mission) -> float:
    return mission.formation.radius_m(3)


def test_a_feasible_mission_is_flown_as_it_is() -> None:
    checked = check_mission(LINE, (ROCK,), FLOOR, 3, ROBOT)
    assert checked.mission is LINE and not checked.notes and not checked.refused


def test_a_goal_too_near_a_safety_circle_moves_out_by_the_formations_footprint() -> None:
    mission = replace(LINE, route=((2.1, 2.0),))
    checked = check_mission(mission, (ROCK,), FLOOR, 3, ROBOT)
    ((gx, gy),) = checked.mission.route
    need = ROCK.safety_radius_m + ROBOT.body_radius_m + _extent(mission) + MARGIN_M
    assert math.hypot(gx - ROCK.x, gy - ROCK.y) == pytest.approx(need)
    assert gy == pytest.approx(2.0) and gx > 2.1  # straight out, away from the centre
    assert checked.notes == (
        f"goal (2.10, 2.00) moved {gx - 2.1:.2f} m to ({gx:.2f}, 2.00): too near obstacle 0's safety circle "
        "for the formation",
    )


def test_a_goal_off_the_floor_comes_back_onto_it_and_a_waypoint_needs_only_the_leader() -> None:
    mission = replace(LINE, route=((2.0, 2.35), (5.0, 1.0)))
    checked = check_mission(mission, (ROCK,), FLOOR, 3, ROBOT)
    (wx, wy), (gx, gy) = checked.mission.route
    assert wx == 2.0 and wy == pytest.approx(2.0 + ROCK.safety_radius_m + ROBOT.body_radius_m + MARGIN_M)
    assert gx == pytest.approx(4.0 - (_extent(mission) + ROBOT.body_radius_m + MARGIN_M)) and gy == 1.0
    assert "waypoint 0" in checked.notes[0] and "for the leader" in checked.notes[0]
    assert "off the floor for the formation" in checked.notes[1]


def test_a_goal_with_no_room_for_the_formation_is_refused() -> None:
    tiny = (0.0, 0.0, 0.6, 0.6)  # smaller than the line's footprint
    checked = check_mission(replace(LINE, route=((0.3, 0.3),)), (), tiny, 3, ROBOT)
    assert checked.refused.startswith("no place for the formation near the goal (0.30, 0.30)")


DEMO = (SCENARIO_DIR / "swarm_obstacle_noisy.toml").read_text(encoding="utf-8")


def test_a_goal_inside_a_safety_circle_is_moved_and_the_swarm_parks_clear_of_it(tmp_path: Path) -> None:
    path = tmp_path / "inside.toml"
    path.write_text(DEMO + "\n[[events]]\nt_s = 5\nkind = 'goal'\ngoal = [4.4, 6.8]\n", encoding="utf-8")
    scenario = load_scenario(path)
    sim = Sim(scenario)
    record = sim.run()
    metrics, _ = compute_metrics(record)
    assert metrics["min_safety_clearance_m"] > 0.0 and metrics["collisions"] == 0
    flown = check_mission(
        replace(scenario.mission, route=((4.4, 6.8),)),
        scenario.obstacles,
        scenario.arena.bounds,
        3,
        scenario.agent.robot,
    )
    ((gx, gy),) = flown.mission.route
    leader = record.pose[-1, record.robot_ids.index(1)]
    assert math.hypot(leader[0] - gx, leader[1] - gy) < 0.01  # at the moved goal
    modes = [MODES[m] for m in record.mode[:, 0]]
    gaps = [math.hypot(p[0] - gx, p[1] - gy) for p in record.pose[:, 0]]
    assert all(gap < 0.0105 for gap, mode in zip(gaps, modes, strict=True) if mode == "arrived")
    assert sim.last[2].mode != "blocked" and sim.last[3].mode != "blocked"  # nobody pinned


def test_a_mission_that_cannot_be_flown_stops_the_leader_with_the_reason(tmp_path: Path) -> None:
    path = tmp_path / "tiny.toml"
    text = DEMO.replace("[mission]", "[arena]\nx = [2.7, 3.3]\ny = [5.7, 6.3]\n\n[mission]")
    text = text.replace("goal = [5.8, 8.0]", "goal = [3.0, 6.1]")
    path.write_text(text.replace("[[obstacles]]", "[[ignored]]").split("[[ignored]]")[0], encoding="utf-8")
    sim = Sim(load_scenario(path))
    for k in range(10):
        sim.tick(k)
    assert sim.last[1].mode == "stopped" and sim.last[1].reason.startswith(
        "mission refused: no place for the formation"
    )


@pytest.mark.parametrize(
    ("name", "heading_deg"),
    # (`swarm bench heading` runs 8 headings on 6 scenarios; 180 here has no room: the arena's edge)
    [("swarm_obstacle_noisy", h) for h in (135.0, -90.0, 20.0)]
    + [("swarm_obstacle", h) for h in (180.0, -90.0)],
)
def test_a_goal_heading_brings_the_formation_in_facing_it(name: str, heading_deg: float) -> None:
    """Item 8 of issue 13: with a goal heading, the last leg comes in along it (round an arc where the
    heading points back the way the swarm comes), the leader parks at the goal facing it and each
    follower docks in its slot about that heading.  With the route planner and with the paper's
    limit cycles; headings on every side of the way in."""
    scenario = load_scenario(name)
    heading = math.radians(heading_deg)
    flown = replace(
        scenario,
        mission=replace(scenario.mission, goal_heading=heading),
        sim=replace(scenario.sim, duration_s=scenario.sim.duration_s + 30.0),  # (the longer way in)
    )
    sim = Sim(flown)
    record = sim.run()
    metrics, _ = compute_metrics(record)
    leader = record.pose[-1, 0]
    gx, gy = scenario.mission.goal  # type: ignore[misc]
    assert math.hypot(leader[0] - gx, leader[1] - gy) < 0.01
    assert abs(math.remainder(leader[2] - heading, 2 * math.pi)) < math.radians(6.0)
    assert sim.last[1].mode == "arrived" and metrics["collisions"] == 0
    assert max(slot_errors(sim, record)) < 0.01
    assert {sim.last[rid].mode for rid in record.robot_ids[1:]} == {"docking"}


def test_without_a_goal_heading_the_swarm_arrives_as_it_came() -> None:
    record = Sim(load_scenario("swarm_obstacle_noisy")).run()
    assert abs(math.degrees(math.remainder(record.pose[-1, 0, 2] - math.radians(-90.0), 2 * math.pi))) > 60.0


def test_a_goal_heading_with_no_room_behind_the_goal_says_so() -> None:
    scenario = load_scenario("swarm_obstacle_noisy")
    _, ymin, xmax, ymax = scenario.arena.bounds
    goal = (xmax - 0.4, 0.5 * (ymin + ymax))
    mission = replace(scenario.mission, route=(goal,), goal_heading=math.pi)  # facing away from the wall
    checked = check_mission(mission, (), scenario.arena.bounds, 3, scenario.agent.robot)
    assert not checked.refused and any("behind the goal" in note for note in checked.notes)
    facing_wall = replace(mission, goal_heading=0.0)
    assert not check_mission(facing_wall, (), scenario.arena.bounds, 3, scenario.agent.robot).notes


def test_a_waypoint_inside_a_limit_cycle_is_reached_not_orbited() -> None:
    """The paper's limit cycles with a route: a cycle holding a waypoint shrinks to leave it outside, as
    S-16 (iii) does for the goal; before, the reference orbited such a cycle for ever."""
    scenario = load_scenario("swarm_obstacle")  # (obstacle at (4.4, 7.2); its cycle reaches 1.2 m)
    waypoint = (5.3, 8.0)
    flown = replace(scenario, mission=replace(scenario.mission, route=(waypoint, scenario.mission.route[-1])))
    record = Sim(flown).run()
    leader = record.pose[:, 0]
    assert min(math.hypot(p[0] - waypoint[0], p[1] - waypoint[1]) for p in leader) < 0.05
    gx, gy = scenario.mission.route[-1]
    assert math.hypot(leader[-1][0] - gx, leader[-1][1] - gy) < 0.01


def test_a_goal_heading_is_read_from_a_scenario_and_its_events(tmp_path: Path) -> None:
    path = tmp_path / "heading.toml"
    text = DEMO.replace("[mission]\n", "[mission]\ngoal_heading_deg = 90\n", 1)
    text += "\n[[events]]\nt_s = 5\nkind = 'goal'\ngoal = [5.0, 7.9]\ngoal_heading_deg = -45\n"
    text += "\n[[events]]\nt_s = 9\nkind = 'goal'\ngoal = [5.2, 7.9]\n"
    path.write_text(text, encoding="utf-8")
    scenario = load_scenario(path)
    assert scenario.mission.goal_heading == pytest.approx(math.pi / 2)
    first, second = scenario.events
    assert first.heading == pytest.approx(-math.pi / 4) and second.heading is None
    assert "facing -45 deg" in first.describe()
