"""The wire protocol: key space, message schemas and the msgpack codec (docs/PROTOCOL.md).

Every message is a msgpack map with the schema version under ``"ver"``.  `decode` validates the version,
every field's type, finiteness and range, and raises `ProtocolError` naming the field; the shells count
and drop such messages, so nothing malformed reaches a filter, a control law or a motor.  Unknown extra
fields are ignored, so a newer sender with additional fields stays readable.

Times are seconds since the Unix epoch (the camera's capture time for poses): the peers, the world and
the camera share a clock (one machine, or NTP/chrony on hardware).
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import msgpack

from shared.agent import Mission
from shared.control.limit_cycle import Obstacle
from shared.control.tracking import CircleReference, FigureEightReference, LineReference, TimedReference
from shared.formations import FormationError, from_offsets
from shared.geometry import Pose, slot_init
from shared.record import MODES

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024
MAX_COORD_M = 1000.0
"""Floor coordinates beyond this are not an arena: the message is rejected."""
MAX_SPEED_MPS = 10.0
MAX_TURN_RPS = 100.0
MAX_ROBOT_ID = 65535
ROLES = ("leader", "follower", "none")
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class ProtocolError(ValueError):
    """A message that does not follow the schema; the text names the field and the problem."""


# ---------------------------------------------------------------------------------------------------
# Key space


@dataclass(frozen=True, slots=True)
class Keys:
    """The key expressions of one swarm (ARCHITECTURE.md): ``swarm/<name>/...``."""

    swarm: str

    def __post_init__(self) -> None:
        if not _NAME.match(self.swarm):
            raise ValueError(
                f"swarm name {self.swarm!r} must be 1-64 letters, digits, '_', '-' or '.' (no '/', '*')"
            )

    @property
    def root(self) -> str:
        return f"swarm/{self.swarm}"

    def robot(self, robot_id: int, topic: str) -> str:
        return f"{self.root}/robot/{robot_id}/{topic}"

    def pose(self, robot_id: int) -> str:
        return self.robot(robot_id, "pose")

    def state(self, robot_id: int) -> str:
        return self.robot(robot_id, "state")

    def wheels(self, robot_id: int) -> str:
        return self.robot(robot_id, "wheels")

    def truth(self, robot_id: int) -> str:
        return self.robot(robot_id, "truth")

    def alive(self, robot_id: int) -> str:
        return f"{self.root}/alive/{robot_id}"

    def all_robots(self, topic: str) -> str:
        return f"{self.root}/robot/*/{topic}"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/*"

    @property
    def obstacles(self) -> str:
        return f"{self.root}/obstacles"

    @property
    def mission(self) -> str:
        return f"{self.root}/mission"

    @property
    def estop(self) -> str:
        return f"{self.root}/estop"

    @property
    def frame(self) -> str:
        return f"{self.root}/frame"

    @property
    def camera(self) -> str:
        """Health of the camera node(s) that publish this swarm's poses."""
        return f"{self.root}/camera"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"

    def topic_of(self, key: str) -> tuple[str, int | None] | None:
        """(topic, robot id or None) of a key of this swarm, e.g. ("pose", 3) or ("mission", None)."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix) :].split("/")
        if len(parts) == 3 and parts[0] == "robot" and parts[2] in ROBOT_TOPICS:
            robot_id = _parse_id(parts[1])
            return (parts[2], robot_id) if robot_id is not None else None
        if len(parts) == 2 and parts[0] == "alive":
            robot_id = _parse_id(parts[1])
            return ("alive", robot_id) if robot_id is not None else None
        if len(parts) == 1 and parts[0] in SWARM_TOPICS:
            return parts[0], None
        return None


def _parse_id(text: str) -> int | None:
    if not text.isdigit() or len(text) > 5:
        return None
    value = int(text)
    return value if 1 <= value <= MAX_ROBOT_ID else None


def topic_of_key(key: str) -> tuple[str, str, int | None] | None:
    """(swarm name, topic, robot id) of any swarm key, for tools that watch every swarm."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "swarm" or not _NAME.match(parts[1]):
        return None
    found = Keys(parts[1]).topic_of(key)
    return None if found is None else (parts[1], found[0], found[1])


