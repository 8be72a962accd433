"""One-page PNG report of a run, in the style of the paper's Figs. 17-25.

The page shows the floor-plane trajectories in the arena with obstacles and formation snapshots, the
leader's tracking errors, the formation link outputs against their desired values, the per-robot mode
timeline, obstacle clearance and inter-robot separation; each change of mission is a numbered line on
every time plot and each mission's goal is marked on the map.  Under the plots, a text band as tall
as its rows: warnings (a recording cut off, arena exits, a stretch under an unknown mission), every
key metric, and the Missions table (one line per mission, `metrics["segments"]`).  The trajectory
panel is the left column for square or tall runs and a band across the top for wide ones (see
`build_figure`).

Everything is drawn with the object-oriented matplotlib API on a private ``Figure`` (Agg canvas), so the
module has no pyplot global state and is safe to call from worker threads or processes.
"""

from __future__ import annotations

import itertools
import logging
import math
import pathlib
import textwrap
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

import matplotlib

matplotlib.use("Agg")

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import BoundaryNorm, ListedColormap, to_rgb
from matplotlib.figure import Figure, FigureBase, SubFigure
from matplotlib.gridspec import GridSpec, SubplotSpec
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle

from shared.metrics import (
    FloatArray,
    IntArray,
    arena_exits,
    goal_distance,
    link_outputs,
    nearest_neighbour_distance,
    obstacle_clearance,
    slot_columns,
    tracking_errors,
    wrap_array,
)
from shared.record import MODES, LinkInfo, Phase, RunRecord

logger = logging.getLogger(__name__)

FIGSIZE_IN: tuple[float, float] = (16.0, 10.0)
DPI: int = 150
N_SNAPSHOTS: int = 5

# Robot colours avoid the reds/oranges/greys used for obstacles and references.
ROBOT_COLOURS: tuple[str, ...] = (
    "#1f77b4",  # blue
    "#2ca02c",  # green
    "#9467bd",  # purple
    "#17becf",  # cyan
    "#8c564b",  # brown
    "#e377c2",  # pink
    "#bcbd22",  # olive
    "#393b79",  # navy
    "#637939",  # moss
    "#7b4173",  # plum
)
MODE_COLOURS: dict[str, str] = {
    "idle": "#e0e0e0",
    "stopped": "#404040",
    "hold": "#9ecae1",
    "track": "#3182bd",
    "goal": "#31a354",
    "avoid": "#fd8d3c",
    "arrived": "#756bb1",
    "formation": "#74c476",
    "forming": "#c7e9c0",
    "docking": "#e377c2",
    "blocked": "#d62728",
}
OBSTACLE_BODY = "#7f7f7f"
SAFETY_COLOUR = "#d62728"
EVENT_COLOUR = "0.35"
MISSION_COLOUR = "#6a3d9a"
ARENA_COLOUR = "0.15"
_T = TypeVar("_T")
CYCLE_COLOUR = "#ff7f0e"
LEADER_CYCLE_COLOUR = "#222222"
REFERENCE_COLOUR = "0.55"
PATH_COLOUR = "0.65"
PANEL_TITLE_SIZE = 10
LEGEND_SIZE = 7


# --------------------------------------------------------------------------------------------------------
# Drawing helpers (the derived series themselves come from shared.metrics)
# --------------------------------------------------------------------------------------------------------


def robot_colour(column: int) -> str:
    """Colour of robot column `column`, the same in every panel."""
    return ROBOT_COLOURS[column % len(ROBOT_COLOURS)]


def _lighten(colour: str, amount: float = 0.45) -> tuple[float, float, float]:
    """Mix `colour` with white; used for a link's second output."""
    r, g, b = to_rgb(colour)
    return (r + (1.0 - r) * amount, g + (1.0 - g) * amount, b + (1.0 - b) * amount)


def majority_column(columns: IntArray) -> int:
    """The column that held a slot for the most ticks (-1 if nobody ever held it)."""
    held = columns[columns >= 0]
    if held.size == 0:
        return -1
    return int(np.bincount(held).argmax())


def time_edges(t: FloatArray, period: float) -> FloatArray:
    """Cell edges around tick times, for drawing bands. Shape (K + 1,)."""
    if t.size == 1:
        half = 0.5 * (period if period > 0 else 1.0)
        return np.array([t[0] - half, t[0] + half])
    mid = 0.5 * (t[:-1] + t[1:])
    return np.concatenate(([t[0] - (mid[0] - t[0])], mid, [t[-1] + (t[-1] - mid[-1])]))


# --------------------------------------------------------------------------------------------------------
# Formatting helpers
# --------------------------------------------------------------------------------------------------------


def format_metric(key: str, value: object) -> str:
    """Human-readable value of one metric: keys ending in _m are shown in millimetres."""
    if value is None:
        return "n/a"
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, int | np.integer):
        return f"{int(value)}" if not key.endswith("_m") else f"{1000.0 * int(value):.1f} mm"
    if isinstance(value, float | np.floating):
        v = float(value)
        if not math.isfinite(v):
            return str(v)
        if key.endswith("_length_m"):
            return f"{v:.2f} m"
        if key.endswith("_m"):
            return f"{1000.0 * v:.1f} mm"
        if key.endswith("_s"):
            return f"{v:.2f} s"
        if key.endswith("_deg"):
            return f"{v:.2f}°"
        if key.endswith("_rad"):
            return f"{v:.4f} rad ({math.degrees(v):.2f}°)"
        return f"{v:.4g}"
    text = str(value)
    return text if len(text) <= 40 else text[:37] + "..."


def metric_label(key: str) -> str:
    """'min_safety_clearance_m' -> 'min safety clearance'."""
    for suffix in ("_m", "_s", "_deg", "_rad"):
        if key.endswith(suffix) and len(key) > len(suffix):
            key = key[: -len(suffix)]
            break
    return key.replace("_", " ")


LABELS = {"truncated": "recording cut off", "segments": "missions"}


def metric_rows(record: RunRecord, metrics: Mapping[str, object]) -> list[tuple[str, str]]:
    """The rows of the metrics box: the run's robots, length and rate, then every metric but the
    per-mission ones (the Missions table has those), none left out."""
    t = np.asarray(record.t, dtype=float)
    duration = float(t[-1] - t[0]) if t.size else 0.0
    rows: list[tuple[str, str]] = [
        ("robots", ", ".join(f"R{r}" for r in record.robot_ids)),
        ("duration", f"{duration:.1f} s"),
        ("control ticks", f"{t.size} @ {record.control_period_s * 1000:.0f} ms"),
    ]
    for k, v in metrics.items():
        if k in ("scenario", "robots", "duration_s", "segments"):
            continue
        rows.append((LABELS.get(str(k), metric_label(str(k))), format_metric(str(k), v)))
    return rows


def _rows_text(rows: Sequence[tuple[str, str]]) -> str:
    width = max((len(name) for name, _ in rows), default=0)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def _text_panel(ax: Axes, title: str, message: str) -> None:
    """An empty panel that only says why it is empty."""
    ax.set_title(title, fontsize=PANEL_TITLE_SIZE, loc="left")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_color("0.85")
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes, color="0.45", fontsize=10)


