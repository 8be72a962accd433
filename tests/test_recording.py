"""Tests of tools/recording.py: the MCAP recording that lockstep, live and hardware runs share."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, simulated
from mcap.reader import make_reader
from mcap.writer import Writer

from runtime.files import load_scenario
from shared.control.limit_cycle import Obstacle, build_cycles
from shared.control.tracking import CircleReference
from shared.formations import builtin
from shared.metrics import compute_metrics
from shared.missions import Mission
from shared.protocol import (
    MESSAGES,
    EstopMsg,
    Keys,
    MissionMsg,
    ObstaclesMsg,
    PoseMsg,
    StateMsg,
    TruthMsg,
    WheelsMsg,
)
from shared.record import MODE_INDEX
from shared.timing import Timing
from tools.recording import (
    FLUSH_PERIOD_S,
    MCAP_MAGIC,
    Recorder,
    RecordingError,
    _scan,
    read_metadata,
    read_recording,
    record_from_recording,
    write_sim_recording,
)
from tools.run_output import write_report_from_recording, write_run

KEYS = Keys("test")
T0 = 1.75e9  # an epoch time, s
FRAME_S = 1.0 / 30.0
HEALTH = {
    "pose_age_s": 0.01,
    "pose_hz": 30.0,
    "state_hz": 30.0,
    "steps": 5,
    "rejected": 0,
    "overruns": 0,
    "errors": 0,
    "stale": ("3",),
}


def _state(rid: int, pose_t: float, x: float = 0.0, slot: int = 0, **changes: object) -> StateMsg:
    fields = {
        "id": rid,
        "t": pose_t + 0.004,
        "pose_t": pose_t,
        "x": x,
        "y": 0.5 * rid,
        "theta": 0.1,
        "v": 0.1,
        "omega": -0.2,
        "mode": "goal" if slot == 0 else "formation",
        "role": "leader" if slot == 0 else "follower",
        "leader": 1,
        "slot": slot,
        "mission_seq": 1,
        "saturated": False,
        "safety": False,
        "reason": "",
        "reference": (x + 0.01, 0.0, 0.1, 0.1, 0.0) if slot == 0 else None,
        "health": HEALTH,
    }
    fields.update(changes)
    return StateMsg(**fields)


def _one_of_each() -> list[tuple[str, object]]:
    formation = builtin("triangle", 3, 0.4, 0.16)
    route_mission = Mission(formation=formation, route=((1.0, 2.0), (3.0, 4.0)), seq=2, start_time_s=T0)
    path_mission = Mission(formation=formation, path=CircleReference(1.0, 1.0, 0.5, 0.05, True, 0.3), seq=3)
    obstacles = (Obstacle(2.0, 2.0, 0.2, 0.3, 0.08), Obstacle(4.0, 1.0, 0.1, 0.2, 0.08))
    return [
        (KEYS.pose(1), PoseMsg(1, T0, 17, 1.0, 2.0, 0.5)),
        (KEYS.truth(1), TruthMsg(1, T0, 1.001, 2.002, 0.499)),
        (KEYS.wheels(2), WheelsMsg(2, T0, 0.1, -0.1, "")),
        (KEYS.state(1), _state(1, T0)),
        (KEYS.state(2), _state(2, T0, slot=1)),
        (KEYS.obstacles, ObstaclesMsg.of(T0, obstacles)),
        (KEYS.mission, MissionMsg.of(route_mission, T0)),
        (KEYS.mission, MissionMsg.of(path_mission, T0)),
        (KEYS.estop, EstopMsg(T0, True, "operator")),
    ]


def test_every_message_type_round_trips_with_one_schema_per_topic(tmp_path: Path) -> None:
    path = tmp_path / "all.mcap"
    sent = _one_of_each()
    # Written in reverse time order, half as Zenoh payloads and half in-process: read in log-time order.
    times = [int(T0 * 1e9) + 1000 * (len(sent) - i) for i in range(len(sent))]
    with Recorder(path, {"scenario": "all"}) as recorder:
        for i, ((key, message), t) in enumerate(zip(sent, times, strict=True)):
            ok = (
                recorder.write(key, message.encode(), t) if i % 2 else recorder.write_message(key, message, t)
            )
            assert ok, key
        assert (recorder.written, recorder.rejected) == (len(sent), 0)
    got = list(read_recording(path))
    assert [(s.key, s.message, s.log_time_ns) for s in got] == list(
        zip([k for k, _ in sent][::-1], [m for _, m in sent][::-1], sorted(times), strict=True)
    )

    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None
    # (the Foxglove scene's channels beside them are tests/test_foxglove.py's)
    schemas = {s.id: s for s in summary.schemas.values() if s.name.startswith("zenoh_swarm.")}
    channels = [c for c in summary.channels.values() if c.schema_id in schemas]
    topics = {m.TOPIC for _, m in sent}
    assert sorted(s.name for s in schemas.values()) == sorted(f"zenoh_swarm.{t}" for t in topics)
    for channel in channels:
        schema = schemas[channel.schema_id]
        topic = schema.name.removeprefix("zenoh_swarm.")
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        assert channel.topic.rsplit("/", 1)[-1] == topic
        assert json.loads(schema.data) == MESSAGES[topic].json_schema()
    assert sorted(c.topic for c in channels) == sorted({k for k, _ in sent})
    with path.open("rb") as handle:
        published = [
            m.publish_time for _, c, m in make_reader(handle).iter_messages() if c.message_encoding == "json"
        ]
    assert published == [round(m.t * 1e9) for _, m in sent][::-1]  # the message's own time


def test_bad_samples_are_counted_and_dropped_never_raised(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    good = TruthMsg(1, T0, 1.0, 2.0, 0.0)
    wire = good.to_wire()
    with Recorder(path, {}) as recorder:
        bad = [
            (KEYS.truth(1), b"\xc1\xff garbage"),  # not msgpack
            (KEYS.truth(1), b""),
            (KEYS.truth(1), None),  # not bytes at all
            (KEYS.truth(1), TruthMsg(1, T0, math.nan, 0.0, 0.0).encode()),  # NaN field
            (KEYS.truth(2), good.encode()),  # robot 1's message on robot 2's key
            (KEYS.state(1), good.encode()),  # a truth on a state key
            (KEYS.truth(1), json.dumps(wire).encode()),  # JSON is not the wire format
            (KEYS.alive(1), b""),  # a liveliness key carries no message
            ("swarm/test/robot/x/truth", good.encode()),
            ("elsewhere/truth", good.encode()),
            (None, good.encode()),
        ]
        for key, payload in bad:
            assert recorder.write(key, payload, 1) is False
        assert recorder.write(KEYS.truth(1), good.encode(), -5) is False  # a negative log time
        assert recorder.write_message(KEYS.state(1), good, 1) is False  # wrong key for the type
        assert (
            recorder.write_message(KEYS.truth(1), TruthMsg(1, T0, 2e3, 0.0, 0.0), 1) is False
        )  # off the map
        assert recorder.write(KEYS.truth(1), good.encode(), 7) is True
        assert (recorder.written, recorder.rejected) == (1, len(bad) + 3)
    assert recorder.write(KEYS.truth(1), good.encode(), 8) is False  # after close
    assert recorder.rejected == len(bad) + 4
    assert [(s.key, s.message, s.log_time_ns) for s in read_recording(path)] == [(KEYS.truth(1), good, 7)]


def test_metadata_is_kept_and_must_be_strings(tmp_path: Path) -> None:
    meta = {"scenario": "x", "control_period_s": "0.05", "inflate_cycles": "false"}
    with Recorder(tmp_path / "m.mcap", meta) as recorder:
        recorder.write_message(KEYS.truth(1), TruthMsg(1, T0, 0.0, 0.0, 0.0), 1)
    assert read_metadata(tmp_path / "m.mcap") == meta
    with pytest.raises(TypeError, match="control_period_s"):
        Recorder(tmp_path / "bad.mcap", {"control_period_s": 0.05})  # (deliberately not a str)


def test_concurrent_writers_lose_nothing(tmp_path: Path) -> None:
    path = tmp_path / "threads.mcap"
    per_thread = 300

    def feed(recorder: Recorder, rid: int) -> None:
        for i in range(per_thread):
            t = T0 + i * 0.001
            recorder.write(KEYS.truth(rid), TruthMsg(rid, t, 0.001 * i, 0.0, 0.0).encode(), int(t * 1e9))
            recorder.write(KEYS.truth(rid), b"junk", int(t * 1e9))

    with Recorder(path, {}) as recorder:
        threads = [threading.Thread(target=feed, args=(recorder, rid)) for rid in range(1, 5)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert (recorder.written, recorder.rejected) == (4 * per_thread, 4 * per_thread)
    samples = list(read_recording(path))
    assert len(samples) == 4 * per_thread
    assert [s.log_time_ns for s in samples] == sorted(s.log_time_ns for s in samples)
    for rid in range(1, 5):
        xs = [s.message.x for s in samples if s.message.id == rid]
        assert xs == [0.001 * i for i in range(per_thread)]


WRITER = """
import sys, time
from shared.protocol import Keys, TruthMsg
from tools.recording import Recorder

