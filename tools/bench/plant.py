"""`swarm bench plant`: wheel calibration against a faithful plant, end to end, in lockstep.

1. Recovery: `swarm calibrate wheels`' pattern and fit (`tools.wheels.run_pattern`) on virtual robots
   with random mismatch (gains 0.7-1.3, dead bands 0.05-0.25, either motor reversed, a 0-0.12 s motor
   lag, 5 mm/s speed noise, a camera with 2 mm and 0.6 degree noise): the worst relative error of the
   fitted gains and dead bands.
2. Formation: scenarios run with (a) ideal wheels, (b) ideal curves with the mismatched plants' lag and
   noise (the baseline: what calibration can reach, since it measures curves, not lag), (c) the
   mismatched plants, uncalibrated, (d) the same plants with each robot's calibration from step 1's
   procedure.  It prints each formation RMS error and (d) / (b).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from shared.config import MotorOptions, RobotWheels, Scenario, robot_config_of
from shared.metrics import compute_metrics
from shared.wheels import Plant, WheelCurve
from tools.wheels import SimRig, Square, run_pattern

SCENARIOS = ("exp_triangle", "swarm_triangle_track", "swarm_obstacle_noisy")
WIDTHS = (7, 13, 13, 11, 6)


def random_plant(rng: np.random.Generator, reversed_ok: bool = True, lag_s: float | None = None) -> Plant:
    def curve() -> WheelCurve:
        direction = int(rng.choice([1, -1])) if reversed_ok else 1
        return WheelCurve(float(rng.uniform(0.7, 1.3)), float(rng.uniform(0.05, 0.25)), direction)

    lag = float(rng.uniform(0.0, 0.12)) if lag_s is None else lag_s
    return Plant(curve(), curve(), lag, 0.005)


def calibrated(plant: Plant, scenario: Scenario, seed: int) -> MotorOptions:
    """The motor options `swarm calibrate wheels` would write for a robot with `plant`."""
    config = robot_config_of(scenario)
    rig = SimRig(plant, config, seed=seed, heading_sigma_rad=0.01)
    return run_pattern(rig, Square(0.0, 0.0, 1.0), config).motor_options(MotorOptions())


def recovery_errors(plant: Plant, options: MotorOptions) -> list[float]:
    """|fitted / true - 1| of both wheels' gains and dead bands, and 1.0 for a wrong direction."""
    out = []
    for fit, true in ((options.left, plant.left), (options.right, plant.right)):
        out += [abs(fit.gain / true.gain - 1.0), abs(fit.dead_band / true.dead_band - 1.0)]
        out.append(0.0 if fit.direction == true.direction else 1.0)
    return out


def formation_rms(scenario: Scenario, wheels: dict[int, RobotWheels]) -> float:
    from tools.sim import run

    metrics, _ = compute_metrics(run(replace(scenario, wheels=tuple(sorted(wheels.items())))))
    return float(metrics["formation_rms_error_m"])


def formation_cases(scenario: Scenario, seed: int, lag_s: float = 0.08) -> dict[str, float]:
    """The four formation RMS errors of the module docstring, for one scenario."""
    rng = np.random.default_rng(seed)
    plants = {rid: random_plant(rng, reversed_ok=False, lag_s=lag_s) for rid in scenario.robot_ids}
    ideal_curves = {
        rid: RobotWheels(Plant(lag_s=p.lag_s, noise_mps=p.noise_mps)) for rid, p in plants.items()
    }
    return {
        "ideal": formation_rms(scenario, {}),
        "ideal curves": formation_rms(scenario, ideal_curves),
        "uncalibrated": formation_rms(scenario, {rid: RobotWheels(p) for rid, p in plants.items()}),
        "calibrated": formation_rms(
            scenario,
            {rid: RobotWheels(p, calibrated(p, scenario, seed + rid)) for rid, p in plants.items()},
        ),
    }


def main(argv: list[str]) -> int:
    from runtime.files import load_scenario

    parser = argparse.ArgumentParser(prog="swarm bench plant", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=20, help="random plants to calibrate (default 20)")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)

    scenario = load_scenario(SCENARIOS[0])
    rng = np.random.default_rng(args.seed)
    started, worst = time.perf_counter(), []
    for k in range(args.robots):
        plant = random_plant(rng)
        worst.append(max(recovery_errors(plant, calibrated(plant, scenario, k))))
    print(f"calibration on {args.robots} random plants ({time.perf_counter() - started:.1f} s):")
    print(
        f"  worst gain or dead-band error {100 * max(worst):.2f} %, "
        f"median {100 * float(np.median(worst)):.2f} %"
    )
    print("formation RMS error, mm (lag 0.08 s, speed noise 5 mm/s):")
    heads = ("ideal", "ideal curves", "uncalibrated", "calibrated", "ratio")
    print(f"  {'scenario':<22} " + " ".join(f"{h:>{w}}" for h, w in zip(heads, WIDTHS, strict=True)))
    for name in args.scenarios:
        cases = formation_cases(load_scenario(name), args.seed)
        ratio = cases["calibrated"] / cases["ideal curves"]
        row = " ".join(f"{1000 * cases[k]:>{w}.2f}" for k, w in zip(cases, WIDTHS, strict=False))
        print(f"  {name:<22} {row} {ratio:>6.2f}")
    return 0
