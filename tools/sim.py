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
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from shared.agent import AgentMemory, AgentOutput, AgentView, agent_step, robot_barrier_reach_m
from shared.config import Scenario
from shared.control.limit_cycle import build_cycles
from shared.estimation import make_bank
from shared.formations import assign_roles
from shared.geometry import Pose
from shared.record import MODE_INDEX, LinkInfo, ObstacleInfo, RunRecord

log = logging.getLogger(__name__)

NEARBY_M = 0.45
"""Robots closer than this along x and y are handed to an agent as collision candidates: beyond the
barrier's reach (2 r_b + margin + activation band = 0.33 m) with room for one tick of motion.  The
agent itself drops every candidate beyond the reach, so the simulator hands it only those within
min(NEARBY_M, reach + NEARBY_SLACK_M): the same barriers, fewer candidates to look at."""
NEARBY_SLACK_M = 0.01
NOISE_BLOCK_TICKS = 64
"""Camera noise is drawn for this many ticks at once (the same numbers as one draw per tick)."""
NEARBY_LOOP_MAX = 12
"""Up to this many robots the nearby sets are found by a plain loop; beyond it numpy is cheaper."""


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


def _nearby(believed: list[Pose], ids: list[int], ids_arr: np.ndarray, box: float) -> list[list[int]]:
    """Per robot (column order), the ids of the robots closer than `box` along x and y, itself
    included, in column order."""
    n = len(ids)
    if n <= 1:
        return [[]]
    if n <= NEARBY_LOOP_MAX:
        return [
            [ids[j] for j, q in enumerate(believed) if abs(q.x - p.x) < box and abs(q.y - p.y) < box]
            for p in believed
        ]
    xs = np.array([p.x for p in believed])
    ys = np.array([p.y for p in believed])
    close = (np.abs(xs[:, None] - xs[None, :]) < box) & (np.abs(ys[:, None] - ys[None, :]) < box)
    rows, cols = np.nonzero(close)
    found = ids_arr[cols].tolist()
    ends = np.cumsum(np.bincount(rows, minlength=n)).tolist()
    return [found[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]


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

    start_pose = dict(scenario.robots)
    # True poses as (x, y, theta) in column order; a new list every tick.
    truth = [(p.x, p.y, p.theta) for p in (start_pose[rid] for rid in ids)]
    plants = {
        rid: Plant(1.0 + rng.normal(0.0, opts.wheel_gain_sigma), 1.0 + rng.normal(0.0, opts.wheel_gain_sigma))
        if opts.wheel_gain_sigma > 0.0
        else Plant()
        for rid in ids
    }
    gains = [(plants[rid].left_gain, plants[rid].right_gain) for rid in ids]
    bank = make_bank(scenario.estimator, n, scenario.estimator_params)
    memories = [AgentMemory()] * n  # by column
    commands: dict[int, tuple[float, float]] = {rid: (0.0, 0.0) for rid in ids}
    history: deque[list[tuple[float, float, float]]] = deque(maxlen=opts.latency_ticks + 1)  # for latency

    nan_ref = (math.nan,) * 5
    # The record is kept in flat float lists (numpy converts those far faster than nested tuples).
    est_flat: list[float] = []
    cmd_flat: list[float] = []
    flag_flat: list[float] = []  # (saturated, mode, slot) per robot
    ref_flat: list[float] = []
    fine_flat: list[float] = []  # per tick, robot, sub-step: x, y, theta
    noisy = opts.position_sigma_m > 0.0 or opts.heading_sigma_rad > 0.0
    sigma_xy, sigma_th = opts.position_sigma_m, opts.heading_sigma_rad
    roles = assign_roles(live, mission.formation)
    order = sorted(range(n), key=lambda col: roles.slot_of.get(ids[col], n + col))
    wheel_base = params.wheel_base_m
    wheel_noise = opts.wheel_noise_mps
    current = opts.feedforward == "current"
    obstacles = scenario.obstacles
    ids_arr = np.array(ids)
    box = min(NEARBY_M, robot_barrier_reach_m(config) + NEARBY_SLACK_M)
    pi, two_pi = math.pi, 2.0 * math.pi
    cos, sin = math.cos, math.sin
    block: list[list[list[float]]] = []

    for k in range(ticks):
        t = k * period
        history.append(truth)
        measured = history[0]
        stamp = t - (len(history) - 1) * period
        if noisy:
            if wheel_noise > 0.0:  # the plant draws from the same generator every tick
                noise = rng.normal(0.0, 1.0, size=(n, 3)).tolist()
            else:  # nothing else draws: take the same stream in blocks of ticks
                if k % NOISE_BLOCK_TICKS == 0:
                    block = rng.normal(0.0, 1.0, size=(NOISE_BLOCK_TICKS, n, 3)).tolist()
                noise = block[k % NOISE_BLOCK_TICKS]
            z = [
                [x + a * sigma_xy, y + b * sigma_xy, (th + c * sigma_th + pi) % two_pi - pi]
                for (x, y, th), (a, b, c) in zip(measured, noise, strict=True)
            ]
        else:
            z = [list(p) for p in measured]
        bank.update(z, stamp)
        believed = bank.estimate(t)
        estimates = dict(zip(ids, believed, strict=True))
        nearby_of = _nearby(believed, ids, ids_arr, box)

        # Leader first, then the followers in slot order (parents before children, section 4.6): with
        # "current" feed-forward a follower sees the command its parents broadcast this tick.
        new_commands = dict(commands)
        seen = new_commands if current else commands
        outs: list[AgentOutput] = [None] * n  # type: ignore[list-item]  # every column is in `order`
        reference = nan_ref
        for col in order:
            rid = ids[col]
            view = AgentView(rid, t, estimates, seen, obstacles, mission, live, nearby_of[col])
            out = agent_step(memories[col], view, config)
            memories[col] = out.memory
            new_commands[rid] = (out.v, out.omega)
            outs[col] = out
            if out.reference is not None:
                r = out.reference
                reference = (r.x, r.y, r.theta, r.v, r.omega)
        commands = new_commands
        vs, omegas = [o.v for o in outs], [o.omega for o in outs]
        bank.command(t, vs, omegas)
        for p in believed:
            est_flat += (p.x, p.y, p.theta)
        for o in outs:
            cmd_flat += (o.v, o.omega)
            flag_flat += (o.saturated, MODE_INDEX[o.mode], o.slot)
        ref_flat += reference

        # Plant: the wheels get the command, scaled by the actuator mismatch, held over the period, and
        # integrated exactly (S-4, `unicycle_step` written out) over the sub-steps.
        moved: list[tuple[float, float, float]] = []
        for (x, y, th), v, omega, (left_gain, right_gain) in zip(truth, vs, omegas, gains, strict=True):
            half = 0.5 * omega * wheel_base
            left, right = (v - half) * left_gain, (v + half) * right_gain
            if wheel_noise > 0.0:
                left += rng.normal(0.0, wheel_noise)
                right += rng.normal(0.0, wheel_noise)
            v_true, omega_true = 0.5 * (left + right), (right - left) / wheel_base
            turn = omega_true * h
            if abs(omega_true) < 1e-9:
                run_h, half_turn = v_true * h, 0.5 * omega_true * h
                for _ in range(substeps):
                    mid = th + half_turn
                    x, y, th = x + run_h * cos(mid), y + run_h * sin(mid), (th + turn + pi) % two_pi - pi
                    fine_flat += (x, y, th)
            else:
                radius = v_true / omega_true
                for _ in range(substeps):
                    th_next = th + turn
                    x = x + radius * (sin(th_next) - sin(th))
                    y = y - radius * (cos(th_next) - cos(th))
                    th = (th_next + pi) % two_pi - pi
                    fine_flat += (x, y, th)
            moved.append((x, y, th))
        truth = moved

    fine = (
        np.array(fine_flat)
        .reshape(ticks, n, substeps, 3)
        .transpose(0, 2, 1, 3)
        .reshape(ticks * substeps, n, 3)
    )
    start = np.array([(p.x, p.y, p.theta) for p in (start_pose[rid] for rid in ids)]).reshape(1, n, 3)
    pose = np.concatenate([start, fine[substeps - 1 :: substeps][:-1]])  # truth at each tick's start
    flags_arr = np.array(flag_flat).reshape(ticks, n, 3)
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
        pose=pose,
        estimate=np.array(est_flat).reshape(ticks, n, 3),
        command=np.array(cmd_flat).reshape(ticks, n, 2),
        saturated=flags_arr[:, :, 0].astype(bool),
        mode=flags_arr[:, :, 1].astype(np.int8),
        slot=flags_arr[:, :, 2].astype(np.int16),
        reference=np.array(ref_flat).reshape(ticks, 5),
        fine_t=(np.arange(ticks * substeps) + 1) * h,
        fine_pose=fine,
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
