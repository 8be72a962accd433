"""The dashboard's actions as pure functions: parse and validate an operator's request, and turn it into
the message the swarm understands.

Everything a browser sends is untrusted: the page may be stale, buggy or not ours at all.  A request is
either fully valid, and becomes exactly one message, or it is refused with a `RequestError` that says
what is wrong; nothing is published for it.  The last check is the protocol's own decoder, so the
dashboard can never put a message on Zenoh that the peers would drop.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgspec

from shared.config import Arena, FormationFile
from shared.control.limit_cycle import Obstacle
from shared.geometry import RobotParams
from shared.missions import Mission, check_mission, next_seq
from shared.protocol import EstopMsg, MissionMsg, ProtocolError, decode

MAX_BODY_BYTES = 64 * 1024
MAX_DEPTH = 8
"""The deepest a request may nest: a waypoint list is 3 deep (object, list, pair)."""
"""A request body larger than this is refused unread: 1000 waypoints in JSON take about 40 KiB."""
MAX_WAYPOINTS = 1000
"""The protocol's limit on a mission's route."""
ESTOP_SOURCE = "dashboard"


class RequestError(ValueError):
    """A request the dashboard refuses; the message names the field and the problem, for the page."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


def _reject_constant(name: str) -> Any:
    raise RequestError(f"{name} is not a number: give finite values")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise RequestError(f"key {key!r} appears twice")
        out[key] = value
    return out


def _depth(value: Any) -> int:
    """How deep arrays and objects nest (a scalar 0, [] 1, [[1]] 2), counted up to MAX_DEPTH + 1."""
    depth, level = 0, [value]
    while depth <= MAX_DEPTH:
        containers = [v for v in level if isinstance(v, dict | list)]
        if not containers:
            return depth
        depth += 1
        level = [c for v in containers for c in (v.values() if isinstance(v, dict) else v)]
    return depth


def parse_body(body: bytes, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict[str, Any]:
    """A JSON object with only `allowed` keys and every `required` one.  NaN, Infinity and duplicate keys
    are refused: Python's json accepts them, but they are never what an operator meant."""
    if len(body) > MAX_BODY_BYTES:
        raise RequestError(f"request body of {len(body)} bytes exceeds {MAX_BODY_BYTES}", 413)
    try:
        data = json.loads(
            body.decode("utf-8"), parse_constant=_reject_constant, object_pairs_hook=_no_duplicates
        )
    except UnicodeDecodeError:
        raise RequestError("request body is not UTF-8") from None
    except json.JSONDecodeError as exc:
        raise RequestError(
            f"request body is not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    except RecursionError:  # (Python's parser recurses per level)
        raise RequestError(f"request body nests deeper than {MAX_DEPTH} levels") from None
    if _depth(data) > MAX_DEPTH:
        raise RequestError(f"request body nests deeper than {MAX_DEPTH} levels")
    if not isinstance(data, dict):
        raise RequestError(f"request body must be a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise RequestError(f"unknown key {unknown[0]!r}; allowed: {', '.join(allowed)}")
    missing = [key for key in required if key not in data]
    if missing:
        raise RequestError(f"missing key {missing[0]!r}")
    return data


def parse_flag(data: Mapping[str, Any], key: str) -> bool:
    value = data[key]
    if not isinstance(value, bool):
        raise RequestError(f"{key} must be true or false, got {json.dumps(value)[:40]}")
    return value


def parse_point(value: Any, name: str, arena: Arena) -> tuple[float, float]:
    """[x, y] in metres, on the arena's floor.  Where the formation fits is the core's to say
    (`new_mission`, `shared.missions.check_mission`): a goal inside an obstacle is moved out of it."""
    if not isinstance(value, list) or len(value) != 2:
        raise RequestError(f"{name} must be [x, y] in metres, got {json.dumps(value)[:60]}")
    coords = []
    for axis, item in zip("xy", value, strict=True):
        if isinstance(item, bool) or not isinstance(item, int | float):
            raise RequestError(f"{name}.{axis} must be a number, got {json.dumps(item)[:40]}")
        if not math.isfinite(item):
            raise RequestError(f"{name}.{axis} is not finite")
        coords.append(float(item))
    x, y = coords
    if not arena.contains(x, y):
        raise RequestError(
            f"{name} ({x:.2f}, {y:.2f}) is outside the arena "
            f"x {arena.xmin:.2f}..{arena.xmax:.2f}, y {arena.ymin:.2f}..{arena.ymax:.2f} m"
        )
    return x, y


def active_waypoint(
    route: tuple[tuple[float, float], ...] | list[list[float]], at: tuple[float, float]
) -> int:
    """The index of the waypoint a leader at `at` (its reference point) is heading for: the end of the
    route segment nearest to it (the first waypoint while it is nearer that than any segment)."""
    if len(route) < 2:
        return 0
    px, py = at
    best, index = math.hypot(px - route[0][0], py - route[0][1]), 0
    for i in range(1, len(route)):
        (ax, ay), (bx, by) = route[i - 1], route[i]
        dx, dy = bx - ax, by - ay
        u = max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy or 1.0)))
        d = math.hypot(px - ax - u * dx, py - ay - u * dy)
        if d < best - 1e-9:
            best, index = d, i
    return index


