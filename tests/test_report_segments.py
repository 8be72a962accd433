"""Reports of operator sessions: each mission judged against its own formation and goal and marked on
the page, the arena drawn with its exits counted, a recording cut off or begun mid-run said so."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.patches import Rectangle
from rig import short_scenario_file

from runtime.files import load_scenario
from shared.config import Scenario
from shared.metrics import compute_metrics
from shared.record import MODE_INDEX, RunRecord
from tools.recording import (
    UNKNOWN_MISSION_NOTE,
    Recorder,
    read_metadata,
    read_recording,
    record_from_recording,
    write_sim_recording,
)
from tools.report import MISSION_COLOUR, build_figure, warnings_text
from tools.run_output import write_report_from_recording
from tools.sim import run


def _event(**fields: object) -> str:
    return "[[events]]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in fields.items())


# Three missions: the triangle to (2.2, 1.0), then a line to (1.6, 1.6), then a column to (1.1, 2.1).
SESSION = (
    _event(t_s=16.0, kind="formation", formation="line")
    + _event(t_s=16.0, kind="goal", goal=[1.6, 1.6])
    + _event(t_s=36.0, kind="formation", formation="column")
    + _event(t_s=36.0, kind="goal", goal=[1.1, 2.1])
)
STARTS = (0.0, 16.0, 36.0)
FORMATIONS = ("triangle", "line", "column")
GOALS = ((2.2, 1.0), (1.6, 1.6), (1.1, 2.1))


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Scenario, RunRecord, Path]:
    """The session in lockstep, and its recording."""
    folder = tmp_path_factory.mktemp("session")
    scenario = load_scenario(short_scenario_file(folder, SESSION, 64.0))
    record = run(scenario)
    return scenario, record, write_sim_recording(record, scenario, folder / "run.mcap")


def _time_axes(figure: Any) -> list[Any]:
    titles = ("Leader error", "Leader heading", "Formation link", "Mode timeline", "Distance to the nearest")
    return [ax for ax in figure.axes if ax.get_title(loc="left").startswith(titles)]


def test_each_mission_is_judged_against_its_own_formation_and_goal(session: Any, tmp_path: Path) -> None:
    _, record, mcap = session
    metrics = write_report_from_recording(mcap, tmp_path / "report", report=False)
    assert json.loads((tmp_path / "report" / "metrics.json").read_text()) == metrics
    segments = metrics["segments"]
    print(json.dumps(segments, indent=1))
    assert [s["number"] for s in segments] == [1, 2, 3]
    assert [s["formation"] for s in segments] == list(FORMATIONS)
    assert [tuple(s["goal"]) for s in segments] == list(GOALS)
    assert [s["t_s"] for s in segments] == pytest.approx(STARTS, abs=1e-6)
    assert [s["end_s"] for s in segments[:-1]] == pytest.approx(STARTS[1:], abs=1e-6)
    assert [s["events"] for s in segments] == [[], ["formation line", "goal"], ["formation column", "goal"]]
    for s, end in zip(segments, [*STARTS[1:], record.t[-1]], strict=True):
        # Each mission's own formation held to millimetres, and its own goal reached before the next.
        assert s["formation_rms_error_m"] < 0.003 and s["formation_max_error_m"] < 0.01, s
        assert s["reached_goal"] and s["goal_error_m"] < 0.01, s
        assert 5.0 < s["time_to_goal_s"] < end - s["t_s"], s
    assert segments[1]["time_to_form_s"] > 1.0  # a switch takes the robots a while to form
    assert metrics["time_to_goal_s"] == pytest.approx(36.0 + segments[2]["time_to_goal_s"], abs=1e-6)
    # The lockstep run itself gives the same figures.
    direct, _ = compute_metrics(record)
    for a, b in zip(direct["segments"], segments, strict=True):
        assert a["formation_rms_error_m"] == pytest.approx(b["formation_rms_error_m"], abs=2e-4)
        assert a["time_to_goal_s"] == pytest.approx(b["time_to_goal_s"], abs=record.control_period_s)
    # Judged as one mission (the first one's formation and goal all along), the run looks broken.
    whole, _ = compute_metrics(dataclasses.replace(record, phases=[], events=[]))
    assert whole["formation_rms_error_m"] > 0.05 and whole["reached_goal"] is False
    assert len(whole["segments"]) == 1


def test_the_report_marks_each_mission_on_the_time_plots_and_its_goal_on_the_map(session: Any) -> None:
    _, record, _ = session
    metrics, _ = compute_metrics(record)
    figure = build_figure(record, metrics)
    panels = _time_axes(figure)
    assert len(panels) == 6, [ax.get_title(loc="left") for ax in figure.axes]
    for ax in panels:
        lines = [
            float(line.get_xdata()[0])
            for line in ax.get_lines()
            if line.get_color() == MISSION_COLOUR and len(set(line.get_xdata())) == 1
        ]
        assert lines == pytest.approx(STARTS[1:]), ax.get_title(loc="left")
        labels = {text.get_text().strip() for text in ax.texts}
        assert {"#2", "#3"} <= labels, ax.get_title(loc="left")
    trajectory = figure.axes[0]
    stars = [line for line in trajectory.get_lines() if line.get_marker() == "*"]
    assert sorted((float(s.get_xdata()[0]), float(s.get_ydata()[0])) for s in stars) == sorted(GOALS)
    assert {text.get_text() for text in trajectory.texts} >= {"#1", "#2", "#3"}
    band = " ".join(text.get_text() for text in figure.subfigs[1].texts)
    for number, formation in enumerate(FORMATIONS, start=1):
        assert f"#{number}" in band and formation in band


def _waving(floor: tuple[float, float, float, float]) -> RunRecord:
    """One robot along x, its y waving to 0.5 m twice (two crests) and down to -0.5 m once."""
    t = 0.1 * np.arange(200)
    pose = np.zeros((200, 1, 3))
    pose[:, 0, 0] = 0.02 * t
    pose[:, 0, 1] = 0.5 * np.sin(2.0 * math.pi * t / 13.3)  # crests at 3.3 s and 16.6 s
    fine_t = t + 0.05
    fine_pose = pose.copy()
    fine_pose[:, 0, 1] = 0.5 * np.sin(2.0 * math.pi * fine_t / 13.3)
    fine_pose[:, 0, 0] = 0.02 * fine_t
    return RunRecord(
        scenario="waving",
        robot_ids=[4],
        control_period_s=0.1,
        t=t,
        pose=pose,
        estimate=pose.copy(),
        command=np.zeros((200, 1, 2)),
        saturated=np.zeros((200, 1), dtype=bool),
        mode=np.full((200, 1), MODE_INDEX["goal"], dtype=np.int8),
        slot=np.zeros((200, 1), dtype=np.int16),
        reference=np.full((200, 5), np.nan),
        fine_t=fine_t,
        fine_pose=fine_pose,
        offsets={0: (0.0, 0.0)},
        links=[],
        obstacles=[],
        goal=None,
        off_axis_m=0.05,
        body_radius_m=0.08,
        floor=floor,
    )


def test_arena_exits_are_counted_drawn_and_stated() -> None:
    floor = (-0.2, -0.7, 5.0, 0.5)  # the body (0.08 m) crosses y = 0.5 at each crest, never the others
    record = _waving(floor)
    metrics, details = compute_metrics(record)
    assert metrics["arena_exits"] == 2 == len(details["arena_exits"])
    first, second = details["arena_exits"]
    assert first["robot"] == second["robot"] == 4
    assert first["t_s"] < 3.3 < first["t_s"] + first["for_s"] and second["t_s"] < 16.6 < second["t_s"] + 2.0
    assert first["max_m"] == pytest.approx(0.08, abs=1e-3) == metrics["max_arena_exit_m"]
    assert first["y"] == pytest.approx(0.5, abs=1e-3)
    figure = build_figure(record, metrics)
    trajectory = figure.axes[0]
    (arena,) = [p for p in trajectory.patches if isinstance(p, Rectangle)]
    assert (arena.get_x(), arena.get_y(), arena.get_width(), arena.get_height()) == pytest.approx(
        (-0.2, -0.7, 5.2, 1.2)
    )
    crosses = [line for line in trajectory.get_lines() if line.get_marker() == "X"]
    assert len(crosses) == 2
    assert "2 arena exits: R4 80 mm beyond at" in warnings_text(record)
    assert any("2 arena exits" in t.get_text() for t in figure.subfigs[1].texts)
    inside, _ = compute_metrics(_waving((-0.2, -0.7, 5.0, 0.7)))
    unknown, _ = compute_metrics(dataclasses.replace(record, floor=None))
    assert (inside["arena_exits"], unknown["arena_exits"]) == (0, None)
    assert warnings_text(_waving((-0.2, -0.7, 5.0, 0.7))) == ""


def test_a_recording_cut_off_says_so_in_metrics_and_report(session: Any, tmp_path: Path) -> None:
    mcap = session[2]
    data = mcap.read_bytes()
    whole = record_from_recording(mcap)
    assert whole.truncated is None
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(0.6 * len(data))])  # (a recorder killed 60 % of the way through)
    partial = record_from_recording(cut)
    assert partial.truncated is not None and "before the end of its data" in partial.truncated
    assert 5.0 < partial.t[-1] < whole.t[-1] - 5.0
    metrics = write_report_from_recording(cut, tmp_path / "out", report=False)
    assert metrics["truncated"] is True
    details = json.loads((tmp_path / "out" / "details.json").read_text())
    assert details["truncated"] == partial.truncated
    figure = build_figure(partial, metrics)
    assert figure.subfigs[0].get_suptitle().endswith("(recording cut off)")
    (warning,) = [
        t.get_text() for t in figure.subfigs[1].texts if t.get_text().startswith("Recording cut off")
    ]
    assert f"covers its first {partial.t[-1]:.1f} s" in warning
    assert compute_metrics(whole)[0]["truncated"] is False
    # Cut in its summary, after the data: every message is there, nothing to say.
    summary_cut = tmp_path / "summary_cut.mcap"
    summary_cut.write_bytes(data[:-40])
    assert record_from_recording(summary_cut).truncated is None


def _recorded_from(mcap: Path, out: Path, from_s: float) -> Path:
    """What a recorder started `from_s` into the run hears when it asks nobody for the mission."""
    samples = list(read_recording(mcap))
    first = samples[0].log_time_ns
    with Recorder(out, read_metadata(mcap)) as recorder:
        for key, message, log_ns in samples:
            if log_ns - first >= from_s * 1e9:
                recorder.write_message(key, message, log_ns)
    return out


def test_a_recording_begun_under_a_mission_it_lacks_is_not_judged_against_a_later_one(
    session: Any, tmp_path: Path
) -> None:
    """Started at 10 s, it hears missions 2 and 3 only: 10-16 s (robots on mission 1) is no mission's."""
    _, _, mcap = session
    late = record_from_recording(_recorded_from(mcap, tmp_path / "late.mcap", 10.0))
    assert late.start is None and late.phases[0].formation is None
    assert late.phases[0].notes == (UNKNOWN_MISSION_NOTE,)
    metrics, _ = compute_metrics(late)
    segments = metrics["segments"]
    assert [(s["formation"], s["number"]) for s in segments] == [(None, 1), ("line", 2), ("column", 3)]
    assert [s["t_s"] for s in segments] == pytest.approx([0.0, 6.0, 26.0], abs=0.05)
    assert segments[0]["formation_rms_error_m"] is None and segments[0]["goal"] is None
    assert segments[1]["formation_rms_error_m"] < 0.003 and segments[1]["reached_goal"]
    assert "No mission is known before 6.0 s" in warnings_text(late)
