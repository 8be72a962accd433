"""Foxglove, live and recorded (issue 13, item 11).

A client speaking Foxglove's WebSocket protocol (foxglove.sdk.v1, with the `websockets` library)
subscribes to `swarm foxglove` serving a live swarm: world, render camera, three peers.  What it gets
is decoded with Foxglove's published protobuf schemas (foxglove-schemas-protobuf), not the SDK that
encoded it, and a recording's scene channels are checked against the same schemas.
"""

from __future__ import annotations

import json
import math
import struct
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf import (
    CompressedImage_pb2,
    FrameTransforms_pb2,
    ImageAnnotations_pb2,
    SceneUpdate_pb2,
)
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from rig import Rig
from websockets.sync.client import connect

from camera_node.calib import virtual_camera
from camera_node.detect import make_detector
from camera_node.picture import Picture
from camera_node.render import Renderer
from camera_node.sources import Frame
from runtime.files import load_scenario, resolve
from runtime.net import local_endpoint
from shared.protocol import Keys, StateMsg, decode_json
from tools import foxglove as fx
from tools.recording import Recorder, write_sim_recording
from tools.sim import run

SCENARIO = "swarm_obstacle"
OFFICIAL = {
    "foxglove.SceneUpdate": SceneUpdate_pb2.SceneUpdate,
    "foxglove.FrameTransforms": FrameTransforms_pb2.FrameTransforms,
    "foxglove.CompressedImage": CompressedImage_pb2.CompressedImage,
    "foxglove.ImageAnnotations": ImageAnnotations_pb2.ImageAnnotations,
}
SCHEMA_OF_TOPIC = {topic: f"foxglove.{kind.__name__}" for topic, kind in fx.TOPICS.items()}


def _decode(schema: str, payload: bytes):
    """Parse with Foxglove's published schema; a payload with fields that schema does not know fails."""
    message = OFFICIAL[schema].FromString(payload)
    _no_unknown_fields(message)
    return message


def _no_unknown_fields(message) -> None:
    from google.protobuf import unknown_fields

    assert len(unknown_fields.UnknownFieldSet(message)) == 0, type(message).__name__
    for field, value in message.ListFields():
        if field.type != field.TYPE_MESSAGE:
            continue
        for item in value if field.is_repeated else [value]:
            _no_unknown_fields(item)


def _same_schema(name: str, data: bytes) -> None:
    """The schema a channel carries describes `name` as Foxglove's published one does, field by field."""
    files = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    carried = message_factory.GetMessageClass(pool.FindMessageTypeByName(name)).DESCRIPTOR
    official = OFFICIAL[name].DESCRIPTOR

    def fields(d) -> set[tuple]:
        return {
            (f.name, f.number, f.type, f.message_type.full_name if f.message_type else "") for f in d.fields
        }

    seen: set[str] = set()

    def compare(a, b) -> None:
        if a.full_name in seen:
            return
        seen.add(a.full_name)
        assert fields(a) == fields(b), a.full_name
        for fa in a.fields:
            if fa.message_type is not None:
                compare(fa.message_type, b.fields_by_name[fa.name].message_type)

    compare(carried, official)


# ---------------------------------------------------------------------------------------------------
# Live: a Foxglove WebSocket client against `swarm foxglove`