def mission_starts(record: RunRecord) -> list[tuple[int, float]]:
    """(number from 1, time) of each mission after the first: where a new one came in force."""
    out: list[tuple[int, float]] = []
    for before, phase in itertools.pairwise(record.phases):
        if phase.mission != before.mission:
            out.append((phase.mission + 1, phase.t_s))
    return out


def _mark_changes(ax: Axes, record: RunRecord) -> None:
    """A line at each change of mission, labelled with the new mission's number (the Missions table
    says what it was), and a dotted one at each other operator event (an estop, an obstacle, a kill)."""
    t = np.asarray(record.t, dtype=float)
    starts = mission_starts(record)
    for number, t_s in starts:
        ax.axvline(t_s, color=MISSION_COLOUR, ls="-", lw=1.0, alpha=0.8, zorder=3)
        if t.size and t[0] <= t_s <= t[-1]:
            ax.text(
                t_s,
                0.985,
                f" #{number}",
                transform=ax.get_xaxis_transform(),
                ha="left",
                va="top",
                fontsize=6,
                color=MISSION_COLOUR,
                zorder=4,
            )
    at = {t_s for _, t_s in starts}
    for event in record.events:
        if not any(abs(event.t_s - s) < 1e-9 for s in at):
            ax.axvline(event.t_s, color=EVENT_COLOUR, ls=":", lw=0.9, zorder=2)


def _time_axis(
    ax: Axes, t: FloatArray, title: str, ylabel: str, xlabel: bool = True, record: RunRecord | None = None
) -> None:
    """Common styling of a panel plotted against time, with the mission changes and other operator
    events marked (`_mark_changes`)."""
    if record is not None:
        _mark_changes(ax, record)
    ax.set_title(title, fontsize=PANEL_TITLE_SIZE, loc="left")
    ax.set_ylabel(ylabel)
    if xlabel:
        ax.set_xlabel("t (s)")
    if t.size >= 2 and t[-1] > t[0]:
        ax.set_xlim(float(t[0]), float(t[-1]))
    ax.grid(True, alpha=0.3, linewidth=0.6)
    ax.tick_params(labelsize=8)


def _label_events(ax: Axes, record: RunRecord) -> None:
    """What each operator event was, along a line at its time (those within the run: a label far
    outside the axes would be rasterised there), over the mission changes (`_mark_changes`)."""
    t = np.asarray(record.t, dtype=float)
    for event in record.events:
        if not (t.size and t[0] <= event.t_s <= t[-1]):
            continue
        ax.axvline(event.t_s, color=EVENT_COLOUR, ls=":", lw=0.9, zorder=3)
        ax.text(
            event.t_s,
            0.02,
            " " + event.label(),
            transform=ax.get_xaxis_transform(),
            rotation=90,
            va="bottom",
            ha="right",
            fontsize=6,
            color="black",
            zorder=4,
        )
    _mark_changes(ax, record)


# --------------------------------------------------------------------------------------------------------
# Panels
# --------------------------------------------------------------------------------------------------------


def _snapshot_ticks(k_count: int, count: int = N_SNAPSHOTS) -> list[int]:
    """~count evenly spaced tick indices, first and last included."""
    return sorted({int(x) for x in np.rint(np.linspace(0, k_count - 1, min(count, k_count)))})


def _trajectory_series(record: RunRecord) -> FloatArray:
    """The densest pose series available for drawing paths: fine_pose if it is usable, else pose."""
    fine = np.asarray(record.fine_pose, dtype=float)
    pose = np.asarray(record.pose, dtype=float)
    if fine.ndim == 3 and fine.shape[0] >= 2 and fine.shape[1:] == pose.shape[1:]:
        return fine
    return pose


def _phase_items(record: RunRecord, items: Callable[[RunRecord | Phase], list[_T]]) -> list[tuple[_T, bool]]:
    """Every distinct item (obstacle, cycle) of any phase, and whether it is there at the end."""
    phases: list[RunRecord | Phase] = [record, *record.phases]
    final = items(phases[-1])
    seen: list[_T] = []
    for phase in phases:
        seen += [item for item in items(phase) if item not in seen]
    return [(item, item in final) for item in seen]


def _ring(ax: Axes, x: float, y: float, radius: float, **style: Any) -> None:
    ax.add_patch(Circle((x, y), radius, zorder=2, **({"fill": False} | style)))


def _draw_obstacles(ax: Axes, record: RunRecord) -> list[Any]:
    """Each obstacle's body, safety circle and limit cycle, and the leader's own cycles; legend handles.
    With operator events, every phase's: those gone by the end (moved or removed) faded."""
    handles: list[Any] = []
    for o, present in _phase_items(record, lambda p: p.obstacles):
        alpha = 1.0 if present else 0.3
        body = {"fill": True, "facecolor": OBSTACLE_BODY, "edgecolor": "0.2", "lw": 0.8}
        _ring(ax, o.x, o.y, o.radius_m, alpha=alpha, **body)
        _ring(ax, o.x, o.y, o.safety_radius_m, edgecolor=SAFETY_COLOUR, ls="--", lw=1.0, alpha=alpha)
        _ring(ax, o.x, o.y, o.cycle_radius_m, edgecolor=CYCLE_COLOUR, ls=":", lw=1.3, alpha=alpha)
    if any(p.obstacles for p in (record, *record.phases)):
        handles += [
            Patch(facecolor=OBSTACLE_BODY, edgecolor="0.2", label="obstacle"),
            Line2D([], [], color=SAFETY_COLOUR, ls="--", lw=1.0, label="safety circle"),
            Line2D([], [], color=CYCLE_COLOUR, ls=":", lw=1.3, label="limit cycle"),
        ]
    for (cx, cy, radius), present in _phase_items(record, lambda p: p.cycles):
        _ring(
            ax, cx, cy, radius, edgecolor=LEADER_CYCLE_COLOUR, ls="-.", lw=0.7, alpha=0.7 if present else 0.25
        )
    if any(p.cycles for p in (record, *record.phases)):
        handles.append(
            Line2D([], [], color=LEADER_CYCLE_COLOUR, ls="-.", lw=0.7, alpha=0.7, label="leader's cycle")
        )
    return handles


def _draw_path_and_reference(ax: Axes, record: RunRecord) -> list[Any]:
    """The nominal path and the leader's reference; legend handles."""
    handles: list[Any] = []
    if record.path is not None and np.size(record.path) >= 2:
        path = np.asarray(record.path, dtype=float).reshape(-1, 2)
        ax.plot(path[:, 0], path[:, 1], color=PATH_COLOUR, ls="--", lw=1.2, zorder=1)
        handles.append(Line2D([], [], color=PATH_COLOUR, ls="--", lw=1.2, label="nominal path"))
    ref = np.asarray(record.reference, dtype=float)
    if ref.size and np.isfinite(ref[:, 0:2]).all(axis=1).any():
        ax.plot(ref[:, 0], ref[:, 1], color=REFERENCE_COLOUR, lw=0.8, zorder=3)
        handles.append(Line2D([], [], color=REFERENCE_COLOUR, lw=0.8, label="leader reference"))
    return handles


