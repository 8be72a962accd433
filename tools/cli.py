"""`swarm`: the one command line of zenoh-swarm.

    swarm sim SCENARIO [--out DIR] [--seed N]   lockstep run: metrics.json, trajectory.csv, report.png
    swarm demo [--out DIR]                      the paper's swarm obstacle case, with a short summary
    swarm bench sim [--robots 3 10 30 100]      simulator speed and real-time factor
    swarm scenarios                             list the bundled scenarios

Errors in scenario files print one line naming the file, the key and the fix, and exit with code 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from shared.config import ConfigError

log = logging.getLogger("swarm")


def _fmt_mm(value: float | None) -> str:
    return "n/a" if value is None else f"{value * 1000:.1f} mm"


def summary(metrics: dict) -> str:
    """A few lines for a person: goal, formation, clearances."""
    lines = [f"scenario {metrics['scenario']}: {metrics['robots']} robots, {metrics['duration_s']:.1f} s"]
    if metrics["goal_error_m"] is not None:
        reached = "reached" if metrics["reached_goal"] else "NOT reached"
        when = f" at {metrics['time_to_goal_s']:.1f} s" if metrics["time_to_goal_s"] is not None else ""
        lines.append(f"  goal {reached}{when}, error {_fmt_mm(metrics['goal_error_m'])}")
    if metrics["formation_rms_error_m"] is not None:
        lines.append(
            f"  formation RMS {_fmt_mm(metrics['formation_rms_error_m'])}, "
            f"max {_fmt_mm(metrics['formation_max_error_m'])}, "
            f"shape error {_fmt_mm(metrics['formation_shape_error_m'])}"
        )
    if metrics["min_safety_clearance_m"] is not None:
        lines.append(
            f"  clearance to safety circles {_fmt_mm(metrics['min_safety_clearance_m'])}, to obstacle bodies "
            f"{_fmt_mm(metrics['min_body_clearance_m'])}"
        )
    if metrics["min_inter_robot_distance_m"] is not None:
        lines.append(f"  closest robots {_fmt_mm(metrics['min_inter_robot_distance_m'])} apart (centres)")
    lines.append(
        f"  collisions {metrics['collisions']}, wheel saturation {metrics['wheel_saturation_fraction']:.1%}"
    )
    return "\n".join(lines)


def _cmd_sim(args: argparse.Namespace) -> int:
    from tools.run_output import write_run
    from tools.scenarios import load_scenario
    from tools.sim import run

    scenario = load_scenario(args.scenario)
    out = Path(args.out) if args.out else Path("runs") / scenario.name
    started = time.perf_counter()
    record = run(scenario, seed=args.seed)
    elapsed = time.perf_counter() - started
    metrics = write_run(record, out, report=not args.no_report)
    print(summary(metrics))
    print(f"  simulated {metrics['duration_s']:.0f} s in {elapsed:.1f} s; results in {out}/")
    if not args.no_report:
        print(f"  report: {out / 'report.png'}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    args.scenario = "swarm_obstacle"
    args.seed = None
    args.no_report = False
    args.out = args.out or "runs/demo"
    print("zenoh-swarm demo: three robots in a triangle avoid an obstacle (lockstep simulation)")
    return _cmd_sim(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from tools.bench.sim import main as bench_sim

    return bench_sim(args.robots, args.seconds)


def _cmd_scenarios(_: argparse.Namespace) -> int:
    from tools.scenarios import bundled_scenarios, load_scenario

    for name in bundled_scenarios():
        scenario = load_scenario(name)
        print(f"{name:24s} {len(scenario.robots):3d} robots  {scenario.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm", description=__doc__.split("\n\n")[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("sim", help="run a scenario in the lockstep simulator")
    sim.add_argument("scenario", help="a scenario file, or the name of a bundled one (see `swarm scenarios`)")
    sim.add_argument("--out", help="run folder (default runs/NAME)")
    sim.add_argument("--seed", type=int, help="override the scenario's seed")
    sim.add_argument("--no-report", action="store_true", help="skip report.png (faster)")
    sim.set_defaults(func=_cmd_sim)

    demo = sub.add_parser("demo", help="the paper's swarm obstacle case, with a summary")
    demo.add_argument("--out", help="run folder (default runs/demo)")
    demo.set_defaults(func=_cmd_demo)

    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
    bench_sim = bench_sub.add_parser("sim", help="lockstep simulator speed for several swarm sizes")
    bench_sim.add_argument("--robots", type=int, nargs="+", default=[3, 10, 30, 100])
    bench_sim.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per size")
    bench_sim.set_defaults(func=_cmd_bench)

    scenarios = sub.add_parser("scenarios", help="list the bundled scenarios")
    scenarios.set_defaults(func=_cmd_scenarios)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(name)s: %(message)s"
    )
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"swarm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("swarm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
