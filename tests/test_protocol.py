"""The wire protocol: keys, round trips, and that every kind of bad message is refused by name."""

from __future__ import annotations

import base64
import json
import math
import typing

import jsonschema
import msgpack
import pytest

from runtime.files import load_scenario
from shared.protocol import (
    MESSAGES,
    SCHEMA_VERSION,
    CameraMsg,
    ClockMsg,
    EstopMsg,
    FrameMsg,
    ImageMsg,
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
        WheelsMsg(2, T, 0.1, -0.1, "", (0.4, -0.35)),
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
        ObstaclesMsg.of(T, scenario.obstacles, scenario.arena.bounds),
        MissionMsg.of(scenario.mission, T),
        MissionMsg.of(load_scenario("track_single").mission, T),
        EstopMsg(T, True, "operator"),
        FrameMsg(T, 7, "world", ((1, 1.0, 2.0, 0.1), (2, 1.5, -0.25, 3.0))),
        FrameMsg(T, 8, "camera0", ()),
        CameraMsg(T, "usb:0", "retrying", 120, 0.0, 4.2, 6.9, 0, 0, 3, 2, "no frame from /dev/video0"),
        CameraMsg(
            T, "render", "degraded", 9, 30.0, 4.2, 6.9, 2, 0, 0, 0, "robots 4 not seen", 3, (4,), 5.2, 1.9
        ),
        ClockMsg(T, "world"),
        *_pictures(),
    ]


def _pictures() -> list[object]:
    return [
        ImageMsg(
            T, 9, "render", 320, 240, 0.5, b"\xff\xd8jpeg", ((3, 10.5, 20.0, 14.0, 21.0, 1.0, 0.5, 0.1),)
        ),
        ImageMsg(T, 10, "usb:0", 64, 48, 0.1, b"", (), ((1.0, 2.0),), ((30.0, 20.0, 7.5),)),
    ]