key = Keys("kill").truth(1)
recorder = Recorder(sys.argv[1], {"scenario": "kill"})
i = 0
while True:
    now = time.time_ns()
    recorder.write(key, TruthMsg(1, now / 1e9, 0.001 * (i % 1000), 0.0, 0.0).encode(), now)
    if i == 0:
        print("ready", flush=True)
    i += 1
    time.sleep(0.005)
"""


def test_a_killed_recorder_leaves_a_file_readable_to_within_a_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == b"ready", proc.stderr.read() if proc.stderr else ""
        started_ns = time.time_ns()
        time.sleep(FLUSH_PERIOD_S + 1.0)
        killed_ns = time.time_ns()
    finally:
        proc.kill()  # SIGKILL, to our own child by its pid
        proc.communicate()  # (reaps it and closes the pipes)
    assert proc.returncode == -9
    data = path.read_bytes()
    assert not data.endswith(MCAP_MAGIC)  # no summary: the writer really died mid-recording
    samples = list(read_recording(path))
    assert read_metadata(path) == {"scenario": "kill"}
    lost_s = (killed_ns - samples[-1].log_time_ns) / 1e9
    assert lost_s <= FLUSH_PERIOD_S + 0.5, f"lost the last {lost_s:.2f} s"
    assert samples[0].log_time_ns <= started_ns
    assert len(samples) > 100  # about 200 Hz, minus at most the last flush period


def _three_chunks(path: Path) -> list[tuple[int, int]]:
    """A closed recording of three flushed batches of 10 messages; (start, length) of each chunk."""
    with Recorder(path, {"scenario": "cut"}) as recorder:
        for batch in range(3):
            for i in range(10):
                t = T0 + batch + 0.01 * i
                recorder.write_message(
                    KEYS.truth(1), TruthMsg(1, t, float(i), float(batch), 0.0), int(t * 1e9)
                )
            recorder.flush()
    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def test_a_truncated_recording_reads_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    chunks = _three_chunks(full)
    assert len(chunks) == 3
    data = full.read_bytes()
    last_start, last_length = chunks[-1]
    cuts = {
        len(data) - 20: 30,  # inside the summary
        last_start + last_length: 30,  # right after the last chunk
        last_start + last_length // 2: 20,  # inside the last chunk
        chunks[1][0] + 5: 10,  # inside the second chunk's header
    }
    for cut, expected in cuts.items():
        path = tmp_path / f"cut_{cut}.mcap"
        path.write_bytes(data[:cut])
        samples = list(read_recording(path))
        assert len(samples) == expected, cut
        assert [s.message.y for s in samples] == [float(i // 10) for i in range(expected)]
        assert read_metadata(path) == {"scenario": "cut"}
        # Broken off before the end of its data, it says so (`RunRecord.truncated`); cut in its summary,
        # with every message there, it does not.
        broke = _scan(path)[1]
        assert (broke is None) == (cut == len(data) - 20), (cut, broke)
        assert broke is None or broke.startswith(f"it broke off at byte {cut} ")
    assert _scan(full)[1] is None
    corrupt = bytearray(data)
    corrupt[last_start + last_length // 2] ^= 0xFF  # one flipped bit pattern inside the last chunk
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(corrupt))
    assert len(list(read_recording(damaged))) == 20  # the chunk's CRC fails: reading stops before it
    assert _scan(damaged)[1] is not None
    before_any_chunk = tmp_path / "header_only.mcap"
    before_any_chunk.write_bytes(data[: chunks[0][0] + 3])
    with pytest.raises(RecordingError, match="has no zenoh-swarm channels"):
        list(read_recording(before_any_chunk))


def _foreign_mcap(path: Path, topic: str, encoding: str) -> None:
    with path.open("wb") as handle:
        writer = Writer(handle)
        writer.start()
        schema = writer.register_schema("imu", "jsonschema", b"{}")
        channel = writer.register_channel(topic, encoding, schema)
        writer.add_message(channel, 1, b'{"ax": 1}', 1)
        writer.finish()


def test_foreign_and_broken_files_give_one_clear_error(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    half_magic = tmp_path / "half.mcap"
    half_magic.write_bytes(MCAP_MAGIC[:4])
    for path in (text, empty, half_magic):
        for read in (lambda p: list(read_recording(p)), read_metadata, record_from_recording):
            with pytest.raises(RecordingError, match=f"{path.name}: not an MCAP file"):
                read(path)
    with pytest.raises(RecordingError, match="cannot be read"):
        read_recording(tmp_path / "missing.mcap")

    imu = tmp_path / "imu.mcap"
    _foreign_mcap(imu, "/imu", "json")
    protobuf = tmp_path / "protobuf.mcap"
    _foreign_mcap(protobuf, KEYS.truth(1), "protobuf")  # our key, but not our encoding
    for path in (imu, protobuf):
        with pytest.raises(RecordingError, match=f"{path.name}: has no zenoh-swarm channels"):
            list(read_recording(path))
        with pytest.raises(RecordingError, match="has no zenoh-swarm channels"):
            write_report_from_recording(path, tmp_path / "out")
        assert read_metadata(path) == {}

    truth_only = tmp_path / "truth_only.mcap"
    with Recorder(truth_only, {}) as recorder:
        recorder.write_message(KEYS.truth(1), TruthMsg(1, T0, 0.0, 0.0, 0.0), 1)
    with pytest.raises(RecordingError, match="has no robot states"):
        record_from_recording(truth_only)
    bad_meta = tmp_path / "bad_meta.mcap"
    with Recorder(bad_meta, {"control_period_s": "fast"}) as recorder:
        recorder.write_message(KEYS.state(1), _state(1, T0), 1)
    with pytest.raises(RecordingError, match="control_period_s = 'fast' is not a positive number"):
        record_from_recording(bad_meta)


def test_ticks_of_a_hardware_recording_without_truth_or_metadata(tmp_path: Path) -> None:
    """Robot 1 misses frame 10, robot 2 starts at frame 2 and falls silent after frame 12 (25 Hz)."""
    path = tmp_path / "jetbots.mcap"
    frames, frame_s = 40, 0.04
    with Recorder(path, {}) as recorder:
        for f in range(frames):
            pose_t = T0 + f * frame_s
            if f != 10:
                recorder.write_message(KEYS.state(1), _state(1, pose_t, x=0.01 * f), int(pose_t * 1e9))
            if 2 <= f <= 12:
                recorder.write_message(
                    KEYS.state(2), _state(2, pose_t, x=0.01 * f - 0.3, slot=1), int(pose_t * 1e9)
                )
    record = record_from_recording(path)
    assert record.robot_ids == [1, 2]
    assert (record.scenario, record.control_period_s) == ("jetbots", FRAME_S)
    assert (record.off_axis_m, record.body_radius_m) == (0.08, 0.08)
    assert (record.goal, record.links, record.obstacles, record.path) == (None, [], [], None)
    # The run starts at frame 2, the first frame by which both robots have spoken.
    assert len(record.t) == frames - 2 and record.t[0] == 0.0
    np.testing.assert_allclose(record.t, np.arange(frames - 2) * frame_s, atol=1e-6)
    np.testing.assert_array_equal(record.pose, record.estimate)  # no truth: the estimates stand in
    np.testing.assert_array_equal(record.fine_pose, record.pose)
    x1 = record.pose[:, 0, 0]
    assert x1[10 - 2] == x1[9 - 2] == pytest.approx(0.09)  # robot 1 repeats its newest state at frame 10
    stale_s = Timing().leader_timeout_s  # (the recording's metadata names none)
    stale_from = 12 + math.ceil(stale_s / frame_s) - 2  # the first tick at which robot 2's state is too old
    assert (record.slot[:stale_from, 1] == 1).all() and (record.slot[stale_from:, 1] == -1).all()
    assert (record.mode[stale_from:, 1] == MODE_INDEX["idle"]).all()
    assert (record.command[stale_from:, 1] == 0.0).all() and (record.command[:stale_from, 1] != 0.0).all()
    assert record.pose[-1, 1, 0] == pytest.approx(0.12 - 0.3)  # its last word on where it is
    assert np.isfinite(record.reference[:, 0]).all()
    metrics, _ = compute_metrics(record)
    assert metrics["robots"] == 2 and math.isfinite(metrics["min_inter_robot_distance_m"])


def test_truth_between_frames_is_interpolated_and_bounds_the_fine_samples(tmp_path: Path) -> None:
    """World truth at 60 Hz, half a frame off the camera: the pose at each tick is interpolated.

    Also: the mission with the highest seq counts, even when an older one arrives later."""
    path = tmp_path / "interp.mcap"
    speed = 0.1
    formation = builtin("line", 1, 0.4, 0.16)
    old, new = (
        Mission(formation, route=(goal,), seq=seq) for goal, seq in (((9.0, 9.0), 1), ((5.0, 1.0), 2))
    )
    obstacles = (Obstacle(2.0, 1.0, 0.2, 0.3, 0.08),)
    with Recorder(path, {"control_period_s": repr(FRAME_S), "inflate_cycles": "false"}) as recorder:
        for mission in (old, new, old):
            recorder.write_message(KEYS.mission, MissionMsg.of(mission, T0), int(T0 * 1e9))
        recorder.write_message(KEYS.obstacles, ObstaclesMsg.of(T0, obstacles), int(T0 * 1e9))
        for f in range(30):
            t = T0 + f * FRAME_S
            recorder.write_message(KEYS.state(1), _state(1, t, x=7.0), int(t * 1e9))
        for j in range(-2, 70):
            t = T0 + (j + 0.5) * FRAME_S / 2
            recorder.write_message(KEYS.truth(1), TruthMsg(1, t, speed * (t - T0), 1.0, 3.1), int(t * 1e9))
    record = record_from_recording(path)
    np.testing.assert_allclose(record.pose[:, 0, 0], speed * record.t, atol=1e-6)
    assert (record.pose[:, 0, 1] == 1.0).all()
    assert record.fine_t[0] > 0.0 and record.fine_t[-1] <= record.t[-1] + FRAME_S
    assert len(record.fine_t) == 2 * len(record.t)  # the truth samples in (first tick, last + period]
    np.testing.assert_allclose(record.fine_pose[:, 0, 0], speed * record.fine_t, atol=1e-6)
    assert record.goal == (5.0, 1.0)
    assert [(o.x, o.y, o.cycle_radius_m) for o in record.obstacles] == [
        (2.0, 1.0, obstacles[0].cycle_radius_m)
    ]
    assert record.cycles == [(c.x, c.y, c.radius_m) for c in build_cycles(obstacles, 0.0, ((5.0, 1.0),))]


@pytest.mark.parametrize("inflate", [True, False])
def test_metadata_inflate_cycles_sets_the_leader_cycle_radius(tmp_path: Path, inflate: bool) -> None:
    path = tmp_path / "cycles.mcap"
    formation = builtin("triangle", 3, 0.4, 0.16)
    obstacle = Obstacle(3.0, 0.0, 0.2, 0.3, 0.08)
    with Recorder(path, {"inflate_cycles": "true" if inflate else "false"}) as recorder:
        recorder.write_message(KEYS.mission, MissionMsg.of(Mission(formation, route=((6.0, 0.0),)), T0), 1)
        recorder.write_message(KEYS.obstacles, ObstaclesMsg.of(T0, (obstacle,)), 1)
        for rid, slot in ((1, 0), (2, 1)):
            recorder.write_message(KEYS.state(rid), _state(rid, T0, slot=slot), 2)
    record = record_from_recording(path)
    radius = formation.radius_m(2) if inflate else 0.0
    assert radius > 0.0 or not inflate
    assert record.cycles == [(3.0, 0.0, obstacle.cycle_radius_m + radius)]
    assert [link.slot for link in record.links] == [1] and sorted(record.offsets) == [0, 1]


# Tolerances of a lockstep run read back from its recording against the run itself.  Positions and
# commands round-trip exactly through JSON; the only loss is the times, which are stored as epoch
# seconds (about 2.4e-7 s resolution at 1.7e9 s).
GOAL_TOL_M = 0.5e-3
TRACK_TOL_M = 0.5e-3
FORMATION_TOL_M = 0.2e-3
CLEARANCE_TOL_M = 2e-3
TOLERANCES = {
    "goal_error_m": GOAL_TOL_M,
    "tracking_final_error_m": TRACK_TOL_M,
    "formation_rms_error_m": FORMATION_TOL_M,
    "formation_max_error_m": FORMATION_TOL_M,
    "formation_shape_error_m": FORMATION_TOL_M,
    "min_safety_clearance_m": CLEARANCE_TOL_M,
    "min_body_clearance_m": CLEARANCE_TOL_M,
    "min_inter_robot_distance_m": CLEARANCE_TOL_M,
    "wheel_saturation_fraction": 1e-9,
    "leader_path_length_m": CLEARANCE_TOL_M,
    "detour_ratio": 1e-3,
    "max_arena_exit_m": 1e-9,
    "time_blocked_s": 1e-9,
}
TIMES = ("duration_s", "time_to_goal_s", "tracking_time_to_converge_s", "formation_time_to_form_s")
EXACT = ("scenario", "robots", "reached_goal", "collisions", "arena_exits", "truncated")
LISTS = ("segments",)


def assert_same_segments(again: list[dict], segments: list[dict], period_s: float) -> None:
    """Mission by mission, the figures of a run and of its recording agree: the names and numbers
    exactly, distances to TOLERANCES' and times to a control period."""
    assert [(s["number"], s["formation"], s["events"]) for s in again] == [
        (s["number"], s["formation"], s["events"]) for s in segments
    ]
    for a, b in zip(again, segments, strict=True):
        for key, value in b.items():
            if isinstance(value, float):
                distance = FORMATION_TOL_M if "formation" in key else GOAL_TOL_M
                tol = period_s if key.endswith("_s") else distance
                assert a[key] == pytest.approx(value, abs=tol), (b["number"], key)
            elif key == "goal" and value is not None:
                assert a[key] == pytest.approx(value, abs=1e-9), b["number"]
            else:
                assert a[key] == value, (b["number"], key)


