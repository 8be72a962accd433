"""Foxglove: the live swarm, and every recording, as Foxglove's 3D and Image panels read them.

`Scene` turns swarm messages into Foxglove's own schemas, one translation for both uses:

* `swarm foxglove` (`serve`) feeds it every sample it hears on Zenoh and logs what it returns through
  the Foxglove SDK's WebSocket server, beside the plain JSON channels (one per key, as in a recording);
* the recorder (`tools.recording.Recorder`) feeds it every message it writes and stores what it returns
  as protobuf channels with the SDK's schemas, so an `.mcap` opens in Foxglove as the live view does.

The channels:

| topic | schema | what |
|---|---|---|
| ``/tf`` | FrameTransforms | ``floor`` -> ``robot_<id>``: each robot's filtered pose |
| ``/swarm/robots`` | SceneUpdate | each robot in its own frame: body, heading, id, role and mode |
| ``/swarm/mission`` | SceneUpdate | the route and goal (or the path), and the formation's slots |
| ``/swarm/world`` | SceneUpdate | the arena, each obstacle with its safety circle and limit cycle |
| ``/camera/image`` | CompressedImage | the camera's picture (``swarm camera --image-hz``) |
| ``/camera/annotations`` | ImageAnnotations | what it found there: features, ids, headings, obstacles |

Robots and slots are sent at most `SCENE_HZ` times a second each (Foxglove needs no more, and a
recording stays small); the world and the mission whenever they change and once a second besides, so
that a viewer joining late, or seeking in a recording, has them within a second.  A robot's entity
lives `ROBOT_LIFETIME_S`: one that stops reporting fades from the scene instead of standing there.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import foxglove.messages as fm

from shared.control.tracking import drawn_path
from shared.geometry import rotate
from shared.protocol import ImageMsg, Message, MissionMsg, ObstaclesMsg, StateMsg

FLOOR_FRAME = "floor"
CAMERA_FRAME = "camera"
TF = "/tf"
ROBOTS = "/swarm/robots"
MISSION = "/swarm/mission"
WORLD = "/swarm/world"
IMAGE = "/camera/image"
ANNOTATIONS = "/camera/annotations"
TOPICS: dict[str, type] = {
    TF: fm.FrameTransforms,
    ROBOTS: fm.SceneUpdate,
    MISSION: fm.SceneUpdate,
    WORLD: fm.SceneUpdate,
    IMAGE: fm.CompressedImage,
    ANNOTATIONS: fm.ImageAnnotations,
}
SCENE_HZ = 10.0
REFRESH_S = 1.0
ROBOT_LIFETIME_S = 1.0
BODY_HEIGHT_M = 0.07

ROLE_RGB = {"leader": (0.96, 0.65, 0.14), "follower": (0.22, 0.74, 0.97), "none": (0.55, 0.59, 0.66)}
SLOT_RGB = (0.22, 0.74, 0.97)
ROUTE_RGB = (0.29, 0.87, 0.5)
OBSTACLE_RGB = (0.3, 0.33, 0.38)
SAFETY_RGB = (0.97, 0.44, 0.44)
CYCLE_RGB = (0.75, 0.52, 0.99)
ARENA_RGB = (0.6, 0.65, 0.72)

Emitted = tuple[str, fm.FoxgloveMessage]
"""(topic, Foxglove message) to log."""


def _colour(rgb: tuple[float, float, float], a: float = 1.0) -> fm.Color:
    return fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


MAX_STAMP_S = 2**32 - 1
"""Foxglove's Timestamp counts seconds in 32 bits (to 2106); the protocol's times go further."""


def _stamp(t: float) -> fm.Timestamp:
    t = min(max(t, 0.0), float(MAX_STAMP_S))
    sec = math.floor(t)
    return fm.Timestamp(sec, min(999_999_999, round((t - sec) * 1e9)))


def _yaw(theta: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=_yaw(0.0))


def _ring(
    x: float, y: float, r: float, rgb: tuple[float, float, float], width: float = 0.01
) -> fm.LinePrimitive:
    points = [
        fm.Point3(x=x + r * math.cos(a), y=y + r * math.sin(a), z=0.002)
        for a in (2.0 * math.pi * k / 48 for k in range(48))
    ]
    return fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineLoop,
        pose=_pose(),
        thickness=width,
        points=points,
        color=_colour(rgb),
    )


def _polyline(points: list[tuple[float, float]], rgb: tuple[float, float, float]) -> fm.LinePrimitive:
    return fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineStrip,
        pose=_pose(),
        thickness=0.015,
        points=[fm.Point3(x=x, y=y, z=0.003) for x, y in points],
        color=_colour(rgb),
    )


def _label(text: str, z: float, x: float = 0.0, y: float = 0.0) -> fm.TextPrimitive:
    return fm.TextPrimitive(
        pose=_pose(x, y, z),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=_colour((1.0, 1.0, 1.0)),
        text=text,
    )


def _update(entities: list[fm.SceneEntity], replace: bool) -> fm.SceneUpdate:
    """A scene update; `replace` deletes the topic's older entities first (obstacles that went)."""
    deletions = [fm.SceneEntityDeletion(type=fm.SceneEntityDeletionType.All)] if replace else []
    return fm.SceneUpdate(deletions=deletions, entities=entities)