class FoxgloveClient:
    """The client side of Foxglove's WebSocket protocol: advertisements in, subscriptions out, binary message
    data (opcode 1, subscription id u32, log time u64, payload) in."""

    SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # (the SDK's name now, and the old one)

    def __init__(self, url: str, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.ws = connect(url, subprotocols=list(self.SUBPROTOCOLS), open_timeout=2.0).__enter__()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        assert self.ws.subprotocol in self.SUBPROTOCOLS
        self.channels: dict[int, dict] = {}
        self.server_info: dict = {}
        self.subscribed: dict[int, dict] = {}  # subscription id -> channel

    def pump(self, until, timeout_s: float) -> list[tuple[dict, int, bytes]]:
        """Read until `until(got)` holds: every message data frame of a subscription, with its channel."""
        got: list[tuple[dict, int, bytes]] = []
        deadline = time.monotonic() + timeout_s
        while not until(got):
            left = deadline - time.monotonic()
            advertised = sorted(c["topic"] for c in self.channels.values())
            came = sorted({c["topic"] for c, _, _ in got})
            assert left > 0, f"timed out; got {came}, advertised {advertised}"
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                self._on_text(json.loads(frame))
            elif frame[0] == 1:
                sub, log_ns = struct.unpack_from("<IQ", frame, 1)
                got.append((self.subscribed[sub], log_ns, frame[13:]))
        return got

    def _on_text(self, op: dict) -> None:
        if op["op"] == "serverInfo":
            self.server_info = op
        elif op["op"] == "advertise":
            for channel in op["channels"]:
                self.channels[channel["id"]] = channel

    def subscribe(self, topics: list[str]) -> None:
        wanted = [c for c in self.channels.values() if c["topic"] in topics]
        subs = [{"id": 100 + k, "channelId": c["id"]} for k, c in enumerate(wanted)]
        self.subscribed.update({s["id"]: c for s, c in zip(subs, wanted, strict=True)})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        self.ws.close()


@pytest.mark.xdist_group("heavy")
def test_a_foxglove_client_gets_the_live_scene_and_the_camera_picture(
    tmp_path: Path, port_block: int
) -> None:
    rig = Rig(tmp_path, port_block, load_scenario(SCENARIO), str(resolve(SCENARIO)))
    ws_port = port_block + 35
    try:
        rig.start_world(camera="none")
        rig.start_camera(image_hz=5.0)
        for rid in rig.scenario.robot_ids:
            rig.start_peer(rid)
        rig.spawn(
            "foxglove",
            ["foxglove", "--swarm", rig.keys.swarm, "--port", str(ws_port),
             "--connect", rig.seed, "--listen", local_endpoint(port_block + 25)],
        )  # fmt: skip
        rig.wait_for(lambda: set(rig.scenario.robot_ids) <= rig.live(), 20.0, "every peer's token")
        rig.publish_mission(seq=1)
        client = FoxgloveClient(f"ws://127.0.0.1:{ws_port}")
        try:
            scene_topics = list(fx.TOPICS)
            state_key = rig.keys.state(1)
            client.pump(
                lambda _: {*scene_topics, state_key} <= {c["topic"] for c in client.channels.values()}, 30.0
            )
            assert client.server_info["name"] == f"zenoh-swarm {rig.keys.swarm}"
            for channel in client.channels.values():
                if channel["topic"] in fx.TOPICS:
                    assert channel["encoding"] == "protobuf"
                    assert channel["schemaName"] == SCHEMA_OF_TOPIC[channel["topic"]]
                    _same_schema(channel["schemaName"], _b64(channel["schema"]))
            client.subscribe([*scene_topics, state_key])

            def enough(got) -> bool:
                topics = [c["topic"] for c, _, _ in got]
                robots = {_robot_id(p) for c, _, p in got if c["topic"] == fx.ROBOTS}
                return robots >= {1, 2, 3} and all(t in topics for t in [*scene_topics, state_key])

            got = client.pump(enough, 20.0)
        finally:
            client.close()
        truth = rig.latest_truth()
    finally:
        codes = rig.close()
    assert codes.get("foxglove") == 0, (tmp_path / "foxglove.log").read_text()[-2000:]
    _check_live(got, truth, state_key)


def _b64(text: str) -> bytes:
    import base64

    return base64.b64decode(text)


def _robot_id(payload: bytes) -> int | None:
    update = SceneUpdate_pb2.SceneUpdate.FromString(payload)
    ids = [e.id for e in update.entities if e.id.startswith("robot/")]
    return int(ids[0].split("/")[1]) if ids else None


def _check_live(got, truth, state_key: str) -> None:
    by_topic: dict[str, list] = {}
    for channel, log_ns, payload in got:
        if channel["topic"] == state_key:
            state = decode_json("state", payload)
            assert isinstance(state, StateMsg) and state.id == 1  # the plain JSON channel as recorded
            continue
        by_topic.setdefault(channel["topic"], []).append(_decode(SCHEMA_OF_TOPIC[channel["topic"]], payload))
        assert abs(log_ns / 1e9 - time.time()) < 60.0
    for tf in by_topic[fx.TF]:
        for t in tf.transforms:
            rid = int(t.child_frame_id.removeprefix("robot_"))
            assert t.parent_frame_id == "floor" and rid in truth
            assert math.hypot(t.translation.x - truth[rid].x, t.translation.y - truth[rid].y) < 0.5
            assert abs(t.rotation.x) < 1e-9 and abs(t.rotation.z**2 + t.rotation.w**2 - 1.0) < 1e-6
    for update in by_topic[fx.ROBOTS]:
        (entity,) = update.entities
        assert entity.frame_id == entity.id.replace("robot/", "robot_") and entity.frame_locked
        assert len(entity.cylinders) == 1 and len(entity.arrows) == 1 and entity.texts[0].text
    world = by_topic[fx.WORLD][-1]
    names = {e.id for e in world.entities}
    assert "arena" in names and any(n.startswith("obstacle/") for n in names)
    obstacle = next(e for e in world.entities if e.id.startswith("obstacle/"))
    assert len(obstacle.cylinders) == 1 and len(obstacle.lines) == 2  # safety circle and limit cycle
    mission = by_topic[fx.MISSION][-1]
    route = next(e for e in mission.entities if e.id == "route")
    assert route.lines and route.spheres and "mission 1" in route.texts[0].text
    slots = next(e for e in mission.entities if e.id == "slots")
    assert len(slots.spheres) == 2
    image = by_topic[fx.IMAGE][-1]
    assert image.format == "jpeg" and image.frame_id == "camera"
    picture = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)
    assert picture is not None and picture.shape[1] == 640
    notes = by_topic[fx.ANNOTATIONS][-1]
    assert len(notes.texts) == 3 and len(notes.points) == 3 and len(notes.circles) >= 6
    for text in notes.texts:
        assert 0 <= text.position.x <= picture.shape[1] + 10 and 0 <= text.position.y <= picture.shape[0]


