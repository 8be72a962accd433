"""A recorded run as a scenario file: the robots where they started, what the swarm was asked at the
start, and the operator's later missions, obstacles and estops as `[[events]]` (docs/CONFIG.md).

`swarm report` writes it beside the report as ``session.toml``, so that a live session that went wrong
can be run again, deterministically, with `swarm sim`.  What a recording does not keep is left at its
defaults: the camera's noise, the estimator, the gains (the robot's geometry, the control rate and the
leader timeout come from the recording's metadata).  A killed or frozen program leaves no message of
its own, so it is not among the events.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

from shared.control.limit_cycle import Obstacle
from shared.control.tracking import CircleReference, FigureEightReference, LineReference, TimedReference
from shared.events import Event
from shared.formations import Formation
from shared.missions import Mission
from shared.record import RunRecord


def _value(value: Any) -> str:
    """A TOML value: numbers as Python writes them (TOML reads inf, 1e-05 alike), lists, strings."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(float(value)) if isinstance(value, float) else str(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_value(v)}" for k, v in value.items()) + " }"
    return "[" + ", ".join(_value(v) for v in value) + "]"


def _table(header: str, fields: dict[str, Any]) -> list[str]:
    return ["", header, *(f"{k} = {_value(v)}" for k, v in fields.items() if v is not None)]


def _formation(formation: Formation, robots: int) -> dict[str, Any]:
    """The formation as [formation] keys: its offsets and parents (a name is not a key there)."""
    return {
        "offsets": [list(p) for p in formation.offsets[: max(robots, 1)]],
        "parents": [list(p) for p in formation.parents[: max(robots, 1)]],
    }


def _formation_value(formation: Formation, robots: int, catalog: Mapping[str, Formation]) -> Any:
    """An event's formation: by its name when the catalogue has exactly it, else inline."""
    if catalog.get(formation.name) == formation:
        return formation.name
    return _formation(formation, robots)


def _path(path: TimedReference) -> dict[str, Any]:
    if isinstance(path, LineReference):
        return {
            "kind": "line",
            "x": path.x,
            "y": path.y,
            "theta_deg": math.degrees(path.theta),
            "speed_mps": path.speed_mps,
        }
    if isinstance(path, CircleReference):
        fields = ("cx", "cy", "radius_m", "speed_mps", "ccw")
        return {
            "kind": "circle",
            **{k: getattr(path, k) for k in fields},
            "phase_deg": math.degrees(path.phase),
        }
    assert isinstance(path, FigureEightReference)
    fields = ("cx", "cy", "size_m", "speed_mps")
    return {
        "kind": "figure_eight",
        **{k: getattr(path, k) for k in fields},
        "theta_deg": math.degrees(path.theta),
    }


def _mission(mission: Mission) -> list[str]:
    route = [list(p) for p in mission.route]
    fields: dict[str, Any] = {"cruise_speed_mps": mission.cruise_speed_mps}
    if route:
        fields["goal"] = route[-1]
        if len(route) > 1:
            fields["waypoints"] = route[:-1]
        if mission.goal_heading is not None:
            fields["goal_heading_deg"] = math.degrees(mission.goal_heading)
    lines = _table("[mission]", fields)
    if mission.path is not None:
        lines += _table("[mission.path]", _path(mission.path))
    return lines


def _obstacle(o: Obstacle) -> dict[str, Any]:
    return {
        "x": o.x,
        "y": o.y,
        "radius_m": o.radius_m,
        "safety_radius_m": o.safety_radius_m,
        "robot_radius_m": o.robot_radius_m,
    }


def _event(event: Event, robots: int, catalog: Mapping[str, Formation]) -> dict[str, Any]:
    fields: dict[str, Any] = {"t_s": event.t_s, "kind": event.kind}
    if event.kind == "formation":
        assert event.formation is not None
        fields["formation"] = _formation_value(event.formation, robots, catalog)
    elif event.kind in ("goal", "route"):
        fields["goal"] = list(event.route[-1])
        if event.kind == "route":
            fields["waypoints"] = [list(p) for p in event.route[:-1]]
        if event.heading is not None:
            fields["goal_heading_deg"] = math.degrees(event.heading)
    elif event.kind in ("obstacle_move", "obstacle_remove"):
        fields["index"] = event.index
    if event.obstacle is not None:
        fields.update(_obstacle(event.obstacle))
    if event.kind in ("kill", "freeze"):
        fields["robot"] = event.robot
        if not math.isinf(event.for_s):
            fields["for_s"] = event.for_s
    return fields


def _header(record: RunRecord, source: str, meta: dict[str, str]) -> list[str]:
    name = "".join(c if c.isalnum() or c in "_.-" else "_" for c in f"{record.scenario}_session") or "session"
    lines = [
        f"# The operator session of {source}, read back from the recording by swarm report.",
        "# Run it again in lockstep with: swarm sim THIS_FILE",
        f"name = {_value(name)}",
        f"description = {_value(f'the session recorded in {source}')}",
    ]
    robot = {
        "wheel_base_m": meta.get("wheel_base_m"),
        "body_radius_m": record.body_radius_m,
        "off_axis_m": record.off_axis_m,
    }
    lines += _table("[robot]", {k: float(v) for k, v in robot.items() if v is not None})
    control = {"rate_hz": 1.0 / record.control_period_s, "leader_timeout_s": meta.get("leader_timeout_s")}
    control["inflate_cycles"] = meta.get("inflate_cycles", "true") == "true"
    if control["leader_timeout_s"] is not None:
        control["leader_timeout_s"] = float(control["leader_timeout_s"])
    lines += _table("[control]", control)
    lines += _table("[sim]", {"duration_s": max(float(record.t[-1]), record.control_period_s)})
    return lines


def session_scenario(
    record: RunRecord, source: str, meta: dict[str, str], catalog: Mapping[str, Formation]
) -> str | None:
    """The scenario file (TOML text) of a record's session, naming the formations of `catalog` (those
    `swarm sim` resolves) by name; None when the record knows no mission."""
    start = record.start
    if start is None:
        return None
    robots = len(record.robot_ids)
    lines = _header(record, source, meta)
    for col, rid in enumerate(record.robot_ids):
        x, y, theta = (float(v) for v in record.pose[0, col])
        lines += _table("[[robots]]", {"id": rid, "x": x, "y": y, "theta_deg": math.degrees(theta)})
    lines += _table("[formation]", _formation(start.mission.formation, robots))
    lines += _mission(start.mission)
    for o in start.numbered:
        if o is not None:  # (a scenario's obstacles are numbered afresh from 0)
            lines += _table("[[obstacles]]", _obstacle(o))
    events: Iterable[Event] = record.events
    if not start.mission.running:
        lines += _table("[[events]]", {"t_s": 0.0, "kind": "stop"})
    if start.estop:
        lines += _table("[[events]]", {"t_s": 0.0, "kind": "estop"})
    for event in events:
        lines += _table("[[events]]", _event(event, robots, catalog))
    return "\n".join(lines) + "\n"