@dataclass
class Scene:
    """Swarm messages in (`take`), Foxglove messages out.  Not thread-safe: one feeder."""

    body_radius_m: float = 0.1
    _robot_sent: dict[int, float] = field(default_factory=dict)  # robot -> message time last sent
    _mission: MissionMsg | None = None
    _mission_sent: float = -math.inf
    _leader: StateMsg | None = None
    _obstacles: ObstaclesMsg | None = None
    _world_sent: float = -math.inf

    def take(self, message: Message) -> list[Emitted]:
        """What `message` changes in the Foxglove view (often nothing: a rate limit, or a topic it does
        not draw)."""
        if isinstance(message, StateMsg):
            return list(self._state(message))
        if isinstance(message, MissionMsg):
            if self._mission is None or message.seq != self._mission.seq:
                self._mission = message
                return [(MISSION, self._mission_scene(message.t))]
            return []
        if isinstance(message, ObstaclesMsg):
            changed = self._obstacles is None or (message.obstacles, message.floor) != (
                self._obstacles.obstacles,
                self._obstacles.floor,
            )
            self._obstacles = message
            if changed or message.t - self._world_sent >= REFRESH_S:
                self._world_sent = message.t
                return [(WORLD, self._world_scene(message))]
            return []
        if isinstance(message, ImageMsg):
            return [(IMAGE, _image(message)), (ANNOTATIONS, _annotations(message))]
        return []

    def _state(self, state: StateMsg) -> Iterator[Emitted]:
        if state.role == "leader":
            self._leader = state
        if state.t - self._robot_sent.get(state.id, -math.inf) < 1.0 / SCENE_HZ:
            return
        self._robot_sent[state.id] = state.t
        frame = f"robot_{state.id}"
        transform = fm.FrameTransform(
            timestamp=_stamp(state.t),
            parent_frame_id=FLOOR_FRAME,
            child_frame_id=frame,
            translation=fm.Vector3(x=state.x, y=state.y, z=0.0),
            rotation=_yaw(state.theta),
        )
        yield TF, fm.FrameTransforms(transforms=[transform])
        yield ROBOTS, _update([self._robot(state, frame)], replace=False)
        if (
            state.role == "leader"
            and self._mission is not None
            and state.t - self._mission_sent >= 1.0 / SCENE_HZ
        ):
            yield MISSION, self._mission_scene(state.t)

    def _robot(self, state: StateMsg, frame: str) -> fm.SceneEntity:
        r, rgb = self.body_radius_m, ROLE_RGB.get(state.role, ROLE_RGB["none"])
        stopped = f" · {state.reason}" if state.reason else ""
        return fm.SceneEntity(
            timestamp=_stamp(state.t),
            frame_id=frame,
            id=f"robot/{state.id}",
            lifetime=fm.Duration(int(ROBOT_LIFETIME_S), 0),
            frame_locked=True,
            metadata=[
                fm.KeyValuePair(key="role", value=state.role),
                fm.KeyValuePair(key="mode", value=state.mode),
                fm.KeyValuePair(key="mission_seq", value=str(state.mission_seq)),
            ],
            cylinders=[
                fm.CylinderPrimitive(
                    pose=_pose(z=BODY_HEIGHT_M / 2.0),
                    size=fm.Vector3(x=2.0 * r, y=2.0 * r, z=BODY_HEIGHT_M),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    color=_colour(rgb, 0.9),
                )
            ],
            arrows=[
                fm.ArrowPrimitive(
                    pose=_pose(z=BODY_HEIGHT_M + 0.01),
                    shaft_length=1.2 * r,
                    shaft_diameter=0.15 * r,
                    head_length=0.5 * r,
                    head_diameter=0.4 * r,
                    color=_colour((1.0, 1.0, 1.0)),
                )
            ],
            texts=[_label(f"{state.id} {state.role} · {state.mode}{stopped}", BODY_HEIGHT_M + 0.12)],
        )

    def _mission_scene(self, t: float) -> fm.SceneUpdate:
        """The route (or the path) and goal of the mission in force, and the slots about the leader."""
        self._mission_sent = t
        mission = self._mission
        assert mission is not None
        entities = []
        goal = mission.route[-1] if mission.route else None
        route = list(mission.route)
        if self._leader is not None and route:
            route.insert(0, (self._leader.x, self._leader.y))
        path = mission.to_mission().path
        lines = [_polyline([(float(x), float(y)) for x, y in drawn_path(path)], ROUTE_RGB)] if path else []
        if len(route) >= 2:
            lines.append(_polyline(route, ROUTE_RGB))
        spheres = [] if goal is None else [_sphere(goal[0], goal[1], 0.06, ROUTE_RGB)]
        texts = [] if goal is None else [_label(f"goal · mission {mission.seq}", 0.12, goal[0], goal[1])]
        arrows = []
        if goal is not None and mission.goal_heading is not None:  # the heading to arrive in
            pose = fm.Pose(
                position=fm.Vector3(x=goal[0], y=goal[1], z=0.01), orientation=_yaw(mission.goal_heading)
            )
            arrows.append(
                fm.ArrowPrimitive(
                    pose=pose,
                    shaft_length=0.2,
                    shaft_diameter=0.015,
                    head_length=0.06,
                    head_diameter=0.045,
                    color=_colour(ROUTE_RGB),
                )
            )
        entities.append(
            fm.SceneEntity(
                timestamp=_stamp(t),
                frame_id=FLOOR_FRAME,
                id="route",
                lines=lines,
                spheres=spheres,
                texts=texts,
                arrows=arrows,
            )
        )
        leader = self._leader
        if leader is not None and mission.running:
            slots = [
                _sphere(leader.x + rx, leader.y + ry, 0.05, SLOT_RGB)
                for rx, ry in (rotate(dx, dy, leader.theta) for dx, dy in mission.formation["offsets"][1:])
            ]
            entities.append(
                fm.SceneEntity(timestamp=_stamp(t), frame_id=FLOOR_FRAME, id="slots", spheres=slots)
            )
        return _update(entities, replace=True)

    def _world_scene(self, msg: ObstaclesMsg) -> fm.SceneUpdate:
        entities = []
        for k, o in enumerate(msg.to_obstacles()):
            entities.append(
                fm.SceneEntity(
                    timestamp=_stamp(msg.t),
                    frame_id=FLOOR_FRAME,
                    id=f"obstacle/{k}",
                    cylinders=[
                        fm.CylinderPrimitive(
                            pose=_pose(o.x, o.y, 0.05),
                            size=fm.Vector3(x=2.0 * o.radius_m, y=2.0 * o.radius_m, z=0.1),
                            bottom_scale=1.0,
                            top_scale=1.0,
                            color=_colour(OBSTACLE_RGB),
                        )
                    ],
                    lines=[
                        _ring(o.x, o.y, o.safety_radius_m, SAFETY_RGB),
                        _ring(o.x, o.y, o.cycle_radius_m, CYCLE_RGB),
                    ],
                )
            )
        if msg.floor is not None:
            x0, y0, x1, y1 = msg.floor
            arena = fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineLoop,
                pose=_pose(),
                thickness=0.02,
                points=[fm.Point3(x=x, y=y, z=0.001) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))],
                color=_colour(ARENA_RGB),
            )
            entities.append(
                fm.SceneEntity(timestamp=_stamp(msg.t), frame_id=FLOOR_FRAME, id="arena", lines=[arena])
            )
        return _update(entities, replace=True)


