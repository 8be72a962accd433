"""The motor boards JetBots ship with, driven over I2C without NVIDIA's `jetbot` package (docs/CONFIG.md,
``[motors]``):

* the PCA9685-based motor HAT or FeatherWing at 0x60 (NVIDIA's and Waveshare's JetBot, Adafruit's
  Motor HAT wiring): each DC motor is three PWM channels, the speed and the two bridge inputs;
* SparkFun's qwiic motor driver (SCMD) at 0x5D (SparkFun's JetBot kit): one drive register per motor,
  128 for stop, 128 +- 127 for full either way.

A board is found by probing its address (or the one the robot file gives) on the bus, through anything
with smbus2's ``read_byte_data`` / ``write_byte_data``: smbus2 itself on the robot (imported only
there), an in-memory model of the registers in the tests.  Each board takes a signed duty in [-1, 1]
per wheel.

Waveshare's JetBot also carries an INA219 current and voltage monitor at 0x41 on the same bus, across
its three-cell pack (Waveshare's stats display shows that pack from 9.0 V, empty, to 12.6 V, full).
`read_battery_v` reads the chip's bus-voltage register, and only reads: its power-on configuration
measures the bus voltage continuously, calibrated or not.
"""

from __future__ import annotations

import time
from typing import ClassVar, Protocol, runtime_checkable

from shared.config import MOTOR_BOARDS

BOARDS = MOTOR_BOARDS


class BoardError(RuntimeError):
    """No board where one was expected, or one that does not answer as it should."""


class Bus(Protocol):
    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...


@runtime_checkable
class BlockBus(Protocol):
    """A bus that reads several bytes in one transfer (smbus2's ``read_i2c_block_data``): what a 16-bit
    register, the INA219's, needs."""

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...


class I2CBus(Bus, BlockBus, Protocol):
    """An open /dev/i2c-N (smbus2's SMBus)."""

    def close(self) -> None: ...


class Board(Protocol):
    name: str
    address: int

    def set(self, left: float, right: float) -> None: ...

    def release(self) -> None: ...

    def close(self) -> None: ...


class Pca9685:
    """The Adafruit Motor HAT wiring of a PCA9685 (JetBot: motor 1 left, motor 2 right)."""

    name = "pca9685"
    DEFAULT_ADDRESS = 0x60
    MODE1, MODE2, PRESCALE, LED0_ON_L = 0x00, 0x01, 0xFE, 0x06
    SLEEP, ALLCALL, RESTART, AUTO_INCREMENT, OUTDRV = 0x10, 0x01, 0x80, 0x20, 0x04
    MOTORS: ClassVar[dict[int, tuple[int, int, int]]] = {
        1: (8, 9, 10),
        2: (13, 12, 11),
        3: (2, 3, 4),
        4: (7, 6, 5),
    }
    """Each motor's channels: speed, IN2, IN1."""
    OSCILLATOR_HZ = 25e6
    PWM_HZ = 1600.0  # (the Motor HAT's: above hearing, within the bridge's switching rate)

    def __init__(self, bus: Bus, address: int = DEFAULT_ADDRESS, left: int = 1, right: int = 2) -> None:
        self.bus, self.address = bus, address
        self.left, self.right = self.MOTORS[left], self.MOTORS[right]
        self._write(self.MODE2, self.OUTDRV)
        self._write(self.MODE1, self.ALLCALL)
        time.sleep(0.005)  # (the oscillator starts)
        prescale = round(self.OSCILLATOR_HZ / (4096.0 * self.PWM_HZ)) - 1
        mode = self.bus.read_byte_data(address, self.MODE1) & ~self.RESTART
        self._write(self.MODE1, (mode & 0x7F) | self.SLEEP)  # the prescaler is written asleep only
        self._write(self.PRESCALE, prescale)
        self._write(self.MODE1, mode)
        time.sleep(0.005)
        self._write(self.MODE1, mode | self.RESTART | self.AUTO_INCREMENT)
        self.release()

    def _write(self, register: int, value: int) -> None:
        self.bus.write_byte_data(self.address, register, value)

    def _channel(self, channel: int, on: int, off: int) -> None:
        base = self.LED0_ON_L + 4 * channel
        for offset, value in enumerate((on & 0xFF, on >> 8, off & 0xFF, off >> 8)):
            self._write(base + offset, value)

    def _pin(self, channel: int, high: bool) -> None:
        self._channel(channel, 4096, 0) if high else self._channel(channel, 0, 4096)

    def _motor(self, pins: tuple[int, int, int], duty: float) -> None:
        speed, in2, in1 = pins
        level = round(min(abs(duty), 1.0) * 4095)
        if level == 0:  # both inputs low: the bridge lets the motor coast
            self._pin(in1, False)
            self._pin(in2, False)
        else:
            self._pin(in2 if duty > 0 else in1, False)  # (the one going low first: never both high)
            self._pin(in1 if duty > 0 else in2, True)
        self._channel(speed, 0, level)

    def set(self, left: float, right: float) -> None:
        self._motor(self.left, left)
        self._motor(self.right, right)

    def release(self) -> None:
        self.set(0.0, 0.0)

    def close(self) -> None:
        self.release()