@pytest.mark.parametrize("message", samples(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips(message) -> None:
    back = decode(message.TOPIC, message.encode())
    assert back == message


def _mutations(wire: dict) -> list[tuple[str, dict]]:
    """Every field of a wire map, and every field of its nested maps, replaced by odd values."""
    odd = (None, True, 0, 1, -1, 2.5, 7.0, 1e301, -1e301, "", "formation", "x" * 300, [], [1.0] * 5, {})
    out = [("extra key", {**wire, "later": 1}), ("no version", {k: v for k, v in wire.items() if k != "ver"})]
    for key, value in wire.items():
        out.append((f"without {key}", {k: v for k, v in wire.items() if k != key}))
        out += [(f"{key}={v!r}", {**wire, key: v}) for v in odd]
        if isinstance(value, dict):
            for inner in value:
                out += [(f"{key}.{inner}={v!r}", {**wire, key: {**value, inner: v}}) for v in odd]
    return out


def _unbase64(text: str) -> bytes | None:
    try:
        return base64.b64decode(text, validate=True)
    except ValueError:
        return None


def _schema_accepts(validator: jsonschema.protocols.Validator, data: dict) -> bool:
    return not any(True for _ in validator.iter_errors(data))


@pytest.mark.parametrize("message", samples(), ids=lambda m: type(m).__name__)
def test_the_decoder_decides_as_the_published_json_schema(message) -> None:
    """Every message validates against the JSON schema its recordings carry, and on odd values the
        decoder and that schema agree, but where JSON Schema cannot say it: a float with an integral value
        is an "integer" to JSON Schema and not to the decoder, text that is not base64 in a bytes field (JSON
    Schema does not assert a content encoding), and the cross-field checks (a mission's
        formation and path, a frame's unique ids) are the decoder's own."""
    kind = type(message)
    validator = jsonschema.Draft202012Validator(kind.json_schema())
    assert _schema_accepts(validator, json.loads(message.encode_json()))
    accepted = refused = 0
    wire = json.loads(message.encode_json())
    binary = {k: getattr(message, k) for k in wire if isinstance(getattr(message, k, None), bytes)}
    for label, data in _mutations(wire):
        # JSON carries bytes as base64 text and msgpack as bytes: text that is base64 goes as bytes
        raw = {
            k: _unbase64(data[k])
            for k in binary
            if isinstance(data.get(k), str) and _unbase64(data[k]) is not None
        }
        payload = msgpack.packb({**data, **raw}, use_bin_type=True)
        try:
            decode(kind.TOPIC, payload)
            decided = True
        except ProtocolError:
            decided = False
        if decided:
            accepted += 1
            assert _schema_accepts(validator, data), f"{label}: decoded, but the schema refuses it"
        else:
            refused += 1
            if _schema_accepts(validator, data):  # only what JSON Schema cannot express
                integral = any(mark in label for mark in ("7.0", "=0", "=1", "=-1", "=[1.0"))
                not_base64 = label.split("=")[0] in binary  # JSON Schema does not assert contentEncoding
                assert integral or not_base64 or kind in (MissionMsg, FrameMsg), (
                    f"{label}: refused, the schema accepts it"
                )
    assert accepted >= 2 and refused >= 10, (accepted, refused)  # the test can tell both outcomes


def test_every_float_field_has_both_bounds_so_nan_and_infinities_are_refused() -> None:
    """msgspec's bare float takes NaN and +-inf; only a lower and an upper bound together refuse all three."""

    def floats(annotation: object, where: str) -> list[str]:
        origin, args = typing.get_origin(annotation), typing.get_args(annotation)
        if origin is typing.Annotated:
            base, *metas = args
            if base is float:
                bounds = {k for m in metas for k in ("ge", "le") if getattr(m, k, None) is not None}
                return [] if bounds == {"ge", "le"} else [where]
            return floats(base, where)
        if annotation is float:
            return [where]
        if typing.is_typeddict(annotation):
            hints = typing.get_type_hints(annotation, include_extras=True)
            return [bad for name, hint in hints.items() for bad in floats(hint, f"{where}.{name}")]
        return [bad for arg in args for bad in floats(arg, where)]

    unbounded = []
    for topic, kind in MESSAGES.items():
        hints = typing.get_type_hints(kind, include_extras=True)
        unbounded += [
            bad for name in kind.__struct_fields__ for bad in floats(hints[name], f"{topic}.{name}")
        ]
    assert unbounded == []
    for value in (math.nan, math.inf, -math.inf):
        for topic, field in (
            ("pose", "x"),
            ("state", "omega"),
            ("camera", "fps"),
            ("mission", "cruise_speed_mps"),
        ):
            wire = next(m for m in samples() if topic == m.TOPIC).to_wire()
            with pytest.raises(ProtocolError, match=f"{topic}.{field}: .*got {value}"):
                decode(topic, msgpack.packb({**wire, field: value}, use_bin_type=True))


def test_a_payload_nested_too_deeply_is_refused_not_raised() -> None:
    """msgspec parses nested arrays recursively, even in a field it then ignores."""
    packed = msgpack.packb({**PoseMsg(2, T, 7, 1.5, -0.25, 3.0).to_wire(), "later": "HOLE"})
    deep = packed.replace(msgpack.packb("HOLE"), b"\x91" * 20_000 + b"\x01")  # [[[... 1 ...]]]
    with pytest.raises(ProtocolError, match=r"pose: not msgpack: nested too deeply"):
        decode("pose", deep)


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
        (msgpack.packb([1, 2]), "Expected `object`, got `array`"),
        (_pose(ver=SCHEMA_VERSION + 1), "pose.ver: schema version 2, this build speaks 1"),
        (_pose(ver=None), "pose.ver"),
        (_pose(ver=True), "pose.ver"),
        (_pose(ver=1.0), "pose.ver"),
        (msgpack.packb({"id": 2, "t": T}), "pose.ver: missing"),
        (_pose(x=math.nan), "pose.x: Expected `float` >= -1000.0, got nan"),
        (_pose(y=math.inf), "pose.y: .*got inf"),
        (_pose(x=5000.0), "pose.x: Expected `float` <= 1000.0, got 5000.0"),
        (_pose(theta="north"), "pose.theta: Expected `float`, got `str`"),
        (_pose(id=True), "pose.id: Expected `int`, got `bool`"),
        (_pose(id=-1), "pose.id"),
        (_pose(id=0), "pose.id: Expected `int` >= 1, got 0"),
        (_pose(frame=1.5), "pose.frame: Expected `int`, got `float`"),
        (msgpack.packb({"ver": SCHEMA_VERSION, "id": 2}), "pose.t: missing"),
        (b"\x00" * 70_000, "exceeds"),
    ],
)
def test_bad_poses_are_refused_with_the_field_named(payload: bytes, names: str) -> None:
    with pytest.raises(ProtocolError, match=names.replace("(", r"\(").replace("[", r"\[")):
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
        ([[1, 0.0, 0.0]], r"frame.poses\[0\]: Expected `array` of length 4, got 3"),
        ([[1, math.nan, 0.0, 0.0]], r"frame.poses\[0\].x: .*got nan"),
        ([[0, 0.0, 0.0, 0.0]], r"frame.poses\[0\].id: Expected `int` >= 1"),
        ([[1.5, 0.0, 0.0, 0.0]], r"frame.poses\[0\].id: Expected `int`, got `float`"),
        ([[1, 0.0, 0.0, 0.0], [1, 1.0, 1.0, 0.0]], r"frame.poses\[1\].id: robot 1 appears twice"),
        ("everyone", r"frame.poses: Expected `array`, got `str`"),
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
        optional = {name for name in schema["properties"] if name not in schema["required"]} - {"ver"}
        assert set(schema["required"]) | optional == set(sample.to_wire()), topic
        assert schema["properties"]["ver"] == {"const": SCHEMA_VERSION, "description": "schema version"}
        assert schema["title"] == f"zenoh-swarm {topic} v{SCHEMA_VERSION}"


def test_zenoh_cli_codec() -> None:
    state = next(m for m in samples() if isinstance(m, StateMsg))
    line = cli_decode("swarm/t/robot/2/state", state.encode())
    assert json.loads(line)["mode"] == "formation" and "\n" not in line
    estop = cli_encode("swarm/t/estop", json.dumps(EstopMsg(T, True, "cli").to_wire()))
    assert decode("estop", estop) == EstopMsg(T, True, "cli")
