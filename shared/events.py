"""Operator sessions: timed events that change what the swarm is asked to do (docs/CONFIG.md, `[[events]]`).

An event is what an operator does at the dashboard, written down with its time: switch the formation,
set a goal or a route, stop or start the mission, press or release the emergency stop, add, move or
remove an obstacle, kill or freeze a robot's program.  `swarm sim` plays a scenario's events in
lockstep and `swarm launch` plays the same file live, so an operator session is a file: deterministic,
testable, and re-runnable from a live recording.

`Operator` is the state the events build up (the mission, the obstacles, the estop), and `apply` the
one place that turns an event into a new state; both players use it.  A mission an event makes
supersedes the one before (its `seq` is the next), as the dashboard's do.  Kill and freeze act on
programs, not on that state: the players turn them into faults (the simulator) or signals (the
launcher).  Times are counted from the mission's start, as every figure of a run is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from shared.control.limit_cycle import Obstacle
from shared.formations import Formation
from shared.missions import Mission, next_seq

MISSION_KINDS = ("formation", "goal", "route", "stop", "start")
ESTOP_KINDS = ("estop", "release")
OBSTACLE_KINDS = ("obstacle_add", "obstacle_move", "obstacle_remove")
PROGRAM_KINDS = ("kill", "freeze")
EVENT_KINDS = (*MISSION_KINDS, *ESTOP_KINDS, *OBSTACLE_KINDS, *PROGRAM_KINDS)
ESTOP_SOURCE = "operator"
"""Who pressed the estop, in the states of robots stopped by an `estop` event."""


@dataclass(frozen=True, slots=True)
class Event:
    """One operator action at `t_s`.  Which fields it uses depends on `kind`:

    * ``formation``: `formation` (the route and the running flag stay);
    * ``goal`` and ``route``: `route`, waypoints then the goal (the mission runs), and `heading`, the
      heading to turn to there (rad; None: none);
    * ``stop``, ``start``, ``estop``, ``release``: nothing else;
    * ``obstacle_add``: `obstacle`; ``obstacle_move``: `index` and `obstacle` (its new place and size);
      ``obstacle_remove``: `index`.  Obstacles are numbered from 0 in the order of the scenario's
      `[[obstacles]]`, then each added one in turn; a removed one keeps its number unused;
    * ``kill``: `robot`'s program dies, and starts again after `for_s` (never, when infinite);
      ``freeze``: it stops for `for_s` (SIGSTOP, or its network gone), then carries on."""

    t_s: float
    kind: str
    formation: Formation | None = None
    route: tuple[tuple[float, float], ...] = ()
    obstacle: Obstacle | None = None
    index: int = -1
    robot: int = 0
    for_s: float = math.inf
    heading: float | None = None

    def describe(self) -> str:
        """A short line for logs and reports, e.g. 'formation wide_line' or 'kill robot 1 for 5 s'."""
        kind = self.kind
        if kind == "formation":
            assert self.formation is not None
            return f"formation {self.formation.name}"
        if kind in ("goal", "route"):
            x, y = self.route[-1]
            via = f" via {len(self.route) - 1} waypoints" if len(self.route) > 1 else ""
            facing = "" if self.heading is None else f" facing {math.degrees(self.heading):.0f} deg"
            return f"goal ({x:.2f}, {y:.2f}){facing}{via}"
        if kind in PROGRAM_KINDS:
            span = "" if math.isinf(self.for_s) else f" for {self.for_s:g} s"
            return f"{kind} robot {self.robot}{span}"
        if kind == "obstacle_remove":
            return f"remove obstacle {self.index}"
        if kind in OBSTACLE_KINDS:
            assert self.obstacle is not None
            o = self.obstacle
            what = "add obstacle" if kind == "obstacle_add" else f"move obstacle {self.index} to"
            return f"{what} ({o.x:.2f}, {o.y:.2f}) r {o.radius_m:.2f} m"
        return kind

    def label(self) -> str:
        """A few words for a plot: 'formation wide_line', 'goal', 'kill R1', 'move obstacle 0'."""
        kind = self.kind
        if kind == "formation":
            assert self.formation is not None
            return f"formation {self.formation.name}"
        if kind in PROGRAM_KINDS:
            return f"{kind} R{self.robot}"
        if kind in OBSTACLE_KINDS:
            verb = kind.removeprefix("obstacle_")
            return f"{verb} obstacle" + ("" if kind == "obstacle_add" else f" {self.index}")
        return kind


@dataclass(frozen=True, slots=True)
class Operator:
    """What the operator has set so far: the mission, the obstacles by number (None: removed), and
    whether the estop is pressed."""

    mission: Mission
    numbered: tuple[Obstacle | None, ...]
    estop: bool = False

    @classmethod
    def start(cls, mission: Mission, obstacles: tuple[Obstacle, ...]) -> Operator:
        return cls(mission, tuple(obstacles))

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        return tuple(o for o in self.numbered if o is not None)

    def apply(self, event: Event) -> Operator:
        """The state after `event` (itself for kill and freeze, which act on programs).  An event
        naming an obstacle that is not there raises ValueError (the scenario parser checks this)."""
        kind, mission = event.kind, self.mission
        if kind in MISSION_KINDS:
            if kind == "formation":
                assert event.formation is not None
                changed = replace(mission, formation=event.formation)
            elif kind in ("goal", "route"):
                changed = replace(
                    mission,
                    route=event.route,
                    goal_heading=event.heading,
                    path=None,
                    running=True,
                    start_time_s=event.t_s,
                )
            else:
                changed = replace(mission, running=kind == "start")
            return replace(self, mission=replace(changed, seq=next_seq(mission.seq)))
        if kind in ESTOP_KINDS:
            return replace(self, estop=kind == "estop")
        if kind == "obstacle_add":
            assert event.obstacle is not None
            return replace(self, numbered=(*self.numbered, event.obstacle))
        if kind in ("obstacle_move", "obstacle_remove"):
            if not 0 <= event.index < len(self.numbered) or self.numbered[event.index] is None:
                raise ValueError(f"{event.describe()}: there is no obstacle {event.index} at {event.t_s:g} s")
            numbered = list(self.numbered)
            numbered[event.index] = event.obstacle if kind == "obstacle_move" else None
            return replace(self, numbered=tuple(numbered))
        return self


# ---------------------------------------------------------------------------------------------------
# Reading a session back: the events that turn what the swarm was asked into what it was asked next
# (a recording keeps the missions, obstacles and estops it saw; `swarm report` writes them as events).

MOVED_M = 0.02
"""An obstacle that moved less than this between two obstacle messages did not move (a camera's
detections jitter by millimetres)."""
SAME_OBSTACLE_M = 0.5
"""Farther than this from every old obstacle, a new one was added rather than moved."""


def mission_events(t_s: float, old: Mission, new: Mission) -> list[Event]:
    """The events that turn mission `old` into `new` at t_s: a formation switch, a new route, a stop or
    a start (none when only the seq differs)."""
    out = []
    if new.formation != old.formation:
        out.append(Event(t_s, "formation", formation=new.formation))
    if (new.route, new.goal_heading) != (old.route, old.goal_heading) and new.route:
        kind = "route" if len(new.route) > 1 else "goal"
        out.append(Event(t_s, kind, route=new.route, heading=new.goal_heading))
    state = Operator(old, ())
    for event in out:
        state = state.apply(event)
    if state.mission.running != new.running:  # (a new route runs the mission by itself)
        out.append(Event(t_s, "start" if new.running else "stop"))
    return out


def _moved(a: Obstacle, b: Obstacle) -> bool:
    sizes = (
        a.radius_m - b.radius_m,
        a.safety_radius_m - b.safety_radius_m,
        a.robot_radius_m - b.robot_radius_m,
    )
    return math.hypot(a.x - b.x, a.y - b.y) >= MOVED_M or max(abs(d) for d in sizes) >= MOVED_M


def obstacle_events(t_s: float, state: Operator, new: tuple[Obstacle, ...]) -> list[Event]:
    """The events that turn the obstacles of `state` into `new` at t_s: each new obstacle is the old one
    nearest it (greedily, nearest pairs first, within SAME_OBSTACLE_M) moved, if it moved at all; the
    old ones left over were removed and the new ones left over added."""
    old = [(i, o) for i, o in enumerate(state.numbered) if o is not None]
    pairs = sorted((math.hypot(o.x - n.x, o.y - n.y), i, j) for i, o in old for j, n in enumerate(new))
    matched_old: dict[int, int] = {}
    matched_new: set[int] = set()
    for gap, i, j in pairs:
        if gap <= SAME_OBSTACLE_M and i not in matched_old and j not in matched_new:
            matched_old[i] = j
            matched_new.add(j)
    out = []
    for i, o in old:
        if i not in matched_old:
            out.append(Event(t_s, "obstacle_remove", index=i))
        elif _moved(o, new[matched_old[i]]):
            out.append(Event(t_s, "obstacle_move", index=i, obstacle=new[matched_old[i]]))
    out += [Event(t_s, "obstacle_add", obstacle=n) for j, n in enumerate(new) if j not in matched_new]
    return out
