"""Motor backends of a peer.  Each takes wheel rim speeds in m/s; `stop()` must always work.

* `virtual`: the wheel speeds go out on ``robot/<id>/wheels`` and the virtual world moves the robot.
* `none`: a dry run; the peer computes and publishes its state, but nothing moves.
* `jetbot`: the JetBot's motor driver (the `jetbot` package on the robot), with the speeds also
  published on the wheels key for the record.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Protocol

from shared.config import MotorOptions

log = logging.getLogger(__name__)

BACKENDS = ("virtual", "none", "jetbot")


class MotorError(RuntimeError):
    """The motor backend cannot start; the message says what is missing."""


class Motors(Protocol):
    publishes_wheels: bool

    def drive(self, left_mps: float, right_mps: float) -> None: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


class NoMotors:
    publishes_wheels = False

    def drive(self, left_mps: float, right_mps: float) -> None:
        pass

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


class VirtualMotors(NoMotors):
    """The virtual world reads the wheels key; there is nothing local to drive."""

    publishes_wheels = True


class JetbotMotors:
    """Open-loop duty commands: duty = trim * speed / max_wheel_speed, clipped to max_duty."""

    publishes_wheels = True

    def __init__(self, max_wheel_speed_mps: float, options: MotorOptions) -> None:
        try:
            from jetbot import Robot  # type: ignore[import-not-found]
        except ImportError:
            raise MotorError(
                "--motors jetbot needs the `jetbot` package (NVIDIA-AI-IOT/jetbot) on the robot; "
                "use --motors virtual with `swarm world`, or --motors none for a dry run"
            ) from None
        self._robot = Robot()
        self._scale = 1.0 / max_wheel_speed_mps
        self._options = options

    def _duty(self, speed: float, trim: float) -> float:
        limit = self._options.max_duty
        return max(-limit, min(limit, trim * speed * self._scale))

    def drive(self, left_mps: float, right_mps: float) -> None:
        self._robot.set_motors(
            self._duty(left_mps, self._options.left_trim), self._duty(right_mps, self._options.right_trim)
        )

    def stop(self) -> None:
        self._robot.stop()

    def close(self) -> None:
        self.stop()


def make_motors(kind: str, max_wheel_speed_mps: float, options: MotorOptions) -> Motors:
    factories: dict[str, Callable[[], Motors]] = {
        "virtual": VirtualMotors,
        "none": NoMotors,
        "jetbot": lambda: JetbotMotors(max_wheel_speed_mps, options),
    }
    if kind not in factories:
        raise MotorError(f"unknown motor backend {kind!r}; use one of {', '.join(BACKENDS)}")
    return factories[kind]()
