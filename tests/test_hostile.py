"""What a message cannot do by what it says (issue 16, item 1): be dated ahead, release an estop it is
older than, exhaust the mission numbers, or carry a path that breaks the maths.  And what the recorder
and the report survive: any value the protocol allows, and recordings built to break them."""

from __future__ import annotations

import logging
import math
import random
import time
from pathlib import Path

import msgpack
import pytest

from runtime.health import Failures
from shared.control.limit_cycle import Obstacle
from shared.control.tracking import CircleReference, FigureEightReference, LineReference, path_problem
from shared.formations import builtin
from shared.missions import SEQ_MODULUS, Mission, next_seq, seq_after
from shared.protocol import (
    MAX_AHEAD_S,
    EstopMsg,
    Health,
    Keys,
    MissionMsg,
    ObstaclesMsg,
    PoseMsg,
    ProtocolError,
    StateMsg,
    TruthMsg,
    check_not_ahead,
    decode,
    latch_estop,
    supersedes,
)
from tools.recording import MISDATED_S, Recorder, RecordingError, read_recording, record_from_recording
from tools.run_output import write_report_from_recording

T = 1_797_000_000.0
KEYS = Keys("hostile")
HEALTH = Health(
    pose_age_s=0.0, pose_hz=30.0, state_hz=30.0, steps=1, rejected=0, overruns=0, errors=0, stale=()
)
TRIANGLE = builtin("triangle", 3, 0.3, 0.16)


def state(rid: int, t: float, x: float = 0.5, seq: int = 1) -> StateMsg:
    role, slot = ("leader", 0) if rid == 1 else ("follower", rid - 1)
    return StateMsg(
        rid, t, t, x, 0.5 * rid, 0.0, 0.1, 0.0, "goal", role, 1, slot, seq, False, False, "", None, HEALTH
    )


# ---------------------------------------------------------------------------------------------------
# Time


def test_a_message_dated_beyond_the_tolerance_is_refused_by_field() -> None:
    now = T
    assert check_not_ahead(PoseMsg(1, now + 0.9 * MAX_AHEAD_S, 1, 0.0, 0.0, 0.0), now).t > now
    with pytest.raises(ProtocolError, match=r"^pose\.t: 20 s ahead of this receiver's clock"):
        check_not_ahead(PoseMsg(1, now + 20.0, 1, 0.0, 0.0, 0.0), now)
    late = state(1, now)
    with pytest.raises(ProtocolError, match=r"^state\.pose_t: "):
        check_not_ahead(
            StateMsg(**{**{f: getattr(late, f) for f in late.__struct_fields__}, "pose_t": now + 5}), now
        )
    with pytest.raises(ProtocolError, match=r"^estop\.t: "):
        check_not_ahead(EstopMsg(1e11, False, "forger"), now)


# ---------------------------------------------------------------------------------------------------
# The estop latch


def test_an_estop_always_wins_and_a_release_must_be_newer_than_what_it_releases() -> None:
    press, release = EstopMsg(T, True, "op"), EstopMsg(T + 1.0, False, "op")
    assert latch_estop(None, press) is press
    assert latch_estop(press, release) is release
    assert latch_estop(press, EstopMsg(T - 1.0, False, "late")) is press  # an old release comes late
    assert latch_estop(press, EstopMsg(T, False, "same")) is press  # not newer: no release
    forged = EstopMsg(T + 0.4, False, "forger")  # dated ahead, within the tolerance
    pressed_after = EstopMsg(T + 0.1, True, "op")
    assert latch_estop(forged, pressed_after) is pressed_after  # the press wins all the same
    assert latch_estop(pressed_after, EstopMsg(T + 0.2, False, "op")).active is False
    assert latch_estop(EstopMsg(T + 5, True, "a"), EstopMsg(T + 1, True, "b")).t == T + 5  # newest press


# ---------------------------------------------------------------------------------------------------
# Mission numbers


