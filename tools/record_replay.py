"""`swarm record OUT.mcap` and `swarm replay IN.mcap`: a run to a file, and a file back onto Zenoh.

`record` joins the Zenoh network like any tool (a peer of the mesh, or a client of a router) and writes
every ``swarm/**`` sample it hears to an MCAP recording (tools.recording: one channel per key, a JSON
schema per topic, flushed every 2 s so that a killed recorder leaves a readable file).  As it starts it
asks, as a late-joining peer does, for what is published only on change or once a second (the mission,
the estop and the obstacles), and records the newest answers first: a recording started mid-run knows
what the robots were flying (`record_held`).

`replay` publishes a recording's messages with their original spacing in time (scaled by `--speed`),
so that the dashboard, the zenoh CLI or a peer watches it as if it were live.  By default every time
field is moved to the present (a message recorded 2.0 s into the run goes out 2.0 s into the replay
with times 2.0 s after the replay started), because a consumer judges freshness by those times: a peer
would call a pose with its original capture time stale.  `--original-times` sends them untouched.
"""

from __future__ import annotations

import argparse
import bisect
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import zenoh

from runtime.args import seconds, swarm_name
from runtime.net import add_net_args, ask_everyone, net_options
from runtime.program import Program
from shared.protocol import (
    HELD_TOPICS,
    EstopMsg,
    Keys,
    Message,
    MissionMsg,
    ObstaclesMsg,
    ProtocolError,
    decode,
    latch_estop,
    supersedes,
    time_fields,
    topic_of_key,
)
from shared.timing import Timing
from tools.recording import Recorder, RecordingError, Sample, SampleTap, read_recording

log = logging.getLogger(__name__)

REPORT_EVERY_S = 5.0


def _shifted(message: Message, shift: Callable[[float], float]) -> Message:
    names = time_fields(type(message))
    if not names:
        return message
    return msgspec.structs.replace(message, **{n: shift(getattr(message, n)) for n in names})


def load(path: Path) -> list[Sample]:
    """Every message of a recording, in log-time order; RecordingError for a foreign, broken or empty
    file (before a replay opens any network)."""
    samples = list(read_recording(path))
    if not samples:
        raise RecordingError(f"{path}: holds no messages")
    return samples