def _draw_robot_paths(ax: Axes, record: RunRecord, leader_col: int) -> list[Any]:
    """Each robot's path (the leader's thicker) with start and end markers; one legend handle per robot."""
    pose = np.asarray(record.pose, dtype=float)
    series = _trajectory_series(record)
    handles: list[Any] = []
    for n, rid in enumerate(record.robot_ids):
        colour = robot_colour(n)
        is_leader = n == leader_col
        xy = series[:, n, 0:2]
        ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=2.0 if is_leader else 1.4, zorder=4)
        label = f"R{rid} (leader)" if is_leader else f"R{rid}"
        handles.append(Line2D([], [], color=colour, lw=2.0 if is_leader else 1.4, label=label))
        finite = np.nonzero(np.isfinite(pose[:, n, 0:2]).all(axis=1))[0]
        if finite.size:
            x0, y0 = pose[finite[0], n, 0:2]
            x1, y1 = pose[finite[-1], n, 0:2]
            ax.plot(x0, y0, marker="o", ms=7, mfc="white", mec=colour, mew=1.6, ls="none", zorder=6)
            ax.plot(x1, y1, marker="s", ms=6, mfc=colour, mec="black", mew=0.6, ls="none", zorder=6)
    return handles


def _numbers(numbers: list[int]) -> str:
    """'#1-3, #5' for [1, 2, 3, 5]."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return ", ".join(f"#{r[0]}" if len(r) == 1 else f"#{r[0]}-{r[-1]}" for r in runs)


def mission_goals(record: RunRecord) -> list[tuple[tuple[float, float], list[int]]]:
    """Each distinct goal the leader flew, with the numbers (from 1) of the missions that had it, in the
    order they first did."""
    goals: dict[tuple[float, float], list[int]] = {}
    for n, (_, piece) in enumerate(record.missions(), start=1):
        if piece.goal is not None:
            goals.setdefault((float(piece.goal[0]), float(piece.goal[1])), []).append(n)
    return list(goals.items())


def _start_end_goal_handles(ax: Axes, record: RunRecord) -> list[Any]:
    """Legend handles of the start and end markers; draws each mission's goal star, labelled with the
    missions that had it when there were several (the last one gold), and adds their handles."""
    handles: list[Any] = [
        Line2D([], [], marker="o", ms=7, mfc="white", mec="0.3", mew=1.4, ls="none", label="start"),
        Line2D([], [], marker="s", ms=6, mfc="0.5", mec="black", mew=0.6, ls="none", label="end"),
    ]
    goals = mission_goals(record)
    several = len(record.missions()) > 1
    for i, (goal, numbers) in enumerate(goals):
        face = "gold" if i == len(goals) - 1 else "none"
        ax.plot(*goal, marker="*", ms=18, mfc=face, mec="black", mew=0.8, ls="none", zorder=7)
        if several:
            ax.annotate(
                _numbers(numbers),
                goal,
                xytext=(7, -9),
                textcoords="offset points",
                fontsize=7,
                color=MISSION_COLOUR,
                zorder=8,
            )
    if goals:
        handles.append(
            Line2D([], [], marker="*", ms=13, mfc="gold", mec="black", mew=0.8, ls="none", label="goal")
        )
    if len(goals) > 1:
        handles.append(
            Line2D(
                [], [], marker="*", ms=13, mfc="none", mec="black", mew=0.8, ls="none", label="earlier goal"
            )
        )
    return handles


def _draw_arena(ax: Axes, record: RunRecord) -> list[Any]:
    """The arena's edges (the floor the barriers keep the bodies on) and a cross where each arena exit
    went farthest (`shared.metrics.arena_exits`); legend handles."""
    if record.floor is None:
        return []
    xmin, ymin, xmax, ymax = record.floor
    style = {"edgecolor": ARENA_COLOUR, "lw": 1.3, "ls": "-", "fill": False, "zorder": 2}
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, **style))
    handles: list[Any] = [Line2D([], [], color=ARENA_COLOUR, lw=1.3, label="arena")]
    exits = arena_exits(record) or []
    for exit_ in exits:
        ax.plot(exit_["x"], exit_["y"], marker="X", ms=9, mfc=SAFETY_COLOUR, mec="white", ls="none", zorder=9)
    if exits:
        handles.append(
            Line2D([], [], marker="X", ms=9, mfc=SAFETY_COLOUR, mec="white", ls="none", label="arena exit")
        )
    return handles


def _draw_snapshot_layer(ax: Axes, record: RunRecord) -> list[Any]:
    """Formation snapshots (bodies, headings, links, desired slots) if there are any; legend handles."""
    k_count, n_robots = np.shape(record.pose)[0:2]
    if not (n_robots and k_count):
        return []
    _draw_snapshots(ax, record)
    handles: list[Any] = [
        Line2D([], [], marker="o", ms=8, mfc=(0.5, 0.5, 0.5, 0.25), mec="0.3", ls="none", label="snapshot"),
    ]
    phases: list[RunRecord | Phase] = [record, *record.phases]
    if any(p.links for p in phases):
        handles.append(Line2D([], [], color="0.25", lw=0.8, label="formation link"))
    if any(len(p.offsets) > 1 for p in phases):
        handles.append(Line2D([], [], marker="x", ms=6, color="0.3", ls="none", label="desired slot"))
    return handles


def _trajectory_legend(ax: Axes, handles: list[Any], wide: bool) -> None:
    """The trajectory legend: right of the panel in the wide layout, below it otherwise."""
    if wide:
        ax.legend(
            handles=handles,
            loc="upper left",
            bbox_to_anchor=(1.01, 1.0),
            ncol=2 if len(handles) > 9 else 1,
            fontsize=LEGEND_SIZE + 1,
            frameon=False,
            handlelength=2.2,
            columnspacing=1.2,
        )
    else:
        ax.legend(
            handles=handles,
            loc="upper center",
            bbox_to_anchor=(0.5, -0.07),
            ncol=min(5, max(1, len(handles))),
            fontsize=LEGEND_SIZE + 1,
            frameon=False,
            handlelength=2.2,
            columnspacing=1.4,
        )


def _draw_trajectories(ax: Axes, record: RunRecord, leader_col: int, wide: bool = False) -> None:
    """Panel 1: floor-plane paths, obstacles, cycles, goal, references and formation snapshots.

    `wide` puts the legend to the right of the panel (wide layout) instead of below it.
    """
    scenery = _draw_arena(ax, record) + _draw_obstacles(ax, record) + _draw_path_and_reference(ax, record)
    robots = _draw_robot_paths(ax, record, leader_col)
    handles = robots + scenery + _start_end_goal_handles(ax, record) + _draw_snapshot_layer(ax, record)
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.06)
    _ensure_min_span(ax, max(12.0 * record.body_radius_m, 0.5))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Trajectories in the floor plane", fontsize=PANEL_TITLE_SIZE + 1, loc="left")
    ax.grid(True, alpha=0.3, linewidth=0.6)
    _trajectory_legend(ax, handles, wide)


def _ensure_min_span(ax: Axes, span: float) -> None:
    """Grow the data limits about their centre to at least `span` metres each way (a static robot)."""
    lim = ax.dataLim
    if not (np.isfinite(lim.bounds).all() and lim.width >= 0 and lim.height >= 0):
        return
    cx, cy = 0.5 * (lim.x0 + lim.x1), 0.5 * (lim.y0 + lim.y1)
    half_w, half_h = 0.5 * max(lim.width, span), 0.5 * max(lim.height, span)
    ax.update_datalim([(cx - half_w, cy - half_h), (cx + half_w, cy + half_h)])
    ax.autoscale_view()


Segment = tuple[tuple[float, float], tuple[float, float]]


def _draw_bodies(ax: Axes, pose_k: FloatArray, r: float, headings: list[Segment], colours: list[str]) -> None:
    """Every robot's body at one tick; its heading tick is appended to `headings` and `colours`."""
    for n in range(pose_k.shape[0]):
        x, y, th = pose_k[n]
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        colour = robot_colour(n)
        ax.add_patch(Circle((x, y), r, facecolor=colour, alpha=0.22, edgecolor="none", zorder=5))
        ax.add_patch(Circle((x, y), r, fill=False, edgecolor=colour, lw=1.0, zorder=5))
        if math.isfinite(th):
            tip = (x + 1.7 * r * math.cos(th), y + 1.7 * r * math.sin(th))
            headings.append(((x, y), tip))
            colours.append(colour)


