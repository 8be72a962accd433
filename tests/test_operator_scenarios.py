"""The bundled operator scenarios of issue 12, held to its acceptance: no collision, no body in a
safety circle, no robot off the arena, a detour of at most 1.15 where a route exists, formation RMS of
at most 5 mm once each phase has formed, and a re-form within 10 s of every switch."""

from __future__ import annotations

import pytest

from runtime.files import formation_catalog, load_scenario
from tests.conftest import simulated

SCENARIOS = ["cluttered_gap", "column6_two_obstacles", "formation_switches", "goal_in_safety_circle"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_an_operator_scenario_is_safe_short_and_in_formation(name: str) -> None:
    _, m, details = simulated(name)
    assert m["collisions"] == 0 and m["min_inter_robot_distance_m"] > 0.16
    assert (m["min_safety_clearance_m"] or 0.0) >= 0.0 and m["max_arena_exit_m"] == 0.0
    assert m["reached_goal"] is True and m["goal_error_m"] < 0.01
    assert m["formation_rms_error_m"] <= 0.005
    assert m["detour_ratio"] is None or m["detour_ratio"] <= 1.15
    for phase in details.get("phases", []):
        assert phase["time_to_form_s"] is not None and phase["time_to_form_s"] <= 10.0, phase


def test_the_cluttered_field_goes_round_the_gap_the_wedge_cannot_pass() -> None:
    record, m, _ = simulated("cluttered_gap")
    scenario = load_scenario("cluttered_gap")
    low, high = scenario.obstacles[0], scenario.obstacles[1]  # the gap: 0.5 m between safety circles
    gap = (high.y - low.y) - low.safety_radius_m - high.safety_radius_m
    width = 2 * max(abs(y) for _, y in scenario.mission.formation.offsets[:5])
    assert gap < width  # the wedge does not fit through
    at = abs(record.pose[:, 0, 0] - low.x).argmin()  # the leader, as it passes the gap's line
    assert not low.y < record.pose[at, 0, 1] < high.y  # went round, not through
    assert m["detour_ratio"] <= 1.1 and m["time_blocked_s"] == 0.0


def test_the_formation_switch_scenario_runs_the_whole_catalogue() -> None:
    scenario = load_scenario("formation_switches")
    switched = [e.formation for e in scenario.events if e.kind == "formation"]
    catalog = formation_catalog(len(scenario.robot_ids))
    assert {f.offsets for f in switched} | {scenario.mission.formation.offsets} == {
        entry.formation.offsets for entry in catalog.values()
    }
    gaps = [e2.t_s - e1.t_s for e1, e2 in zip(scenario.events, scenario.events[1:], strict=False)]
    assert gaps and all(g == 10.0 for g in gaps)


def test_a_goal_inside_a_safety_circle_and_one_off_the_arena_are_moved_with_their_reasons() -> None:
    _, m, details = simulated("goal_in_safety_circle")
    notes = [note for phase in details["phases"] for note in phase["notes"]]
    assert len(notes) == 2
    assert "too near obstacle 0's safety circle for the formation" in notes[0]
    assert "off the floor for the formation" in notes[1]
    assert m["reached_goal"] is True
