"""The lockstep simulator: a fixed-step, deterministic run of the same agent step the peers run.

Per control tick (default 30 Hz): the camera measures every robot (noise, latency), each robot's
estimator takes the pose, every robot runs `agent_step` on the estimates and the commands the others
broadcast on the previous tick, and the plant integrates the wheel commands exactly over `substeps`
zero-order-hold sub-steps (S-4).

All robots see the same camera poses and the same broadcast commands, so the estimates every peer would
hold of robot k are identical; one estimator per robot stands for all of them (O(N) filters, not N^2).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from shared.agent import AgentMemory, AgentView, agent_step
from shared.config import Scenario
from shared.control.limit_cycle import build_cycles
from shared.estimation import make_bank
from shared.formations import assign_roles
from shared.geometry import Pose, body_to_wheels, unicycle_step, wheels_to_body
from shared.record import MODE_INDEX, LinkInfo, ObstacleInfo, RunRecord

log = logging.getLogger(__name__)

NEARBY_M = 0.45
"""Robots closer than this along x and y are handed to an agent as collision candidates: beyond the
barrier's reach (2 r_b + margin + activation band = 0.33 m) with room for one tick of motion."""


@dataclass(frozen=True, slots=True)
class Plant:
    """Actuator mismatch of one robot: the true wheel speed is the commanded one times the gain."""

    left_gain: float = 1.0
    right_gain: float = 1.0


def _nominal_path(scenario: Scenario) -> np.ndarray | None:
    path = scenario.mission.path
    if path is None:
        return None
    times = np.linspace(0.0, scenario.sim.duration_s, 400)
    return np.array([[r.x, r.y] for r in (path.at(t) for t in times)])


