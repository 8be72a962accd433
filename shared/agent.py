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
    ll_point_velocity,
    lpsi_outputs,
    lpsi_point_velocity,
    point_to_unicycle,
    unicycle_to_point,
)
from shared.control.limit_cycle import Cycle, Obstacle, build_cycles
from shared.control.safety import (
    HalfPlane,
    SafetyParams,
    filter_velocity,
    obstacle_constraint,
    robot_constraint,
)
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
from shared.geometry import Pose, RobotParams, rotate, saturate, wrap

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


@dataclass(frozen=True, slots=True)
class AgentView:
    """What the robot knows at time t.  `nearby` limits the robots checked for collisions (None: all
    robots in `estimates`)."""

    robot_id: int
    t: float
    estimates: Mapping[int, Pose]
    commands: Mapping[int, tuple[float, float]]
    obstacles: tuple[Obstacle, ...]
    mission: Mission
    live_ids: frozenset[int]
    nearby: Collection[int] | None = None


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


def _finish(
    v: float,
    omega: float,
    me: Pose,
    constraints: list[HalfPlane],
    params: RobotParams,
) -> tuple[float, float, bool, bool]:
    """Safety filter on P (S-24), then curvature-preserving saturation (S-3)."""
    active = False
    if constraints:
        d = params.off_axis_m
        pdx, pdy = unicycle_to_point(v, omega, me.theta, d)
        fx, fy, active = filter_velocity(pdx, pdy, constraints)
        if active:
            v, omega = point_to_unicycle(fx, fy, me.theta, d)
    v, omega, saturated = saturate(v, omega, params)
    return v, omega, saturated, active


def _obstacle_constraints(me: Pose, obstacles: tuple[Obstacle, ...], config: AgentConfig) -> list[HalfPlane]:
    d = config.robot.off_axis_m
    px, py = me.off_axis_point(d)
    out = []
    for ob in obstacles:
        keep_out = (
            max(ob.safety_radius_m, ob.radius_m) + ob.robot_radius_m + d + config.safety.obstacle_margin_m
        )
        c = obstacle_constraint(px, py, ob.x, ob.y, keep_out, config.safety.alpha)
        if c is not None:
            out.append(c)
    return out


def _robot_constraints(
    me: Pose, view: AgentView, config: AgentConfig, roles: Roles, in_formation: bool
) -> list[HalfPlane]:
    """S-24 robot barriers.  A follower that holds its slot trusts the formation geometry (the config
    check keeps slots two bodies apart) and guards only against robots without a slot; out of formation
    (forming up, displaced, docking from afar) it guards against everyone."""
    safety = config.safety
    min_distance = 2.0 * config.robot.body_radius_m + safety.robot_margin_m
    limit = min_distance + safety.robot_activation_m
    out = []
    others = view.nearby if view.nearby is not None else view.estimates.keys()
    if in_formation:
        others = [o for o in others if o not in roles.slot_of]
    for other_id in others:
        if other_id == view.robot_id:
            continue
        other = view.estimates.get(other_id)
        if other is None or abs(other.x - me.x) > limit or abs(other.y - me.y) > limit:
            continue
        if math.hypot(other.x - me.x, other.y - me.y) >= limit:
            continue
        other_v = view.commands.get(other_id, (0.0, 0.0))[0]
        c = robot_constraint(me, other, other_v, min_distance, safety.alpha)
        if c is not None:
            out.append(c)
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
    memory = _roles(memory, view, config.robot.off_axis_m)
    roles = memory.roles
    assert roles is not None
    slot = roles.slot_of.get(view.robot_id, -1)
    common = {"leader_id": roles.leader, "slot": slot}
    if slot < 0:
        return _stop(replace(memory, was_leader=False), "idle", "no formation slot for me", **common)
    if not mission.running:
        return _stop(replace(memory, was_leader=slot == 0), "stopped", "mission stopped", **common)
    if slot == 0:
        return _leader_step(memory, view, config, me, roles)
    return _follower_step(memory, view, config, me, roles, slot)