@pytest.mark.parametrize("name", ["swarm_obstacle", "track_single"])
def test_a_lockstep_run_and_its_recording_get_the_same_metrics(tmp_path: Path, name: str) -> None:
    record, metrics, _ = simulated(name)
    scenario = load_scenario(name)
    back = record_from_recording(write_sim_recording(record, scenario, tmp_path / "run.mcap"))
    again, _ = compute_metrics(back)
    assert set(again) == set(metrics) == set(TOLERANCES) | set(TIMES) | set(EXACT) | set(LISTS)
    assert again["truncated"] is False and len(again["segments"]) == 1
    assert_same_segments(again["segments"], metrics["segments"], record.control_period_s)
    for key in EXACT:
        assert again[key] == metrics[key], key
    for key, tol in TOLERANCES.items():
        if metrics[key] is None:
            assert again[key] is None, key
        else:
            assert again[key] == pytest.approx(metrics[key], abs=tol), key
    for key in TIMES:
        if metrics[key] is None:
            assert again[key] is None, key
        else:
            assert again[key] == pytest.approx(metrics[key], abs=record.control_period_s), key
    assert back.robot_ids == record.robot_ids and back.pose.shape == record.pose.shape
    assert back.fine_pose.shape == record.fine_pose.shape
    assert (back.offsets, back.links, back.obstacles) == (record.offsets, record.links, record.obstacles)
    assert (back.goal, back.cycles) == (record.goal, record.cycles)
    assert (back.path is None) == (record.path is None)
    if record.path is not None:
        np.testing.assert_allclose(back.path, record.path, atol=1e-6)


