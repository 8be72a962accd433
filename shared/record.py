"""The in-memory record of one run: what metrics and reports are computed from.

A lockstep simulation fills it directly; later, live runs and hardware recordings are converted into
the same structure, so one piece of code judges all of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from shared.control.limit_cycle import Obstacle, build_cycles
from shared.events import MISSION_KINDS, Event, Operator
from shared.geometry import RobotParams
from shared.missions import Mission, check_mission

MODES: tuple[str, ...] = (
    "idle",  # no mission or no slot
    "stopped",  # mission says stop, or a watchdog stopped the motors
    "hold",  # leader without a goal or path: stays where it is
    "track",  # leader tracking a time-parameterised path
    "goal",  # leader going to the goal, no obstacle active
    "avoid",  # leader's reference is on a limit cycle
    "arrived",  # leader's reference is parked at the goal
    "formation",  # follower holding its formation link (within 2 cm and 2 deg)
    "forming",  # follower running its formation link, not yet within that band
    "docking",  # follower in the rest-pose law (static leader)
    "blocked",  # driving, but the safety filter holds it back (the state's reason says by what)
)
"""Every mode an agent step can report; records store the index into this tuple."""
MODE_INDEX: dict[str, int] = {name: i for i, name in enumerate(MODES)}


@dataclass(frozen=True, slots=True)
class ObstacleInfo:
    """One obstacle as a report draws it."""

    x: float
    y: float
    radius_m: float  # r_o, the body
    safety_radius_m: float  # delta, the safety circle about Q
    robot_radius_m: float  # r_r used by the avoidance
    cycle_radius_m: float  # r_v = r_r + r_o + delta (the paper's limit cycle, not inflated)


@dataclass(frozen=True, slots=True)
class LinkInfo:
    """One formation link in slot terms: the follower in `slot` keeps it to its parent slot(s).

    kind "lpsi": parents = (i,), desired = (l_d, psi_d).  kind "ll": parents = (i, j),
    desired = (l_ik_d, l_jk_d).
    """

    slot: int
    kind: str
    parents: tuple[int, ...]
    desired: tuple[float, float]


@dataclass(frozen=True, slots=True)
class Phase:
    """What the swarm was asked to do from `t_s` on, until the next phase: a run whose operator changed
    the formation, the goal or the obstacles has one phase per change (`RunRecord.phases`)."""

    t_s: float
    offsets: dict[int, tuple[float, float]]
    links: list[LinkInfo]
    obstacles: list[ObstacleInfo]
    goal: tuple[float, float] | None
    cycles: list[tuple[float, float, float]] = field(default_factory=list)

    notes: tuple[str, ...] = ()  # how the leader's check moved the operator's goal (`shared.missions`)
    # Which mission is in force: 0 the first, n after the n-th change of the mission (a formation, goal,
    # route, stop or start; an estop or an obstacle begins a phase of the same mission), and the name
    # of its formation (None: no mission is known, the recording did not hold it).
    mission: int = 0
    formation: str | None = None

    @classmethod
    def of(
        cls,
        t_s: float,
        mission: Mission | None,
        obstacles: tuple[Obstacle, ...],
        ctx: Judged,
        number: int = 0,
    ) -> Phase:
        """What `mission` (the `number`-th of the run) asks of the robots among `obstacles`, as the
        metrics judge it: the slots they fill, their links, the goal the leader flies (the operator's,
        moved where the formation does not fit it: `shared.missions.check_mission`), and the leader's
        limit cycles (inflated by the formation's radius, as the leader inflates them).  No mission: no
        formation and no goal."""
        infos = [
            ObstacleInfo(o.x, o.y, o.radius_m, o.safety_radius_m, o.robot_radius_m, o.cycle_radius_m)
            for o in obstacles
        ]
        if mission is None:
            return cls(t_s, {}, [], infos, None, mission=number)
        formation = mission.formation
        occupied = min(ctx.robots, formation.size)
        flown = check_mission(mission, obstacles, ctx.floor, occupied, ctx.robot)
        route = flown.mission.route if not flown.refused else ()
        radius = formation.radius_m(occupied) if ctx.inflate_cycles else 0.0
        cycles = build_cycles(obstacles, radius, route) if mission.route else ()
        d = ctx.robot.off_axis_m
        return cls(
            t_s,
            {s: formation.offsets[s] for s in range(occupied)},
            [LinkInfo(k.slot, k.kind, k.parents, k.desired) for k in formation.links(occupied, d)],
            infos,
            route[-1] if route else None,
            [(c.x, c.y, c.radius_m) for c in cycles],
            (*flown.notes, *((f"refused: {flown.refused}",) if flown.refused else ())),
            number,
            formation.name,
        )


@dataclass(frozen=True, slots=True)
class Judged:
    """How a run's phases are judged: how many robots fly the missions, their body, whether the leader
    inflates its cycles, and the floor (the arena, if known)."""

    robots: int
    robot: RobotParams
    inflate_cycles: bool
    floor: tuple[float, float, float, float] | None


def phases_of(start: Operator, events: list[Event] | tuple[Event, ...], ctx: Judged) -> list[Phase]:
    """The phases of a session that began in state `start`: one from time 0, then one from each time at
    which events were played (the phase a tick falls in is the one its events made: `segments` cuts at
    the first tick at or after each phase's time).  Empty without events: the run is one phase."""
    if not events:
        return []
    state, number, changed = start, 0, False
    phases = [Phase.of(0.0, state.mission, state.obstacles, ctx)]
    for k, event in enumerate(events):
        state = state.apply(event)
        changed |= event.kind in MISSION_KINDS
        if k + 1 == len(events) or events[k + 1].t_s != event.t_s:
            number += changed
            phases.append(Phase.of(event.t_s, state.mission, state.obstacles, ctx, number))
            changed = False
    return phases


@dataclass(slots=True)
class RunRecord:
    """Arrays of one run. K control ticks, N robots (columns in `robot_ids` order), F = K * substeps."""

    scenario: str
    robot_ids: list[int]
    control_period_s: float
    t: np.ndarray  # (K,) time of each control tick, s
    pose: np.ndarray  # (K, N, 3) true pose at each tick
    estimate: np.ndarray  # (K, N, 3) pose the robot's own filter believed at the tick
    command: np.ndarray  # (K, N, 2) applied (v, omega) after saturation
    saturated: np.ndarray  # (K, N) bool, S-3 scaled the command
    mode: np.ndarray  # (K, N) int8 index into MODES
    slot: np.ndarray  # (K, N) int16 formation slot of each robot (-1: none); slot 0 leads
    reference: np.ndarray  # (K, 5) leader reference x, y, theta, v, omega (NaN when none)
    fine_t: np.ndarray  # (F,) time of each plant sub-step
    fine_pose: np.ndarray  # (F, N, 3) true pose at each plant sub-step
    offsets: dict[int, tuple[float, float]]  # slot -> desired centre in the leader frame
    links: list[LinkInfo]
    obstacles: list[ObstacleInfo]
    goal: tuple[float, float] | None
    off_axis_m: float
    body_radius_m: float
    cycles: list[tuple[float, float, float]] = field(default_factory=list)  # leader's limit cycles (x, y, R)
    path: np.ndarray | None = None  # (M, 2) the nominal path for time-parameterised references
    # Health, known for recorded runs: the age of the pose each control step ran on (K, N) s, NaN where a
    # robot did not step; and a watchdog warning (stale own pose, leader or estop) at that tick (K, N).
    latency: np.ndarray | None = None
    warning: np.ndarray | None = None
    # Lockstep runs: whether each robot published a state at each tick (K, N) (not while its program was
    # frozen or dead, nor between camera frames it was not in); None: at every tick.
    published: np.ndarray | None = None
    # Operator sessions (`shared.events`): what the swarm was asked at the start (None: not known), the
    # events that changed it, and the phases they began, the first being the one the record's own
    # offsets, links, obstacles, goal and cycles describe.  No phases: one phase, the whole run.
    floor: tuple[float, float, float, float] | None = None  # the arena (xmin, ymin, xmax, ymax), if known
    start: Operator | None = None
    events: list[Event] = field(default_factory=list)
    phases: list[Phase] = field(default_factory=list)
    # A recording that broke off (no summary: its recorder was killed, or the file is a partial copy):
    # how, in a few words; None for a whole file or a lockstep run.
    truncated: str | None = None

    def segments(self) -> list[RunRecord]:
        """The record cut at each phase's start, each piece carrying its phase's formation, obstacles,
        goal and cycles (itself, for a run of one phase).  A piece keeps the ticks from its start to the
        next one's, and the plant sub-steps after its first tick up to the next piece's first."""
        if len(self.phases) <= 1:
            return [self]
        return [piece for _, piece in self._cut([(p.t_s, p) for p in self.phases])]

    def missions(self) -> list[tuple[Phase, RunRecord]]:
        """The record cut where a new mission comes in force (`Phase.mission`): one piece per mission
        segment, with the phase in force at its end (its formation, and its goal as the leader's check
        left it among the obstacles of then).  A run without phases is one segment: itself, with the
        phase its own fields describe (mission 0)."""
        if len(self.phases) <= 1:
            name = None if self.start is None else self.start.mission.formation.name
            own = Phase(0.0, self.offsets, self.links, self.obstacles, self.goal, self.cycles, formation=name)
            return [(self.phases[0] if self.phases else own, self)]
        cuts: list[tuple[float, Phase]] = []
        for phase in self.phases:
            if cuts and cuts[-1][1].mission == phase.mission:
                cuts[-1] = (cuts[-1][0], phase)
            else:
                cuts.append((phase.t_s, phase))
        return self._cut(cuts)

    def _cut(self, cuts: list[tuple[float, Phase]]) -> list[tuple[Phase, RunRecord]]:
        """Pieces from each cut's time to the next one's, each carrying its cut's phase; empty ones left
        out."""
        starts = [t for t, _ in cuts[1:]]
        tick_cuts = [0, *np.searchsorted(self.t, starts, side="left").tolist(), len(self.t)]
        pieces = []
        for (_, phase), a, b in zip(cuts, tick_cuts[:-1], tick_cuts[1:], strict=True):
            if b <= a:
                continue
            lo = -np.inf if a == 0 else self.t[a]
            hi = np.inf if b == len(self.t) else self.t[b]
            fine = (self.fine_t > lo) & (self.fine_t <= hi)
            pieces.append((phase, self._piece(phase, slice(a, b), fine)))
        return pieces

    def _piece(self, phase: Phase, ticks: slice, fine: np.ndarray) -> RunRecord:
        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[ticks]

        return replace(
            self,
            t=self.t[ticks],
            pose=self.pose[ticks],
            estimate=self.estimate[ticks],
            command=self.command[ticks],
            saturated=self.saturated[ticks],
            mode=self.mode[ticks],
            slot=self.slot[ticks],
            reference=self.reference[ticks],
            fine_t=self.fine_t[fine],
            fine_pose=self.fine_pose[fine],
            offsets=phase.offsets,
            links=phase.links,
            obstacles=phase.obstacles,
            goal=phase.goal,
            cycles=phase.cycles,
            latency=cut(self.latency),
            warning=cut(self.warning),
            published=cut(self.published),
            start=None,
            events=[],
            phases=[],
        )
