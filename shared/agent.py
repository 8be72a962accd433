"""The agent step: one robot's decision for one control tick (ARCHITECTURE.md, "the rule").

`agent_step(memory, view, config)` is pure.  It takes what the robot knows now (estimates of itself and
the others, their last broadcast commands, the obstacles, the mission, the live set) and the memory it
returned last tick, and returns the saturated command, a mode, diagnostics and the next memory.  The
lockstep simulator, the live peers and the hardware peers all call it.

Roles come from the live set: the lowest live id leads (slot 0) and the rest fill the formation slots in
id order, so every robot derives the same assignment with nobody in charge.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field, replace

from shared.control.formation import (
    FormationGains,
    docking,
    ll_law,
    lpsi_law,
    lpsi_outputs,
    point_to_unicycle,
)
from shared.control.limit_cycle import Cycle, Obstacle, build_cycles
from shared.control.safety import Plane, SafetyParams, solve_planes
from shared.control.tracking import (
    GoalReferenceParams,
    GoalReferenceState,
    ReferenceState,
    TimedReference,
    TrackingGains,
    goal_reference_step,
    kanayama,
)
from shared.formations import Formation, Link, Roles, assign_roles
from shared.geometry import Pose, RobotParams, rotate, saturate, slot_init, wrap

STATIC_SPEED_MPS = 1e-3
STATIC_TURN_RPS = 1e-2
"""A leader whose broadcast command is below both is at rest: its followers may dock (S-25)."""
PARK_M, PARK_LEAVE_M = 0.0005, 0.02
"""The leader's reference has stopped at the goal: the leader parks (exactly zero command, so followers
may dock) once it is this close, and drives again only if pushed this far away."""
FORMED_M, FORMED_RAD = 0.02, math.radians(2.0)
DOCK_ENTER_M = 0.02
DOCK_EXIT_M = 0.10
DOCK_HOLD_M, DOCK_HOLD_RAD = 0.002, math.radians(0.5)
DOCK_RESUME_M, DOCK_RESUME_RAD = 0.008, math.radians(2.0)
"""A docked follower holds still inside the first band and docks again outside the second: the polar law
is singular at rho = 0, and there its turn rate would only chase noise."""
REFERENCE_CATCHUP_S = 0.3
"""The goal reference keeps to the frame clock (`AgentView.frame_t`), a control period per period:
after a gap in the frames (dropped, or the robot not found) it catches up on the periods missed, up to
this long (the own-pose watchdog's limit, beyond which the robot has stood still, and the reference has
waited with it)."""


@dataclass(frozen=True, slots=True)
class Mission:
    """What the swarm is asked to do.  `route` is a list of waypoints ending at the goal; `path` a
    time-parameterised reference started at `start_time_s`.  With neither, the leader holds still."""

    formation: Formation
    route: tuple[tuple[float, float], ...] = ()
    path: TimedReference | None = None
    cruise_speed_mps: float = 0.1
    running: bool = True
    seq: int = 0
    start_time_s: float = 0.0

    @property
    def goal(self) -> tuple[float, float] | None:
        return self.route[-1] if self.route else None


@dataclass(frozen=True, slots=True)
class AgentConfig:
    """Gains, limits and switches of the agent step; defaults follow ALGORITHMS.md section 11."""

    robot: RobotParams = field(default_factory=RobotParams)
    tracking: TrackingGains = field(default_factory=TrackingGains)
    formation: FormationGains = field(default_factory=FormationGains)
    safety: SafetyParams = field(default_factory=SafetyParams)
    control_period_s: float = 1.0 / 30.0
    deceleration_mps2: float = 0.02
    inflate_cycles: bool = True  # S-23
    safety_filter: bool = True  # S-24
    scale_free_field: bool = True  # S-12
    docking: bool = True  # S-25 when the mission holds the leader still
    dock_at_goal: bool = False  # S-25 also once the leader has parked at its goal


@slot_init
@dataclass(frozen=True, slots=True)
class AgentView:
    """What the robot knows at time t.  `nearby` limits the robots checked for collisions (None: all
    robots in `estimates`).  `frame_t` is the capture time of the camera frame that clocks the step
    (None: t); the goal reference keeps to its clock, which delivery jitter does not disturb."""

    robot_id: int
    t: float
    estimates: Mapping[int, Pose]
    commands: Mapping[int, tuple[float, float]]
    obstacles: tuple[Obstacle, ...]
    mission: Mission
    live_ids: frozenset[int]
    nearby: Collection[int] | None = None
    frame_t: float | None = None


@slot_init
@dataclass(frozen=True, slots=True)
class AgentMemory:
    """What the agent carries from one tick to the next (returned, never mutated)."""

    mission_seq: int = -1
    was_leader: bool = False
    reference: GoalReferenceState | None = None
    docking: bool = False
    dock_hold: bool = False
    parked: bool = False
    roles_key: tuple[frozenset[int], Formation] | None = None
    roles: Roles | None = None
    links: tuple[Link, ...] = ()
    cycles_key: tuple[tuple[Obstacle, ...], float, tuple[float, float] | None] | None = None
    cycles: tuple[Cycle, ...] = ()
    reference_t: float = 0.0  # the time `reference` is the goal reference of


@slot_init
@dataclass(frozen=True, slots=True)
class AgentOutput:
    v: float
    omega: float
    mode: str
    saturated: bool
    memory: AgentMemory
    role: str = "none"  # "leader", "follower" or "none"
    leader_id: int | None = None
    slot: int = -1
    reference: ReferenceState | None = None
    safety_active: bool = False
    reason: str = ""  # why the robot is stopped, when it is


def _stop(memory: AgentMemory, mode: str, reason: str, **extra: object) -> AgentOutput:
    return AgentOutput(0.0, 0.0, mode, False, memory, reason=reason, **extra)  # type: ignore[arg-type]


def _roles(memory: AgentMemory, view: AgentView, d: float) -> AgentMemory:
    key = memory.roles_key
    formation = view.mission.formation
    if key is not None and (key[0] is view.live_ids or key[0] == view.live_ids) and key[1] is formation:
        return memory
    roles = assign_roles(view.live_ids, formation)
    links = formation.links(len(roles.slot_of), d)
    return replace(memory, roles_key=(view.live_ids, formation), roles=roles, links=links)


def _obstacle_planes(
    px: float, py: float, obstacles: tuple[Obstacle, ...], d: float, safety: SafetyParams
) -> list[Plane]:
    """S-24 obstacle barriers on P = (px, py), as `obstacle_constraint` builds them."""
    out = []
    margin, alpha = safety.obstacle_margin_m, safety.alpha
    for ob in obstacles:
        safety_radius, radius = ob.safety_radius_m, ob.radius_m
        keep_out = (radius if radius > safety_radius else safety_radius) + ob.robot_radius_m + d + margin
        dx, dy = px - ob.x, py - ob.y
        dist = math.hypot(dx, dy)
        if dist >= 1e-9:
            out.append((dx / dist, dy / dist, -alpha * (dist - keep_out)))
    return out


def robot_barrier_reach_m(config: AgentConfig) -> float:
    """Centre distance beyond which another robot puts no barrier on this one (S-24): two bodies, the
    margin and the activation band.  Robots farther than this need not be tracked for collisions."""
    safety = config.safety
    return 2.0 * config.robot.body_radius_m + safety.robot_margin_m + safety.robot_activation_m


def _robot_planes(
    me: Pose, ex: float, ey: float, view: AgentView, config: AgentConfig, roles: Roles, in_formation: bool
) -> list[Plane]:
    """S-24 robot barriers (`robot_constraint`), e = (cos theta, sin theta) of `me`.  A follower that
    holds its slot trusts the formation geometry (the config check keeps slots two bodies apart) and
    guards only against robots without a slot; out of formation (forming up, displaced, docking from
    afar) it guards against everyone."""
    others = view.nearby if view.nearby is not None else view.estimates.keys()
    if in_formation:
        slot_of = roles.slot_of
        for o in others:
            if o not in slot_of:
                break
        else:
            return []  # every candidate holds a slot (checked without building a list)
        others = [o for o in others if o not in slot_of]
    safety = config.safety
    min_distance = 2.0 * config.robot.body_radius_m + safety.robot_margin_m
    limit = robot_barrier_reach_m(config)
    alpha = safety.alpha
    estimates, commands = view.estimates, view.commands
    x, y, me_id = me.x, me.y, view.robot_id
    out = []
    for other_id in others:
        if other_id == me_id:
            continue
        other = estimates.get(other_id)
        if other is None or abs(other.x - x) > limit or abs(other.y - y) > limit:
            continue
        dx, dy = x - other.x, y - other.y
        dist = math.hypot(dx, dy)
        if dist >= limit or dist < 1e-9:
            continue
        other_v = commands.get(other_id, _STILL)[0]
        nx, ny = dx / dist, dy / dist
        along = nx * ex + ny * ey
        other_along = other_v * (nx * math.cos(other.theta) + ny * math.sin(other.theta))
        out.append((along * ex, along * ey, -alpha * (dist - min_distance) + other_along))
    return out


def _holds_link(link: Link, parents: list[Pose], me: Pose, d: float) -> bool:
    """Link outputs within the 'formed' band of the metrics (2 cm, 2 deg)."""
    if link.kind == "lpsi":
        length, psi = lpsi_outputs(parents[0], me, d)
        return abs(length - link.desired[0]) < FORMED_M and abs(wrap(psi - link.desired[1])) < FORMED_RAD
    px, py = me.off_axis_point(d)
    return all(
        abs(math.hypot(px - p.x, py - p.y) - want) < FORMED_M
        for p, want in zip(parents, link.desired, strict=True)
    )


def agent_step(memory: AgentMemory, view: AgentView, config: AgentConfig) -> AgentOutput:
    """One control tick of one robot (see the module docstring)."""
    mission = view.mission
    me = view.estimates.get(view.robot_id)
    if me is None:
        return _stop(memory, "stopped", "no pose of my own")
    key = memory.roles_key
    if (
        key is None
        or key[1] is not mission.formation
        or (key[0] is not view.live_ids and key[0] != view.live_ids)
    ):
        memory = _roles(memory, view, config.robot.off_axis_m)
    roles = memory.roles
    assert roles is not None
    slot = roles.slot_of.get(view.robot_id, -1)
    if slot < 0:
        return _stop(
            replace(memory, was_leader=False),
            "idle",
            "no formation slot for me",
            leader_id=roles.leader,
            slot=slot,
        )
    if not mission.running:
        return _stop(
            replace(memory, was_leader=slot == 0),
            "stopped",
            "mission stopped",
            leader_id=roles.leader,
            slot=slot,
        )
    if slot == 0:
        return _leader_step(memory, view, config, me, roles)
    return _follower_step(memory, view, config, me, roles, slot)


_STILL = (0.0, 0.0)
_params_cache: dict[tuple[float, float, bool], GoalReferenceParams] = {}


def _reference_params(mission: Mission, config: AgentConfig) -> GoalReferenceParams:
    key = (mission.cruise_speed_mps, config.deceleration_mps2, config.scale_free_field)
    params = _params_cache.get(key)
    if params is None:
        if len(_params_cache) > 64:
            _params_cache.clear()
        params = _params_cache[key] = GoalReferenceParams(*key)
    return params


_last_radius: tuple[Formation | None, int, float] = (None, -1, 0.0)


def _formation_radius(formation: Formation, slots: int) -> float:
    """`formation.radius_m(slots)`, remembered for the last formation asked (a max over all slots)."""
    global _last_radius
    known, count, radius = _last_radius  # one tuple, so a concurrent caller never sees a torn entry
    if known is not formation or count != slots:
        radius = formation.radius_m(slots)
        _last_radius = (formation, slots, radius)
    return radius


def _leader_step(
    memory: AgentMemory, view: AgentView, config: AgentConfig, me: Pose, roles: Roles
) -> AgentOutput:
    mission = view.mission
    fresh = memory.mission_seq != mission.seq or not memory.was_leader
    parked = memory.parked and not fresh
    state, state_t = memory.reference, memory.reference_t
    cycles_key, cycles = memory.cycles_key, memory.cycles

    def remember() -> AgentMemory:
        """The memory with this tick's leader fields (the same object when nothing changed)."""
        m = memory
        if (
            m.mission_seq == mission.seq
            and m.was_leader
            and m.reference is state
            and m.reference_t == state_t
            and not m.docking
            and m.parked == parked
            and m.cycles_key is cycles_key
        ):
            return m
        return AgentMemory(
            mission.seq,
            True,
            state,
            False,
            m.dock_hold,
            parked,
            m.roles_key,
            m.roles,
            m.links,
            cycles_key,
            cycles,
            state_t,
        )

    if mission.path is not None:
        ref = mission.path.at(view.t - mission.start_time_s)
        mode = "track"
    elif mission.route:
        radius = _formation_radius(mission.formation, len(roles.slot_of)) if config.inflate_cycles else 0.0
        key = (view.obstacles, radius, mission.goal)
        if cycles_key != key:
            cycles_key, cycles = key, build_cycles(view.obstacles, radius, mission.goal)
        clock = view.t if view.frame_t is None else view.frame_t
        if fresh or state is None:
            state, state_t = GoalReferenceState(me.x, me.y, me.theta), clock
        params, period = _reference_params(mission, config), config.control_period_s
        lag = round((clock - state_t) / period)  # periods the reference is behind this tick
        if lag * period > REFERENCE_CATCHUP_S:
            state_t, lag = clock, 0
        for _ in range(lag):  # ticks were missed: catch up, period by period, as they would have
            _, state, _ = goal_reference_step(state, mission.route, cycles, params, period)
            state_t += period
        ref, ahead, mode = goal_reference_step(state, mission.route, cycles, params, period)
        if lag >= 0:  # (a tick a period early takes this reference again and does not advance it)
            state, state_t = ahead, state_t + period
    else:
        return _stop(remember(), "hold", "", role="leader", leader_id=roles.leader, slot=0)

    if mode == "arrived" and mission.goal is not None:
        gap = math.hypot(mission.goal[0] - me.x, mission.goal[1] - me.y)
        parked = gap < (PARK_LEAVE_M if parked else PARK_M)
        if parked:
            return _stop(
                remember(), "arrived", "", reference=ref, role="leader", leader_id=roles.leader, slot=0
            )
    v, omega = kanayama(me.x, me.y, me.theta, ref, config.tracking)
    active = False
    if config.safety_filter and view.obstacles:
        # Safety filter on P (S-24), then curvature-preserving saturation (S-3).
        d = config.robot.off_axis_m
        c, s = math.cos(me.theta), math.sin(me.theta)
        planes = _obstacle_planes(me.x + d * c, me.y + d * s, view.obstacles, d, config.safety)
        if planes:
            pdx, pdy = v * c - d * omega * s, v * s + d * omega * c
            fx, fy, active = solve_planes(pdx, pdy, planes)
            if active:
                v, omega = point_to_unicycle(fx, fy, me.theta, d)
    v, omega, saturated = saturate(v, omega, config.robot)
    return AgentOutput(
        v,
        omega,
        mode,
        saturated,
        remember(),
        role="leader",
        leader_id=roles.leader,
        slot=0,
        reference=ref,
        safety_active=active,
    )