def test_write_run_leaves_a_recording_that_reports_the_same(tmp_path: Path) -> None:
    record, metrics, _ = simulated("track_single")
    direct = write_run(record, tmp_path / "sim", report=False, scenario=load_scenario("track_single"))
    assert direct == metrics
    out = tmp_path / "from_recording"
    again = write_report_from_recording(tmp_path / "sim" / "recording.mcap", out)
    for name in ("metrics.json", "details.json", "trajectory.csv", "report.png"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "metrics.json").read_text()) == again
    assert again["tracking_final_error_m"] == pytest.approx(
        metrics["tracking_final_error_m"], abs=TRACK_TOL_M
    )
    write_run(record, tmp_path / "plain", report=False)  # without a scenario: no recording, as before
    assert not (tmp_path / "plain" / "recording.mcap").exists()


@pytest.mark.parametrize("asked_after_capture_s", [0.0, 0.01])
def test_a_late_recorders_held_estop_is_in_force_from_the_first_tick(
    tmp_path: Path, asked_after_capture_s: float
) -> None:
    """`swarm record` started mid-run asks for what is held and writes it, dated when it asked, before
    anything it hears later.  The first frame it then records may have been captured a few milliseconds
    before it asked: the estop still held the swarm at that tick (and pressing it later is an event)."""
    mission = Mission(builtin("line", 2), route=((2.0, 1.0),), seq=1)
    for late in (False, True):
        path = tmp_path / f"late-{late}.mcap"
        first_frame = T0 + 0.01
        asked = first_frame + asked_after_capture_s
        with Recorder(path, {}) as recorder:
            if not late:
                recorder.write_message(KEYS.mission, MissionMsg.of(mission, asked), int(asked * 1e9))
                recorder.write_message(KEYS.estop, EstopMsg(asked, True, "cli"), int(asked * 1e9))
            for f in range(30):
                pose_t = first_frame + f * FRAME_S
                heard = int((pose_t + 0.02) * 1e9)  # (the states arrive after the ask was answered)
                recorder.write_message(KEYS.state(1), _state(1, pose_t, reason="estop (cli)"), heard)
                recorder.write_message(KEYS.state(2), _state(2, pose_t, slot=1, reason="estop (cli)"), heard)
            if late:  # (pressed half a second into the recording, by then at the 15th frame)
                pressed = first_frame + 0.5
                recorder.write_message(KEYS.mission, MissionMsg.of(mission, T0), int(T0 * 1e9))
                recorder.write_message(KEYS.estop, EstopMsg(pressed, True, "cli"), int(pressed * 1e9))
        record = record_from_recording(path)
        assert record.start is not None and record.start.mission.seq == 1
        assert record.start.estop is not late, late
        assert [e.kind for e in record.events] == (["estop"] if late else [])
