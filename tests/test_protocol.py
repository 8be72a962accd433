"""The wire protocol: keys, round trips, and that every kind of bad message is refused by name."""

from __future__ import annotations

import json
import math

import msgpack
import pytest

from runtime.files import load_scenario
from shared.protocol import (
    MESSAGES,
    SCHEMA_VERSION,
    CameraMsg,
    EstopMsg,
    FrameMsg,
    Keys,
    MissionMsg,
    ObstaclesMsg,
    PoseMsg,
    ProtocolError,
    StateMsg,
    TruthMsg,
    WheelsMsg,
    cli_decode,
    cli_encode,
    decode,
    decode_robot,
    topic_of_key,
)

T = 1_797_000_000.0
HEALTH = {
    "pose_age_s": 0.01,
    "pose_hz": 30.0,
    "state_hz": 30.0,
    "steps": 10,
    "rejected": 0,
    "overruns": 0,
    "errors": 0,
    "stale": ("leader",),
}


def samples() -> list[object]:
    scenario = load_scenario("swarm_obstacle")
    return [
        PoseMsg(2, T, 7, 1.5, -0.25, 3.0),
        TruthMsg(2, T, 1.5, -0.25, -3.0),
        WheelsMsg(2, T, 0.1, -0.1, ""),
        StateMsg(
            2,
            T,
            T - 0.01,
            1.0,
            2.0,
            0.5,
            0.1,
            -0.2,
            "formation",
            "follower",
            1,
            1,
            3,
            False,
            True,
            "",
            None,
            HEALTH,
        ),
        StateMsg(
            1,
            T,
            T,
            1.0,
            2.0,
            0.5,
            0.1,
            0.0,
            "avoid",
            "leader",
            1,
            0,
            3,
            True,
            False,
            "",
            (1.0, 2.0, 0.5, 0.1, 0.0),
            {**HEALTH, "pose_age_s": None, "stale": ()},
        ),
        ObstaclesMsg.of(T, scenario.obstacles),
        MissionMsg.of(scenario.mission, T),
        MissionMsg.of(load_scenario("track_single").mission, T),
        EstopMsg(T, True, "operator"),
        FrameMsg(T, 7, "world", ((1, 1.0, 2.0, 0.1), (2, 1.5, -0.25, 3.0))),
        FrameMsg(T, 8, "camera0", ()),
        CameraMsg(T, "usb:0", "retrying", 120, 0.0, 4.2, 6.9, 0, 0, 3, 2, "no frame from /dev/video0"),
    ]