def _phase_at(record: RunRecord, t: float) -> RunRecord | Phase:
    """The phase in force at time `t` (the record itself for a run of one phase)."""
    return next((p for p in reversed(record.phases) if p.t_s <= t + 1e-9), record)


def _link_segments(record: RunRecord, phase: RunRecord | Phase, cols: IntArray, k: int) -> list[Segment]:
    """Centre-to-centre segments of the formation links of `phase` held at tick k."""
    pose = record.pose
    segments: list[Segment] = []
    for link in phase.links:
        if max(link.slot, *link.parents) >= cols.shape[1]:
            continue
        child = cols[k, link.slot]
        if child < 0:
            continue
        c = pose[k, child, 0:2]
        for p in link.parents:
            parent = cols[k, p]
            if parent < 0:
                continue
            q = pose[k, parent, 0:2]
            segments.append(((float(c[0]), float(c[1])), (float(q[0]), float(q[1]))))
    return segments


def _draw_slot_targets(ax: Axes, record: RunRecord, phase: RunRecord | Phase, cols: IntArray, k: int) -> None:
    """Desired slot centres of `phase` relative to the leader at tick k, in the colour of the robot
    holding each."""
    lead = cols[k, 0]
    if lead < 0 or len(phase.offsets) <= 1:
        return
    lx, ly, lth = record.pose[k, lead]
    rot = np.array([[math.cos(lth), -math.sin(lth)], [math.sin(lth), math.cos(lth)]])
    origin = np.asarray(phase.offsets.get(0, (0.0, 0.0)), dtype=float)
    for s, off in phase.offsets.items():
        if s == 0:
            continue
        held = cols[k, s] if s < cols.shape[1] else -1
        colour = robot_colour(int(held)) if held >= 0 else "0.3"
        dx, dy = rot @ (np.asarray(off, dtype=float) - origin)
        ax.plot(lx + dx, ly + dy, marker="x", ms=5, mew=1.0, color=colour, alpha=0.8, zorder=6)


def _label_snapshot_time(ax: Axes, record: RunRecord, cols: IntArray, k: int, r: float) -> None:
    """The snapshot's time since the start, above the leader."""
    t = np.asarray(record.t, dtype=float)
    lead = cols[k, 0]
    if lead < 0:
        return
    duration = float(t[-1] - t[0]) if t.size else 0.0
    time_format = "{:.0f} s" if duration >= 20.0 else "{:.1f} s"
    lx, ly = record.pose[k, lead, 0:2]
    ax.annotate(
        time_format.format(t[k] - t[0]) if t.size else "",
        (lx, ly + 1.8 * r),
        xytext=(0, 2),
        textcoords="offset points",
        ha="center",
        va="bottom",
        fontsize=7,
        color="0.3",
        zorder=8,
    )


def _draw_snapshots(ax: Axes, record: RunRecord) -> None:
    """Robots drawn as bodies with heading ticks at a few times, joined along the formation links."""
    pose = np.asarray(record.pose, dtype=float)
    r = float(record.body_radius_m) if record.body_radius_m > 0 else 0.05
    cols = slot_columns(record)
    link_segments: list[Segment] = []
    heading_segments: list[Segment] = []
    heading_colours: list[str] = []
    for k in _distinct_snapshots(pose, _snapshot_ticks(pose.shape[0]), r):
        phase = _phase_at(record, float(record.t[k]))
        _draw_bodies(ax, pose[k], r, heading_segments, heading_colours)
        link_segments += _link_segments(record, phase, cols, k)
        _draw_slot_targets(ax, record, phase, cols, k)
        _label_snapshot_time(ax, record, cols, k, r)
    if link_segments:
        ax.add_collection(LineCollection(link_segments, colors="0.25", linewidths=0.8, alpha=0.8, zorder=5))
    if heading_segments:
        ax.add_collection(LineCollection(heading_segments, colors=heading_colours, linewidths=1.4, zorder=6))


def _distinct_snapshots(pose: FloatArray, ticks: list[int], r: float) -> list[int]:
    """Drop snapshot ticks at which no robot has moved (by r / 2 or 10 deg) since the last one kept."""
    kept: list[int] = []
    for k in ticks:
        if kept:
            last = pose[kept[-1]]
            moved = np.hypot(pose[k, :, 0] - last[:, 0], pose[k, :, 1] - last[:, 1])
            turned = np.abs(wrap_array(pose[k, :, 2] - last[:, 2]))
            change = (moved > 0.5 * r) | (turned > math.radians(10.0))
            # NaN comparisons are False; a robot appearing or vanishing counts as a change.
            change |= np.isfinite(pose[k, :, 0]) != np.isfinite(last[:, 0])
            if not change.any():
                continue
        kept.append(k)
    return kept