# ---------------------------------------------------------------------------------------------------
# Recorded: the scene channels of an .mcap


def _picture_messages(count: int) -> list:
    """Camera pictures made by the real pipeline: rendered frames, the tag detector, `Picture`."""
    calib = virtual_camera((0.0, 0.0, 2.5, 2.0), (640, 480))
    renderer, detector = Renderer(calib), make_detector("tags", calib)
    picture, rng = Picture(calib, "render", 320), np.random.default_rng(3)
    out = []
    for k in range(count):
        scene = [(1, 0.5 + 0.05 * k, 0.5, 0.0), (2, 1.8, 1.5, 2.0)]
        image = renderer.render(scene, (), rng)
        out.append(picture.message(Frame(k + 1, 1.7e9 + k, image), detector.detect(image)))
    return out


def test_a_recording_carries_the_scene_in_foxglove_schemas(tmp_path: Path) -> None:
    scenario = load_scenario(SCENARIO)
    scenario = replace(scenario, sim=replace(scenario.sim, duration_s=6.0))
    path = write_sim_recording(run(scenario), scenario, tmp_path / "sim.mcap")
    camera = tmp_path / "camera.mcap"
    keys = Keys("sim")
    with Recorder(camera, {}) as recorder:
        for message in _picture_messages(3):
            assert recorder.write_message(keys.image, message, round(message.t * 1e9))
    seen: dict[str, list] = {}
    for file in (path, camera):
        with file.open("rb") as handle:
            reader = make_reader(handle)
            summary = reader.get_summary()
            assert summary is not None
            for schema in summary.schemas.values():
                if schema.encoding == "protobuf":
                    _same_schema(schema.name, schema.data)
            for schema, channel, message in reader.iter_messages():
                if channel.message_encoding != "protobuf":
                    continue
                assert SCHEMA_OF_TOPIC[channel.topic] == schema.name
                seen.setdefault(channel.topic, []).append(_decode(schema.name, message.data))
    assert set(seen) == set(fx.TOPICS)
    ids = {e.id for u in seen[fx.ROBOTS] for e in u.entities}
    assert ids == {f"robot/{rid}" for rid in scenario.robot_ids}
    per_robot = len(seen[fx.ROBOTS]) / len(scenario.robot_ids)
    assert 0.8 * fx.SCENE_HZ * 6.0 <= per_robot <= 1.1 * fx.SCENE_HZ * 6.0 + 1  # at most SCENE_HZ
    assert len(seen[fx.IMAGE]) == len(seen[fx.ANNOTATIONS]) == 3
    for image, notes in zip(seen[fx.IMAGE], seen[fx.ANNOTATIONS], strict=True):
        assert cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR).shape == (240, 320, 3)
        assert image.timestamp == notes.timestamp and len(notes.texts) == 2
