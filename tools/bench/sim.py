"""`swarm bench sim`: lockstep-simulator speed for several swarm sizes, on one core.

Each size flies a triangle formation past one obstacle to a goal at 30 Hz with 5 mm / 1 deg pose noise
and the command-driven EKF; every robot runs its own loop (`shared.loop.RobotLoop`), as a peer does.
The baseline in the same run is the same scenario with raw poses (no filter), which isolates the
estimator's share of the cost.
"""

from __future__ import annotations

import time
from typing import Any

from shared.config import Scenario, parse_scenario
from tools.sim import run

TARGETS = {3: 200.0, 100: 10.0}
"""Real-time factor the EKF rows should reach, by swarm size."""


def bench_scenario(robots: int, seconds: float, estimator: str) -> Scenario:
    data: dict[str, Any] = {
        "name": f"bench_{robots}",
        "robots": [{"id": 1, "x": 0.0, "y": 0.0, "theta_deg": 0.0}]
        + [{"id": i} for i in range(2, robots + 1)],
        "formation": {"shape": "triangle", "spacing_m": 0.4, "start_in_formation": True},
        "mission": {"goal": [30.0, 0.0], "cruise_speed_mps": 0.1},
        "obstacles": [{"x": 1.5, "y": 0.6, "radius_m": 0.2, "safety_radius_m": 0.3, "robot_radius_m": 0.1}],
        "control": {"estimator": estimator},
        "sim": {"duration_s": seconds, "noise": {"position_sigma_m": 0.005, "heading_sigma_deg": 1.0}},
    }
    return parse_scenario(data, f"<bench {robots} robots>")


def measure(robots: int, seconds: float, estimator: str) -> tuple[float, float]:
    """(control ticks per wall second, real-time factor), timed on this process's CPU clock."""
    scenario = bench_scenario(robots, seconds, estimator)
    started = time.process_time()
    record = run(scenario)
    elapsed = time.process_time() - started
    return len(record.t) / elapsed, seconds / elapsed


def main(sizes: list[int], seconds: float) -> int:
    print(f"lockstep simulator, 30 Hz control, 3 plant sub-steps, {seconds:g} simulated s per size, one core")
    measure(3, 1.0, "ekf")  # warm-up: the first run pays the imports and the caches
    header = ("robots", "estimator", "ticks/s", "robot-steps/s", "x real time", "us/robot-step")
    print("{:>6} {:>9} {:>9} {:>14} {:>12} {:>14}".format(*header))
    ekf_factor: dict[int, float] = {}
    for n in sizes:
        for estimator in ("ekf", "none"):
            ticks_per_s, factor = measure(n, seconds, estimator)
            per_robot_us = 1e6 / (ticks_per_s * n)
            row = (n, estimator, ticks_per_s, ticks_per_s * n, factor, per_robot_us)
            print("{:6d} {:>9} {:9.0f} {:14.0f} {:12.1f} {:14.1f}".format(*row))
            if estimator == "ekf":
                ekf_factor[n] = factor
    print("targets: >= 200x real time for 3 robots, >= 10x for 100 robots (ekf rows)")
    for n, want in TARGETS.items():
        if n in ekf_factor:
            verdict = "met" if ekf_factor[n] >= want else "MISSED"
            print(f"  target for {n} robots: {want:g}x, measured {ekf_factor[n]:.1f}x: {verdict}")
    return 0