def _draw_tracking(ax_xy: Axes, ax_th: Axes | None, record: RunRecord) -> None:
    """Panel 2: the leader's tracking errors e1, e2 (in its own frame) and e3 against its reference."""
    t = np.asarray(record.t, dtype=float)
    ref = np.asarray(record.reference, dtype=float)
    has_ref = ref.size > 0 and np.isfinite(ref[:, 0:3]).all(axis=1).any()
    if not has_ref:
        _text_panel(ax_xy, "Leader tracking error", "no reference (static leader)")
        if ax_th is not None:
            ax_th.set_visible(False)
        return
    err = tracking_errors(record)
    ax_xy.axhline(0.0, color="0.3", lw=0.7)
    ax_xy.plot(t, err[:, 0], color="#1f77b4", lw=1.3, label="$e_1$ (along heading)")
    ax_xy.plot(t, err[:, 1], color="#d62728", lw=1.3, label="$e_2$ (to the left)")
    _time_axis(
        ax_xy,
        t,
        "Leader error in its own frame (reference − leader)",
        "position error (m)",
        False,
        record,
    )
    ax_xy.legend(fontsize=LEGEND_SIZE, loc="best", ncol=2)
    if ax_th is not None:
        ax_th.axhline(0.0, color="0.3", lw=0.7)
        ax_th.plot(t, np.degrees(err[:, 2]), color="#9467bd", lw=1.3, label=r"$e_3 = \theta_r - \theta$")
        _time_axis(ax_th, t, "Leader heading error", r"$e_3$ (deg)", record=record)
        ax_th.legend(fontsize=LEGEND_SIZE, loc="best")


def _link_label(record: RunRecord, link: LinkInfo, col: int, name: str, parent: int) -> str:
    """'R2: l to S0', `col` the robot that held the link's slot the longest (-1: nobody)."""
    who = f"R{record.robot_ids[col]}" if col >= 0 else f"S{link.slot}"
    return f"{who}: {name} to S{parent}"


def _draw_link(
    ax_l: Axes, ax_psi: Axes | None, record: RunRecord, link: LinkInfo, cols: IntArray, col: int
) -> tuple[list[Any], list[Any]]:
    """One link's outputs against its desired values; its (distance, bearing) legend handles, naming and
    colouring the link by robot column `col` (the one that held its slot the longest in the run)."""
    t = np.asarray(record.t, dtype=float)
    colour = robot_colour(col if col >= 0 else link.slot)
    try:
        first, second = link_outputs(record, link, cols)
    except (ValueError, IndexError) as exc:
        logger.warning("skipping link %s in the report: %s", link, exc)
        return [], []
    span = (float(t[0]), float(t[-1]))
    ax_l.plot(t, first, color=colour, lw=1.4)
    ax_l.hlines(link.desired[0], *span, color=colour, ls="--", lw=1.0)
    name = "l" if link.kind == "lpsi" else "$l_{ik}$"
    label = _link_label(record, link, col, name, link.parents[0])
    dist_handles: list[Any] = [Line2D([], [], color=colour, lw=1.4, label=label)]
    if link.kind != "lpsi":
        light = _lighten(colour)
        ax_l.plot(t, second, color=light, lw=1.4)
        ax_l.hlines(link.desired[1], *span, color=light, ls="--", lw=1.0)
        label = _link_label(record, link, col, "$l_{jk}$", link.parents[1])
        return [*dist_handles, Line2D([], [], color=light, lw=1.4, label=label)], []
    if ax_psi is None:
        return dist_handles, []
    # Shown as psi_d + wrap(psi - psi_d) so a bearing near +-180 deg does not jump.
    psi_d = float(link.desired[1])
    ax_psi.plot(t, np.degrees(psi_d + wrap_array(second - psi_d)), color=colour, lw=1.4)
    ax_psi.hlines(math.degrees(psi_d), *span, color=colour, ls="--", lw=1.0)
    label = _link_label(record, link, col, "ψ", link.parents[0])
    return dist_handles, [Line2D([], [], color=colour, lw=1.4, label=label)]


def _draw_links(ax_l: Axes, ax_psi: Axes | None, record: RunRecord) -> None:
    """Panel 3: each link's measured outputs with its desired values dashed in the same colour (phase by
    phase, against the formation in force then)."""
    t = np.asarray(record.t, dtype=float)
    dist_handles: list[Any] = []
    psi_handles: list[Any] = []
    whole = slot_columns(record)
    for piece in record.segments():
        cols = slot_columns(piece)
        for link in piece.links:
            col = majority_column(whole[:, link.slot]) if link.slot < whole.shape[1] else -1
            dist, psi = _draw_link(ax_l, ax_psi, piece, link, cols, col)
            dist_handles += [h for h in dist if h.get_label() not in {d.get_label() for d in dist_handles}]
            psi_handles += [h for h in psi if h.get_label() not in {d.get_label() for d in psi_handles}]
    desired = Line2D([], [], color="0.3", ls="--", lw=1.0, label="desired")
    _time_axis(ax_l, t, "Formation link distances |P − C|", "distance (m)", False, record)
    ax_l.legend(
        handles=[*dist_handles, desired],
        fontsize=LEGEND_SIZE,
        loc="best",
        ncol=2 if len(dist_handles) > 3 else 1,
    )
    if ax_psi is not None:
        _time_axis(ax_psi, t, "Formation link bearings", "ψ (deg)", record=record)
        ax_psi.legend(handles=[*psi_handles, desired], fontsize=LEGEND_SIZE, loc="best")


def _draw_goal_distance(ax: Axes, record: RunRecord) -> None:
    """Panel 3 without formation links: the leader's distance to each mission's goal, or a note."""
    colour = robot_colour(max(majority_column(slot_columns(record)[:, 0]), 0))
    drawn = False
    for _, piece in record.missions():
        dist = goal_distance(piece)
        if dist is not None:
            ax.plot(piece.t, dist, color=colour, lw=1.4)
            drawn = True
    if not drawn:
        known = any(p.formation is not None for p, _ in record.missions()) or record.start is not None
        robots = "single robot" if len(record.robot_ids) == 1 else f"{len(record.robot_ids)} robots"
        why = f"{robots}, no goal" if known else f"{robots}; the recording holds no mission"
        _text_panel(ax, "Formation", f"no formation links ({why})")
        return
    t = np.asarray(record.t, dtype=float)
    ax.axhline(0.0, color="0.3", lw=0.7)
    _time_axis(ax, t, "Leader distance to goal (no formation links)", "distance (m)", record=record)


def _draw_modes(ax: Axes, record: RunRecord) -> None:
    """Panel 4a: per-robot bands coloured by mode."""
    t = np.asarray(record.t, dtype=float)
    mode = np.clip(np.asarray(record.mode, dtype=np.int64), 0, len(MODES) - 1)  # (K, N)
    n_robots = mode.shape[1]
    cmap = ListedColormap([MODE_COLOURS.get(m, "#cccccc") for m in MODES])
    norm = BoundaryNorm(np.arange(len(MODES) + 1) - 0.5, len(MODES))
    x_edges = time_edges(t, record.control_period_s)
    y_edges = np.arange(n_robots + 1) - 0.5
    if n_robots:
        ax.pcolormesh(x_edges, y_edges, mode.T, cmap=cmap, norm=norm, shading="flat", edgecolors="none")
        for y in y_edges[1:-1]:
            ax.axhline(y, color="white", lw=2.0)
    ax.set_yticks(np.arange(n_robots))
    ax.set_yticklabels([f"R{rid}" for rid in record.robot_ids])
    for n, label in enumerate(ax.get_yticklabels()):
        label.set_color(robot_colour(n))
        label.set_fontweight("bold")
    ax.set_ylim(n_robots - 0.5, -0.5)
    _label_events(ax, record)
    ax.set_xlabel("t (s)")
    ax.set_xlim(float(x_edges[0]), float(x_edges[-1]))
    ax.tick_params(labelsize=8)
    used = [MODES[i] for i in np.unique(mode)]
    ax.legend(
        handles=[Patch(facecolor=MODE_COLOURS.get(m, "#cccccc"), edgecolor="0.5", label=m) for m in used],
        loc="lower center",
        bbox_to_anchor=(0.5, 1.0),
        ncol=min(len(used), 3),
        fontsize=LEGEND_SIZE,
        frameon=False,
        handlelength=1.2,
        columnspacing=1.0,
        borderaxespad=0.2,
    )
    legend_rows = math.ceil(len(used) / 3)
    ax.set_title("Mode timeline", fontsize=PANEL_TITLE_SIZE, loc="left", pad=2 + 12 * max(legend_rows, 1))


