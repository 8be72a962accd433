"""The report draws the series shared/metrics.py computes: its plotted minima are the metrics.json values."""

from __future__ import annotations

import numpy as np
from conftest import simulated
from matplotlib.axes import Axes

from shared.metrics import nearest_neighbour_distance, obstacle_clearance, slot_columns, tracking_errors
from tools.report import build_figure

SCENARIO = "swarm_obstacle"


def _panel(axes: list[Axes], title_start: str) -> Axes:
    """The report panel whose title starts with `title_start`."""
    found = [ax for ax in axes if ax.get_title(loc="left").startswith(title_start)]
    assert len(found) == 1, [ax.get_title(loc="left") for ax in axes]
    return found[0]


def _robot_curves(ax: Axes, robot_ids: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(x, y) data of the per-robot lines of a panel (not its reference lines)."""
    labels = {f"R{rid}" for rid in robot_ids}
    curves = [
        (np.asarray(line.get_xdata(), dtype=float), np.asarray(line.get_ydata(), dtype=float))
        for line in ax.get_lines()
        if line.get_label() in labels
    ]
    assert len(curves) == len(robot_ids)
    return curves


def test_clearance_and_separation_are_computed_on_the_plant_substeps() -> None:
    record, metrics, _ = simulated(SCENARIO)
    assert len(record.fine_t) > len(record.t)  # the scenario has several sub-steps per tick
    clearance = obstacle_clearance(record)
    near = nearest_neighbour_distance(record)
    assert clearance is not None and near is not None
    assert clearance.shape == near.shape == (len(record.fine_t), len(record.robot_ids))
    assert float(clearance.min()) == metrics["min_safety_clearance_m"]
    assert float(np.nanmin(near)) == metrics["min_inter_robot_distance_m"]


def test_the_report_plots_the_metric_minima_against_the_substep_times() -> None:
    record, metrics, _ = simulated(SCENARIO)
    axes = build_figure(record, metrics).axes
    expected = {
        "Obstacle clearance": metrics["min_safety_clearance_m"],
        "Distance to the nearest other robot": metrics["min_inter_robot_distance_m"],
    }
    for title, value in expected.items():
        curves = _robot_curves(_panel(axes, title), record.robot_ids)
        for x, y in curves:
            assert len(x) == len(y) == len(record.fine_t), title
            np.testing.assert_array_equal(x, record.fine_t)
        assert min(float(np.nanmin(y)) for _, y in curves) == value, title


def test_tracking_errors_are_in_the_leader_frame_and_give_the_final_tracking_error() -> None:
    record, metrics, _ = simulated(SCENARIO)
    err = tracking_errors(record)
    assert err.shape == (len(record.t), 3)
    last = np.flatnonzero(np.isfinite(record.reference[:, 0]))[-1]
    assert float(np.hypot(err[last, 0], err[last, 1])) == metrics["tracking_final_error_m"]
    cols = slot_columns(record)
    assert cols.shape[0] == len(record.t) and (cols[:, 0] >= 0).all()


def test_the_session_metrics_measure_the_leaders_path_the_arena_and_each_collision() -> None:
    import dataclasses

    from shared.metrics import arena_exit, compute_metrics, leader_path_length

    record, metrics, details = simulated("swarm_obstacle")
    leader = record.robot_ids.index(1)
    xy = np.vstack([record.pose[:1, leader, :2], record.fine_pose[:, leader, :2]])
    walked = float(np.hypot(*np.diff(xy, axis=0).T).sum())
    assert metrics["leader_path_length_m"] == leader_path_length(record) == np.float64(walked)
    assert metrics["max_arena_exit_m"] == 0.0 and metrics["time_blocked_s"] == 0.0
    assert details["collisions"] == [] and metrics["collisions"] == 0
    # The same run on a floor cut 0.1 m short of where the leader ends: its body ends 0.18 m beyond.
    assert record.floor is not None
    xmin, ymin, xmax, ymax = record.floor
    goal_x = record.pose[-1, leader, 0]
    assert goal_x < xmax
    narrow = dataclasses.replace(record, floor=(xmin, ymin, goal_x - 0.1, ymax))
    beyond = arena_exit(narrow)
    assert beyond is not None and float(beyond[-1, leader]) == np.float64(goal_x + 0.08 - (goal_x - 0.1))
    assert compute_metrics(narrow)[0]["max_arena_exit_m"] >= 0.18 - 1e-9
    # The paper's own triangle-track start puts R1 and R3 16 mm into each other: one collision, listed.
    _, track, track_details = simulated("swarm_triangle_track")
    (contact,) = track_details["collisions"]
    assert track["collisions"] == 1 and contact["between"] == "R1 and R3" and contact["t_s"] < 0.05
    assert 0.0 < contact["depth_m"] < 0.02


def test_formation_switches_is_judged_mission_by_mission() -> None:
    """Eight missions, each its own formation: every one held to millimetres once formed, where the
    first formation's yardstick over the whole run reads a tenth of a metre."""
    import dataclasses

    from shared.metrics import compute_metrics

    record, metrics, _ = simulated("formation_switches")
    segments = metrics["segments"]
    names = ["triangle", "line", "column", "wedge", "circle", "diamond", "wide_line", "triangle"]
    assert [s["formation"] for s in segments] == names
    assert [s["t_s"] for s in segments] == [10.0 * n for n in range(8)]
    assert all(s["formation_rms_error_m"] < 0.005 and s["formation_max_error_m"] < 0.02 for s in segments)
    pooled = np.concatenate([[s["formation_max_error_m"]] for s in segments])
    assert metrics["formation_max_error_m"] == float(pooled.max())
    assert [s["reached_goal"] for s in segments] == [False] * 7 + [True]
    assert abs(metrics["time_to_goal_s"] - (segments[-1]["t_s"] + segments[-1]["time_to_goal_s"])) < 1e-9
    one, _ = compute_metrics(dataclasses.replace(record, phases=[], events=[]))
    assert one["formation_rms_error_m"] > 0.1 > 0.005 > metrics["formation_rms_error_m"]