class Playback:
    """Where a replay is in its recording, and how it plays: paused or not, how fast, and seeks.  The
    player (`replay`) reads it; `control` (a query on ``swarm/<name>/replay``, from the dashboard)
    changes it from another thread.  Positions are seconds from the recording's first message."""

    SPEEDS = (0.1, 10.0)

    def __init__(self, samples: list[Sample], speed: float = 1.0, loop: bool = False) -> None:
        self.samples, self.loop = samples, loop
        self._first = samples[0].log_time_ns
        self.duration_s = (samples[-1].log_time_ns - self._first) * 1e-9
        self._offsets = [(s.log_time_ns - self._first) * 1e-9 for s in samples]
        self._changed = threading.Condition()
        self.speed, self.paused = speed, False
        self._anchor = (time.monotonic(), 0.0)  # (monotonic time, position then)
        self._wall = time.time()  # the wall time at the anchor: a replayed message's times follow it
        self.index = 0  # the next sample to publish
        self.seeks = 0  # counts the seeks, so the player knows to publish what is in force there

    def position(self, now: float | None = None) -> float:
        with self._changed:
            return self._position(time.monotonic() if now is None else now)

    def _position(self, now: float) -> float:
        at, pos = self._anchor
        return pos if self.paused else min(self.duration_s, pos + (now - at) * self.speed)

    def status(self) -> dict[str, object]:
        with self._changed:
            return {
                "position_s": round(self._position(time.monotonic()), 3),
                "duration_s": round(self.duration_s, 3),
                "speed": self.speed,
                "paused": self.paused,
                "loop": self.loop,
            }

    def control(self, op: str, value: float | None = None) -> dict[str, object]:
        """Apply one operator command: "pause", "play", "speed" (a factor) or "seek" (seconds); the
        status after it.  ValueError names a command that cannot be applied."""
        if op == "status":
            return self.status()
        with self._changed:
            now = time.monotonic()
            pos = self._position(now)
            if op == "pause":
                self.paused = True
            elif op == "play":
                self.paused = False
            elif op == "speed":
                low, high = self.SPEEDS
                if value is None or not low <= value <= high:
                    raise ValueError(f"speed: give a factor of {low:g} to {high:g}")
                self.speed = value
            elif op == "seek":
                if value is None or not 0.0 <= value <= self.duration_s:
                    raise ValueError(f"seek: give a position of 0 to {self.duration_s:.1f} s")
                pos = value
                self.index = bisect.bisect_left(self._offsets, pos)
                self.seeks += 1
            else:
                raise ValueError(f"{op!r}: the commands are status, pause, play, speed and seek")
            self._anchor, self._wall = (now, pos), time.time()
            self._changed.notify_all()
        return self.status()

    def wait_due(self, stop: threading.Event) -> tuple[int, Callable[[float], float]] | None:
        """Block until the next sample is due; its index and the map of recorded times to the present
        (None at the end, or on `stop`).  A command wakes it, so a pause, a seek or a new speed takes
        effect at once."""
        with self._changed:
            while not stop.is_set():
                if self.index >= len(self.samples):
                    if not self.loop:
                        return None
                    self.index, self._anchor, self._wall = 0, (time.monotonic(), 0.0), time.time()
                    self.seeks += 1
                now = time.monotonic()
                ahead = self._offsets[self.index] - self._position(now)
                if not self.paused and ahead <= 0.0:
                    self.index += 1
                    origin = self._wall - self._anchor[1] / self.speed + self._first * -1e-9 / self.speed
                    return self.index - 1, lambda t, o=origin, k=1.0 / self.speed: o + t * k
                self._changed.wait(0.1 if self.paused else min(0.1, ahead / self.speed))
        return None

    def held_before(self, index: int) -> list[Sample]:
        """The newest mission, estop and obstacles of each key before sample `index`: what a viewer
        needs after a seek, or they would show what was in force where the replay left."""
        newest: dict[str, Sample] = {}
        for sample in self.samples[:index]:
            if isinstance(sample.message, MissionMsg | EstopMsg | ObstaclesMsg):
                newest[sample.key] = sample
        return sorted(newest.values(), key=lambda s: s.log_time_ns)


def replay(
    samples: list[Sample],
    publish: Callable[[str, bytes], None],
    stop: threading.Event,
    *,
    speed: float = 1.0,
    loop: bool = False,
    retime: bool = True,
    playback: Playback | None = None,
) -> int:
    """Publish the recording's messages in log-time order, spaced as recorded divided by the speed,
    until the end (or, with `loop`, until `stop`), following `playback`'s pauses, speeds and seeks.
    Retimed, a message recorded 2.0 s after the position played from goes out with times 2.0 s (at 1x)
    after the moment it was played from: a consumer judges freshness by those times.  Returns the number
    of messages sent."""
    play = playback or Playback(samples, speed, loop)
    sent, seeks = 0, 0
    while (due := play.wait_due(stop)) is not None:
        index, shift = due
        if play.seeks != seeks:  # a seek, or a loop back to the start: first what is in force there
            seeks = play.seeks
            for key, message, log_ns in play.held_before(index):
                now = time.time() - log_ns * 1e-9
                publish(key, (_shifted(message, lambda t, d=now: t + d) if retime else message).encode())
                sent += 1
        key, message, _ = samples[index]
        publish(key, (_shifted(message, shift) if retime else message).encode())
        sent += 1
    return sent