def _leader_step(
    memory: AgentMemory, view: AgentView, config: AgentConfig, me: Pose, roles: Roles
) -> AgentOutput:
    mission = view.mission
    common = {"role": "leader", "leader_id": roles.leader, "slot": 0}
    fresh = memory.mission_seq != mission.seq or not memory.was_leader
    memory = replace(
        memory, mission_seq=mission.seq, was_leader=True, docking=False, parked=memory.parked and not fresh
    )

    if mission.path is not None:
        ref = mission.path.at(view.t - mission.start_time_s)
        mode = "track"
    elif mission.route:
        radius = mission.formation.radius_m(len(roles.slot_of)) if config.inflate_cycles else 0.0
        key = (view.obstacles, radius, mission.goal)
        if memory.cycles_key != key:
            memory = replace(
                memory, cycles_key=key, cycles=build_cycles(view.obstacles, radius, mission.goal)
            )
        state = memory.reference
        if fresh or state is None:
            state = GoalReferenceState(me.x, me.y, me.theta)
        params = GoalReferenceParams(
            mission.cruise_speed_mps, config.deceleration_mps2, config.scale_free_field
        )
        ref, state, mode = goal_reference_step(
            state, mission.route, memory.cycles, params, config.control_period_s
        )
        memory = replace(memory, reference=state)
    else:
        return _stop(memory, "hold", "", **common)

    if mode == "arrived" and mission.goal is not None:
        gap = math.hypot(mission.goal[0] - me.x, mission.goal[1] - me.y)
        parked = gap < (PARK_LEAVE_M if memory.parked else PARK_M)
        memory = replace(memory, parked=parked)
        if parked:
            return _stop(memory, "arrived", "", reference=ref, **common)
    v, omega = kanayama(me.x, me.y, me.theta, ref, config.tracking)
    constraints = _obstacle_constraints(me, view.obstacles, config) if config.safety_filter else []
    v, omega, saturated, active = _finish(v, omega, me, constraints, config.robot)
    return AgentOutput(v, omega, mode, saturated, memory, reference=ref, safety_active=active, **common)


def _follower_step(
    memory: AgentMemory, view: AgentView, config: AgentConfig, me: Pose, roles: Roles, slot: int
) -> AgentOutput:
    common = {"role": "follower", "leader_id": roles.leader, "slot": slot}
    link = memory.links[slot - 1]
    parent_ids = [roles.robot_in[p] for p in link.parents]
    parents = [view.estimates.get(pid) for pid in parent_ids]
    leader = view.estimates.get(roles.robot_in[0])
    if leader is None or any(p is None for p in parents):
        return _stop(replace(memory, docking=False), "stopped", "no pose of my formation parent", **common)
    d = config.robot.off_axis_m
    gains = config.formation
    leader_v, leader_omega = view.commands.get(roles.robot_in[0], (0.0, 0.0))

    docked = False
    holding_mission = view.mission.path is None and not view.mission.route
    if (
        config.docking
        and (holding_mission or config.dock_at_goal)
        and abs(leader_v) < STATIC_SPEED_MPS
        and abs(leader_omega) < STATIC_TURN_RPS
    ):
        ox, oy = view.mission.formation.offsets[slot]
        rx, ry = rotate(ox, oy, leader.theta)
        cx, cy = leader.x + rx, leader.y + ry
        if memory.docking:
            docked = math.hypot(cx - me.x, cy - me.y) < DOCK_EXIT_M
        else:
            px, py = me.off_axis_point(d)
            tx, ty = cx + d * math.cos(leader.theta), cy + d * math.sin(leader.theta)
            docked = math.hypot(tx - px, ty - py) < DOCK_ENTER_M
    hold = False
    if docked:
        gap, turn = math.hypot(cx - me.x, cy - me.y), abs(wrap(leader.theta - me.theta))
        if memory.dock_hold:
            hold = gap < DOCK_RESUME_M and turn < DOCK_RESUME_RAD
        else:
            hold = gap < DOCK_HOLD_M and turn < DOCK_HOLD_RAD
    if (memory.was_leader, memory.mission_seq, memory.docking, memory.dock_hold) != (
        False,
        view.mission.seq,
        docked,
        hold,
    ):
        memory = replace(
            memory, was_leader=False, mission_seq=view.mission.seq, docking=docked, dock_hold=hold
        )

    if docked:
        v, omega = (0.0, 0.0) if hold else docking(me, cx, cy, leader.theta, gains)
        pdx, pdy = unicycle_to_point(v, omega, me.theta, d)
        mode = "docking"
    elif link.kind == "lpsi":
        parent = parents[0]
        assert parent is not None
        pv, pw = view.commands.get(parent_ids[0], (0.0, 0.0))
        pdx, pdy = lpsi_point_velocity(parent, pv, pw, me, link.desired[0], link.desired[1], gains, d)
        mode = "formation"
    else:
        first, second = parents
        assert first is not None and second is not None
        v1 = view.commands.get(parent_ids[0], (0.0, 0.0))[0]
        v2 = view.commands.get(parent_ids[1], (0.0, 0.0))[0]
        pdx, pdy = ll_point_velocity(first, v1, second, v2, me, link.desired[0], link.desired[1], gains, d)
        mode = "formation"

    active = False
    if config.safety_filter:
        in_formation = _holds_link(link, parents, me, d)  # type: ignore[arg-type]
        constraints = _obstacle_constraints(me, view.obstacles, config) + _robot_constraints(
            me, view, config, roles, in_formation
        )
        if constraints:
            pdx, pdy, active = filter_velocity(pdx, pdy, constraints)
    v, omega = point_to_unicycle(pdx, pdy, me.theta, d)
    v, omega, saturated = saturate(v, omega, config.robot)
    return AgentOutput(v, omega, mode, saturated, memory, safety_active=active, **common)
