"""The I2C motor boards (issue 14, item 1) against in-memory models of their registers: a PCA9685 as
wired on the Adafruit Motor HAT (NVIDIA's and Waveshare's JetBot) and SparkFun's SCMD.  The models
read the registers the way the chips do, so each test asserts what the wheels would do."""

from __future__ import annotations

import pytest

from peers.boards import BoardError, Pca9685, Scmd, find_board
from peers.motors import I2CMotors, MotorError
from shared.config import MotorOptions, parse_robot_config

MAX_SPEED = 0.3


class FakeBus:
    """Devices at addresses, each 256 registers; reading an empty address fails as a NACK does."""

    def __init__(self, **devices: dict[int, int]) -> None:
        self.devices = {int(address, 16): dict(registers) for address, registers in devices.items()}
        self.writes: list[tuple[int, int, int]] = []

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        if i2c_addr not in self.devices:
            raise OSError(121, "Remote I/O error")
        return self.devices[i2c_addr].get(register, 0)

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        if i2c_addr not in self.devices:
            raise OSError(121, "Remote I/O error")
        assert 0 <= value <= 255, f"a byte out of range: {value} to {register:#04x}"
        self.devices[i2c_addr][register] = value
        self.writes.append((i2c_addr, register, value))


def pca_channel(bus: FakeBus, address: int, channel: int) -> float:
    """A PCA9685 channel's duty as the chip makes it: the full-on and full-off bits, else OFF/4096."""
    regs = bus.devices[address]
    base = Pca9685.LED0_ON_L + 4 * channel
    on = regs.get(base, 0) | regs.get(base + 1, 0) << 8
    off = regs.get(base + 2, 0) | regs.get(base + 3, 0) << 8
    if off & 0x1000:
        return 0.0
    if on & 0x1000:
        return 1.0
    return (off - on) / 4096.0


def pca_motor(bus: FakeBus, address: int, motor: int) -> float:
    """The signed drive the Motor HAT's bridge gives `motor`: speed PWM, direction from IN1/IN2."""
    speed, in2, in1 = Pca9685.MOTORS[motor]
    a, b = pca_channel(bus, address, in1), pca_channel(bus, address, in2)
    assert not (a and b), "both bridge inputs high: a brake, never commanded"
    return pca_channel(bus, address, speed) * (1.0 if a else -1.0 if b else 0.0)


def scmd_motor(bus: FakeBus, address: int, motor: int) -> float:
    return (bus.devices[address][Scmd.MA_DRIVE + motor] - 128) / 127.0


def scmd_bus() -> FakeBus:
    return FakeBus(**{"0x5d": {Scmd.ID: Scmd.ID_VALUE, Scmd.STATUS_1: Scmd.ENUMERATED}})


def test_a_pca9685_is_found_at_0x60_set_up_at_1600_hz_and_drives_both_ways() -> None:
    bus = FakeBus(**{"0x60": {}})
    board = find_board(bus)
    assert isinstance(board, Pca9685) and board.address == 0x60
    regs = bus.devices[0x60]
    assert regs[Pca9685.PRESCALE] == 3  # round(25 MHz / (4096 * 1600 Hz)) - 1
    assert regs[Pca9685.MODE1] & Pca9685.RESTART and not regs[Pca9685.MODE1] & Pca9685.SLEEP
    assert pca_motor(bus, 0x60, 1) == pca_motor(bus, 0x60, 2) == 0.0  # released at start
    board.set(0.5, -0.25)
    assert pca_motor(bus, 0x60, 1) == pytest.approx(0.5, abs=1e-3)  # left: motor 1
    assert pca_motor(bus, 0x60, 2) == pytest.approx(-0.25, abs=1e-3)  # right: motor 2
    board.set(3.0, -3.0)  # (clamped to full)
    assert pca_motor(bus, 0x60, 1) == pytest.approx(4095 / 4096) and pca_motor(bus, 0x60, 2) < -0.99
    board.release()
    assert pca_motor(bus, 0x60, 1) == pca_motor(bus, 0x60, 2) == 0.0


def test_an_scmd_is_found_by_its_id_enabled_and_drives_both_ways() -> None:
    bus = scmd_bus()
    board = find_board(bus)
    assert isinstance(board, Scmd) and board.address == 0x5D
    assert bus.devices[0x5D][Scmd.DRIVER_ENABLE] == 0x01
    board.set(1.0, -0.5)
    assert scmd_motor(bus, 0x5D, 1) == 1.0  # left: motor B
    assert scmd_motor(bus, 0x5D, 0) == pytest.approx(-0.5, abs=0.01)
    board.release()
    assert bus.devices[0x5D][Scmd.MA_DRIVE] == bus.devices[0x5D][Scmd.MA_DRIVE + 1] == 128


def test_an_address_override_and_the_errors_that_name_what_was_tried() -> None:
    bus = FakeBus(**{"0x61": {}})
    assert find_board(bus, "pca9685", 0x61).address == 0x61
    with pytest.raises(BoardError, match=r"no motor board answered \(scmd at 0x5d, pca9685 at 0x60\)"):
        find_board(FakeBus())
    wrong = FakeBus(**{"0x5d": {Scmd.ID: 0x42}})
    with pytest.raises(BoardError, match="says id 0x42; an SCMD says 0xa9"):
        find_board(wrong, "scmd")
    with pytest.raises(BoardError, match="no motor board answered"):
        find_board(wrong)  # (auto: a device at 0x5d that is no SCMD is not taken for one)


def test_the_backend_maps_speeds_to_duties_with_trim_and_limit_and_reports_what_it_applied() -> None:
    bus = scmd_bus()
    options = MotorOptions(left_trim=1.2, right_trim=1.0, max_duty=0.8, board="scmd")
    motors = I2CMotors(MAX_SPEED, options, bus)
    applied = motors.drive(0.15, -0.3)
    assert scmd_motor(bus, 0x5D, 1) == pytest.approx(0.6, abs=0.01)  # 1.2 * 0.15 / 0.3
    assert scmd_motor(bus, 0x5D, 0) == pytest.approx(-0.8, abs=0.01)  # clipped to max_duty
    assert applied == pytest.approx((0.15, -0.24))  # the right wheel's speed at the clipped duty
    motors.close()
    assert scmd_motor(bus, 0x5D, 0) == scmd_motor(bus, 0x5D, 1) == 0.0
    assert bus.devices[0x5D][Scmd.DRIVER_ENABLE] == 0x00  # and the bridges off
    with pytest.raises(MotorError, match=r"^--motors i2c: no motor board answered"):
        I2CMotors(MAX_SPEED, MotorOptions(), FakeBus())


def test_the_robot_file_names_the_board_bus_and_address() -> None:
    config = parse_robot_config({"motors": {"board": "pca9685", "bus": 0, "address": 0x61}}, "robot.toml")
    assert (config.motors.board, config.motors.bus, config.motors.address) == ("pca9685", 0, 0x61)
    assert parse_robot_config({}, "robot.toml").motors.address is None
    from shared.config import ConfigError

    with pytest.raises(ConfigError, match=r"robot.toml: motors.address"):
        parse_robot_config({"motors": {"address": 0x80}}, "robot.toml")
    with pytest.raises(ConfigError, match=r"robot.toml: motors.board"):
        parse_robot_config({"motors": {"board": "l298n"}}, "robot.toml")
