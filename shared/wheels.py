"""Wheels as they are: duty to rim speed, its inverse, the motor's lag, and the fit that measures them.

A JetBot has no encoders, so a wheel is known only through its curve, measured by the camera
(`swarm calibrate wheels`)::

    speed(duty) = direction * gain * v_max * sign(duty) * max(0, |duty| - dead_band) / (1 - dead_band)

`v_max` is the robot file's `max_wheel_speed_mps`: an ideal wheel (gain 1, no dead band) turns at
`duty * v_max`, and a wheel of gain g reaches `g * v_max` at full duty.  The same curve serves twice:

* a motor backend's *calibration* (`MotorOptions.left` / `.right`): it inverts the curve, so a
  commanded speed gets the duty that gives it, dead band included;
* a virtual robot's *plant* (`Plant`): what the simulator and the virtual world turn a duty into, with
  a first-order motor lag and speed noise.  Calibration is proved against it end to end.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

MAX_DEAD_BAND = 0.9
"""A dead band past this leaves too little of the duty range to drive with."""


@dataclass(frozen=True, slots=True)
class WheelCurve:
    gain: float = 1.0
    dead_band: float = 0.0  # |duty| at or below which the wheel does not turn
    direction: int = 1  # -1: the motor is wired reversed (a positive duty turns it backwards)

    @property
    def ideal(self) -> bool:
        return self.gain == 1.0 and self.dead_band == 0.0 and self.direction == 1

    def speed(self, duty: float, v_max: float) -> float:
        """The rim speed, m/s, that `duty` in [-1, 1] turns the wheel at."""
        excess = abs(duty) - self.dead_band
        if excess <= 0.0:
            return 0.0
        return self.direction * math.copysign(self.gain * v_max * excess / (1.0 - self.dead_band), duty)

    def duty(self, speed: float, v_max: float) -> float:
        """The duty that turns the wheel at `speed` (not clipped): 0 for 0, past the dead band otherwise."""
        if speed == 0.0:
            return 0.0
        magnitude = self.dead_band + (1.0 - self.dead_band) * abs(speed) / (self.gain * v_max)
        return math.copysign(magnitude, speed * self.direction)


IDEAL = WheelCurve()


def duty_for(curve: WheelCurve, speed: float, v_max: float, max_duty: float) -> tuple[float, float]:
    """(duty, the speed it stands for) of one wheel asked for `speed`: the curve's duty, clipped to
    `max_duty`; the speed is the one asked for unless the clip took some of it."""
    duty = curve.duty(speed, v_max)
    if abs(duty) <= max_duty:
        return duty, speed
    duty = math.copysign(max_duty, duty)
    return duty, curve.speed(duty, v_max)


@dataclass(frozen=True, slots=True)
class Plant:
    """A virtual robot's real wheels: what the simulator and the world drive, whatever its peer believes."""

    left: WheelCurve = IDEAL
    right: WheelCurve = IDEAL
    lag_s: float = 0.0  # first-order time constant of the wheel speed
    noise_mps: float = 0.0  # standard deviation of each wheel's speed, per command

    @property
    def ideal(self) -> bool:
        return self.left.ideal and self.right.ideal and self.lag_s == 0.0 and self.noise_mps == 0.0


IDEAL_PLANT = Plant()


def relax(start: float, target: float, dt: float, lag_s: float) -> tuple[float, float]:
    """(mean, end) of a first-order lag's output over dt, from `start` towards a held `target`.  The mean
    is what a zero-order hold over dt should use: it moves the wheel the exact distance."""
    if lag_s <= 0.0 or dt <= 0.0:
        return target, target if dt > 0.0 else start
    decay = math.exp(-dt / lag_s)
    return target + (start - target) * lag_s / dt * (1.0 - decay), target + (start - target) * decay


# ---------------------------------------------------------------------------------------------------
# The calibration fit: camera-measured runs at known duties -> each wheel's curve

MOVING_MPS = 0.01
"""A wheel slower than this, measured, is taken as standing: its duty lies in the dead band."""


class FitError(ValueError):
    """The runs do not determine a wheel's curve; the message says what to change."""


@dataclass(frozen=True, slots=True)
class Run:
    """One segment of the pattern: the duties held, and the body speeds the camera measured."""

    left_duty: float
    right_duty: float
    v: float
    omega: float