def run(scenario: Scenario, seed: int | None = None) -> RunRecord:
    """Simulate `scenario` for its duration and return the record."""
    opts = scenario.sim if seed is None else replace(scenario.sim, seed=seed)
    rng = np.random.default_rng(opts.seed)
    config = scenario.agent
    params = config.robot
    period = config.control_period_s
    ticks = round(opts.duration_s / period) + 1
    substeps = opts.substeps
    h = period / substeps
    ids = scenario.robot_ids
    n = len(ids)
    mission = scenario.mission
    live = frozenset(ids)

    truth = {rid: pose for rid, pose in scenario.robots}
    plants = {
        rid: Plant(1.0 + rng.normal(0.0, opts.wheel_gain_sigma), 1.0 + rng.normal(0.0, opts.wheel_gain_sigma))
        if opts.wheel_gain_sigma > 0.0
        else Plant()
        for rid in ids
    }
    bank = make_bank(scenario.estimator, n, scenario.estimator_params)
    memories = {rid: AgentMemory() for rid in ids}
    commands: dict[int, tuple[float, float]] = {rid: (0.0, 0.0) for rid in ids}
    history: list[dict[int, Pose]] = []  # truth at past ticks, for latency

    nan_ref = (math.nan,) * 5
    pose_rows: list[list[tuple[float, float, float]]] = []
    est_rows: list[list[tuple[float, float, float]]] = []
    cmd_rows: list[list[tuple[float, float]]] = []
    flag_rows: list[list[tuple[bool, int, int]]] = []  # (saturated, mode, slot)
    ref_rows: list[tuple[float, ...]] = []
    fine_rows: list[list[tuple[float, float, float]]] = []
    noisy = opts.position_sigma_m > 0.0 or opts.heading_sigma_rad > 0.0
    noise_scale = np.array([opts.position_sigma_m, opts.position_sigma_m, opts.heading_sigma_rad])
    roles = assign_roles(live, mission.formation)
    order = sorted(range(n), key=lambda col: roles.slot_of.get(ids[col], n + col))
    wheel_base = params.wheel_base_m

    for k in range(ticks):
        t = k * period
        history.append(dict(truth))
        if len(history) > opts.latency_ticks + 1:
            history.pop(0)
        measured = history[0]
        stamp = t - (len(history) - 1) * period
        z = np.array([(p.x, p.y, p.theta) for p in (measured[rid] for rid in ids)])
        if noisy:
            z += rng.normal(0.0, 1.0, size=(n, 3)) * noise_scale
            z[:, 2] = (z[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
        bank.update(z, stamp)
        believed = bank.estimate(t)
        estimates = dict(zip(ids, believed, strict=True))
        if n > 1:
            xy = np.array([(p.x, p.y) for p in believed])
            close = np.abs(xy[:, None, :] - xy[None, :, :]).max(axis=2) < NEARBY_M
            nearby_of = [[ids[j] for j in np.flatnonzero(row)] for row in close]
        else:
            nearby_of = [[]]

        # Leader first, then the followers in slot order (parents before children, section 4.6): with
        # "current" feed-forward a follower sees the command its parents broadcast this tick.
        new_commands = dict(commands)
        seen = new_commands if opts.feedforward == "current" else commands
        flags: list[tuple[bool, int, int]] = [(False, 0, -1)] * n
        reference = nan_ref
        for col in order:
            rid = ids[col]
            view = AgentView(rid, t, estimates, seen, scenario.obstacles, mission, live, nearby_of[col])
            out = agent_step(memories[rid], view, config)
            memories[rid] = out.memory
            new_commands[rid] = (out.v, out.omega)
            flags[col] = (out.saturated, MODE_INDEX[out.mode], out.slot)
            if out.reference is not None:
                r = out.reference
                reference = (r.x, r.y, r.theta, r.v, r.omega)
        commands = new_commands
        cmd_row = [commands[rid] for rid in ids]
        bank.command(t, [c[0] for c in cmd_row], [c[1] for c in cmd_row])
        pose_rows.append([(p.x, p.y, p.theta) for p in (truth[rid] for rid in ids)])
        est_rows.append([(p.x, p.y, p.theta) for p in believed])
        cmd_rows.append(cmd_row)
        flag_rows.append(flags)
        ref_rows.append(reference)

        # Plant: the wheels get the command, scaled by the actuator mismatch, held over the period.
        sub: list[list[tuple[float, float, float]]] = [[] for _ in range(substeps)]
        for rid, (v, omega) in zip(ids, cmd_row, strict=True):
            plant = plants[rid]
            left, right = body_to_wheels(v, omega, wheel_base)
            left, right = left * plant.left_gain, right * plant.right_gain
            if opts.wheel_noise_mps > 0.0:
                left += rng.normal(0.0, opts.wheel_noise_mps)
                right += rng.normal(0.0, opts.wheel_noise_mps)
            v_true, omega_true = wheels_to_body(left, right, wheel_base)
            pose = truth[rid]
            x, y, th = pose.x, pose.y, pose.theta
            for step in sub:
                x, y, th = unicycle_step(x, y, th, v_true, omega_true, h)
                step.append((x, y, th))
            truth[rid] = Pose(x, y, th)
        fine_rows.extend(sub)

    flags_arr = np.array(flag_rows, dtype=float).reshape(ticks, n, 3)
    t_arr = np.arange(ticks) * period
    occupied = n
    formation = mission.formation
    radius = formation.radius_m(occupied) if config.inflate_cycles else 0.0
    cycles = build_cycles(scenario.obstacles, radius, mission.goal) if mission.route else ()
    return RunRecord(
        scenario=scenario.name,
        robot_ids=list(ids),
        control_period_s=period,
        t=t_arr,
        pose=np.array(pose_rows).reshape(ticks, n, 3),
        estimate=np.array(est_rows).reshape(ticks, n, 3),
        command=np.array(cmd_rows).reshape(ticks, n, 2),
        saturated=flags_arr[:, :, 0].astype(bool),
        mode=flags_arr[:, :, 1].astype(np.int8),
        slot=flags_arr[:, :, 2].astype(np.int16),
        reference=np.array(ref_rows).reshape(ticks, 5),
        fine_t=(np.arange(ticks * substeps) + 1) * h,
        fine_pose=np.array(fine_rows).reshape(ticks * substeps, n, 3),
        offsets={s: formation.offsets[s] for s in range(min(occupied, formation.size))},
        links=[
            LinkInfo(link.slot, link.kind, link.parents, link.desired)
            for link in formation.links(occupied, params.off_axis_m)
        ],
        obstacles=[
            ObstacleInfo(o.x, o.y, o.radius_m, o.safety_radius_m, o.robot_radius_m, o.cycle_radius_m)
            for o in scenario.obstacles
        ],
        goal=mission.goal,
        off_axis_m=params.off_axis_m,
        body_radius_m=params.body_radius_m,
        cycles=[(c.x, c.y, c.radius_m) for c in cycles],
        path=_nominal_path(scenario),
    )