class Scmd:
    """SparkFun's serial controlled motor driver (JetBot kit: motor B left, motor A right)."""

    name = "scmd"
    DEFAULT_ADDRESS = 0x5D
    ID, ID_VALUE, STATUS_1, ENUMERATED = 0x01, 0xA9, 0x77, 0x01
    MA_DRIVE, DRIVER_ENABLE = 0x20, 0x70
    STOP = 128

    def __init__(self, bus: Bus, address: int = DEFAULT_ADDRESS, left: int = 1, right: int = 0) -> None:
        self.bus, self.address, self.left, self.right = bus, address, left, right
        bus.read_byte_data(address, self.ID)  # (the first read after power-up may be stale)
        found = bus.read_byte_data(address, self.ID)
        if found != self.ID_VALUE:
            raise BoardError(
                f"the board at {address:#04x} says id {found:#04x}; an SCMD says {self.ID_VALUE:#04x}"
            )
        deadline = time.monotonic() + 1.0
        while not bus.read_byte_data(address, self.STATUS_1) & self.ENUMERATED:
            if time.monotonic() > deadline:
                raise BoardError(f"the SCMD at {address:#04x} did not finish enumerating within 1 s")
            time.sleep(0.01)
        self.release()
        bus.write_byte_data(address, self.DRIVER_ENABLE, 0x01)

    def _motor(self, motor: int, duty: float) -> None:
        value = self.STOP + round(max(-1.0, min(1.0, duty)) * 127)
        self.bus.write_byte_data(self.address, self.MA_DRIVE + motor, value)

    def set(self, left: float, right: float) -> None:
        self._motor(self.left, left)
        self._motor(self.right, right)

    def release(self) -> None:
        self.set(0.0, 0.0)

    def close(self) -> None:
        """Stop, and switch the bridges off: the motors are free until the next peer enables them."""
        self.release()
        self.bus.write_byte_data(self.address, self.DRIVER_ENABLE, 0x00)


def _answers(bus: Bus, address: int, register: int) -> int | None:
    try:
        return bus.read_byte_data(address, register)
    except OSError:  # (nothing at that address: the read is not acknowledged)
        return None


def identify_board(bus: Bus, kind: str = "auto", address: int | None = None) -> tuple[str, int]:
    """(name, address) of the board `find_board` would take, found by reading only: nothing is written,
    so `swarm doctor` may look while a peer or the guard drives the board."""
    board, where = _identify(bus, kind, address)
    return board.name, where


def find_board(bus: Bus, kind: str = "auto", address: int | None = None) -> Board:
    """The board on `bus`: `kind` at `address` (default: its usual one), or with "auto" the first that
    answers at its usual address (or at `address`), the SCMD by its id."""
    board, where = _identify(bus, kind, address)
    return board(bus, where)


def _identify(bus: Bus, kind: str, address: int | None) -> tuple[type[Scmd] | type[Pca9685], int]:
    if kind not in BOARDS:
        raise BoardError(f"unknown motor board {kind!r}; use one of {', '.join(BOARDS)}")
    tried = []
    for board in (Scmd, Pca9685):
        if kind not in ("auto", board.name):
            continue
        where = address if address is not None else board.DEFAULT_ADDRESS
        tried.append(f"{board.name} at {where:#04x}")
        probe = Scmd.ID if board is Scmd else Pca9685.MODE1
        value = _answers(bus, where, probe)
        if value is None or (board is Scmd and kind == "auto" and value != Scmd.ID_VALUE):
            continue
        return board, where
    raise BoardError(
        f"no motor board answered ({', '.join(tried)}); check the wiring, or set [motors] board/address"
    )


INA219_ADDRESS = 0x41
"""Waveshare's JetBot: the INA219 on the battery side (A0 high)."""
INA219_BUS_VOLTAGE = 0x02
INA219_LSB_V = 0.004
INA219_MAX_V = 26.0
"""The chip's rated bus voltage: a reading above it comes from something that is not an INA219."""


def read_battery_v(bus: BlockBus, address: int = INA219_ADDRESS) -> float | None:
    """The battery voltage from an INA219 at `address` (its bus-voltage register: the top 13 bits, 4 mV
    each, the MSB first), or None when nothing answers there or the value cannot be a voltage."""
    try:
        high, low = bus.read_i2c_block_data(address, INA219_BUS_VOLTAGE, 2)
    except (OSError, ValueError):  # (a NACK: no chip there; or a short read)
        return None
    volts = round(((high << 8 | low) >> 3) * INA219_LSB_V, 3)
    return volts if 0.0 <= volts <= INA219_MAX_V else None


def open_bus(number: int) -> I2CBus:
    """The robot's I2C bus `number` (/dev/i2c-N) through smbus2, imported only here (on the robot)."""
    try:
        from smbus2 import SMBus  # (imported only when a bus is opened)
    except ImportError:
        raise BoardError("--motors i2c needs smbus2 on the robot: pip install smbus2") from None
    try:
        bus: I2CBus = SMBus(number)
    except OSError as exc:
        raise BoardError(f"cannot open I2C bus {number} (/dev/i2c-{number}): {exc.strerror}") from None
    return bus
