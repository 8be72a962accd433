"""Tests of tools/report.py, and of the shared.metrics series it draws, on small synthetic run records."""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.image import imread
from matplotlib.patches import Circle

from shared.metrics import (
    compute_metrics,
    link_outputs,
    nearest_neighbour_distance,
    obstacle_clearance,
    tracking_errors,
)
from shared.record import MODE_INDEX, LinkInfo, ObstacleInfo, RunRecord
from tools.report import LABELS, build_figure, metric_label, write_report

SUBSTEPS = 4
BODY_R = 0.08
OFF_AXIS = 0.05
SPACING = 0.4  # leader to follower along the column, m


def _fine(t: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of the tick poses onto SUBSTEPS plant sub-steps per tick."""
    k_count = t.size
    dt = float(t[1] - t[0]) if k_count > 1 else 0.1
    fine_t = t[0] + dt / SUBSTEPS * np.arange(k_count * SUBSTEPS)
    fine_pose = np.stack(
        [
            np.stack([np.interp(fine_t, t, pose[:, n, c]) for c in range(3)], axis=-1)
            for n in range(pose.shape[1])
        ],
        axis=1,
    )
    return fine_t, fine_pose


def _column_pose(t: np.ndarray) -> np.ndarray:
    """(k, robot, x/y/theta): the leader from x = 0 to 4 m, followers lagging along its heading."""
    k_count = t.size
    s = np.linspace(0.0, 1.0, k_count)
    # Leader: x from 0 to 4 m, a bump in y around the obstacle at x = 2.
    lx = 4.0 * s
    ly = 0.45 * np.exp(-(((lx - 2.0) / 0.5) ** 2))
    lth = np.arctan2(np.gradient(ly), np.gradient(lx))
    pose = np.zeros((k_count, 3, 3))
    pose[:, 0] = np.stack((lx, ly, lth), axis=-1)
    for n in (1, 2):
        back = SPACING * n
        # Followers lag behind along the leader's heading, with a small wobble.
        pose[:, n, 0] = lx - back * np.cos(lth) + 0.02 * np.sin(3.0 * t + n)
        pose[:, n, 1] = ly - back * np.sin(lth) + 0.02 * np.cos(2.0 * t + n)
        pose[:, n, 2] = lth + 0.05 * np.sin(t + n)
    return pose


def _leader_reference(t: np.ndarray, leader: np.ndarray) -> np.ndarray:
    """(k, 5): a reference just off the leader's pose, at 0.2 m/s, stopping 10 ticks before the end."""
    lx, ly, lth = leader[:, 0], leader[:, 1], leader[:, 2]
    reference = np.full((t.size, 5), np.nan)
    reference[:, 0] = lx + 0.01 * np.sin(t)
    reference[:, 1] = ly + 0.01 * np.cos(t)
    reference[:, 2] = lth + 0.02
    reference[:, 3] = 0.2
    reference[:, 4] = 0.0
    reference[-10:] = np.nan  # reference stops at the end
    return reference


def _column_modes(k_count: int) -> np.ndarray:
    """Idle at first, then the leader heads for the goal, avoids and arrives; followers keep formation."""
    mode = np.full((k_count, 3), MODE_INDEX["formation"], dtype=np.int8)
    mode[:, 0] = MODE_INDEX["goal"]
    mode[k_count // 3 : 2 * k_count // 3, 0] = MODE_INDEX["avoid"]
    mode[-15:, 0] = MODE_INDEX["arrived"]
    mode[:3, :] = MODE_INDEX["idle"]
    return mode


def make_line_formation(k_count: int = 200) -> RunRecord:
    """Three robots in a column (leader ahead), bending round an obstacle on the way to a goal."""
    dt = 0.1
    t = dt * np.arange(k_count)
    pose = _column_pose(t)
    lx = pose[:, 0, 0]
    fine_t, fine_pose = _fine(t, pose)
    obstacle = ObstacleInfo(
        x=2.0,
        y=-0.15,
        radius_m=0.12,
        safety_radius_m=0.2,
        robot_radius_m=BODY_R,
        cycle_radius_m=0.12 + 0.2 + BODY_R,
    )
    return RunRecord(
        scenario="line formation past one obstacle",
        robot_ids=[1, 2, 3],
        control_period_s=dt,
        t=t,
        pose=pose,
        estimate=pose + 0.005,
        command=np.zeros((k_count, 3, 2)),
        saturated=np.zeros((k_count, 3), dtype=bool),
        mode=_column_modes(k_count),
        slot=np.tile(np.array([0, 1, 2], dtype=np.int16), (k_count, 1)),
        reference=_leader_reference(t, pose[:, 0]),
        fine_t=fine_t,
        fine_pose=fine_pose,
        offsets={0: (0.0, 0.0), 1: (-SPACING, 0.0), 2: (-2 * SPACING, 0.0)},
        links=[
            LinkInfo(slot=1, kind="lpsi", parents=(0,), desired=(SPACING - OFF_AXIS, math.pi)),
            LinkInfo(slot=2, kind="ll", parents=(0, 1), desired=(2 * SPACING - OFF_AXIS, SPACING - OFF_AXIS)),
        ],
        obstacles=[obstacle],
        goal=(4.0, 0.0),
        off_axis_m=OFF_AXIS,
        body_radius_m=BODY_R,
        cycles=[(2.0, -0.15, obstacle.cycle_radius_m + 0.05)],
        path=np.stack((lx, np.zeros_like(lx)), axis=-1),
    )


def make_single_robot(k_count: int = 2) -> RunRecord:
    """One static robot: no links, no obstacles, no goal, NaN reference, one mode, empty fine series."""
    t = 0.1 * np.arange(k_count)
    pose = np.zeros((k_count, 1, 3))
    pose[:, 0, 0] = 0.5
    pose[:, 0, 2] = 0.3
    return RunRecord(
        scenario="single robot hold",
        robot_ids=[7],
        control_period_s=0.1,
        t=t,
        pose=pose,
        estimate=pose.copy(),
        command=np.zeros((k_count, 1, 2)),
        saturated=np.zeros((k_count, 1), dtype=bool),
        mode=np.full((k_count, 1), MODE_INDEX["hold"], dtype=np.int8),
        slot=np.zeros((k_count, 1), dtype=np.int16),
        reference=np.full((k_count, 5), np.nan),
        fine_t=np.zeros(0),
        fine_pose=np.zeros((0, 1, 3)),
        offsets={0: (0.0, 0.0)},
        links=[],
        obstacles=[],
        goal=None,
        off_axis_m=OFF_AXIS,
        body_radius_m=BODY_R,
    )


METRICS = {
    "goal_error_m": 0.0123,
    "formation_rms_error_m": 0.0311,
    "min_safety_clearance_m": -0.004,
    "min_inter_robot_distance_m": None,
    "collisions": 0,
    "settled": True,
}


def _check_png(path: pathlib.Path) -> None:
    assert path.exists()
    assert path.read_bytes()[:4] == b"\x89PNG"
    image = imread(path)
    assert image.ndim == 3
    assert image.shape[1] >= 1000
    assert image.shape[0] >= 600
    assert float(np.std(image[..., :3])) > 0.02


@pytest.mark.parametrize(
    "record",
    [
        make_line_formation(),
        make_line_formation(k_count=2),
        make_single_robot(),
        make_single_robot(k_count=50),
    ],
    ids=["formation", "formation-K2", "single-K2", "single-K50"],
)
def test_write_report_png(record: RunRecord, tmp_path: pathlib.Path) -> None:
    out = tmp_path / "nested" / "report.png"
    write_report(record, METRICS, out)
    _check_png(out)


def test_write_report_empty_metrics_and_str_path(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "r.png"
    write_report(make_line_formation(k_count=30), {}, str(out))
    _check_png(out)


def _leader_frame(reference: np.ndarray, leader: np.ndarray) -> tuple[float, float]:
    """(e1, e2): reference minus leader position, rotated into the leader's frame, by hand."""
    dx, dy = reference[0] - leader[0], reference[1] - leader[1]
    c, s = math.cos(leader[2]), math.sin(leader[2])
    return c * dx + s * dy, -s * dx + c * dy


def test_derived_series() -> None:
    record = make_line_formation(k_count=50)
    # Tracking error = reference - leader pose in the leader's frame, NaN where the reference is absent.
    err = tracking_errors(record)
    assert np.isnan(err[-1]).all()
    k = 20
    e1, e2 = _leader_frame(record.reference[k], record.pose[k, 0])
    assert err[k, 0] == pytest.approx(e1) and err[k, 1] == pytest.approx(e2)
    assert err[k, 2] == pytest.approx(record.reference[k, 2] - record.pose[k, 0, 2])
    # lpsi link output recomputed by hand at one tick.
    dist, psi = link_outputs(record, record.links[0])
    leader, follower = record.pose[k, 0], record.pose[k, 1]
    p = follower[0:2] + OFF_AXIS * np.array([math.cos(follower[2]), math.sin(follower[2])])
    assert dist[k] == pytest.approx(math.hypot(*(p - leader[0:2])))
    expected_psi = (math.atan2(p[1] - leader[1], p[0] - leader[0]) - leader[2] + math.pi) % (
        2 * math.pi
    ) - math.pi
    assert psi[k] == pytest.approx(expected_psi)
    # Clearance: one obstacle, so it is |C - Q| - (delta + r_r), on the plant sub-steps.
    clearance = obstacle_clearance(record)
    assert clearance is not None and clearance.shape == (50 * SUBSTEPS, 3)
    o = record.obstacles[0]
    f = k * SUBSTEPS + 1
    c = record.fine_pose[f, 2, 0:2]
    assert clearance[f, 2] == pytest.approx(
        math.hypot(c[0] - o.x, c[1] - o.y) - (o.safety_radius_m + o.robot_radius_m)
    )
    assert obstacle_clearance(make_single_robot()) is None
    # Separation: the nearer of the two other robots, on the plant sub-steps.
    near = nearest_neighbour_distance(record)
    assert near is not None and near.shape == (50 * SUBSTEPS, 3)
    centres = record.fine_pose[f, :, 0:2]
    gaps = [math.hypot(*(centres[1] - centres[j])) for j in (0, 2)]
    assert near[f, 1] == pytest.approx(min(gaps))
    assert nearest_neighbour_distance(make_single_robot()) is None


def test_slot_reassignment_follows_slots(tmp_path: pathlib.Path) -> None:
    """The leader is whoever holds slot 0, even when slots are swapped half-way through."""
    record = make_line_formation(k_count=40)
    record.slot[20:, 0], record.slot[20:, 1] = 1, 0
    err = tracking_errors(record)
    np.testing.assert_allclose(err[25, 0:2], _leader_frame(record.reference[25], record.pose[25, 1]))
    write_report(record, METRICS, tmp_path / "swap.png")
    _check_png(tmp_path / "swap.png")


def test_robustness_absent_robot_ll_only_and_one_tick(tmp_path: pathlib.Path) -> None:
    """A robot missing for a while (NaN pose, slot -1), only "ll" links, and a one-tick record."""
    record = make_line_formation(k_count=60)
    record.pose[10:20, 2] = np.nan
    record.slot[10:20, 2] = -1
    record.mode[30:35, 1] = 99  # out-of-range mode index is clipped, not fatal
    record.links = [LinkInfo(slot=2, kind="ll", parents=(0, 1), desired=(0.75, 0.35))]
    record.goal = None
    record.path = None
    record.cycles = []
    write_report(record, {"goal_error_m": float("nan")}, tmp_path / "absent.png")
    _check_png(tmp_path / "absent.png")

    one = make_single_robot(k_count=1)
    write_report(one, {}, tmp_path / "one.png")
    _check_png(tmp_path / "one.png")


def make_long_field(length_m: float = 14.0) -> RunRecord:
    """The column of `make_line_formation` stretched along a long, narrow field (the wide layout)."""
    record = make_line_formation(k_count=120)
    stretch = length_m / 4.0
    for series in (record.pose, record.estimate, record.fine_pose):
        series[..., 0] *= stretch
    record.path = None
    record.goal = (length_m, 0.0)
    record.floor = (-0.5, -0.6, length_m + 0.5, 0.9)
    return record


def _band_boxes_in_figure(record: RunRecord, metrics: dict) -> list[str]:
    """Render the report; assert every text of its band, box and all, lies inside the page, below every
    panel and clear of the other boxes; return the band's texts."""
    figure = build_figure(record, metrics)
    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    renderer = canvas.get_renderer()
    page = figure.bbox
    band = figure.subfigs[1]
    panels_bottom = min(ax.get_tightbbox(renderer).y0 for ax in figure.axes)
    boxes = []
    for text in band.texts:
        extent = text.get_window_extent(renderer)
        patch = text.get_bbox_patch()
        if patch is not None:
            extent = patch.get_window_extent(renderer)
        assert page.x0 - 0.5 <= extent.x0 and extent.x1 <= page.x1 + 0.5, (text.get_text()[:40], extent)
        assert page.y0 - 0.5 <= extent.y0 and extent.y1 <= page.y1 + 0.5, (text.get_text()[:40], extent)
        assert extent.y1 <= panels_bottom + 0.5, text.get_text()[:40]  # nothing of the band under a panel
        boxes.append(extent)
    for i, a in enumerate(boxes):
        for b in boxes[:i]:
            assert not a.overlaps(b), (a, b)
    return [text.get_text() for text in band.texts]


@pytest.mark.parametrize("name", ["one robot", "long field"])
def test_the_metrics_box_is_never_clipped(name: str) -> None:
    record = make_single_robot(k_count=50) if name == "one robot" else make_long_field()
    metrics, _ = compute_metrics(record)
    texts = "\n".join(_band_boxes_in_figure(record, metrics))
    for key in metrics:  # every row is there, the collisions and wheel saturation among them
        if key not in ("scenario", "robots", "duration_s", "segments"):
            assert (LABELS.get(key) or metric_label(key)) in texts, key
    assert "collisions" in texts and "wheel saturation fraction" in texts
    # Many more rows and a long Missions table still fit: the band grows with them.
    many = {**metrics, **{f"extra_{i}_m": 0.001 * i for i in range(30)}}
    segment = {"number": 1, "t_s": 0.0, "formation": "line", "goal": [1.0, 2.0], "notes": ["moved 0.2 m"]}
    many["segments"] = [{**segment, "number": n, "t_s": 10.0 * n} for n in range(1, 41)]
    texts = "\n".join(_band_boxes_in_figure(record, many))
    assert "extra 29" in texts and "#29" in texts and "... and 11 more" in texts


def test_page_and_report_draw_the_same_safety_circle() -> None:
    """The safety circle is delta about the centre (`safety_radius_m`), on report.png and on the page."""
    record = make_line_formation(k_count=20)
    (obstacle,) = record.obstacles
    figure = build_figure(record, {})
    dashed = [
        p
        for p in figure.axes[0].patches
        if isinstance(p, Circle) and p.get_linestyle() == "--" and p.center == (obstacle.x, obstacle.y)
    ]
    assert [p.get_radius() for p in dashed] == [obstacle.safety_radius_m]
    page = (pathlib.Path(__file__).resolve().parents[1] / "tools/dashboard/static/app.js").read_text()
    drawn = page[page.index("function drawObstacle") :]
    drawn = drawn[: drawn.index("\n  }\n")]
    assert "circle(o.x, o.y, o.safety_radius_m)" in drawn and "o.radius_m + o.safety_radius_m" not in drawn