def _controls(playback: Playback) -> Callable[[zenoh.Query], None]:
    """The control queryable: a JSON command {"op": ..., "value": ...} in, the status out as JSON
    (with "error" when the command was refused, and nothing changed)."""

    def on_query(query: zenoh.Query) -> None:
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b"{}"
            body = json.loads(raw or b"{}")
            if not isinstance(body, dict):
                raise ValueError('a command is a JSON object, e.g. {"op": "pause"}')
            op, value = body.get("op", "status"), body.get("value")
            number = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
            if not isinstance(op, str) or not (value is None or number):
                raise ValueError("op is a string and value a finite number")
            answer = {"ok": True, **playback.control(op, value)}
        except (ValueError, RecursionError) as exc:  # (JSONDecodeError is a ValueError)
            answer = {"ok": False, "error": str(exc)[:200], **playback.status()}
        query.reply(query.key_expr, json.dumps(answer).encode())

    return on_query


def _newer(new: Message, held: Message | None) -> bool:
    """Whether `new` replaces `held` as what is in force: the mission with the later seq, the estop
    the peers would latch, the obstacles (the world's or the camera's) dated later."""
    if held is None:
        return True
    if isinstance(new, MissionMsg) and isinstance(held, MissionMsg):
        return supersedes(new, held)
    if isinstance(new, EstopMsg) and isinstance(held, EstopMsg):
        return latch_estop(held, new) is new
    return isinstance(new, ObstaclesMsg) and isinstance(held, ObstaclesMsg) and new.t > held.t


def record_held(session: zenoh.Session, swarm: str | None, recorder: Recorder) -> dict[str, Message]:
    """Ask the swarm (`swarm`, or every swarm) for its mission, estop and obstacles, as a late joiner
    does, and record the newest answer for each key, dated now: before anything the recorder hears
    from here on.  Every peer answers; the world and the launcher too.  Returns what was recorded."""
    pattern = Keys(swarm).root if swarm else "swarm/*"
    asked_ns = time.time_ns()
    timing = Timing()
    keys = [f"{pattern}/{topic}" for topic in HELD_TOPICS]
    newest: dict[str, tuple[Message, bytes]] = {}
    for sample in ask_everyone(session, keys, timing.query_timeout_s, timing.join_wait_s):
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        found = topic_of_key(key)
        if found is None or found[1] not in HELD_TOPICS:
            continue
        try:
            message = decode(found[1], payload)
        except ProtocolError:
            continue
        if _newer(message, newest.get(key, (None, b""))[0]):
            newest[key] = (message, payload)
    order = sorted(newest, key=lambda key: (HELD_TOPICS.index(key.rsplit("/", 1)[1]), key))
    return {key: newest[key][0] for key in order if recorder.write(key, newest[key][1], asked_ns)}


def _held_summary(held: dict[str, Message]) -> str:
    """'mission #3, estop released, 2 obstacles' (what `record_held` recorded)."""
    parts = []
    for message in held.values():
        if isinstance(message, MissionMsg):
            parts.append(f"mission #{message.seq}")
        elif isinstance(message, EstopMsg):
            parts.append("estop pressed" if message.active else "estop released")
        elif isinstance(message, ObstaclesMsg):
            count = len(message.obstacles)
            parts.append(f"{count} obstacle{'' if count == 1 else 's'}")
    return ", ".join(parts) or "nothing (no peer answered: the mission comes with its next change)"


def run_record(args: argparse.Namespace) -> int:
    """`swarm record OUT.mcap`: until Ctrl-C, SIGTERM or --duration."""
    out = Path(args.out)
    if out.suffix != ".mcap":
        raise RecordingError(f"{out}: give the recording a .mcap name")
    out.parent.mkdir(parents=True, exist_ok=True)
    key = Keys(args.swarm).everything if args.swarm else "swarm/**"
    metadata = {"source": "record"}
    if args.swarm:
        metadata["swarm"] = args.swarm
    if args.scenario:
        from runtime.files import load_scenario
        from tools.recording import recording_metadata

        metadata = recording_metadata(load_scenario(args.scenario), args.swarm or "", "record")
        if not args.swarm:
            del metadata["swarm"]
    with Program(net_options(args)) as program:
        recorder = Recorder(out, metadata)
        program.defer(recorder.close)
        tap = SampleTap(recorder)
        program.defer(tap.close)  # (before the recorder closes: the tap writes what it has queued)
        program.declare(program.session.declare_subscriber(key, tap))
        held = record_held(program.session, args.swarm, recorder)
        print(f"recording {key} to {out} (Ctrl-C stops); in force: {_held_summary(held)}", flush=True)
        started = time.monotonic()
        while not program.stop.wait(min(REPORT_EVERY_S, args.duration or REPORT_EVERY_S)):
            elapsed = time.monotonic() - started
            log.info("%.0f s: %d samples, %d rejected", elapsed, recorder.written, recorder.rejected)
            if args.duration is not None and elapsed >= args.duration:
                break
    print(f"recorded {recorder.written} samples ({recorder.rejected} rejected) to {out}", flush=True)
    return 0