def _draw_health(ax: Axes, record: RunRecord) -> None:
    """Panel 4a': per robot, how old its pose was when its control step ran, with watchdog warnings."""
    assert record.latency is not None and record.warning is not None
    t = np.asarray(record.t, dtype=float)
    latency_ms = 1000.0 * np.asarray(record.latency, dtype=float)
    for n, rid in enumerate(record.robot_ids):
        ax.plot(t, latency_ms[:, n], color=robot_colour(n), lw=0.9, label=f"R{rid}")
        warned = np.flatnonzero(record.warning[:, n])
        if warned.size:
            ax.plot(t[warned], np.full(warned.size, n * 0.0), "|", color=SAFETY_COLOUR, ms=9, mew=1.5)
    if record.warning.any():
        ax.plot([], [], "|", color=SAFETY_COLOUR, ms=9, mew=1.5, label="watchdog warning")
    finite = latency_ms[np.isfinite(latency_ms)]
    peak = float(np.percentile(finite, 99.5)) if finite.size else 0.0  # start-up outliers go off the top
    ax.set_ylim(0.0, max(1.0, 1.3 * peak))
    median = float(np.median(finite)) if finite.size else math.nan
    _time_axis(ax, t, f"Pose age at the control step (median {median:.1f} ms)", "age (ms)", record=record)
    ax.legend(fontsize=LEGEND_SIZE, loc="upper right", ncol=min(len(record.robot_ids) + 1, 4))


def _substep_span(record: RunRecord) -> FloatArray:
    """First and last time of the ticks and sub-steps together: the sub-step panels' time axis.

    The sub-steps run from one step after the first tick to one period after the last, so on their own
    they would shift the axis against the tick panels.
    """
    times = np.concatenate((np.asarray(record.t, dtype=float), np.asarray(record.fine_t, dtype=float)))
    return np.array([times.min(), times.max()]) if times.size else times


def _draw_clearance(ax: Axes, record: RunRecord) -> None:
    """Panel 4b: min obstacle clearance per robot on the plant sub-steps, zero = on the safety circle.

    The series is the one min_safety_clearance_m is taken from, so its minimum is the metric.
    """
    clearance = obstacle_clearance(record)
    if clearance is None:
        _text_panel(ax, "Obstacle clearance", "no obstacles")
        return
    fine_t = np.asarray(record.fine_t, dtype=float)
    for n, rid in enumerate(record.robot_ids):
        ax.plot(fine_t, clearance[:, n], color=robot_colour(n), lw=1.3, label=f"R{rid}")
    ax.axhline(0.0, color=SAFETY_COLOUR, ls="--", lw=1.0, label="safety limit")
    title = r"Obstacle clearance  $|C-Q| - (\delta + r_r)$"
    _time_axis(ax, _substep_span(record), title, "clearance (m)", record=record)
    ax.legend(fontsize=LEGEND_SIZE, loc="best", ncol=2 if len(record.robot_ids) > 3 else 1)


def _draw_separation(ax: Axes, record: RunRecord) -> None:
    """Panel 4c: distance to the nearest other robot on the plant sub-steps, with the contact distance.

    The series is the one min_inter_robot_distance_m is taken from, so its minimum is the metric.
    """
    near = nearest_neighbour_distance(record)
    if near is None:
        _text_panel(ax, "Inter-robot separation", "single robot")
        return
    fine_t = np.asarray(record.fine_t, dtype=float)
    for n, rid in enumerate(record.robot_ids):
        ax.plot(fine_t, near[:, n], color=robot_colour(n), lw=1.3, label=f"R{rid}")
    ax.axhline(2.0 * record.body_radius_m, color="black", ls="--", lw=1.0, label="contact (2 r)")
    ax.set_ylim(bottom=0.0)
    _time_axis(
        ax, _substep_span(record), "Distance to the nearest other robot", "distance (m)", record=record
    )
    ax.legend(fontsize=LEGEND_SIZE, loc="best", ncol=2 if len(record.robot_ids) > 3 else 1)


# --------------------------------------------------------------------------------------------------------
# The text band: warnings, the key metrics and the missions, sized from their rows (never clipped)
# --------------------------------------------------------------------------------------------------------

BAND_FONT = 8.5
BOX_PAD = 0.6  # the boxes' padding, in font sizes
BAND_MARGIN_IN = 0.12
BAND_GAP_IN = 0.3  # between boxes side by side, and between rows of boxes
BOX_TITLE_IN = 0.26  # a box's title above it
MAX_MISSION_ROWS = 30
MAX_EXITS_LISTED = 4
WARNING_CHARS = 190  # a warning's line, in characters (the page holds about 220 at BAND_FONT)
BOX_STYLE = {"boxstyle": f"round,pad={BOX_PAD}", "facecolor": "#f7f7f7", "edgecolor": "0.75"}


def _millimetres_or_metres(value: float) -> str:
    return f"{1000.0 * value:.0f} mm" if value < 1.0 else f"{value:.2f} m"


def _mission_row(segment: Mapping[str, Any]) -> list[str]:
    """One mission's cells: number, start, formation, goal, time to form, RMS, max, how the goal went."""
    goal = segment.get("goal")
    if goal is None:
        outcome = "no goal"
    elif segment.get("time_to_goal_s") is not None:
        outcome = f"in {segment['time_to_goal_s']:.1f} s"
    elif segment.get("goal_error_m") is not None:
        outcome = f"{_millimetres_or_metres(float(segment['goal_error_m']))} off"
    else:
        outcome = "n/a"
    notes = list(segment.get("notes") or [])
    note = notes[0] if notes else ""
    return [
        f"#{segment['number']}",
        f"{segment['t_s']:.1f} s",
        segment.get("formation") or "unknown",
        "none" if goal is None else f"({goal[0]:.2f}, {goal[1]:.2f})",
        "n/a" if segment.get("time_to_form_s") is None else f"{segment['time_to_form_s']:.1f} s",
        format_metric("x_m", segment.get("formation_rms_error_m")),
        format_metric("x_m", segment.get("formation_max_error_m")),
        outcome,
        note if len(note) <= 44 else note[:41] + "...",
    ]


