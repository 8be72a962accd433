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
from dataclasses import dataclass, replace

import numpy as np

from shared.agent import AgentMemory, AgentView, agent_step
from shared.control.limit_cycle import build_cycles
from shared.config import Scenario
from shared.estimation import make_estimator
from shared.formations import assign_roles
from shared.geometry import Pose, body_to_wheels, unicycle_step, wheels_to_body
from shared.record import MODE_INDEX, LinkInfo, ObstacleInfo, RunRecord

log = logging.getLogger(__name__)

NEARBY_M = 0.6
"""Robots closer than this (centre to centre) are handed to an agent as collision candidates."""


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
    ticks = int(round(opts.duration_s / period)) + 1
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
    estimators = {rid: make_estimator(scenario.estimator, scenario.estimator_params) for rid in ids}
    memories = {rid: AgentMemory() for rid in ids}
    commands: dict[int, tuple[float, float]] = {rid: (0.0, 0.0) for rid in ids}
    history: list[dict[int, Pose]] = []  # truth at past ticks, for latency

    t_arr = np.empty(ticks)
    pose_arr = np.empty((ticks, n, 3))
    est_arr = np.full((ticks, n, 3), np.nan)
    cmd_arr = np.zeros((ticks, n, 2))
    sat_arr = np.zeros((ticks, n), dtype=bool)
    mode_arr = np.zeros((ticks, n), dtype=np.int8)
    slot_arr = np.full((ticks, n), -1, dtype=np.int16)
    ref_arr = np.full((ticks, 5), np.nan)
    fine_t = np.empty(ticks * substeps)
    fine_pose = np.empty((ticks * substeps, n, 3))
    noisy = opts.position_sigma_m > 0.0 or opts.heading_sigma_rad > 0.0
    roles = assign_roles(live, mission.formation)
    order = sorted(range(n), key=lambda col: roles.slot_of.get(ids[col], n + col))

    for k in range(ticks):
        t = k * period
        t_arr[k] = t
        history.append(dict(truth))
        if len(history) > opts.latency_ticks + 1:
            history.pop(0)
        measured = history[0]
        stamp = t - (len(history) - 1) * period
        if noisy:
            noise = rng.normal(0.0, 1.0, size=(n, 3))
        for col, rid in enumerate(ids):
            z = measured[rid]
            if noisy:
                z = Pose(
                    z.x + opts.position_sigma_m * noise[col, 0],
                    z.y + opts.position_sigma_m * noise[col, 1],
                    z.theta + opts.heading_sigma_rad * noise[col, 2],
                )
            estimators[rid].update(z, stamp)
        estimates = {rid: est for rid in ids if (est := estimators[rid].estimate(t)) is not None}

        xy = np.array([[estimates[rid].x, estimates[rid].y] for rid in ids])
        close = (np.abs(xy[:, None, :] - xy[None, :, :]).max(axis=2) < NEARBY_M) if n > 1 else None

        # Leader first, then the followers in slot order (parents before children, section 4.6): with
        # "current" feed-forward a follower sees the command its parents broadcast this tick.
        new_commands = dict(commands)
        seen = new_commands if opts.feedforward == "current" else commands
        for col in order:
            rid = ids[col]
            nearby = [ids[j] for j in np.flatnonzero(close[col])] if close is not None else ()
            view = AgentView(rid, t, estimates, seen, scenario.obstacles, mission, live, nearby)
            out = agent_step(memories[rid], view, config)
            memories[rid] = out.memory
            new_commands[rid] = (out.v, out.omega)
            est = estimates[rid]
            est_arr[k, col] = (est.x, est.y, est.theta)
            cmd_arr[k, col] = (out.v, out.omega)
            sat_arr[k, col] = out.saturated
            mode_arr[k, col] = MODE_INDEX[out.mode]
            slot_arr[k, col] = out.slot
            if out.reference is not None:
                r = out.reference
                ref_arr[k] = (r.x, r.y, r.theta, r.v, r.omega)
        commands = new_commands
        for rid, (v, omega) in commands.items():
            estimators[rid].command(t, v, omega)

        for col, rid in enumerate(ids):
            pose_arr[k, col] = (truth[rid].x, truth[rid].y, truth[rid].theta)
        # Plant: the wheels get the command, scaled by the actuator mismatch, held over the period.
        for col, rid in enumerate(ids):
            v, omega = commands[rid]
            left, right = body_to_wheels(v, omega, params.wheel_base_m)
            plant = plants[rid]
            left, right = left * plant.left_gain, right * plant.right_gain
            if opts.wheel_noise_mps > 0.0:
                left += rng.normal(0.0, opts.wheel_noise_mps)
                right += rng.normal(0.0, opts.wheel_noise_mps)
            v_true, omega_true = wheels_to_body(left, right, params.wheel_base_m)
            x, y, th = truth[rid].x, truth[rid].y, truth[rid].theta
            for s in range(substeps):
                x, y, th = unicycle_step(x, y, th, v_true, omega_true, h)
                fine_pose[k * substeps + s, col] = (x, y, th)
            truth[rid] = Pose(x, y, th)
        fine_t[k * substeps : (k + 1) * substeps] = t + h * np.arange(1, substeps + 1)

    occupied = n
    formation = mission.formation
    radius = formation.radius_m(occupied) if config.inflate_cycles else 0.0
    cycles = build_cycles(scenario.obstacles, radius, mission.goal) if mission.route else ()
    return RunRecord(
        scenario=scenario.name,
        robot_ids=list(ids),
        control_period_s=period,
        t=t_arr,
        pose=pose_arr,
        estimate=est_arr,
        command=cmd_arr,
        saturated=sat_arr,
        mode=mode_arr,
        slot=slot_arr,
        reference=ref_arr,
        fine_t=fine_t,
        fine_pose=fine_pose,
        offsets={s: formation.offsets[s] for s in range(min(occupied, formation.size))},
        links=[LinkInfo(link.slot, link.kind, link.parents, link.desired) for link in formation.links(occupied, params.off_axis_m)],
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
