"""Faults inside a real peer (a real Zenoh session on loopback, in this process): an exception in the
control step stops the motors, is counted, and the peer carries on when the step works again."""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest

from peers.motors import JetbotMotors, Motors, VirtualMotors
from peers.peer import Peer, PeerOptions
from runtime.files import load_scenario
from runtime.net import NetOptions, local_endpoint, open_session
from shared.config import MotorOptions, robot_config_of
from shared.geometry import wheels_to_body
from shared.protocol import Keys, MissionMsg, PoseMsg, StateMsg, WheelsMsg, decode
from shared.wheels import WheelCurve


@contextmanager
def _single_peer(
    port_block: int, wake: threading.Event | None = None, motors: Motors | None = None
) -> Iterator[tuple[Peer, list[WheelsMsg], Callable[[float], float]]]:
    """Robot 1 of `track_single` as a real peer (its control loop in a thread, sleeping on `wake` if
    given), the wheels it publishes, and `feed(seconds)`, which puts its pose at 30 Hz on a real
    session and returns the capture time of the last one."""
    scenario = load_scenario("track_single")
    keys = Keys("faults")
    session = open_session(NetOptions("peer", listen=(local_endpoint(port_block),)))
    wheels: list[WheelsMsg] = []
    sub = session.declare_subscriber(
        keys.wheels(1), lambda s: wheels.append(decode("wheels", s.payload.to_bytes()))
    )
    config = robot_config_of(scenario)
    peer = Peer(session, PeerOptions(1, keys.swarm, config), motors or VirtualMotors(0.3, MotorOptions()))
    if wake is not None:
        peer.wake = wake
    stop = threading.Event()
    thread = threading.Thread(target=peer.run, args=(stop,), daemon=True, name="control-loop")
    start = scenario.robots[0][1]
    frame = [0]

    def feed(seconds: float) -> float:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            frame[0] += 1
            captured = time.time()
            session.put(keys.pose(1), PoseMsg(1, captured, frame[0], start.x, start.y, start.theta).encode())
            time.sleep(1 / 30)
        return captured

    try:
        peer.start()
        thread.start()
        now = time.time()  # (the path's time origin: a line started at t = 0 would be far away by now)
        mission = dataclasses.replace(scenario.mission, start_time_s=now)
        session.put(keys.mission, MissionMsg.of(mission, now).encode())
        yield peer, wheels, feed
        assert thread.is_alive()
    finally:
        stop.set()
        thread.join(2.0)
        peer.close()
        sub.undeclare()
        session.close()
    assert wheels[-1].reason == "shutdown" and wheels[-1].left == 0.0


def test_an_exception_in_the_step_stops_the_motors_and_the_peer_recovers(
    port_block: int, monkeypatch
) -> None:
    with _single_peer(port_block) as (peer, wheels, feed):
        feed(1.0)
        assert wheels and abs(wheels[-1].left) + abs(wheels[-1].right) > 0.01, "not driving before the fault"

        import shared.loop as loop_module

        def broken(*_args, **_kwargs):
            raise ZeroDivisionError("injected")

        monkeypatch.setattr(loop_module, "agent_step", broken)
        feed(0.5)
        assert wheels[-1].left == wheels[-1].right == 0.0
        assert "ZeroDivisionError" in wheels[-1].reason
        assert peer.errors >= 5
        monkeypatch.undo()
        feed(0.5)
        assert abs(wheels[-1].left) + abs(wheels[-1].right) > 0.01, "did not resume after the fault"


class _CountedEvent(threading.Event):
    def __init__(self) -> None:
        super().__init__()
        self.waits: list[float] = []

    def wait(self, timeout: float | None = None) -> bool:
        self.waits.append(time.monotonic())
        return super().wait(timeout)