@dataclass(frozen=True, slots=True)
class WheelFit:
    curve: WheelCurve
    residual_mps: float  # RMS of measured minus fitted speed over every run
    samples: int


def arc_speeds(
    t: Sequence[float], x: Sequence[float], y: Sequence[float], theta: Sequence[float]
) -> tuple[float, float]:
    """(v, omega) of a robot on one constant-speed arc, from its camera poses, by least squares: omega
    is the slope of the unwrapped heading; with that heading, the position is linear in v,
    (x, y)(t) = (x, y)0 + v * integral of (cos, sin) heading, so v is a straight-line fit too.  Every
    pose counts, and any angle turned (a spin, or a straight run that is a spin: a reversed wheel)."""
    n = len(t)
    if n < 6:
        raise FitError(f"{n} poses in a run; the camera must see the robot through every run")
    unwrapped = [theta[0]]
    for a, b in itertools.pairwise(theta):
        unwrapped.append(unwrapped[-1] + math.remainder(b - a, math.tau))
    mt, mh = sum(t) / n, sum(unwrapped) / n
    omega = _slope(t, unwrapped, mt, mh)
    heading = [mh + omega * (ti - mt) for ti in t]
    if abs(omega) > 1e-6:
        sx = [math.sin(h) / omega for h in heading]
        sy = [-math.cos(h) / omega for h in heading]
    else:  # (the straight limit)
        sx = [(ti - mt) * math.cos(mh) for ti in t]
        sy = [(ti - mt) * math.sin(mh) for ti in t]
    mx, my, msx, msy = sum(x) / n, sum(y) / n, sum(sx) / n, sum(sy) / n
    rows = list(zip(sx, sy, x, y, strict=True))
    num = sum((a - msx) * (xi - mx) + (b - msy) * (yi - my) for a, b, xi, yi in rows)
    den = sum((a - msx) ** 2 + (b - msy) ** 2 for a, b, _, _ in rows)
    return num / den, omega


def _slope(xs: Sequence[float], ys: Sequence[float], mx: float, my: float) -> float:
    return sum((a - mx) * (b - my) for a, b in zip(xs, ys, strict=True)) / sum((a - mx) ** 2 for a in xs)


def fit_wheel(samples: Sequence[tuple[float, float]], v_max: float, which: str) -> WheelFit:
    """The curve through (duty, measured speed) samples of one wheel: its direction from the sign of
    the motion, then a straight line through the moving samples' |speed| against |duty|, whose
    intercept on the duty axis is the dead band."""
    moving = [(d, s) for d, s in samples if abs(s) > MOVING_MPS and d != 0.0]
    if len(moving) < 2:
        raise FitError(
            f"the {which} wheel moved in {len(moving)} of {len(samples)} runs; it needs 2 or more: "
            "raise the pattern's duties, or check the wheel turns (swarm motors test)"
        )
    direction = 1 if sum(d * s for d, s in moving) > 0.0 else -1
    points = [(abs(d), direction * s * math.copysign(1.0, d)) for d, s in moving]
    if len({round(x, 6) for x, _ in points}) < 2:
        raise FitError(f"the {which} wheel moved at a single duty; the fit needs two or more")
    xs, ys = [x for x, _ in points], [y for _, y in points]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    slope = _slope(xs, ys, mx, my)
    if slope <= 0.0:
        raise FitError(f"the {which} wheel turned no faster at higher duties; check the wheel and the camera")
    dead_band = min(MAX_DEAD_BAND, max(0.0, mx - my / slope))
    curve = WheelCurve(slope * (1.0 - dead_band) / v_max, dead_band, direction)
    errors = [curve.speed(d, v_max) - s for d, s in samples]
    return WheelFit(curve, math.sqrt(sum(e * e for e in errors) / len(errors)), len(samples))


def fit_wheels(runs: Sequence[Run], wheel_base_m: float, v_max: float) -> tuple[WheelFit, WheelFit]:
    """Both wheels' curves from the pattern's runs (rim speeds from the measured body speeds, S-2)."""
    left, right = [], []
    for run in runs:
        half = 0.5 * run.omega * wheel_base_m
        left.append((run.left_duty, run.v - half))
        right.append((run.right_duty, run.v + half))
    return fit_wheel(left, v_max, "left"), fit_wheel(right, v_max, "right")