def _follower_step(
    memory: AgentMemory, view: AgentView, config: AgentConfig, me: Pose, roles: Roles, slot: int
) -> AgentOutput:
    link = memory.links[slot - 1]
    robot_in = roles.robot_in
    estimates, commands = view.estimates, view.commands
    if len(link.parents) == 1:  # l-psi (no comprehensions: they cost a call each)
        parent_ids = [robot_in[link.parents[0]]]
        parents = [estimates.get(parent_ids[0])]
    else:
        parent_ids = [robot_in[p] for p in link.parents]
        parents = [estimates.get(pid) for pid in parent_ids]
    leader_id = robot_in[0]
    leader = estimates.get(leader_id)
    if leader is None or parents[0] is None or parents[-1] is None:  # a link has one or two parents
        return _stop(
            replace(memory, docking=False),
            "stopped",
            "no pose of my formation parent",
            role="follower",
            leader_id=roles.leader,
            slot=slot,
        )
    d = config.robot.off_axis_m
    gains = config.formation
    leader_v, leader_omega = commands.get(leader_id, _STILL)
    mission = view.mission
    theta = me.theta
    c, s = math.cos(theta), math.sin(theta)
    px, py = me.x + d * c, me.y + d * s  # P = me.off_axis_point(d)

    docked = False
    if (
        config.docking
        and (config.dock_at_goal or (mission.path is None and not mission.route))  # or: holding still
        and abs(leader_v) < STATIC_SPEED_MPS
        and abs(leader_omega) < STATIC_TURN_RPS
    ):
        ox, oy = mission.formation.offsets[slot]
        rx, ry = rotate(ox, oy, leader.theta)
        cx, cy = leader.x + rx, leader.y + ry
        if memory.docking:
            docked = math.hypot(cx - me.x, cy - me.y) < DOCK_EXIT_M
        else:
            tx, ty = cx + d * math.cos(leader.theta), cy + d * math.sin(leader.theta)
            docked = math.hypot(tx - px, ty - py) < DOCK_ENTER_M
    hold = False
    if docked:
        gap, turn = math.hypot(cx - me.x, cy - me.y), abs(wrap(leader.theta - me.theta))
        if memory.dock_hold:
            hold = gap < DOCK_RESUME_M and turn < DOCK_RESUME_RAD
        else:
            hold = gap < DOCK_HOLD_M and turn < DOCK_HOLD_RAD
    if (
        memory.was_leader
        or memory.mission_seq != mission.seq
        or memory.docking != docked
        or memory.dock_hold != hold
    ):
        memory = replace(memory, was_leader=False, mission_seq=mission.seq, docking=docked, dock_hold=hold)

    want = link.desired
    if docked:
        v, omega = (0.0, 0.0) if hold else docking(me, cx, cy, leader.theta, gains)
        pdx, pdy = v * c - d * omega * s, v * s + d * omega * c  # unicycle_to_point
        mode = "docking"
        in_formation = config.safety_filter and _holds_link(link, parents, me, d)  # type: ignore[arg-type]
    elif link.kind == "lpsi":
        parent = parents[0]
        assert parent is not None
        pv, pw = commands.get(parent_ids[0], _STILL)
        pdx, pdy, length, psi = lpsi_law(parent, pv, pw, px, py, want[0], want[1], gains)
        mode = "formation"
        in_formation = abs(length - want[0]) < FORMED_M and abs(wrap(psi - want[1])) < FORMED_RAD
    else:
        first, second = parents
        assert first is not None and second is not None
        v1 = commands.get(parent_ids[0], _STILL)[0]
        v2 = commands.get(parent_ids[1], _STILL)[0]
        pdx, pdy, la, lb = ll_law(first, v1, second, v2, px, py, want[0], want[1], gains)
        mode = "formation"
        in_formation = abs(la - want[0]) < FORMED_M and abs(lb - want[1]) < FORMED_M

    active = False
    if config.safety_filter:
        planes = _obstacle_planes(px, py, view.obstacles, d, config.safety)
        planes += _robot_planes(me, c, s, view, config, roles, in_formation)
        if planes:
            pdx, pdy, active = solve_planes(pdx, pdy, planes)
    v, omega = c * pdx + s * pdy, (-s * pdx + c * pdy) / d  # point_to_unicycle
    v, omega, saturated = saturate(v, omega, config.robot)
    return AgentOutput(v, omega, mode, saturated, memory, "follower", roles.leader, slot, None, active)