def run_replay(args: argparse.Namespace) -> int:
    """`swarm replay IN.mcap`: to the end of the recording (or, with --loop, until a signal)."""
    if not args.speed > 0:
        raise RecordingError(f"--speed {args.speed:g}: give a positive factor, e.g. 2 for twice as fast")
    path = Path(args.recording)
    samples = load(path)
    with Program(net_options(args)) as program:
        publishers: dict[str, zenoh.Publisher] = {}

        def publish(key: str, payload: bytes) -> None:
            pub = publishers.get(key)
            if pub is None:
                pub = publishers[key] = program.declare(program.session.declare_publisher(key))
            pub.put(payload)

        # While it plays, a token on each swarm it plays onto says so: a dashboard marks the view a
        # replay, and refuses missions that would reach only live robots.
        # A query on its control key pauses, speeds up or seeks it (the dashboard's replay bar).
        playback = Playback(samples, args.speed, args.loop)
        for swarm in sorted({found[0] for s in samples if (found := topic_of_key(s.key)) is not None}):
            keys = Keys(swarm)
            program.declare(program.session.liveliness().declare_token(keys.replaying))
            program.declare(program.session.declare_queryable(keys.replay_control, _controls(playback)))
        again = " in a loop" if args.loop else ""
        print(f"replaying {path} at {args.speed:g}x{again} (Ctrl-C stops)", flush=True)
        retime = not args.original_times
        sent = replay(samples, publish, program.stop, retime=retime, playback=playback)
    print(f"replayed {sent} messages", flush=True)
    return 0


def run_report(args: argparse.Namespace) -> int:
    """`swarm report IN.mcap --out DIR`: metrics.json, trajectory.csv and report.png of any recording."""
    from tools.run_output import SESSION_NAME, summary, write_report_from_recording

    path = Path(args.recording)
    out = Path(args.out) if args.out else path.parent / f"{path.stem}_report"
    metrics = write_report_from_recording(path, out, report=not args.no_report)
    print(summary(metrics))
    print(f"  results in {out}/")
    if (out / SESSION_NAME).exists():
        print(f"  session: {out / SESSION_NAME} (swarm sim it to run the session again in lockstep)")
    return 0


def add_record_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", help="the recording to write (.mcap)")
    parser.add_argument("--swarm", type=swarm_name, help="record only swarm/NAME/** (default: every swarm)")
    parser.add_argument(
        "--scenario", help="the scenario being run: its robot geometry goes into the metadata for reports"
    )
    parser.add_argument("--duration", type=seconds, help="stop after this many seconds")
    add_net_args(parser)


def add_replay_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", help="an .mcap recording (swarm record, swarm launch or swarm sim)")
    parser.add_argument("--speed", type=float, default=1.0, help="time factor: 2 plays twice as fast")
    parser.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    parser.add_argument(
        "--original-times",
        action="store_true",
        help="send the recorded times untouched (default: moved to the present, so consumers see fresh data)",
    )
    add_net_args(parser)


def add_report_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", help="an .mcap recording (lockstep, live or hardware)")
    parser.add_argument("--out", help="output folder (default: next to the recording, NAME_report/)")
    parser.add_argument("--no-report", action="store_true", help="metrics only, no report.png")
