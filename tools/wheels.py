"""`swarm calibrate wheels` and `swarm motors test`: a robot's wheels measured by the overhead camera.

The calibration drives a short pattern at raw duties (no calibration applied): at each duty a spin on
the spot and a straight run, forwards or backwards, whichever way the square has more room, each held
long enough for the motor lag to settle and then measured from the camera's poses (`shared.wheels.
arc_speeds`).  The body speeds give each wheel's rim speed (S-2), and `shared.wheels.fit_wheels` fits
each wheel's gain, dead band and direction.  The robot stays inside the given square: a straight run is
as long as the room ahead allows, and a pose outside the square stops the motors and the calibration.

The pattern runs on a `Rig`: `LiveRig` is a real robot (or the virtual world's) under the camera over
Zenoh, driven by the peer's motor backends; `SimRig` is the same plant the simulator drives, in virtual
time, so tests and `swarm bench plant` run the identical procedure in milliseconds.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from peers.motors import BACKENDS, make_motors
from runtime.args import seconds, swarm_name
from runtime.files import load_robot_config
from runtime.health import Rejections
from runtime.net import add_net_args, net_options
from runtime.program import Program
from shared.config import MotorOptions, RobotConfig
from shared.geometry import unicycle_step, wheels_to_body, wrap
from shared.protocol import Keys, WheelsMsg
from shared.wheels import MOVING_MPS, Plant, Run, WheelFit, arc_speeds, fit_wheels, relax

log = logging.getLogger(__name__)

DUTIES = (0.15, 0.3, 0.5, 0.8)
REFINE_STEPS = (0.04, 0.1)  # then duties this far past each dead band the ramp found
SETTLE_S = 0.5  # after a duty change, before the measurement: 5 time constants of a 0.1 s motor lag
STRAIGHT_S = 2.5  # the longest straight run
SPIN_S = 2.0
MIN_WINDOW_S = 0.6  # the shortest measured window a run may have
REST_S = 0.4  # zero duty between runs
SPEED_MARGIN = 1.6  # a wheel may be this much faster than max_wheel_speed_mps: room is planned for it
STALE_POSE_S = 0.5
PROBE_DUTIES = (0.5, 0.8)  # the direction probe, and its retry for a wheel with a wide dead band
PROBE_S = 1.2


class CalibrationError(RuntimeError):
    """The calibration cannot go on; the motors are stopped and the message says why."""


Sample = tuple[float, float, float, float]
"""A camera pose: (t, x, y, theta)."""


class Rig(Protocol):
    def hold(self, left: float, right: float, seconds: float) -> list[Sample]:
        """Hold the duties for `seconds`; the poses captured from SETTLE_S on."""
        ...

    def pose(self) -> Sample: ...

    def stop(self) -> None: ...


@dataclass(frozen=True, slots=True)
class Square:
    cx: float
    cy: float
    side_m: float

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        half = 0.5 * self.side_m + margin
        return abs(x - self.cx) <= half and abs(y - self.cy) <= half

    def room(self, x: float, y: float, heading: float) -> float:
        """How far a robot at (x, y) can go along `heading` before it leaves the square, m."""
        half, best = 0.5 * self.side_m, math.inf
        for p, c, d in ((x, self.cx, math.cos(heading)), (y, self.cy, math.sin(heading))):
            if abs(d) > 1e-9:
                wall = c + math.copysign(half, d)
                best = min(best, (wall - p) / d)
        return max(0.0, best)


@dataclass(slots=True)
class Result:
    left: WheelFit
    right: WheelFit
    runs: list[Run] = field(default_factory=list)

    @property
    def residual_mps(self) -> float:
        return max(self.left.residual_mps, self.right.residual_mps)

    def motor_options(self, base: MotorOptions) -> MotorOptions:
        return replace(base, left=self.left.curve, right=self.right.curve, fit_residual_mps=self.residual_mps)


def _measured(samples: list[Sample], left: float, right: float) -> Run:
    t, x, y, th = (list(column) for column in zip(*samples, strict=True)) if samples else ([], [], [], [])
    v, omega = arc_speeds(t, x, y, th)
    return Run(left, right, v, omega)


def run_pattern(
    rig: Rig,
    square: Square,
    config: RobotConfig,
    duties: Sequence[float] = DUTIES,
    progress: Callable[[str], None] = lambda _: None,
) -> Result:
    """Drive the pattern on `rig` and fit both wheels; the motors are stopped however it ends.

    A probe first finds which way each wheel turns (a reversed motor makes a spin a straight run), so
    that every later spin spins and every straight run goes where the square has room."""
    robot = config.agent.robot
    runs: list[Run] = []
    try:
        left_dir, right_dir = _probe(rig, runs, robot.wheel_base_m)
        plan = list(duties)
        while plan:
            duty = plan.pop(0)
            for spin in (1.0, -1.0):
                left, right = spin * left_dir * duty, -spin * right_dir * duty
                runs.append(_measured(rig.hold(left, right, SPIN_S), left, right))
                rig.hold(0.0, 0.0, REST_S)
            _, x, y, heading = rig.pose()
            forward, backward = square.room(x, y, heading), square.room(x, y, heading + math.pi)
            sign, room = (1.0, forward) if forward >= backward else (-1.0, backward)
            speed = SPEED_MARGIN * duty * robot.max_wheel_speed_mps
            seconds = min(STRAIGHT_S, SETTLE_S + max(0.0, room - robot.body_radius_m) / speed)
            if seconds >= SETTLE_S + MIN_WINDOW_S:
                left, right = sign * left_dir * duty, sign * right_dir * duty
                runs.append(_measured(rig.hold(left, right, seconds), left, right))
                rig.hold(0.0, 0.0, REST_S)
            progress(f"duty {duty:.2f}: {len(runs)} runs")
            if not plan and duties and duty == duties[-1]:
                # The dead band is the line's intercept: runs just past it pin it down best.
                plan = _refinement(fit_wheels(runs, robot.wheel_base_m, robot.max_wheel_speed_mps))
        left_fit, right_fit = fit_wheels(runs, robot.wheel_base_m, robot.max_wheel_speed_mps)
    finally:
        rig.stop()
    return Result(left_fit, right_fit, runs)


def _refinement(fits: tuple[WheelFit, WheelFit]) -> list[float]:
    """Duties just past each wheel's dead band (one set when the two are close)."""
    duties: list[float] = []
    for edge in sorted(fit.curve.dead_band for fit in fits):
        for step in REFINE_STEPS:
            if edge + step <= 1.0 and all(abs(edge + step - d) > 0.03 for d in duties):
                duties.append(edge + step)
    return duties