def test_the_fallback_loop_sleeps_while_poses_drive_and_wakes_for_the_stale_pose(
    port_block: int, monkeypatch
) -> None:
    """Pose-clocked steps need no fallback loop: it sleeps until the own pose could turn stale (it
    used to wake every frame), then stops the motors at 0.3 s and ticks every period while the robot
    stands."""
    ticks: list[tuple[float, str]] = []
    original = Peer._guarded_tick

    def counted(self: Peer, *args: float, **kwargs: float) -> None:
        ticks.append((time.monotonic(), threading.current_thread().name))
        original(self, *args, **kwargs)

    monkeypatch.setattr(Peer, "_guarded_tick", counted)
    wake = _CountedEvent()
    with _single_peer(port_block, wake) as (_peer, wheels, feed):
        feed(0.5)  # the mission and the first poses: the loop ticks for those wake-ups
        assert abs(wheels[-1].left) + abs(wheels[-1].right) > 0.01, "not driving"
        begin = time.monotonic()
        last_capture = feed(1.0)
        driven = time.monotonic()
        time.sleep(1.0)
    in_loop = [t for t, name in ticks if begin <= t < driven and name == "control-loop"]
    posed = [t for t, name in ticks if begin <= t < driven and name != "control-loop"]
    woke = [t for t in wake.waits if begin <= t < driven]
    assert len(posed) >= 25, f"{len(posed)} pose-clocked steps in 1 s at 30 Hz"
    assert in_loop == [], f"the fallback loop ticked {len(in_loop)} times while poses drove"
    assert len(woke) <= 8, f"the fallback loop woke {len(woke)} times in 1 s of driving"
    stale = [w for w in wheels if w.reason.startswith("own pose stale")]
    assert stale, "the stale pose did not stop the motors"
    late = stale[0].t - last_capture
    print(
        f"fallback loop: {len(woke)} wake-ups in 1 s of driving; "
        f"stopped {late * 1000:.0f} ms after the last pose"
    )
    assert 0.3 <= late <= 0.35
    standing = [t for t, name in ticks if t > driven + 0.35 and name == "control-loop"]
    assert 18 <= len(standing) <= 25, f"{len(standing)} fallback ticks in the 0.65 s after the stop (30 Hz)"


class _WeakMotors(VirtualMotors):
    """A backend whose driver cannot turn a wheel faster than 0.05 m/s."""

    def drive(self, left_mps: float, right_mps: float) -> tuple[float, float]:
        return max(-0.05, min(0.05, left_mps)), max(-0.05, min(0.05, right_mps))


def test_the_wheels_and_the_state_carry_what_the_motors_applied(port_block: int) -> None:
    """A driver that clips: the wheels message says what it applied, not what the step asked for,
    and the state's command (what the others feed forward) is the applied one."""
    states: list[StateMsg] = []
    with _single_peer(port_block, motors=_WeakMotors(0.3, MotorOptions())) as (peer, wheels, feed):
        sub = peer.session.declare_subscriber(
            peer.keys.state(1), lambda s: states.append(decode("state", s.payload.to_bytes()))
        )
        feed(1.0)
        sub.undeclare()
    driving = [w for w in wheels if not w.reason]
    assert driving and max(max(abs(w.left), abs(w.right)) for w in driving) == pytest.approx(0.05)
    base = peer.options.config.agent.robot.wheel_base_m
    moving = [s for s in states if s.mode == "track"]
    assert moving, "the robot never drove"
    for state in moving:
        wheel = next(w for w in wheels if w.t == state.t)
        assert (state.v, state.omega) == pytest.approx(wheels_to_body(wheel.left, wheel.right, base))


def test_jetbot_duties_follow_the_wheel_curve_and_are_clipped_and_reported_as_applied(monkeypatch) -> None:
    """The JetBot backend against a stand-in for NVIDIA's `jetbot.Robot` (the hardware boundary)."""
    applied: list[tuple[float, float]] = []

    class Robot:
        def set_motors(self, left: float, right: float) -> None:
            applied.append((left, right))

        def stop(self) -> None:
            applied.append((0.0, 0.0))

    monkeypatch.setitem(sys.modules, "jetbot", types.SimpleNamespace(Robot=Robot))
    motors = JetbotMotors(0.3, MotorOptions(WheelCurve(gain=1 / 1.2), max_duty=0.5))
    assert motors.drive(0.1, -0.3) == pytest.approx((0.1, -0.15))  # right clipped to 0.5 duty
    assert applied[-1] == pytest.approx((0.4, -0.5))  # duty = speed / (gain * 0.3), clipped
    assert motors.drive(0.2, 0.1) == pytest.approx((0.125, 0.1))  # left: 0.8 duty clipped to 0.5
    motors.close()
    assert applied[-1] == (0.0, 0.0)