def missions_text(segments: Sequence[Mapping[str, Any]]) -> str:
    """The Missions table: one line per mission (`metrics["segments"]`), the first MAX_MISSION_ROWS."""
    header = ["#", "from", "formation", "goal", "formed in", "RMS", "max", "to goal", "note"]
    shown = (
        list(segments[:MAX_MISSION_ROWS])
        if len(segments) <= MAX_MISSION_ROWS
        else segments[: MAX_MISSION_ROWS - 1]
    )
    rows = [header, *(_mission_row(s) for s in shown)]
    if not any(row[-1] for row in rows[1:]):
        rows = [row[:-1] for row in rows]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    right = {1, 4, 5, 6}
    lines = [
        "  ".join(
            c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ).rstrip()
        for row in rows
    ]
    if len(shown) < len(segments):
        lines.append(f'... and {len(segments) - len(shown)} more (metrics.json, "segments")')
    return "\n".join(lines)


def warnings_text(record: RunRecord) -> str:
    """What a reader must know before trusting the page: a recording cut off, arena exits, a run begun
    under a mission the recording does not hold ('' when none)."""
    lines = []
    t = np.asarray(record.t, dtype=float)
    if record.truncated is not None:
        end = float(t[-1]) if t.size else 0.0
        lines.append(
            f"Recording cut off: {record.truncated} (a recorder that was killed, or a partial copy). "
            f"This page covers its first {end:.1f} s; the run may have gone on."
        )
    exits = arena_exits(record) or []
    if exits:
        listed = "; ".join(
            f"R{e['robot']} {1000.0 * e['max_m']:.0f} mm beyond at {e['t_s']:.1f} s"
            for e in exits[:MAX_EXITS_LISTED]
        )
        more = (
            f"; and {len(exits) - MAX_EXITS_LISTED} more (details.json)"
            if len(exits) > MAX_EXITS_LISTED
            else ""
        )
        lines.append(f"{len(exits)} arena exit{'s' if len(exits) > 1 else ''}: {listed}{more}.")
    if record.phases and record.phases[0].formation is None and len(record.phases) > 1:
        lines.append(
            f"No mission is known before {record.phases[1].t_s:.1f} s (the recording began under one it "
            "does not hold): that stretch is judged against no formation or goal."
        )
    return "\n".join(textwrap.fill(line, WARNING_CHARS, subsequent_indent="  ") for line in lines)


def _measure(texts: Sequence[str], monospace: bool = True) -> list[tuple[float, float]]:
    """Width and height (in) of each text as the band draws it: monospace at BAND_FONT, or a title."""
    scratch = Figure(dpi=DPI)
    renderer = FigureCanvasAgg(scratch).get_renderer()
    style = {"family": "monospace", "fontsize": BAND_FONT} if monospace else {"fontsize": PANEL_TITLE_SIZE}
    sizes = []
    for text in texts:
        box = scratch.text(0, 0, text, **style).get_window_extent(renderer)
        sizes.append((box.width / DPI, box.height / DPI))
    return sizes


def _pad_in() -> float:
    return BOX_PAD * BAND_FONT / 72.0


def _columns_of(rows: list[tuple[str, str]], count: int) -> list[str]:
    per = max(1, math.ceil(len(rows) / count))
    return [_rows_text(rows[i : i + per]) for i in range(0, len(rows), per)]


Box = tuple[str, str, tuple[float, float]]
"""One box of the band: its title, its text, and the room it takes (in): the box, or its title if wider."""
MISSIONS_TITLE = "Missions (each from a purple line on the time plots)"


def _band_boxes(rows: list[tuple[str, str]], missions: str, width_in: float) -> list[list[Box]]:
    """The band's rows of boxes: the metrics in as many columns (1 to 4) as keep the band lowest
    within `width_in`, the Missions table beside them, or on a row of its own when it does not fit."""
    pad = 2.0 * _pad_in()
    titles = dict(
        zip(("Key metrics", MISSIONS_TITLE), _measure(["Key metrics", MISSIONS_TITLE], False), strict=True)
    )
    candidates: list[tuple[bool, float, list[list[Box]]]] = []
    for count in range(1, 5):
        texts = _columns_of(rows, count) + ([missions] if missions else [])
        names = [
            "Key metrics",
            *([""] * (len(texts) - 1 - bool(missions))),
            *([MISSIONS_TITLE] if missions else []),
        ]
        boxes = [
            (name, text, (max(w + pad, titles[name][0] if name else 0.0), h + pad))
            for name, text, (w, h) in zip(names, texts, _measure(texts), strict=True)
        ]
        layout = [boxes]
        if missions and _row_width(boxes) > width_in:
            layout = [boxes[:-1], boxes[-1:]]
        widest = max(_row_width(row) for row in layout)
        candidates.append((widest > width_in, _rows_height(layout), layout))
    return min(candidates, key=lambda c: (c[0], c[1]))[2]


def _row_width(row: Sequence[Box]) -> float:
    return sum(w for _, _, (w, _) in row) + BAND_GAP_IN * (len(row) - 1)


def _rows_height(layout: Sequence[Sequence[Box]]) -> float:
    return sum(BOX_TITLE_IN + max(h for _, _, (_, h) in row) for row in layout) + BAND_GAP_IN * (
        len(layout) - 1
    )


def band_height(warnings: str, layout: Sequence[Sequence[Box]]) -> float:
    """Height (in) of the text band: its margins, the warnings and the rows of boxes."""
    warned = _measure([warnings])[0][1] + 0.1 if warnings else 0.0
    return 2.0 * BAND_MARGIN_IN + warned + _rows_height(layout)


def _draw_band(
    sub: SubFigure,
    warnings: str,
    layout: Sequence[Sequence[Box]],
    size: tuple[float, float],
) -> None:
    """The band's texts, placed in inches from its top left corner."""
    width, height = size
    x0, y = BAND_MARGIN_IN, height - BAND_MARGIN_IN

    def at(x_in: float, y_in: float) -> tuple[float, float]:
        return x_in / width, y_in / height

    if warnings:
        sub.text(
            *at(x0, y),
            warnings,
            ha="left",
            va="top",
            family="monospace",
            fontsize=BAND_FONT,
            color=SAFETY_COLOUR,
            fontweight="bold",
        )
        y -= _measure([warnings])[0][1] + 0.1
    pad = _pad_in()
    for row in layout:
        x = x0
        for title, text, (w, _) in row:
            if title:
                sub.text(*at(x, y), title, ha="left", va="top", fontsize=PANEL_TITLE_SIZE)
            sub.text(
                *at(x + pad, y - BOX_TITLE_IN - pad),
                text,
                ha="left",
                va="top",
                family="monospace",
                fontsize=BAND_FONT,
                bbox=BOX_STYLE,
            )
            x += w + BAND_GAP_IN
        y -= BOX_TITLE_IN + max(h for _, _, (_, h) in row) + BAND_GAP_IN


# --------------------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------------------