def _probe(rig: Rig, runs: list[Run], wheel_base_m: float) -> tuple[float, float]:
    """Each wheel's direction (1: a positive duty turns it forwards), from a short spin command."""
    for duty in PROBE_DUTIES:
        run = _measured(rig.hold(duty, -duty, PROBE_S), duty, -duty)
        rig.hold(0.0, 0.0, REST_S)
        runs.append(run)
        half = 0.5 * run.omega * wheel_base_m
        left, right = run.v - half, -(run.v + half)  # (each as its duty's sign would have it)
        if abs(left) > MOVING_MPS and abs(right) > MOVING_MPS:
            return math.copysign(1.0, left), math.copysign(1.0, right)
    raise CalibrationError(
        f"a wheel did not turn at duty {PROBE_DUTIES[-1]:g}: check its wiring and battery (swarm motors test)"
    )


# ---------------------------------------------------------------------------------------------------
# Rigs


class SimRig:
    """A virtual robot with `plant` under a camera with Gaussian noise, in virtual time: the plant the
    simulator drives (`shared.wheels`), at the camera's rate."""

    def __init__(
        self,
        plant: Plant,
        config: RobotConfig,
        *,
        seed: int = 0,
        position_sigma_m: float = 0.002,
        heading_sigma_rad: float = 0.01,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.plant, self.rng = plant, np.random.default_rng(seed)
        self.vmax = config.agent.robot.max_wheel_speed_mps
        self.base = config.agent.robot.wheel_base_m
        self.dt = config.timing.period_s
        self.sigma = (position_sigma_m, heading_sigma_rad)
        self.truth, self.t = start, 0.0
        self.turning = (0.0, 0.0)

    def hold(self, left: float, right: float, seconds: float) -> list[Sample]:
        p = self.plant
        out = []
        begin = self.t
        for _ in range(round(seconds / self.dt)):
            targets = [p.left.speed(left, self.vmax), p.right.speed(right, self.vmax)]
            if p.noise_mps > 0.0 and (left or right):
                targets = [s + self.rng.normal(0.0, p.noise_mps) for s in targets]
            (lm, le), (rm, re_) = (
                relax(a, b, self.dt, p.lag_s) for a, b in zip(self.turning, targets, strict=True)
            )
            self.turning = (le, re_)
            self.truth = unicycle_step(*self.truth, *wheels_to_body(lm, rm, self.base), self.dt)
            self.t += self.dt
            if self.t - begin >= SETTLE_S - 1e-9:
                out.append(self.pose())
        return out

    def pose(self) -> Sample:
        (sp, sh), (x, y, th) = self.sigma, self.truth
        a, b, c = self.rng.normal(0.0, 1.0, 3)
        return self.t, x + a * sp, y + b * sp, wrap(th + c * sh)

    def stop(self) -> None:
        self.turning = (0.0, 0.0)


class LiveRig:
    """A robot under the overhead camera over Zenoh, driven by a motor backend of `peers.motors` with no
    calibration applied.  Duties are re-sent at 20 Hz (a guard's and the world's timeouts hold the
    motors only while commands come); a pose older than STALE_POSE_S, or outside the square, stops it."""

    def __init__(self, session: Any, swarm: str, rid: int, kind: str, config: RobotConfig) -> None:
        self.rid = rid
        self.square: Square | None = None  # where the robot must stay (None: unwatched, no camera)
        self.margin = config.agent.robot.body_radius_m
        vmax = config.agent.robot.max_wheel_speed_mps
        raw = replace(config.motors, left=MotorOptions().left, right=MotorOptions().right, max_duty=1.0)
        self.motors = make_motors(kind, vmax, raw)
        self.vmax = vmax
        keys = Keys(swarm)
        self._lock = threading.Lock()
        self._poses: list[tuple[float, Sample]] = []  # (local receive time, pose)
        self._rejections = Rejections(log)
        self._wheels = session.declare_publisher(keys.wheels(rid)) if self.motors.publishes_wheels else None
        self._sub = session.declare_subscriber(keys.pose(rid), self._on_pose)

    def _on_pose(self, sample: Any) -> None:
        msg = self._rejections.decode(sample, "pose", self.rid)
        if msg is not None:
            with self._lock:
                self._poses.append((time.monotonic(), (msg.t, msg.x, msg.y, msg.theta)))

    def wait_for_pose(self, timeout_s: float) -> Sample:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._poses:
                    return self._poses[-1][1]
            time.sleep(0.05)
        raise CalibrationError(
            f"the camera has not seen robot {self.rid} in {timeout_s:g} s: is `swarm camera` (or `swarm "
            "world`) running on this swarm, and the robot's tag in view?"
        )

    def _send(self, left: float, right: float) -> None:
        self.motors.set_duty(left, right)
        if self._wheels is not None:
            msg = WheelsMsg(self.rid, time.time(), left * self.vmax, right * self.vmax, "", (left, right))
            self._wheels.put(msg.encode())

    def hold(self, left: float, right: float, seconds: float) -> list[Sample]:
        start = time.monotonic()
        end = start + seconds
        while (now := time.monotonic()) < end:
            self._send(left, right)
            self._check(now)
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))
        with self._lock:
            return [p for rx, p in self._poses if start + SETTLE_S <= rx <= end]

    def _check(self, now: float) -> None:
        if self.square is None:
            return
        with self._lock:
            last = self._poses[-1] if self._poses else None
        if last is None or now - last[0] > STALE_POSE_S:
            raise CalibrationError(
                f"robot {self.rid}: no pose for {STALE_POSE_S:g} s; the motors are stopped"
            )
        _, x, y, _ = last[1]
        if not self.square.contains(x, y, self.margin):
            raise CalibrationError(
                f"robot {self.rid} left the {self.square.side_m:g} m square at ({x:.2f}, {y:.2f}); "
                "the motors are stopped: give a bigger --square, or start the robot at its centre"
            )

    def pose(self) -> Sample:
        with self._lock:
            if not self._poses:
                raise CalibrationError(f"robot {self.rid}: no pose yet")
            return self._poses[-1][1]

    def stop(self) -> None:
        self._send(0.0, 0.0)

    def close(self) -> None:
        self._sub.undeclare()
        self.stop()
        self.motors.close()