@pytest.mark.parametrize("message", samples(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips(message) -> None:
    back = decode(message.TOPIC, message.encode())
    assert back == message


def _mutations(wire: dict) -> list[tuple[str, dict]]:
    """Every field of a wire map, and every field of its nested maps, replaced by odd values."""
    odd = (
        None,
        True,
        0,
        1,
        -1,
        2.5,
        1e301,
        math.nan,
        math.inf,
        "",
        "formation",
        "x" * 300,
        [],
        [1.0] * 5,
        {},
    )
    out = [("extra key", {**wire, "later": 1}), ("no version", {k: v for k, v in wire.items() if k != "ver"})]
    for key, value in wire.items():
        out.append((f"without {key}", {k: v for k, v in wire.items() if k != key}))
        out += [(f"{key}={v!r}", {**wire, key: v}) for v in odd]
        if isinstance(value, dict):
            for inner in value:
                out += [(f"{key}.{inner}={v!r}", {**wire, key: {**value, inner: v}}) for v in odd]
    return out


@pytest.mark.parametrize("message", samples(), ids=lambda m: type(m).__name__)
def test_the_generated_decoder_agrees_with_the_field_by_field_checks(message) -> None:
    """`from_wire` takes a generated one-pass path for the common case; on any value, valid or not, it
    must decide exactly as the checked path does (same message, or a ProtocolError)."""
    kind = type(message)
    wire = message.to_wire()
    cases = _mutations(wire)
    accepted = 0
    for label, data in cases:
        try:
            expected: object = kind._checked_from_wire(data)
            expected.validate()  # type: ignore[attr-defined]
        except (ProtocolError, TypeError, ValueError) as exc:
            expected = type(exc)
        try:
            got: object = kind.from_wire(data)
        except (ProtocolError, TypeError, ValueError) as exc:
            got = type(exc)
        assert got == expected, label
        assert type(got) is type(expected), label
        if isinstance(got, kind):
            accepted += 1
            for name, value in zip(got.__slots__, (getattr(got, n) for n in got.__slots__), strict=True):
                assert type(value) is type(getattr(expected, name)), f"{label}: {name}"
    assert accepted >= 2, "the extra key and some coercions must pass"  # the test can tell both outcomes
    assert message.encode() == msgpack.packb(wire, use_bin_type=True)  # generated encoder, same bytes


def test_mission_round_trips_to_the_same_mission() -> None:
    for name in ("swarm_obstacle", "track_single", "n10_wedge", "exp_triangle"):
        mission = load_scenario(name).mission
        assert decode("mission", MissionMsg.of(mission, T).encode()).to_mission() == mission


def _pose(**changes: object) -> bytes:
    data = {"ver": SCHEMA_VERSION, "id": 2, "t": T, "frame": 1, "x": 1.0, "y": 1.0, "theta": 0.0, **changes}
    return msgpack.packb(data)


@pytest.mark.parametrize(
    ("payload", "names"),
    [
        (b"\xc1garbage", "not msgpack"),
        (b"", "not msgpack"),
        (msgpack.packb([1, 2]), "expected a map"),
        (_pose(ver=SCHEMA_VERSION + 1), "pose.ver"),
        (_pose(ver=None), "pose.ver"),
        (_pose(x=math.nan), "pose.x: nan is not finite"),
        (_pose(y=math.inf), "pose.y"),
        (_pose(x=5000.0), "pose.x: 5000 is outside"),
        (_pose(theta="north"), "pose.theta: expected a number"),
        (_pose(id=True), "pose.id: expected an integer"),
        (_pose(id=-1), "pose.id"),
        (_pose(id=0), "pose.id"),
        (_pose(frame=1.5), "pose.frame"),
        (msgpack.packb({"ver": SCHEMA_VERSION, "id": 2}), "pose.t: missing"),
        (b"\x00" * 70_000, "exceeds"),
    ],
)
def test_bad_poses_are_refused_with_the_field_named(payload: bytes, names: str) -> None:
    with pytest.raises(ProtocolError, match=names.replace("(", r"\(")):
        decode("pose", payload)


def test_a_pose_on_another_robots_key_is_refused() -> None:
    with pytest.raises(ProtocolError, match="robot 3"):
        decode_robot("pose", PoseMsg(2, T, 1, 0.0, 0.0, 0.0).encode(), 3)


def test_bad_missions_are_refused() -> None:
    good = MissionMsg.of(load_scenario("swarm_obstacle").mission, T).to_wire()
    cases = {
        "overlapping slots": {
            **good,
            "formation": {**good["formation"], "offsets": [[0, 0], [0, 0], [1, 1]]},
        },
        "leader off origin": {
            **good,
            "formation": {**good["formation"], "offsets": [[1, 0], [0, 1], [1, 1]]},
        },
        "parent after child": {**good, "formation": {**good["formation"], "parents": [[], [2], [0]]}},
        "nan goal": {**good, "route": [[math.nan, 1.0]]},
        "zero cruise": {**good, "cruise_speed_mps": 0.0},
        "unknown path": {**good, "route": [], "path": {"kind": "spiral", "params": [1, 2, 3, 4]}},
        "path and route": {**good, "path": {"kind": "line", "params": [0, 0, 0, 0.1]}},
        "negative radius": {**good, "route": [], "path": {"kind": "circle", "params": [0, 0, -1, 0.1, 1, 0]}},
    }
    for label, data in cases.items():
        with pytest.raises(ProtocolError):
            decode("mission", msgpack.packb(data))
            pytest.fail(label)


@pytest.mark.parametrize(
    ("rows", "names"),
    [
        ([[1, 0.0, 0.0]], r"poses\[0\]: expected \[id, x, y, theta\]"),
        ([[1, math.nan, 0.0, 0.0]], r"poses\[0\].x: nan"),
        ([[0, 0.0, 0.0, 0.0]], r"poses\[0\].id"),
        ([[1.5, 0.0, 0.0, 0.0]], r"poses\[0\].id: expected an integer"),
        ([[1, 0.0, 0.0, 0.0], [1, 1.0, 1.0, 0.0]], "robot 1 appears twice"),
        ("everyone", "expected a list"),
    ],
)
def test_bad_frames_are_refused(rows: object, names: str) -> None:
    data = {"ver": SCHEMA_VERSION, "t": T, "frame": 1, "source": "cam", "poses": rows}
    with pytest.raises(ProtocolError, match=names):
        decode("frame", msgpack.packb(data))


def test_a_frame_is_the_same_poses_as_the_pose_keys() -> None:
    poses = [PoseMsg(3, T, 9, 1.0, 2.0, 0.5), PoseMsg(4, T, 9, -1.0, 0.5, -2.0)]
    frame = decode("frame", FrameMsg.of("world", T, 9, poses).encode())
    assert frame.pose_msgs() == poses


def test_keys_and_topics() -> None:
    k = Keys("lab")
    assert k.pose(3) == "swarm/lab/robot/3/pose"
    assert k.topic_of("swarm/lab/robot/3/state") == ("state", 3)
    assert k.topic_of("swarm/lab/mission") == ("mission", None)
    assert k.topic_of("swarm/lab/alive/12") == ("alive", 12)
    for bad in (
        "swarm/lab/robot/x/pose",
        "swarm/lab/robot/3/cmd",
        "swarm/other/mission",
        "swarm/lab/robot/99999999/pose",
    ):
        assert k.topic_of(bad) is None
    assert topic_of_key("swarm/lab/robot/3/truth") == ("lab", "truth", 3)
    with pytest.raises(ValueError, match="swarm name"):
        Keys("a/b")
    with pytest.raises(ValueError, match="swarm name"):
        Keys("*")


def test_json_schemas_describe_every_field() -> None:
    for topic, kind in MESSAGES.items():
        schema = kind.json_schema()
        json.dumps(schema)
        sample = next(m for m in samples() if topic == m.TOPIC)
        assert set(schema["required"]) == set(sample.to_wire()), topic


def test_zenoh_cli_codec() -> None:
    state = samples()[3]
    line = cli_decode("swarm/t/robot/2/state", state.encode())
    assert json.loads(line)["mode"] == "formation" and "\n" not in line
    estop = cli_encode("swarm/t/estop", json.dumps(EstopMsg(T, True, "cli").to_wire()))
    assert decode("estop", estop) == EstopMsg(T, True, "cli")
