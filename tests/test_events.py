"""Operator sessions as files (`[[events]]`): the parser checks each event against the state the ones
before it leave, `shared.events.Operator` is the one place an event changes the mission, the estop
and the obstacles, and `swarm sim` plays them on the tick they fall on, judging each phase of the run
against the formation, goal and obstacles in force then."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from rig import short_scenario_file

from runtime.files import load_scenario
from shared.config import ConfigError, Scenario
from shared.control.limit_cycle import Obstacle
from shared.events import Event, Operator
from shared.formations import builtin
from shared.metrics import compute_metrics, link_errors, slot_columns
from shared.missions import Mission
from shared.record import MODES, RunRecord
from tools.recording import record_from_recording, write_sim_recording
from tools.report import build_figure, write_report
from tools.run_output import write_report_from_recording
from tools.sim import Sim, run


def _scenario(tmp_path: Path, events: str, duration: float = 40.0) -> Scenario:
    return load_scenario(short_scenario_file(tmp_path, events, duration))


def _event(**fields: object) -> str:
    lines = ["[[events]]"] + [f"{k} = {v!r}".replace("'", '"') for k, v in fields.items()]
    return "\n".join(lines) + "\n"


OBSTACLE = "[[obstacles]]\nx = 1.6\ny = 1.8\nradius_m = 0.1\nsafety_radius_m = 0.15\n"


# ---------------------------------------------------------------------------------------------------
# The state events build up


def test_each_event_changes_only_what_it_names_and_a_new_mission_supersedes_the_last() -> None:
    triangle, line = builtin("triangle", 3, 0.3), builtin("line", 3, 0.5)
    rock = Obstacle(1.0, 1.0, 0.1, 0.2, 0.08)
    state = Operator.start(Mission(triangle, route=((2.0, 0.0),), seq=4), (rock,))
    switched = state.apply(Event(5.0, "formation", formation=line))
    assert switched.mission.formation is line and switched.mission.route == ((2.0, 0.0),)
    assert switched.mission.seq == 5
    stopped = switched.apply(Event(6.0, "stop"))
    assert not stopped.mission.running and stopped.mission.seq == 6
    moved_on = stopped.apply(Event(7.0, "goal", route=((3.0, 1.0),)))
    assert moved_on.mission.running and moved_on.mission.goal == (3.0, 1.0) and moved_on.mission.seq == 7
    assert moved_on.mission.start_time_s == 7.0 and moved_on.mission.formation is line
    pressed = moved_on.apply(Event(8.0, "estop"))
    assert pressed.estop and pressed.mission is moved_on.mission
    assert not pressed.apply(Event(9.0, "release")).estop
    assert pressed.apply(Event(9.0, "kill", robot=2, for_s=3.0)) is pressed  # acts on a program


def test_obstacles_keep_their_numbers_when_one_is_removed() -> None:
    a, b, c = (Obstacle(x, 0.0, 0.1, 0.2, 0.08) for x in (1.0, 2.0, 3.0))
    state = Operator.start(Mission(builtin("line", 2, 0.4)), (a, b))
    state = state.apply(Event(1.0, "obstacle_remove", index=0))
    state = state.apply(Event(2.0, "obstacle_add", obstacle=c))
    assert state.obstacles == (b, c)
    moved = Obstacle(2.5, 1.0, 0.1, 0.2, 0.08)
    state = state.apply(Event(3.0, "obstacle_move", index=1, obstacle=moved))
    assert state.obstacles == (moved, c)
    with pytest.raises(ValueError, match="no obstacle 0"):
        state.apply(Event(4.0, "obstacle_move", index=0, obstacle=moved))


# ---------------------------------------------------------------------------------------------------
# Parsing


def test_events_are_parsed_in_time_order_and_a_move_keeps_the_sizes_it_does_not_give(tmp_path: Path) -> None:
    events = (
        _event(t_s=9.0, kind="obstacle_move", index=0, x=1.0, y=2.0)
        + _event(t_s=2.0, kind="formation", formation="wide_line")
        + _event(t_s=2.0, kind="estop")
        + _event(t_s=5.0, kind="route", waypoints=[[1.5, 1.5]], goal=[2.0, 2.0])
        + _event(t_s=7.0, kind="kill", robot=3, for_s=2.5)
        + _event(t_s=8.0, kind="freeze", robot=2)
    )
    scenario = _scenario(tmp_path, OBSTACLE + events)
    kinds = [(e.t_s, e.kind) for e in scenario.events]
    assert kinds == [
        (2.0, "formation"),
        (2.0, "estop"),
        (5.0, "route"),
        (7.0, "kill"),
        (8.0, "freeze"),
        (9.0, "obstacle_move"),
    ]
    formation, route, kill, freeze, move = (scenario.events[i] for i in (0, 2, 3, 4, 5))
    assert formation.formation is not None and formation.formation.name == "wide_line"
    assert route.route == ((1.5, 1.5), (2.0, 2.0))
    assert (kill.robot, kill.for_s) == (3, 2.5) and math.isinf(freeze.for_s)
    assert move.obstacle == Obstacle(1.0, 2.0, 0.1, 0.15, scenario.agent.robot.body_radius_m)
    assert scenario.arena.contains(2.0, 2.0)  # the fitted arena holds the events' goals


@pytest.mark.parametrize(
    ("events", "problem"),
    [
        (_event(t_s=1.0, kind="formation", formation="wide_lin"), "did you mean 'wide_line'"),
        (
            _event(t_s=1.0, kind="formation") + "formation = { offsets = [[0, 0], [-0.4, 0]] }\n",
            "2 slots for 3",
        ),
        (_event(t_s=1.0, kind="obstacle_move", index=1, x=0.0, y=0.0), "no obstacle 1"),
        (
            _event(t_s=1.0, kind="obstacle_remove", index=0)
            + _event(t_s=2.0, kind="obstacle_remove", index=0),
            r"events\[1\]\.index: there is no obstacle 0",
        ),
        (_event(t_s=99.0, kind="stop"), "after the run ends"),
        (_event(t_s=1.0, kind="teleport"), "unknown value 'teleport'"),
        (_event(t_s=1.0, kind="route", goal=[1.0, 1.0]), "waypoints: must be a list"),
        (_event(t_s=1.0, kind="goal", goal=[1.0]), r"goal: must be a point"),
        (_event(t_s=1.0, kind="kill", robot=5), "no robot 5"),
        (_event(t_s=1.0, kind="freeze", robot=1, for_s=0), "must be > 0"),
        (_event(t_s=1.0, kind="stop", robot=1), "robot: unknown key"),
        (_event(kind="stop"), "t_s: is required"),
    ],
)
def test_a_broken_event_is_refused_with_its_key(tmp_path: Path, events: str, problem: str) -> None:
    with pytest.raises(ConfigError, match=problem) as caught:
        _scenario(tmp_path, OBSTACLE + events)
    assert "events[" in str(caught.value)


# ---------------------------------------------------------------------------------------------------
# Playing them in lockstep


def _modes(record: RunRecord, rid: int) -> list[str]:
    column = record.robot_ids.index(rid)
    return [MODES[int(m)] for m in record.mode[:, column]]


def test_a_formation_switch_is_played_and_judged_against_the_new_formation(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, _event(t_s=3.0, kind="formation", formation="wide_line"), 40.0)
    record = run(scenario)
    assert [(e.t_s, e.describe()) for e in record.events] == [(3.0, "formation wide_line")]
    assert [p.t_s for p in record.phases] == [0.0, 3.0]
    before, after = record.segments()
    assert before.t[-1] < 3.0 <= after.t[0]
    assert [link.desired[0] for link in after.links] != [link.desired[0] for link in before.links]
    # In the new phase the links settle on the new formation's outputs.
    distances, _ = link_errors(after, slot_columns(after))
    assert all(abs(float(d[-1])) < 0.005 for d in distances)
    metrics, details = compute_metrics(record)
    assert metrics["reached_goal"]
    first, second = details["phases"]
    assert first["time_to_form_s"] == 0.0  # started in formation
    assert 0.0 < second["time_to_form_s"] < 10.0
    assert metrics["formation_max_error_m"] == max(
        first["max_formation_error_m"], second["max_formation_error_m"]
    )
    assert first["events"] == [] and second["events"] == ["formation wide_line"]
    assert second["min_inter_robot_distance_m"] >= 2 * record.body_radius_m


def test_a_new_goal_an_estop_and_a_stop_are_played_on_their_ticks(tmp_path: Path) -> None:
    events = (
        _event(t_s=4.0, kind="estop")
        + _event(t_s=5.0, kind="release")
        + _event(t_s=8.0, kind="stop")
        + _event(t_s=9.0, kind="start")
        + _event(t_s=10.0, kind="goal", goal=[1.5, 1.6])
    )
    scenario = _scenario(tmp_path, events, 50.0)
    sim = Sim(scenario)
    record = sim.run()
    t = record.t
    for rid in (1, 2, 3):
        modes = _modes(record, rid)
        held = [modes[k] for k in np.flatnonzero((t > 4.1) & (t < 5.0))]
        assert held and set(held) == {"stopped"}, (rid, set(held))
        paused = [modes[k] for k in np.flatnonzero((t > 8.1) & (t < 9.0))]
        assert paused and set(paused) == {"stopped"}, (rid, set(paused))
    column = record.robot_ids.index(1)
    stopped = (t > 4.2) & (t < 5.0)
    assert np.all(record.command[stopped, :, 0] == 0.0)
    leader = record.pose[-1, column]
    assert math.hypot(leader[0] - 1.5, leader[1] - 1.6) < 0.01, leader
    metrics, _ = compute_metrics(record)
    assert metrics["reached_goal"] and metrics["time_to_goal_s"] > 10.0  # the goal of the last phase


def test_an_added_obstacle_is_avoided_and_a_killed_robot_comes_back_fresh(tmp_path: Path) -> None:
    rock = _event(t_s=2.0, kind="obstacle_add", x=1.7, y=1.05, radius_m=0.1, safety_radius_m=0.15)
    events = rock + _event(t_s=4.0, kind="kill", robot=3, for_s=3.0)
    scenario = _scenario(tmp_path, events, 60.0)
    sim = Sim(scenario)
    before = sim.loops[3]
    record = sim.run()
    assert sim.loops[3] is not before  # the restarted program has no memory of the old one
    # The leader planned its route round the new obstacle: it left the straight line to the goal.
    leader = record.fine_pose[:, record.robot_ids.index(1)]
    assert float(abs(leader[:, 1] - 1.0).max()) > 0.1
    metrics, _ = compute_metrics(record)
    assert metrics["min_safety_clearance_m"] is not None and metrics["min_safety_clearance_m"] > 0.0
    assert metrics["reached_goal"]
    published = record.published
    assert published is not None
    dead = (record.t > 4.05) & (record.t < 7.0)
    assert not published[dead, record.robot_ids.index(3)].any()
    assert _modes(record, 3)[-1] in ("formation", "docking")  # back in its slot


def test_a_session_plays_the_same_way_every_time(tmp_path: Path) -> None:
    events = _event(t_s=3.0, kind="formation", formation="line") + _event(
        t_s=6.0, kind="kill", robot=1, for_s=2.0
    )
    scenario = _scenario(tmp_path, events, 15.0)
    a, b = run(scenario), run(scenario)
    np.testing.assert_array_equal(a.fine_pose, b.fine_pose)
    assert a.events == b.events


def test_the_documented_session_parses_and_plays(tmp_path: Path) -> None:
    text = (Path(__file__).resolve().parents[1] / "docs" / "CONFIG.md").read_text(encoding="utf-8")
    section = text[text.index("## `[[events]]`") :]
    example = section[section.index("```toml\n") + 8 : section.index("```\n", section.index("```toml"))]
    scenario = _scenario(tmp_path, example, 40.0)
    assert [e.kind for e in scenario.events] == ["formation", "kill", "obstacle_add"]
    record = run(scenario)
    assert [e.t_s for e in record.events] == [10.0, 20.0, 30.0]


def test_a_session_comes_back_from_its_recording_event_by_event(tmp_path: Path) -> None:
    events = (
        _event(t_s=3.0, kind="formation", formation="wide_line")
        + _event(t_s=6.0, kind="estop")
        + _event(t_s=7.0, kind="release")
        + _event(t_s=9.0, kind="obstacle_move", index=0, x=1.9, y=1.9)
        + _event(t_s=10.0, kind="obstacle_add", x=0.5, y=2.0, radius_m=0.1, safety_radius_m=0.2)
        + _event(t_s=11.0, kind="obstacle_remove", index=0)
        + _event(t_s=12.0, kind="stop")
        + _event(t_s=13.0, kind="goal", goal=[1.6, 0.6])
    )
    scenario = _scenario(tmp_path, OBSTACLE + events, 45.0)
    record = run(scenario)
    back = record_from_recording(write_sim_recording(record, scenario, tmp_path / "run.mcap"))
    assert [(e.t_s, e.describe()) for e in back.events] == [(e.t_s, e.describe()) for e in record.events]
    assert [p.t_s for p in back.phases] == [p.t_s for p in record.phases]
    assert [(p.goal, p.obstacles, p.links) for p in back.phases] == [
        (p.goal, p.obstacles, p.links) for p in record.phases
    ]
    metrics, _ = compute_metrics(record)
    again, _ = compute_metrics(back)
    for key in ("reached_goal", "collisions"):
        assert again[key] == metrics[key], key
    for key in ("goal_error_m", "formation_rms_error_m", "formation_max_error_m", "min_safety_clearance_m"):
        assert again[key] == pytest.approx(metrics[key], abs=2e-3), key
    assert again["time_to_goal_s"] == pytest.approx(metrics["time_to_goal_s"], abs=record.control_period_s)


def test_swarm_report_writes_the_session_and_swarm_sim_runs_it_again(tmp_path: Path) -> None:
    events = (
        _event(t_s=3.0, kind="formation", formation="wide_line")
        + _event(t_s=6.0, kind="estop")
        + _event(t_s=7.0, kind="release")
        + _event(t_s=9.0, kind="obstacle_move", index=0, x=1.9, y=1.9)
        + _event(t_s=12.0, kind="route", waypoints=[[2.0, 0.5]], goal=[1.6, 0.6])
    )
    scenario = _scenario(tmp_path, OBSTACLE + events, 40.0)
    record = run(scenario)
    mcap = write_sim_recording(record, scenario, tmp_path / "run.mcap")
    write_report_from_recording(mcap, tmp_path / "report", report=False)
    again = load_scenario(tmp_path / "report" / "session.toml")
    assert [(e.t_s, e.describe()) for e in again.events] == [(e.t_s, e.describe()) for e in scenario.events]
    assert again.robots == scenario.robots and again.obstacles == scenario.obstacles
    rerun = run(again)
    np.testing.assert_allclose(rerun.fine_pose, record.fine_pose, atol=1e-9)


def test_the_report_of_a_session_marks_its_events_and_every_phase(tmp_path: Path) -> None:
    events = (
        _event(t_s=3.0, kind="formation", formation="wide_line")
        + _event(t_s=9.0, kind="obstacle_move", index=0, x=1.9, y=1.9)
        + _event(t_s=12.0, kind="goal", goal=[1.6, 0.6])
    )
    record = run(_scenario(tmp_path, OBSTACLE + events, 30.0))
    metrics, _ = compute_metrics(record)
    figure = build_figure(record, metrics)
    texts = {text.get_text().strip() for ax in figure.axes for text in ax.texts}
    assert {"formation wide_line", "move obstacle 0", "goal"} <= texts
    trajectory = figure.axes[0]
    bodies = [p for p in trajectory.patches if getattr(p, "get_radius", lambda: 0)() == 0.1]
    assert len(bodies) == 2 and sorted(p.get_alpha() for p in bodies) == [0.3, 1.0]  # moved: old faded
    write_report(record, metrics, tmp_path / "report.png")
    assert (tmp_path / "report.png").stat().st_size > 10_000