# ---------------------------------------------------------------------------------------------------
# The robot file

_HEADER = re.compile(r"^\s*\[([^\]]+)\]\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_]+)\s*=")


def write_motor_keys(path: Path, values: dict[str, float | int]) -> None:
    """Set keys of the robot file's [motors] table, keeping every other line and comment: a key already
    there is rewritten in place, the others are added at the table's end (the table at the file's)."""
    lines = path.read_text(encoding="utf-8").splitlines() if path.exists() else []
    start = next(
        (i for i, line in enumerate(lines) if (m := _HEADER.match(line)) and m[1].strip() == "motors"), None
    )
    if start is None:
        lines += ["", "[motors]  # measured by `swarm calibrate wheels`"] if lines else ["[motors]"]
        start = len(lines) - 1
    end = next((i for i in range(start + 1, len(lines)) if _HEADER.match(lines[i])), len(lines))
    todo = dict(values)
    for i in range(start + 1, end):
        m = _KEY.match(lines[i])
        if m and m[1] in todo:
            comment = lines[i].split("#", 1)[1] if "#" in lines[i] else ""
            lines[i] = f"{m[1]} = {_toml(todo.pop(m[1]))}" + (f"  #{comment}" if comment else "")
    while end > start + 1 and not lines[end - 1].strip():
        end -= 1  # (new keys go before the blank lines that end the table)
    lines[end:end] = [f"{key} = {_toml(value)}" for key, value in todo.items()]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _toml(value: float | int) -> str:
    return str(value) if isinstance(value, int) else repr(float(value))


