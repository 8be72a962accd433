"""Motor backends of a peer.  Each takes wheel rim speeds in m/s and returns the speeds it applied
(after its own limits and trim), which the peer publishes on ``robot/<id>/wheels``; `stop()` must
always work.

* `virtual`: nothing local to drive; the virtual world moves the robot from the wheels key.
* `none`: a dry run; the peer computes and publishes its state, but nothing moves.
* `i2c`: the JetBot's motor board over I2C (`peers.boards`: a PCA9685 motor HAT or SparkFun's SCMD).
* `guard`: through `swarm motor-guard` (`peers.guard`), a process of its own that owns the board and
  releases the motors when the commands stop: also when this peer is frozen or killed.
* `jetbot`: the JetBot's motor driver through NVIDIA's `jetbot` package, if the robot has it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from peers.boards import BoardError, Bus, find_board, open_bus
from peers.guard import GuardClient, GuardError
from shared.config import MotorOptions

log = logging.getLogger(__name__)

BACKENDS = ("virtual", "none", "i2c", "guard", "jetbot")
GUARD_SOCKET = Path(MotorOptions().guard_socket)

Wheels = tuple[float, float]
"""(left, right) rim speeds, m/s."""


class MotorError(RuntimeError):
    """The motor backend cannot start; the message says what is missing."""


class Motors(Protocol):
    publishes_wheels: bool

    def drive(self, left_mps: float, right_mps: float) -> Wheels: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


class NoMotors:
    publishes_wheels = False

    def drive(self, left_mps: float, right_mps: float) -> Wheels:
        return left_mps, right_mps

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


class VirtualMotors(NoMotors):
    """The virtual world reads the wheels key; there is nothing local to drive."""

    publishes_wheels = True


class DutyMotors:
    """Open-loop duty commands: duty = trim * speed / max_wheel_speed, clipped to max_duty.  What it
    reports applied is the speed that the clipped duty stands for.  Subclasses set the duties."""

    publishes_wheels = True

    def __init__(self, max_wheel_speed_mps: float, options: MotorOptions) -> None:
        self._max_speed = max_wheel_speed_mps
        self._options = options

    def _duty(self, speed: float, trim: float) -> float:
        limit = self._options.max_duty
        return max(-limit, min(limit, trim * speed / self._max_speed))

    def drive(self, left_mps: float, right_mps: float) -> Wheels:
        o = self._options
        left, right = self._set(self._duty(left_mps, o.left_trim), self._duty(right_mps, o.right_trim))
        return left * self._max_speed / o.left_trim, right * self._max_speed / o.right_trim

    def _set(self, left: float, right: float) -> tuple[float, float]:
        """Put the duties on the motors; the duties they got."""
        raise NotImplementedError

    def stop(self) -> None:
        self._set(0.0, 0.0)

    def close(self) -> None:
        self.stop()


class I2CMotors(DutyMotors):
    """The motor board on the robot's I2C bus (`peers.boards.find_board`)."""

    def __init__(self, max_wheel_speed_mps: float, options: MotorOptions, bus: Bus | None = None) -> None:
        super().__init__(max_wheel_speed_mps, options)
        try:
            self.board = find_board(bus or open_bus(options.bus), options.board, options.address)
        except (BoardError, OSError) as exc:
            raise MotorError(f"--motors i2c: {exc}") from None
        log.info("motor board %s at %#04x", self.board.name, self.board.address)

    def _set(self, left: float, right: float) -> tuple[float, float]:
        self.board.set(left, right)
        return left, right

    def close(self) -> None:
        self.board.close()


class GuardMotors(DutyMotors):
    """Duties to `swarm motor-guard`, which applies them and says what it applied (`peers.guard`)."""

    def __init__(self, max_wheel_speed_mps: float, options: MotorOptions) -> None:
        super().__init__(max_wheel_speed_mps, options)
        try:
            self._guard = GuardClient(Path(options.guard_socket))
        except GuardError as exc:
            raise MotorError(f"--motors guard: {exc}") from None

    def _set(self, left: float, right: float) -> tuple[float, float]:
        return self._guard.set(left, right)

    def stop(self) -> None:
        try:
            self._guard.set(0.0, 0.0)
        except GuardError as exc:  # (the guard releases the motors by itself when commands stop)
            log.error("motor guard: %s", exc)

    def close(self) -> None:
        self._guard.close()


class JetbotMotors(DutyMotors):
    """NVIDIA's `jetbot` package's Robot, for robots that have it."""

    def __init__(self, max_wheel_speed_mps: float, options: MotorOptions) -> None:
        super().__init__(max_wheel_speed_mps, options)
        try:
            from jetbot import Robot  # (only on a JetBot)
        except ImportError:
            raise MotorError(
                "--motors jetbot needs the `jetbot` package (NVIDIA-AI-IOT/jetbot) on the robot; "
                "use --motors virtual with `swarm world`, or --motors none for a dry run"
            ) from None
        self._robot: Any = Robot()

    def _set(self, left: float, right: float) -> tuple[float, float]:
        self._robot.set_motors(left, right)
        return left, right

    def stop(self) -> None:
        self._robot.stop()


def make_motors(kind: str, max_wheel_speed_mps: float, options: MotorOptions) -> Motors:
    factories: dict[str, Callable[[], Motors]] = {
        "virtual": VirtualMotors,
        "none": NoMotors,
        "i2c": lambda: I2CMotors(max_wheel_speed_mps, options),
        "guard": lambda: GuardMotors(max_wheel_speed_mps, options),
        "jetbot": lambda: JetbotMotors(max_wheel_speed_mps, options),
    }
    if kind not in factories:
        raise MotorError(f"unknown motor backend {kind!r}; use one of {', '.join(BACKENDS)}")
    return factories[kind]()
