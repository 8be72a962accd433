"""`swarm bench heading`: how well a formation arrives facing a goal heading, in lockstep.

Each scenario is run once without a heading (the baseline: how far the leader's final heading is from
each asked-for one, had nobody asked) and once per heading in `--headings`, each 30 s longer than the
scenario's duration (the way in is longer).  A run succeeds with the leader within 1 cm and 6 degrees
of the goal pose, every follower within 1 cm of its slot about it and 6 degrees of its heading, over
the last 5 s, and no collision.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from shared.config import Scenario
from shared.geometry import rotate
from shared.metrics import compute_metrics, wrap_array
from shared.record import RunRecord
from tools.sim import Sim

SCENARIOS = (
    "swarm_obstacle",
    "swarm_obstacle_noisy",
    "exp_obstacle",
    "n5_two_obstacles",
    "cluttered_gap",
    "n10_wedge",
)
GOAL_M, HEADING_DEG, SLOT_M = 0.01, 6.0, 0.01
FACING_S = 5.0


@dataclass(frozen=True, slots=True)
class Arrival:
    goal_m: float  # the leader's distance from the goal
    heading_deg: float  # its heading's error
    slot_m: float  # the worst follower's distance from its slot about the leader
    facing_deg: float  # the worst follower's heading error over the last 5 s (it docks facing the heading)
    collisions: int

    @property
    def good(self) -> bool:
        return (
            self.goal_m < GOAL_M
            and self.heading_deg < HEADING_DEG
            and self.slot_m < SLOT_M
            and self.facing_deg < HEADING_DEG
            and not self.collisions
        )


def slot_errors(sim: Sim, record: RunRecord) -> list[float]:
    """Each follower's distance from its slot about the leader's final pose (robot 1's column), m."""
    leader = record.pose[-1, 0]
    out = []
    for k, rid in enumerate(record.robot_ids[1:], start=1):
        rx, ry = rotate(*record.offsets[sim.last[rid].slot], leader[2])
        me = record.pose[-1, k]
        out.append(math.hypot(me[0] - (leader[0] + rx), me[1] - (leader[1] + ry)))
    return out


def arrive(scenario: Scenario, heading: float | None, extra_s: float = 30.0) -> tuple[Arrival, float]:
    """Run `scenario` with goal heading `heading` (rad, or None); the arrival, and the final heading."""
    assert scenario.mission.goal is not None
    flown = replace(
        scenario,
        mission=replace(scenario.mission, goal_heading=heading),
        sim=replace(scenario.sim, duration_s=scenario.sim.duration_s + extra_s),
    )
    sim = Sim(flown)
    record = sim.run()
    metrics, _ = compute_metrics(record)
    leader = record.pose[-1, 0]
    slots = [0.0, *slot_errors(sim, record)]
    gx, gy = scenario.mission.goal
    error = 0.0 if heading is None else abs(math.degrees(math.remainder(leader[2] - heading, 2 * math.pi)))
    tail = record.pose[-round(FACING_S / record.control_period_s) :]
    facing = np.abs(wrap_array(tail[:, 1:, 2] - tail[:, :1, 2]))
    arrival = Arrival(
        math.hypot(leader[0] - gx, leader[1] - gy),
        error,
        max(slots),
        math.degrees(float(facing.max(initial=0.0))),
        int(metrics["collisions"]),
    )
    return arrival, float(leader[2])


def main(argv: list[str]) -> int:
    from runtime.files import load_scenario

    parser = argparse.ArgumentParser(prog="swarm bench heading", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    parser.add_argument("--headings", type=float, nargs="+", default=[45.0 * k for k in range(8)], help="deg")
    parser.add_argument("--extra", type=float, default=30.0, help="s added to each run")
    args = parser.parse_args(argv)
    started, total, good = time.perf_counter(), 0, 0
    for name in args.scenarios:
        scenario = load_scenario(name)
        _, natural = arrive(scenario, None, 0.0)
        baseline = [
            abs(math.degrees(math.remainder(natural - math.radians(h), 2 * math.pi))) for h in args.headings
        ]
        runs = [(h, arrive(scenario, math.radians(h), args.extra)[0]) for h in args.headings]
        wins = [a for _, a in runs if a.good]
        total, good = total + len(runs), good + len(wins)
        print(f"{name}: {len(wins)}/{len(runs)} headings met; unasked, it arrives "
              f"{sum(baseline) / len(baseline):.0f} deg off them on average")  # fmt: skip
        if wins:
            goal, turn = 1000 * max(a.goal_m for a in wins), max(a.heading_deg for a in wins)
            slot, facing = 1000 * max(a.slot_m for a in wins), max(a.facing_deg for a in wins)
            print(f"  worst of those: goal {goal:.1f} mm, heading {turn:.1f} deg, slot {slot:.1f} mm, "
                  f"followers' heading {facing:.1f} deg")  # fmt: skip
        for h, a in runs:
            if not a.good:
                print(f"  {h:g} deg: goal {1000 * a.goal_m:.0f} mm, heading {a.heading_deg:.0f} deg, "
                      f"slot {1000 * a.slot_m:.0f} mm, followers' heading {a.facing_deg:.0f} deg, "
                      f"collisions {a.collisions}")  # fmt: skip
    print(f"{good}/{total} arrivals in {time.perf_counter() - started:.0f} s")
    return 0