def motor_keys(result: Result) -> dict[str, float | int]:
    out: dict[str, float | int] = {}
    for side, fit in (("left", result.left), ("right", result.right)):
        out[f"{side}_gain"] = round(fit.curve.gain, 4)
        out[f"{side}_dead_band"] = round(fit.curve.dead_band, 4)
        out[f"{side}_direction"] = fit.curve.direction
    out["fit_residual_mps"] = round(result.residual_mps, 5)
    return out


# ---------------------------------------------------------------------------------------------------
# The commands


def add_wheel_commands(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    calibrate: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    """`swarm calibrate wheels` and `swarm motors test`."""

    def common(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--id", type=_robot_id, required=True, help="the robot's id")
        parser.add_argument("--swarm", type=swarm_name, default="demo", help="swarm name")
        parser.add_argument(
            "--robot-config", type=Path, required=True, help="the robot file ([robot], [motors])"
        )
        parser.add_argument(
            "--motors", choices=[b for b in BACKENDS if b != "none"], default="guard", help="motor backend"
        )
        parser.add_argument("--guard-socket", type=Path, help="--motors guard: the guard's socket")
        add_net_args(parser)

    wheels = calibrate.add_parser(
        "wheels", help="each wheel's gain, dead band and direction, driven under the overhead camera"
    )
    common(wheels)
    wheels.add_argument(
        "--square", type=_side, default=1.0, help="side of the floor square to stay in, m (default 1.0)"
    )
    wheels.add_argument(
        "--centre", type=_point, help="X,Y: the square's centre (default: where the robot stands)"
    )
    wheels.add_argument(
        "--duties", type=_duty, nargs="+", default=list(DUTIES), help=f"the ramp (default {DUTIES})"
    )
    wheels.add_argument("--dry-run", action="store_true", help="print the fit, do not write the robot file")
    wheels.set_defaults(func=cmd_calibrate_wheels, fast_exit=True)

    motors = sub.add_parser("motors", help="motor checks on a robot")
    steps = motors.add_subparsers(dest="motors_step", required=True)
    test = steps.add_parser("test", help="spin each wheel forwards in turn, to confirm its direction")
    common(test)
    test.add_argument("--duty", type=_duty, default=0.4, help="the duty each wheel gets (default 0.4)")
    test.set_defaults(func=cmd_motors_test, fast_exit=True)


def _robot_id(text: str) -> int:
    value = int(text) if text.isdigit() else 0
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a robot id (1..65535)")
    return value


def _side(text: str) -> float:

    value = seconds(text)
    if not 0.3 <= value <= 20.0:
        raise argparse.ArgumentTypeError(f"{text} m: give a square of 0.3 to 20 m")
    return value


def _duty(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a duty in (0, 1]")
    return value


def _point(text: str) -> tuple[float, float]:
    try:
        x, y = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not X,Y") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite point")
    return x, y


def _rig(args: argparse.Namespace, program: Any, config: RobotConfig) -> LiveRig:
    if args.guard_socket is not None:
        config = replace(config, motors=replace(config.motors, guard_socket=str(args.guard_socket)))
    rig = LiveRig(program.session, args.swarm, args.id, args.motors, config)
    program.defer(rig.close)
    return rig


def cmd_calibrate_wheels(args: argparse.Namespace) -> int:

    config = load_robot_config(args.robot_config)
    with Program(net_options(args)) as program:
        rig = _rig(args, program, config)
        _, x, y, _ = rig.wait_for_pose(5.0)
        rig.square = Square(*(args.centre or (x, y)), args.square)
        if not rig.square.contains(x, y):
            raise CalibrationError(f"robot {args.id} stands outside the {args.square:g} m square; move it in")
        print(
            f"robot {args.id}: driving the calibration pattern in a {args.square:g} m square ...", flush=True
        )
        result = run_pattern(
            rig, rig.square, config, args.duties, lambda line: print(f"  {line}", flush=True)
        )
    for side, fit in (("left", result.left), ("right", result.right)):
        c = fit.curve
        print(
            f"{side:>5} wheel: gain {c.gain:.3f}, dead band {c.dead_band:.3f}, direction {c.direction:+d}, "
            f"residual {1000 * fit.residual_mps:.1f} mm/s over {fit.samples} runs"
        )
    if args.dry_run:
        return 0
    write_motor_keys(args.robot_config, motor_keys(result))
    print(f"written to [motors] of {args.robot_config}; the peer applies it at its next start")
    return 0


def cmd_motors_test(args: argparse.Namespace) -> int:
    """Each wheel forwards alone for a second: the robot should turn clockwise for the left wheel and
    counter-clockwise for the right.  The camera, if it sees the robot, says which way it did turn."""

    config = load_robot_config(args.robot_config)
    with Program(net_options(args)) as program:
        rig = _rig(args, program, config)
        try:
            _, x, y, _ = rig.wait_for_pose(3.0)
            rig.square = Square(x, y, 2.0)
        except CalibrationError as exc:
            print(f"note: {exc}\nwatch the wheels yourself")
            rig.square = None
        for side, duties, expected in (("left", (args.duty, 0.0), -1.0), ("right", (0.0, args.duty), 1.0)):
            print(f"{side} wheel forwards at duty {args.duty:g} for 1 s: it should push the robot forwards")
            samples = rig.hold(*duties, 1.0)
            rig.hold(0.0, 0.0, REST_S)
            if rig.square is not None:
                _report_turn(side, samples, expected)
    return 0


def _report_turn(side: str, samples: list[Sample], expected: float) -> None:
    if len(samples) < 6:
        print(f"  the camera lost the robot; watch the {side} wheel yourself")
        return
    _, omega = arc_speeds(*(list(c) for c in zip(*samples, strict=True)))
    if abs(omega) < 0.05:
        print(f"  the robot did not turn: the {side} wheel did not move (wiring, battery, dead band?)")
    elif omega * expected > 0:
        print(
            f"  ok: the robot turned {'counter-' if omega > 0 else ''}clockwise, "
            f"as a forward {side} wheel turns it"
        )
    else:
        print(
            f"  the {side} wheel turns backwards: set {side}_direction = -1 in [motors], or run "
            "`swarm calibrate wheels`"
        )
