"""The I2C motor boards (issue 14, item 1) against in-memory models of their registers: a PCA9685 as
wired on the Adafruit Motor HAT (NVIDIA's and Waveshare's JetBot) and SparkFun's SCMD.  The models
read the registers the way the chips do, so each test asserts what the wheels would do."""

from __future__ import annotations

import pytest

from peers.boards import BoardError, Pca9685, Scmd, find_board
from peers.motors import I2CMotors, MotorError
from shared.config import MotorOptions, parse_robot_config
from shared.wheels import WheelCurve

MAX_SPEED = 0.3


class FakeBus:
    """Devices at addresses, each 256 registers; reading an empty address fails as a NACK does.  `words`
    holds the devices whose registers are 16 bits wide (an INA219: `ina219`), read in blocks."""

    def __init__(self, **devices: dict[int, int]) -> None:
        self.devices = {int(address, 16): dict(registers) for address, registers in devices.items()}
        self.writes: list[tuple[int, int, int]] = []
        self.words: dict[int, dict[int, int]] = {}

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

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        """smbus2's block read: a 16-bit register MSB first (as an INA219 sends it), else the byte
        registers from `register` on."""
        if i2c_addr in self.words:
            value = self.words[i2c_addr].get(register, 0)
            return [value >> 8, value & 0xFF][:length]
        if i2c_addr not in self.devices:
            raise OSError(121, "Remote I/O error")
        return [self.devices[i2c_addr].get(register + i, 0) for i in range(length)]


def ina219(bus: FakeBus, volts: float, address: int = 0x41) -> FakeBus:
    """An INA219 at `address` on `bus` (Waveshare's JetBot: 0x41) reading `volts` in its bus-voltage
    register 0x02, as the datasheet lays it out: the 13-bit count of 4 mV in bits 15..3, bit 1 the
    conversion-ready flag; the configuration register 0x00 at its power-on value."""
    bus.words[address] = {0x00: 0x399F, 0x02: round(volts / 0.004) << 3 | 0b010}
    return bus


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


def test_the_backend_maps_speeds_to_duties_by_curve_and_limit_and_reports_what_it_applied() -> None:
    bus = scmd_bus()
    options = MotorOptions(WheelCurve(gain=1 / 1.2), max_duty=0.8, board="scmd")
    motors = I2CMotors(MAX_SPEED, options, bus)
    applied = motors.drive(0.15, -0.3)
    assert scmd_motor(bus, 0x5D, 1) == pytest.approx(0.6, abs=0.01)  # 0.15 / (0.3 / 1.2)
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


def test_the_backend_compensates_each_wheels_dead_band_direction_and_gain() -> None:
    """A calibrated robot: the left wheel turns only past 0.2 duty and reaches 0.24 m/s at full duty
    (gain 0.8), the right is wired reversed.  Each commanded speed gets the duty that gives it."""
    bus = scmd_bus()
    left, right = WheelCurve(0.8, 0.2, 1), WheelCurve(1.0, 0.1, -1)
    motors = I2CMotors(MAX_SPEED, MotorOptions(left, right, board="scmd"), bus)
    assert motors.drive(0.12, 0.135) == pytest.approx((0.12, 0.135))
    # left: 0.2 + 0.8 * 0.12 / 0.24 = 0.6; right: -(0.1 + 0.9 * 0.135 / 0.3) = -0.505
    assert scmd_motor(bus, 0x5D, 1) == pytest.approx(0.6, abs=0.01)
    assert scmd_motor(bus, 0x5D, 0) == pytest.approx(-0.505, abs=0.01)
    assert left.speed(left.duty(-0.05, MAX_SPEED), MAX_SPEED) == pytest.approx(-0.05)
    assert left.speed(0.19, MAX_SPEED) == 0.0  # inside the dead band
    assert motors.drive(0.0, 0.0) == (0.0, 0.0)  # a zero speed is a zero duty, not the dead band
    assert scmd_motor(bus, 0x5D, 0) == scmd_motor(bus, 0x5D, 1) == 0.0
    assert motors.drive(0.3, 0.0) == pytest.approx((0.24, 0.0))  # past the left wheel's reach: clipped
    motors.close()


def test_the_robot_file_holds_the_wheel_curves_and_refuses_impossible_ones() -> None:
    from shared.config import ConfigError

    motors = parse_robot_config(
        {
            "motors": {
                "left_gain": 0.9,
                "right_dead_band": 0.15,
                "right_direction": -1,
                "fit_residual_mps": 0.004,
            }
        },
        "robot.toml",
    ).motors
    assert (motors.left, motors.right) == (WheelCurve(0.9, 0.0, 1), WheelCurve(1.0, 0.15, -1))
    assert motors.fit_residual_mps == 0.004
    for bad, key in [
        ({"left_direction": 0}, "left_direction"),
        ({"right_dead_band": 0.95}, "right_dead_band"),
        ({"left_gain": 0.0}, "left_gain"),
        ({"left_trim": 1.2}, "left_trim"),
    ]:
        with pytest.raises(ConfigError, match=rf"robot.toml: motors.{key}"):
            parse_robot_config({"motors": bad}, "robot.toml")