# ---------------------------------------------------------------------------------------------------
# Field checks (also the source of each message's JSON schema)


def _where(name: str, path: str) -> str:
    return f"{path}.{name}" if path else name


def _number(value: Any, name: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError(f"{name}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ProtocolError(f"{name}: {value} is not finite")
    if not lo <= value <= hi:
        raise ProtocolError(f"{name}: {value:g} is outside [{lo:g}, {hi:g}]")
    return value


def _integer(value: Any, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{name}: expected an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise ProtocolError(f"{name}: {value} is outside [{lo}, {hi}]")
    return value


@dataclass(frozen=True, slots=True)
class Num:
    lo: float = -math.inf
    hi: float = math.inf

    def check(self, value: Any, name: str) -> float:
        # Fast path for the common case (decoding is hot): a finite float in range; NaN fails the
        # comparisons and infinities the +-1e300 bound, and the slow path then names the problem.
        if type(value) is float and -1e300 < value < 1e300 and self.lo <= value <= self.hi:
            return value
        return _number(value, name, self.lo, self.hi)

    def fast(self, v: str) -> str:
        """Source of a test that `v` passes unchanged (see `_fast_decoder`)."""
        lo, hi = max(self.lo, -1e300), min(self.hi, 1e300)
        return f"type({v}) is float and {lo!r} <= {v} <= {hi!r}"

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "number"}
        if math.isfinite(self.lo):
            out["minimum"] = self.lo
        if math.isfinite(self.hi):
            out["maximum"] = self.hi
        return out


@dataclass(frozen=True, slots=True)
class Int:
    lo: int = 0
    hi: int = 2**62

    def check(self, value: Any, name: str) -> int:
        if type(value) is int and self.lo <= value <= self.hi:
            return value
        return _integer(value, name, self.lo, self.hi)

    def fast(self, v: str) -> str:
        return f"type({v}) is int and {self.lo!r} <= {v} <= {self.hi!r}"

    def schema(self) -> dict[str, Any]:
        return {"type": "integer", "minimum": self.lo, "maximum": self.hi}


@dataclass(frozen=True, slots=True)
class Bool:
    def check(self, value: Any, name: str) -> bool:
        if not isinstance(value, bool):
            raise ProtocolError(f"{name}: expected true or false, got {type(value).__name__}")
        return value

    def fast(self, v: str) -> str:
        return f"type({v}) is bool"

    def schema(self) -> dict[str, Any]:
        return {"type": "boolean"}


@dataclass(frozen=True, slots=True)
class Str:
    choices: tuple[str, ...] | None = None
    max_len: int = 200

    def check(self, value: Any, name: str) -> str:
        if not isinstance(value, str):
            raise ProtocolError(f"{name}: expected a string, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise ProtocolError(f"{name}: longer than {self.max_len} characters")
        if self.choices is not None and value not in self.choices:
            raise ProtocolError(f"{name}: {value!r} is not one of {', '.join(self.choices)}")
        return value

    def fast(self, v: str) -> str:
        if self.choices is not None:
            choices = "{" + ", ".join(map(repr, self.choices)) + "}"  # a constant frozenset once compiled
            return f"type({v}) is str and len({v}) <= {self.max_len!r} and {v} in {choices}"
        return f"type({v}) is str and len({v}) <= {self.max_len!r}"

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "string", "maxLength": self.max_len}
        if self.choices is not None:
            out["enum"] = list(self.choices)
        return out


@dataclass(frozen=True, slots=True)
class Optional:
    inner: Any

    def check(self, value: Any, name: str) -> Any:
        return None if value is None else self.inner.check(value, name)

    def fast(self, v: str) -> str | None:
        inner = getattr(self.inner, "fast", None)
        return None if inner is None or inner(v) is None else f"{v} is None or ({inner(v)})"

    def schema(self) -> dict[str, Any]:
        return {"anyOf": [self.inner.schema(), {"type": "null"}]}


@dataclass(frozen=True, slots=True)
class Array:
    item: Any
    min_len: int = 0
    max_len: int = 1000

    def check(self, value: Any, name: str) -> tuple[Any, ...]:
        test = _predicate(self.item) if hasattr(self.item, "fast") else None
        if (
            test is not None
            and type(value) is list
            and self.min_len <= len(value) <= self.max_len
            and all(map(test, value))
        ):
            return tuple(value)  # every item as its check returns it
        if not isinstance(value, list | tuple):
            raise ProtocolError(f"{name}: expected a list, got {type(value).__name__}")
        if not self.min_len <= len(value) <= self.max_len:
            raise ProtocolError(f"{name}: has {len(value)} items, needs {self.min_len} to {self.max_len}")
        return tuple(self.item.check(v, f"{name}[{i}]") for i, v in enumerate(value))

    def schema(self) -> dict[str, Any]:
        return {
            "type": "array",
            "items": self.item.schema(),
            "minItems": self.min_len,
            "maxItems": self.max_len,
        }


@dataclass(frozen=True, slots=True)
class Map:
    """A nested map with fixed fields, e.g. the health block of a state."""

    spec: dict[str, Any]

    def check(self, value: Any, name: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise ProtocolError(f"{name}: expected a map, got {type(value).__name__}")
        out = {}
        for key, check in self.spec.items():
            if key not in value:
                raise ProtocolError(f"{name}.{key}: missing")
            out[key] = check.check(value[key], f"{name}.{key}")
        return out

    def schema(self) -> dict[str, Any]:
        return {
            "type": "object",
            "properties": {k: c.schema() for k, c in self.spec.items()},
            "required": list(self.spec),
        }


COORD = Num(-MAX_COORD_M, MAX_COORD_M)
ANGLE = Num(-4.0 * math.pi, 4.0 * math.pi)
TIME = Num(0.0, 1e11)
ROBOT_ID = Int(1, MAX_ROBOT_ID)
POINT = Array(COORD, 2, 2)


def spec(check: Any, doc: str = "") -> Any:
    """A message field with its wire check (and a description for the JSON schema)."""
    return field(metadata={"check": check, "doc": doc})


class Message:
    """Base of the wire messages: a frozen dataclass whose fields carry their checks."""

    TOPIC: ClassVar[str]

    def to_wire(self) -> dict[str, Any]:
        """The wire map with plain lists (for JSON); `encode` packs the same map without copying."""
        out: dict[str, Any] = {"ver": SCHEMA_VERSION}
        for key, _, _ in _checks(type(self)):
            out[key] = _plain(getattr(self, key))
        return out

    def encode(self) -> bytes:
        return _packb(_fast_encoder(type(self))(self))

    @classmethod
    def from_wire(cls, data: Any) -> Message:
        message = _fast_decoder(cls)(data)  # the common case, in one generated pass
        if message is None:
            message = cls._checked_from_wire(data)
        message.validate()
        return message

    @classmethod
    def _checked_from_wire(cls, data: Any) -> Message:
        """Field by field, raising a ProtocolError that names the first bad one."""
        if not isinstance(data, dict):
            raise ProtocolError(f"{cls.TOPIC}: expected a map, got {type(data).__name__}")
        version = data.get("ver")
        if version != SCHEMA_VERSION:
            raise ProtocolError(
                f"{cls.TOPIC}.ver: schema version {version!r}, this build speaks {SCHEMA_VERSION}"
            )
        values = []
        for key, name, check in _checks(cls):
            value = data.get(key, _MISSING)
            if value is _MISSING:
                raise ProtocolError(f"{name}: missing")
            values.append(check.check(value, name))
        return cls(*values)

    def validate(self) -> None:
        """Checks across fields; raise ProtocolError."""

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        props: dict[str, Any] = {"ver": {"const": SCHEMA_VERSION, "description": "schema version"}}
        for f in fields(cls):  # type: ignore[arg-type]
            props[f.name] = dict(f.metadata["check"].schema())
            if f.metadata["doc"]:
                props[f.name]["description"] = f.metadata["doc"]
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": f"zenoh-swarm {cls.TOPIC} v{SCHEMA_VERSION}",
            "type": "object",
            "properties": props,
            "required": list(props),
        }


_MISSING = object()
_SCALARS = frozenset((float, int, str, bool, type(None)))


@functools.cache
def _checks(kind: type[Message]) -> tuple[tuple[str, str, Any], ...]:
    """(field, "topic.field", check) of a message type, in constructor order (decoding is hot)."""
    return tuple((f.name, f"{kind.TOPIC}.{f.name}", f.metadata["check"]) for f in fields(kind))  # type: ignore[arg-type]


@functools.cache
def time_fields(kind: type[Message]) -> tuple[str, ...]:
    """The fields of a message type that hold epoch times (what a replay shifts to the present)."""
    return tuple(name for name, _, check in _checks(kind) if check is TIME)


_packb = msgpack.Packer(use_bin_type=True, autoreset=True).pack  # packs tuples as arrays, as lists


@functools.cache
def _fast_encoder(kind: type[Message]) -> Any:
    """``message -> wire map``, generated: msgpack packs tuples as arrays, so the map needs no copy."""
    items = ", ".join(f"{key!r}: m.{key}" for key, _, _ in _checks(kind))
    return _compile(f"def encode(m):\n    return {{'ver': {SCHEMA_VERSION!r}, {items}}}\n", {}, "encode")


@functools.cache
def _fast_decoder(kind: type[Message]) -> Any:
    """``wire map -> message``, or None where any field is unusual (the checked path then decides).

    Generated per message type, like the ``__init__`` of a dataclass: the scalar checks (`Num`, `Int`,
    `Bool`, `Str`, and `Optional` of those) become inline tests that accept exactly the values their
    `check` returns unchanged (floats for `Num`, so an int still goes the checked way and becomes a
    float), nested `Map`s are unrolled, and every other check is called as it is.  Decoding is the hot
    path of every process: a peer's state decodes in 21 us instead of 30 (7 of them msgpack's)."""
    scope: dict[str, Any] = {"_MISSING": _MISSING, "_cls": kind}
    lines = [f"    if type(data) is not dict or data.get('ver') != {SCHEMA_VERSION!r}:"]
    lines.append("        return None")
    names = [_fast_value(check, "data", key, name, lines, scope) for key, name, check in _checks(kind)]
    lines.append(f"    return _cls({', '.join(names)})")
    return _compile("def decode(data):\n" + "\n".join(lines) + "\n", scope, "decode")


def _fast_value(check: Any, parent: str, key: str, name: str, lines: list[str], scope: dict[str, Any]) -> str:
    """Emit the lines that read `parent[key]` into a fresh variable and check it; return the variable."""
    var = f"v{len(scope)}"
    scope[var] = None  # reserves the name
    lines += [f"    {var} = {parent}.get({key!r}, _MISSING)"]
    fast = getattr(check, "fast", None)
    test = fast(var) if fast is not None else None
    if test is not None:  # _MISSING fails every test
        lines += [f"    if not ({test}):", "        return None"]
        return var
    lines += [f"    if {var} is _MISSING:", "        return None"]
    if isinstance(check, Map):
        lines += [f"    if type({var}) is not dict:", "        return None"]
        inner = [(k, _fast_value(c, var, k, f"{name}.{k}", lines, scope)) for k, c in check.spec.items()]
        out = f"m{var}"
        lines.append(f"    {out} = {{{', '.join(f'{k!r}: {v}' for k, v in inner)}}}")
        return out
    scope[f"check_{var}"] = check.check
    lines.append(f"    {var} = check_{var}({var}, {name!r})")
    return var


@functools.cache
def _predicate(check: Any) -> Any:
    """A function true for the values `check` (a scalar check, with `fast`) returns unchanged; None
    where the check has no such test."""
    test = check.fast("v")
    return None if test is None else _compile(f"def test(v):\n    return {test}\n", {}, "test")


def _compile(source: str, scope: dict[str, Any], name: str) -> Any:
    exec(compile(source, f"<protocol {name}>", "exec"), scope)  # our own generated source
    return scope[name]


def _plain(value: Any) -> Any:
    """Tuples become lists (msgpack would do the same; JSON recordings need it)."""
    if type(value) in _SCALARS:
        return value
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


# ---------------------------------------------------------------------------------------------------
# Messages


@slot_init
@dataclass(frozen=True, slots=True)
class PoseMsg(Message):
    """A camera measurement of one robot (``robot/<id>/pose``)."""

    TOPIC: ClassVar[str] = "pose"
    id: int = spec(ROBOT_ID)
    t: float = spec(TIME, "capture time, s since the epoch")
    frame: int = spec(Int(), "camera frame number")
    x: float = spec(COORD, "m, floor frame")
    y: float = spec(COORD, "m, floor frame")
    theta: float = spec(ANGLE, "rad, CCW from +x")

    @property
    def pose(self) -> Pose:
        return Pose(self.x, self.y, self.theta)


@slot_init
@dataclass(frozen=True, slots=True)
class TruthMsg(Message):
    """The virtual world's true pose of one robot (``robot/<id>/truth``)."""

    TOPIC: ClassVar[str] = "truth"
    id: int = spec(ROBOT_ID)
    t: float = spec(TIME, "world time of the pose, s since the epoch")
    x: float = spec(COORD, "m")
    y: float = spec(COORD, "m")
    theta: float = spec(ANGLE, "rad")


@slot_init
@dataclass(frozen=True, slots=True)
class WheelsMsg(Message):
    """The wheel speeds a peer sends to its motors (``robot/<id>/wheels``); zero while stopped."""

    TOPIC: ClassVar[str] = "wheels"
    id: int = spec(ROBOT_ID)
    t: float = spec(TIME)
    left: float = spec(Num(-MAX_SPEED_MPS, MAX_SPEED_MPS), "m/s at the rim")
    right: float = spec(Num(-MAX_SPEED_MPS, MAX_SPEED_MPS), "m/s at the rim")
    reason: str = spec(Str(), "why the motors are stopped ('' while driving)")


HEALTH = Map(
    {
        "pose_age_s": Optional(Num(0.0, 1e9)),
        "pose_hz": Num(0.0, 1e4),
        "state_hz": Num(0.0, 1e4),
        "steps": Int(),
        "rejected": Int(),
        "overruns": Int(),
        "errors": Int(),
        "stale": Array(Str(max_len=40), 0, 16),
    }
)


@slot_init
@dataclass(frozen=True, slots=True)
class StateMsg(Message):
    """What a peer believes and did this tick (``robot/<id>/state``)."""

    TOPIC: ClassVar[str] = "state"
    id: int = spec(ROBOT_ID)
    t: float = spec(TIME, "time of the control step")
    pose_t: float = spec(TIME, "capture time of the pose that clocked the step")
    x: float = spec(COORD, "filtered pose at t")
    y: float = spec(COORD)
    theta: float = spec(ANGLE)
    v: float = spec(Num(-MAX_SPEED_MPS, MAX_SPEED_MPS), "applied forward speed, m/s")
    omega: float = spec(Num(-MAX_TURN_RPS, MAX_TURN_RPS), "applied turn rate, rad/s")
    mode: str = spec(Str(MODES))
    role: str = spec(Str(ROLES))
    leader: int | None = spec(Optional(ROBOT_ID))
    slot: int = spec(Int(-1, 10000))
    mission_seq: int = spec(Int(-1, 2**62))
    saturated: bool = spec(Bool())
    safety: bool = spec(Bool(), "the safety filter changed the command")
    reason: str = spec(Str(), "why the robot is stopped ('' while driving)")
    reference: tuple[float, ...] | None = spec(
        Optional(Array(Num(-1e6, 1e6), 5, 5)), "leader reference x, y, theta, v, omega"
    )
    health: dict[str, Any] = spec(HEALTH)


OBSTACLE = Map(
    {
        "x": COORD,
        "y": COORD,
        "radius_m": Num(0.0, 100.0),
        "safety_radius_m": Num(0.0, 100.0),
        "robot_radius_m": Num(0.0, 100.0),
    }
)


@slot_init
@dataclass(frozen=True, slots=True)
class ObstaclesMsg(Message):
    """The round obstacles on the floor (``obstacles``)."""

    TOPIC: ClassVar[str] = "obstacles"
    t: float = spec(TIME)
    obstacles: tuple[dict[str, float], ...] = spec(Array(OBSTACLE, 0, 256))

    @classmethod
    def of(cls, t: float, obstacles: tuple[Obstacle, ...]) -> ObstaclesMsg:
        return cls(
            t,
            tuple(
                {
                    "x": o.x,
                    "y": o.y,
                    "radius_m": o.radius_m,
                    "safety_radius_m": o.safety_radius_m,
                    "robot_radius_m": o.robot_radius_m,
                }
                for o in obstacles
            ),
        )

    def to_obstacles(self) -> tuple[Obstacle, ...]:
        return tuple(Obstacle(**o) for o in self.obstacles)


FORMATION = Map(
    {
        "name": Str(max_len=100),
        "offsets": Array(POINT, 1, 256),
        "parents": Array(Array(Int(0, 255), 0, 2), 1, 256),
    }
)
PATH_SPECS: dict[str, tuple[type, tuple[str, ...]]] = {
    "line": (LineReference, ("x", "y", "theta", "speed_mps")),
    "circle": (CircleReference, ("cx", "cy", "radius_m", "speed_mps", "ccw", "phase")),
    "figure_eight": (FigureEightReference, ("cx", "cy", "size_m", "speed_mps", "theta")),
}


@slot_init
@dataclass(frozen=True, slots=True)
class MissionMsg(Message):
    """What the swarm is asked to do (``mission``).  The highest `seq` wins."""

    TOPIC: ClassVar[str] = "mission"
    seq: int = spec(Int(), "increases with every new mission")
    t: float = spec(TIME, "when it was issued")
    running: bool = spec(Bool(), "false: every robot stops and holds")
    formation: dict[str, Any] = spec(FORMATION, "slot offsets in the leader frame and each slot's parents")
    route: tuple[tuple[float, float], ...] = spec(Array(POINT, 0, 1000), "waypoints, the last is the goal")
    path: dict[str, Any] | None = spec(
        Optional(Map({"kind": Str(tuple(PATH_SPECS)), "params": Array(Num(-1e6, 1e6), 4, 6)})),
        "time-parameterised reference (kind and its parameters), or null",
    )
    cruise_speed_mps: float = spec(Num(0.001, MAX_SPEED_MPS))
    start_time_s: float = spec(TIME, "time origin of the path")

    def validate(self) -> None:
        self.to_mission()

    @classmethod
    def of(cls, mission: Mission, t: float) -> MissionMsg:
        f = mission.formation
        path = None
        if mission.path is not None:
            for kind, (ref_type, names) in PATH_SPECS.items():
                if isinstance(mission.path, ref_type):
                    path = {"kind": kind, "params": tuple(float(getattr(mission.path, n)) for n in names)}
        return cls(
            seq=mission.seq,
            t=t,
            running=mission.running,
            formation={"name": f.name, "offsets": f.offsets, "parents": f.parents},
            route=mission.route,
            path=path,
            cruise_speed_mps=mission.cruise_speed_mps,
            start_time_s=mission.start_time_s,
        )

    def to_mission(self) -> Mission:
        f = self.formation
        try:
            formation = from_offsets(
                f["name"], f["offsets"], [list(p) for p in f["parents"]], min_spacing_m=0.01
            )
        except FormationError as exc:
            raise ProtocolError(f"mission.formation: {exc}") from None
        path: TimedReference | None = None
        if self.path is not None:
            ref_type, names = PATH_SPECS[self.path["kind"]]
            params = self.path["params"]
            if len(params) != len(names):
                raise ProtocolError(f"mission.path.params: {self.path['kind']} takes {', '.join(names)}")
            values = dict(zip(names, params, strict=True))
            if "ccw" in values:
                values["ccw"] = bool(values["ccw"])
            for positive in ("radius_m", "size_m", "speed_mps"):
                if positive in values and values[positive] <= 0.0:
                    raise ProtocolError(f"mission.path.params: {positive} must be positive")
            path = ref_type(**values)
            if self.route:
                raise ProtocolError("mission: give either a path or a route, not both")
        return Mission(
            formation=formation,
            route=self.route,
            path=path,
            cruise_speed_mps=self.cruise_speed_mps,
            running=self.running,
            seq=self.seq,
            start_time_s=self.start_time_s,
        )


@slot_init
@dataclass(frozen=True, slots=True)
class EstopMsg(Message):
    """Emergency stop (``estop``): while `active`, every peer holds its motors at zero."""

    TOPIC: ClassVar[str] = "estop"
    t: float = spec(TIME)
    active: bool = spec(Bool())
    source: str = spec(Str(max_len=100), "who pressed it")


@dataclass(frozen=True, slots=True)
class PoseRows:
    """The robots of one camera frame: rows [id, x, y, theta]."""

    max_len: int = 4096

    def check(self, value: Any, name: str) -> tuple[tuple[int, float, float, float], ...]:
        fast = self._fast(value)  # every peer decodes every frame: the common case in one tight pass
        if fast is not None:
            return fast
        if not isinstance(value, list | tuple):
            raise ProtocolError(f"{name}: expected a list, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise ProtocolError(f"{name}: has {len(value)} rows, at most {self.max_len}")
        rows = []
        seen = set()
        for i, row in enumerate(value):
            where = f"{name}[{i}]"
            if not isinstance(row, list | tuple) or len(row) != 4:
                raise ProtocolError(f"{where}: expected [id, x, y, theta]")
            rid = ROBOT_ID.check(row[0], f"{where}.id")
            if rid in seen:
                raise ProtocolError(f"{where}.id: robot {rid} appears twice")
            seen.add(rid)
            rows.append(
                (
                    rid,
                    COORD.check(row[1], f"{where}.x"),
                    COORD.check(row[2], f"{where}.y"),
                    ANGLE.check(row[3], f"{where}.theta"),
                )
            )
        return tuple(rows)

    def _fast(self, value: Any) -> tuple[tuple[int, float, float, float], ...] | None:
        """The rows if every one is [int id, float x, float y, float theta] within range and the ids are
        unique; None sends the value through the full check, which names the problem."""
        if type(value) is not list or len(value) > self.max_len:
            return None
        rows = []
        ids = set()
        for row in value:
            if type(row) is not list or len(row) != 4:
                return None
            rid, x, y, th = row
            if (
                type(rid) is not int
                or type(x) is not float
                or type(y) is not float
                or type(th) is not float
                or not (1 <= rid <= MAX_ROBOT_ID)
                or not (-MAX_COORD_M <= x <= MAX_COORD_M)  # false for NaN too
                or not (-MAX_COORD_M <= y <= MAX_COORD_M)
                or not (-4.0 * math.pi <= th <= 4.0 * math.pi)
            ):
                return None
            ids.add(rid)
            rows.append((rid, x, y, th))
        return tuple(rows) if len(ids) == len(rows) else None

    def schema(self) -> dict[str, Any]:
        return {
            "type": "array",
            "maxItems": self.max_len,
            "items": {
                "type": "array",
                "prefixItems": [ROBOT_ID.schema(), COORD.schema(), COORD.schema(), ANGLE.schema()],
                "minItems": 4,
                "maxItems": 4,
            },
        }


@slot_init
@dataclass(frozen=True, slots=True)
class FrameMsg(Message):
    """Every robot the camera saw in one frame (``frame``), the same measurements as the per-robot pose
    keys.  A peer reads its neighbours from this one message: subscribing to N pose keys would cost
    every peer N receptions per frame, and the swarm N^2."""

    TOPIC: ClassVar[str] = "frame"
    t: float = spec(TIME, "capture time, s since the epoch")
    frame: int = spec(Int(), "camera frame number")
    source: str = spec(Str(max_len=100), "the camera (or world) that saw it")
    poses: tuple[tuple[int, float, float, float], ...] = spec(PoseRows(), "rows [id, x m, y m, theta rad]")

    @classmethod
    def of(cls, source: str, t: float, frame: int, poses: list[PoseMsg]) -> FrameMsg:
        return cls(t, frame, source, tuple((p.id, p.x, p.y, p.theta) for p in poses))

    def pose_msgs(self) -> list[PoseMsg]:
        return [PoseMsg(rid, self.t, self.frame, x, y, th) for rid, x, y, th in self.poses]


@slot_init
@dataclass(frozen=True, slots=True)
class CameraMsg(Message):
    """The health of a camera node (``camera``), once a second and whenever its status changes."""

    TOPIC: ClassVar[str] = "camera"
    t: float = spec(TIME)
    source: str = spec(Str(max_len=100), "the frame source, e.g. usb:0, video:run.mkv, render")
    status: str = spec(Str(("ok", "waiting", "retrying", "failed")), "ok: frames arrive and are detected")
    frame: int = spec(Int(), "last frame number")
    fps: float = spec(Num(0.0, 1e4), "frames processed per second over the last second")
    proc_ms: float = spec(Num(0.0, 1e6), "median processing time per frame (detect and map), ms")
    proc_p95_ms: float = spec(Num(0.0, 1e6))
    robots: int = spec(Int(0, 4096), "robots found in the last frame")
    obstacles: int = spec(Int(0, 4096), "obstacles found in the last frame")
    dropped: int = spec(Int(), "frames the source dropped because processing was slower (total)")
    errors: int = spec(Int(), "failed reads or corrupt frames (total)")
    detail: str = spec(Str(max_len=200), "the last problem, '' when none")


MESSAGES: dict[str, type[Message]] = {
    m.TOPIC: m
    for m in (PoseMsg, TruthMsg, WheelsMsg, StateMsg, ObstaclesMsg, MissionMsg, EstopMsg, FrameMsg, CameraMsg)
}
ROBOT_TOPICS = ("pose", "state", "wheels", "truth")
SWARM_TOPICS = ("obstacles", "mission", "estop", "frame", "camera")


def unpack(payload: bytes) -> Any:
    """msgpack bytes -> Python data, with every decoder failure turned into a ProtocolError."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise ProtocolError(f"not msgpack: {type(exc).__name__}: {exc}") from None


def decode(topic: str, payload: bytes) -> Message:
    """Decode and validate one message of `topic` (a key's last part: pose, state, mission, ...)."""
    kind = MESSAGES.get(topic)
    if kind is None:
        raise ProtocolError(f"no message is defined for topic {topic!r}")
    try:
        return kind.from_wire(unpack(payload))
    except ProtocolError:
        raise
    except (TypeError, ValueError) as exc:  # a cross-field check in a constructor
        raise ProtocolError(f"{topic}: {exc}") from None


def decode_robot(topic: str, payload: bytes, robot_id: int) -> Message:
    """Like `decode`, and the message's id must be the one in its key."""
    message = decode(topic, payload)
    if getattr(message, "id", robot_id) != robot_id:
        raise ProtocolError(f"{topic}.id: {message.id} arrived on the key of robot {robot_id}")  # type: ignore[attr-defined]
    return message


# ---------------------------------------------------------------------------------------------------
# zenoh-cli codec (registered in pyproject.toml under zenoh_cli.codecs.*): `--decoder msgpack`


def _json_safe(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def cli_decode(key: str, value: bytes) -> str:
    """Any msgpack payload as one line of JSON (it need not be valid for its key: this is for looking)."""
    import json

    return json.dumps(_json_safe(unpack(value)), allow_nan=True, separators=(",", ":"))


def cli_encode(key: str, value: str) -> bytes:
    """A JSON text as a msgpack payload, e.g. `zenoh put -k swarm/demo/estop -v '{...}' --encoder msgpack`."""
    import json

    return msgpack.packb(json.loads(value), use_bin_type=True)