def floor_extent(record: RunRecord) -> tuple[float, float]:
    """Width and height (m) of everything the trajectory panel draws, at least a few body radii each."""
    xs: list[FloatArray] = []
    ys: list[FloatArray] = []
    xy = _trajectory_series(record)[:, :, 0:2].reshape(-1, 2)
    xs.append(xy[:, 0])
    ys.append(xy[:, 1])
    phases: list[RunRecord | Phase] = [record, *record.phases]
    for o in (o for p in phases for o in p.obstacles):
        r = max(o.cycle_radius_m, o.safety_radius_m, o.radius_m)
        xs.append(np.array([o.x - r, o.x + r]))
        ys.append(np.array([o.y - r, o.y + r]))
    for cx, cy, r in (c for p in phases for c in p.cycles):
        xs.append(np.array([cx - r, cx + r]))
        ys.append(np.array([cy - r, cy + r]))
    for goal in (p.goal for p in phases if p.goal is not None):
        xs.append(np.array([goal[0]]))
        ys.append(np.array([goal[1]]))
    if record.floor is not None:
        xs.append(np.array([record.floor[0], record.floor[2]]))
        ys.append(np.array([record.floor[1], record.floor[3]]))
    if record.path is not None and np.size(record.path) >= 2:
        path = np.asarray(record.path, dtype=float).reshape(-1, 2)
        xs.append(path[:, 0])
        ys.append(path[:, 1])
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    x = x[np.isfinite(x)]
    y = y[np.isfinite(y)]
    floor = 6.0 * max(float(record.body_radius_m), 0.01)
    width = float(np.ptp(x)) if x.size else 0.0
    height = float(np.ptp(y)) if y.size else 0.0
    return max(width, floor), max(height, floor)


WIDE_LAYOUT_ASPECT = 1.7
"""Floor extents wider than this (width / height) get the trajectory panel across the top of the page."""


def _wide_cells(fig: FigureBase, has_ref: bool, has_psi: bool, right: list[str]) -> dict[str, SubplotSpec]:
    """Wide layout: trajectories across the top, tracking and links below, the rest along the bottom."""
    gs: GridSpec = fig.add_gridspec(3, 1, height_ratios=[1.45, 1.0, 1.0])
    row = gs[1, 0].subgridspec(1, 4)
    cells = {
        "traj": gs[0, 0],
        "track": row[0, 0] if has_ref else row[0, 0:2],
        "theta": row[0, 1],
        "links": row[0, 2] if has_psi else row[0, 2:4],
        "psi": row[0, 3],
    }
    bottom = gs[2, 0].subgridspec(1, len(right))
    cells.update({name: bottom[0, i] for i, name in enumerate(right)})
    return cells


def _tall_cells(fig: FigureBase, has_ref: bool, has_psi: bool, right: list[str]) -> dict[str, SubplotSpec]:
    """Tall layout: trajectories as the left column, tracking and links in the middle, the rest right."""
    gs: GridSpec = fig.add_gridspec(1, 3, width_ratios=[1.55, 1.0, 1.0])
    middle = gs[0, 1].subgridspec(4, 1)
    cells = {
        "traj": gs[0, 0],
        "track": middle[0, 0] if has_ref else middle[0:2, 0],
        "theta": middle[1, 0],
        "links": middle[2, 0] if has_psi else middle[2:4, 0],
        "psi": middle[3, 0],
    }
    ratios = {"modes": 0.75, "health": 0.85, "clearance": 1.0, "separation": 1.0}
    column = gs[0, 2].subgridspec(len(right), 1, height_ratios=[ratios[n] for n in right])
    cells.update({name: column[i, 0] for i, name in enumerate(right)})
    return cells


def build_figure(record: RunRecord, metrics: Mapping[str, object]) -> Figure:
    """Lay out every panel of the report on a fresh Figure (not yet saved).

    Tall or square runs get the trajectory panel as the left column, with the time series in two columns
    on the right; wide runs (a long straight pass) get it across the top with the time series below.
    Under the panels, a band as tall as its rows need: the warnings, the key metrics and the missions.
    """
    width_in, panels_in = FIGSIZE_IN
    segments = metrics.get("segments")
    missions = missions_text(segments) if isinstance(segments, list) and len(segments) > 1 else ""
    warnings = warnings_text(record)
    layout = _band_boxes(metric_rows(record, metrics), missions, width_in - 2.0 * BAND_MARGIN_IN)
    band_in = band_height(warnings, layout)
    fig = Figure(figsize=(width_in, panels_in + band_in), dpi=DPI, layout="constrained")
    top, band = fig.subfigures(2, 1, height_ratios=[panels_in, band_in], hspace=0.0)
    _draw_panels(top, record)
    _draw_band(band, warnings, layout, (width_in, band_in))
    cut = "  (recording cut off)" if record.truncated is not None else ""
    top.suptitle(record.scenario + cut, fontsize=15, fontweight="bold")
    return fig


def _draw_panels(fig: FigureBase, record: RunRecord) -> None:
    """Every plot of the report, on `fig` (the page above the text band)."""
    leader_col = majority_column(slot_columns(record)[:, 0])
    width, height = floor_extent(record)
    wide = width / height > WIDE_LAYOUT_ASPECT
    phases: list[RunRecord | Phase] = [record, *record.phases]
    ref = np.asarray(record.reference, dtype=float)
    has_ref = bool(ref.size > 0 and np.isfinite(ref[:, 0:3]).all(axis=1).any())
    has_links = any(p.links for p in phases)
    has_psi = any(link.kind == "lpsi" for p in phases for link in p.links)

    health = record.latency is not None and record.warning is not None  # known for recorded runs
    right = ["modes", *(["health"] if health else []), "clearance", "separation"]
    cells = (_wide_cells if wide else _tall_cells)(fig, has_ref, has_psi, right)

    _draw_trajectories(fig.add_subplot(cells["traj"]), record, leader_col, wide=wide)
    _draw_tracking(
        fig.add_subplot(cells["track"]), fig.add_subplot(cells["theta"]) if has_ref else None, record
    )
    if has_links:
        _draw_links(
            fig.add_subplot(cells["links"]), fig.add_subplot(cells["psi"]) if has_psi else None, record
        )
    else:
        _draw_goal_distance(fig.add_subplot(cells["links"]), record)
    _draw_modes(fig.add_subplot(cells["modes"]), record)
    if health:
        _draw_health(fig.add_subplot(cells["health"]), record)
    _draw_clearance(fig.add_subplot(cells["clearance"]), record)
    _draw_separation(fig.add_subplot(cells["separation"]), record)


def write_report(record: RunRecord, metrics: dict[str, Any], path: str | pathlib.Path) -> None:
    """Render the one-page report of `record` with `metrics` and save it as a PNG at `path`.

    `metrics` maps names to scalars (or None); names ending in ``_m`` are shown in millimetres.
    The parent directory is created if needed.
    """
    out = pathlib.Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = build_figure(record, metrics)
    fig.savefig(out, dpi=DPI, format="png", facecolor="white")
    logger.info("report written to %s", out)


__all__: Sequence[str] = ["build_figure", "write_report"]