def _sphere(x: float, y: float, d: float, rgb: tuple[float, float, float]) -> fm.SpherePrimitive:
    return fm.SpherePrimitive(
        pose=_pose(x, y, d / 2.0), size=fm.Vector3(x=d, y=d, z=d), color=_colour(rgb, 0.8)
    )


def _image(msg: ImageMsg) -> fm.CompressedImage:
    return fm.CompressedImage(timestamp=_stamp(msg.t), frame_id=CAMERA_FRAME, data=msg.jpeg, format="jpeg")


def _annotations(msg: ImageMsg) -> fm.ImageAnnotations:
    """The camera's detections in the picture's pixels, as the dashboard draws them."""
    stamp, white, red = _stamp(msg.t), _colour((1.0, 1.0, 1.0)), _colour((0.97, 0.44, 0.44))
    circles = [
        fm.CircleAnnotation(
            timestamp=stamp, position=fm.Point2(x=u, y=v), diameter=6.0, thickness=1.0, outline_color=white
        )
        for u, v in msg.features
    ]
    circles += [
        fm.CircleAnnotation(
            timestamp=stamp,
            position=fm.Point2(x=u, y=v),
            diameter=2.0 * r,
            thickness=2.0,
            outline_color=_colour((0.98, 0.8, 0.08)),
        )
        for u, v, r in msg.obstacles
    ]
    headings = [
        fm.PointsAnnotation(
            timestamp=stamp,
            type=fm.PointsAnnotationType.LineList,
            points=[fm.Point2(x=u, y=v), fm.Point2(x=hu, y=hv)],
            outline_color=red,
            thickness=2.0,
        )
        for _, u, v, hu, hv, *_ in msg.robots
    ]
    texts = [
        fm.TextAnnotation(
            timestamp=stamp,
            position=fm.Point2(x=u + 5.0, y=v - 5.0),
            text=f"{rid} ({x:.2f}, {y:.2f}) {math.degrees(theta):.0f}°",
            font_size=12.0,
            text_color=white,
            background_color=_colour((0.0, 0.0, 0.0), 0.6),
        )
        for rid, u, v, _, _, x, y, theta in msg.robots
    ]
    return fm.ImageAnnotations(timestamp=stamp, circles=circles, points=headings, texts=texts)