def test_mission_numbers_wrap_and_the_next_one_always_wins() -> None:
    last = SEQ_MODULUS - 1
    assert next_seq(-1) == 1 and next_seq(7) == 8 and next_seq(last) == 0
    assert seq_after(0, last) and not seq_after(last, 0)
    assert seq_after(8, 7) and not seq_after(7, 8) and not seq_after(7, 7)
    assert seq_after(0, -1) and not seq_after(-1, 0)
    assert not seq_after(SEQ_MODULUS // 2, 0) and not seq_after(0, SEQ_MODULUS // 2)  # no newer at half
    held = MissionMsg.of(Mission(TRIANGLE, route=((1.0, 1.0),), seq=last), T)
    after = MissionMsg.of(Mission(TRIANGLE, route=((1.0, 1.0),), seq=next_seq(held.seq)), T)
    assert supersedes(after, held) and not supersedes(held, after)
    wire = held.to_wire() | {"seq": SEQ_MODULUS}
    with pytest.raises(ProtocolError, match=r"^mission\.seq: "):
        decode("mission", msgpack.packb(wire))


# ---------------------------------------------------------------------------------------------------
# Paths


@pytest.mark.parametrize(
    ("path", "problem"),
    [
        (FigureEightReference(1.0, 1.0, 5e-324, 0.1), "does not compute a finite reference"),
        (FigureEightReference(1.0, 1.0, 1.0, 1e-300), "speed_mps 1e-300 is outside"),
        (CircleReference(1.0, 1.0, 1e-4, 0.1), "turns at 1e+03 rad/s"),
        (CircleReference(1.0, 1.0, 1e-300, 10.0), "turns at 1e+301 rad/s"),
        (LineReference(0.0, 0.0, 0.0, 11.0), "speed_mps 11 is outside"),
    ],
)
def test_a_path_is_refused_by_what_it_computes(path, problem: str) -> None:
    found = path_problem(path)
    assert found is not None and problem in found
    wire = MissionMsg.of(Mission(TRIANGLE, path=CircleReference(1.0, 1.0, 1.0, 0.1)), T).to_wire()
    kind = {FigureEightReference: "figure_eight", CircleReference: "circle", LineReference: "line"}[
        type(path)
    ]
    names = {
        "figure_eight": ("cx", "cy", "size_m", "speed_mps", "theta"),
        "line": ("x", "y", "theta", "speed_mps"),
    }
    params = [
        float(getattr(path, n))
        for n in names.get(kind, ("cx", "cy", "radius_m", "speed_mps", "ccw", "phase"))
    ]
    wire["path"] = {"kind": kind, "params": params}
    with pytest.raises(ProtocolError, match=rf"^mission\.path\.params: the {kind} "):
        decode("mission", msgpack.packb(wire))


def test_paths_a_robot_flies_pass() -> None:
    for path in (
        CircleReference(2.0, 2.0, 0.6, 0.1, False, 1.0),
        FigureEightReference(2.0, 2.0, 0.8, 0.15, 0.3),
        LineReference(0.5, 0.5, 0.7, 0.05),
    ):
        assert path_problem(path) is None


# ---------------------------------------------------------------------------------------------------
# A failing step logs its traceback once


def test_a_step_that_keeps_failing_logs_one_traceback_then_counts(caplog) -> None:
    failures = Failures(logging.getLogger("test.failures"), interval_s=60.0)
    with caplog.at_level(logging.ERROR, "test.failures"):
        for _ in range(90):
            try:
                math.sqrt(-1.0)
            except ValueError as exc:
                failures.report("robot 1: control step failed", exc)
    tracebacks = [r for r in caplog.records if r.exc_info]
    assert len(tracebacks) == 1 and len(caplog.records) == 2  # the traceback, then one count line
    assert "1 times since the traceback above" in caplog.records[1].getMessage()


# ---------------------------------------------------------------------------------------------------
# The recorder and the report


def test_the_recorder_keeps_every_time_the_protocol_allows(tmp_path: Path) -> None:
    path = tmp_path / "far.mcap"
    with Recorder(path, {}) as recorder:
        for t in (0.0, 1.85e10, 1e11):
            assert recorder.write(KEYS.estop, EstopMsg(t, True, "x").encode(), time.time_ns())
    assert [s.message.t for s in read_recording(path)] == [0.0, 1.85e10, 1e11]


def _hostile_recording(path: Path, rnd: random.Random) -> None:
    """A recording of a few robots whose messages jump in time (back, ahead, to 0 and to the wire's
    limit), in place (up to the 1 km edge), mission and slot, with missions, obstacles and estops."""
    t, robots = time.time(), rnd.randint(1, 4)
    steps = (0.0, 0.033, 0.033, 1.0, -0.5, 1e3)
    with Recorder(path, {"source": "hostile"}) as recorder:
        for n in range(rnd.randint(0, 40)):
            t = min(max(t + rnd.choice(steps), 0.0), 1e11)
            if rnd.random() < 0.03:
                t = rnd.choice((0.0, 1e11))
            rid, kind = rnd.randint(1, robots), rnd.random()
            x = rnd.uniform(-1000.0, 1000.0) if rnd.random() < 0.1 else rnd.uniform(0.0, 2.0)
            if kind < 0.6:
                key, message = KEYS.state(rid), state(rid, t, x, rnd.choice((-1, 1, 2)))
            elif kind < 0.75:
                key, message = KEYS.truth(rid), TruthMsg(rid, t, x, 1.0, 0.0)
            elif kind < 0.85:
                goal = (rnd.uniform(0.0, 3.0), rnd.uniform(0.0, 3.0))
                mission = Mission(TRIANGLE, route=(goal,), seq=rnd.randint(0, 5), start_time_s=t)
                key, message = KEYS.mission, MissionMsg.of(mission, t)
            elif kind < 0.92:
                floor = rnd.choice((None, (0.0, 0.0, 3.0, 3.0)))
                key, message = KEYS.obstacles, ObstaclesMsg.of(t, (Obstacle(1.0, 1.0, 0.1, 0.3, 0.1),), floor)
            else:
                key, message = KEYS.estop, EstopMsg(t, rnd.random() < 0.5, "x")
            log_ns = round(t * 1e9) if rnd.random() < 0.5 else time.time_ns() + n
            assert recorder.write_message(key, message, min(log_ns, 2**63 - 1))


@pytest.mark.parametrize("seed", range(3))
def test_the_report_survives_hostile_recordings(tmp_path: Path, seed: int) -> None:
    """Seeded: each seed is 12 recordings, every fourth with its picture drawn."""
    rnd = random.Random(seed)
    built = 0
    for n in range(12):
        path = tmp_path / f"{n}.mcap"
        _hostile_recording(path, rnd)
        try:
            metrics = write_report_from_recording(path, tmp_path / str(n), report=n % 4 == 0)
        except RecordingError as exc:  # the one way a report may decline: a file it names the problem of
            assert str(path) in str(exc)
            continue
        built += 1
        logged = [s.log_time_ns * 1e-9 for s in read_recording(path)]
        assert metrics["duration_s"] <= max(logged) - min(logged) + 2 * MISDATED_S  # not over a forged date
        if n % 4 == 0:
            assert (tmp_path / str(n) / "report.png").stat().st_size > 10_000
    assert built > 0


def test_a_state_dated_years_off_is_left_out_of_the_run(tmp_path: Path) -> None:
    path = tmp_path / "forged.mcap"
    now = time.time()
    with Recorder(path, {}) as recorder:
        for k in range(30):
            t = now + k / 30
            recorder.write_message(KEYS.state(1), state(1, t, 0.5 + 0.003 * k), round(t * 1e9))
        recorder.write_message(KEYS.state(1), state(1, 1e11), round((now + 1.1) * 1e9))
    record = record_from_recording(path)
    assert len(record.t) == 30 and record.t[-1] == pytest.approx(29 / 30, abs=1e-3)