MISSION_KEYS = ("formation", "goal", "waypoints", "heading_deg")
"""What a mission request may hold (`parse_mission_request`, `parse_heading`)."""


def parse_heading(data: Mapping[str, Any]) -> float | None:
    """`heading_deg` (-360..360, or null/absent: none) of a new route, in rad."""
    value = data.get("heading_deg")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RequestError(f"heading_deg must be a number of degrees, got {json.dumps(value)[:40]}")
    if not -360.0 <= value <= 360.0:
        raise RequestError(f"heading_deg {value:g} is outside -360..360")
    if "goal" not in data and "waypoints" not in data:
        raise RequestError("heading_deg is the heading at a new goal: give it with goal or waypoints")
    return math.radians(value)


def parse_mission_request(
    data: Mapping[str, Any], arena: Arena, catalog: Mapping[str, FormationFile]
) -> tuple[FormationFile, tuple[tuple[float, float], ...] | None]:
    """`{"formation": name, "goal": [x, y]}` or `{"formation": name, "waypoints": [[x, y], ...]}` (the
    body already went through `parse_body`): the catalog entry and the route, goal last.  A formation
    alone (`{"formation": name}`) keeps the route in force: None.  (`heading_deg`: `parse_heading`.)"""
    name = data.get("formation")
    if not isinstance(name, str):
        raise RequestError(f"formation must be a name, got {json.dumps(name)[:40]}")
    entry = catalog.get(name)
    if entry is None:
        raise RequestError(f"unknown formation {name[:100]!r}; choose one of: {', '.join(catalog)}")
    has_goal, has_waypoints = "goal" in data, "waypoints" in data
    if has_goal and has_waypoints:
        raise RequestError("give either goal [x, y] or waypoints [[x, y], ...], not both")
    if not has_goal and not has_waypoints:
        return entry, None
    if has_goal:
        return entry, (parse_point(data["goal"], "goal", arena),)
    waypoints = data["waypoints"]
    if not isinstance(waypoints, list) or not 1 <= len(waypoints) <= MAX_WAYPOINTS:
        count = len(waypoints) if isinstance(waypoints, list) else type(waypoints).__name__
        raise RequestError(f"waypoints must be a list of 1 to {MAX_WAYPOINTS} points [x, y], got {count}")
    route = tuple(parse_point(p, f"waypoints[{i}]", arena) for i, p in enumerate(waypoints))
    return entry, route


def _checked(message: MissionMsg) -> MissionMsg:
    """The message as the peers will decode it: if they would drop it, refuse it here instead."""
    try:
        decoded = decode("mission", message.encode())
    except ProtocolError as exc:
        raise RequestError(f"the swarm would refuse this mission: {exc}") from None
    assert isinstance(decoded, MissionMsg)
    return decoded


def new_mission(
    formation: FormationFile,
    route: tuple[tuple[float, float], ...],
    cruise_speed_mps: float,
    highest_seq: int,
    now: float,
    ground: Ground,
    heading: float | None = None,
) -> tuple[MissionMsg, tuple[str, ...]]:
    """A running mission that supersedes every one seen (`seq` the next, `next_seq`), timed from `now`, as the
    leader will fly it on `ground` (`shared.missions.check_mission`: a goal the formation does not fit
    moved, with notes for the operator); RequestError when it cannot be flown at all."""
    mission = Mission(
        formation=formation.formation,
        route=route,
        cruise_speed_mps=cruise_speed_mps,
        running=True,
        seq=next_seq(highest_seq),
        start_time_s=now,
        goal_heading=heading,
    )
    checked = check_mission(mission, ground.obstacles, ground.floor, ground.robots, ground.robot)
    if checked.refused:
        raise RequestError(f"the swarm cannot fly this mission: {checked.refused}", 422)
    return _checked(MissionMsg.of(checked.mission, now)), checked.notes


@dataclass(frozen=True, slots=True)
class Ground:
    """What a mission is checked against: the obstacles, the floor, how many robots fly it and their
    body."""

    obstacles: tuple[Obstacle, ...]
    floor: tuple[float, float, float, float] | None
    robots: int
    robot: RobotParams


def reissue(current: MissionMsg | None, running: bool, highest_seq: int, now: float) -> MissionMsg:
    """Start or stop: the mission in force again, with the new `running` flag and a higher `seq`."""
    if current is None:
        raise RequestError("no mission is known yet: set a goal or a path first", 409)
    return _checked(msgspec.structs.replace(current, seq=next_seq(highest_seq), t=now, running=running))


def estop(active: bool, now: float) -> EstopMsg:
    return EstopMsg(now, active, ESTOP_SOURCE)
