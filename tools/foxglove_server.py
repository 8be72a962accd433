"""`swarm foxglove`: the live swarm in Foxglove, through the Foxglove SDK's WebSocket server.

It listens to every key of one swarm, as the dashboard does, and logs two kinds of channel:

* the scene (`tools.foxglove.Scene`): ``/tf``, ``/swarm/robots``, ``/swarm/mission``, ``/swarm/world``,
  ``/camera/image`` and ``/camera/annotations``, in Foxglove's own schemas, for the 3D and Image panels;
* the plain messages, one JSON channel per key with the JSON schema a recording carries, for the Raw
  Messages and Plot panels.

A recording (`swarm record`, `swarm launch`, `swarm sim --record`) carries the same channels, so a saved
layout works on both.  The server answers on 127.0.0.1 unless told otherwise; open Foxglove and connect
to ``ws://127.0.0.1:8765``.  It reads the swarm and publishes nothing on it.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time

import foxglove
import foxglove.channels
import zenoh

from runtime.clock import SwarmClock
from runtime.health import Failures, Rejections
from runtime.net import ask_everyone
from shared.protocol import MESSAGES, Keys, Message
from shared.timing import Timing
from tools.foxglove import Scene

log = logging.getLogger(__name__)


class Bridge:
    """Zenoh samples of one swarm in, Foxglove channels out (on the SDK's server, in its own context)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        host: str = "127.0.0.1",
        port: int = 8765,
        body_radius_m: float = 0.1,
    ) -> None:
        self.session, self.keys = session, keys
        self.clock = SwarmClock(session, keys, logger=log)
        self.rejections = Rejections(log, clock=self.clock.now)
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"zenoh-swarm {keys.swarm}", host=host, port=port, context=self.context
        )
        self._scene = Scene(body_radius_m=body_radius_m)
        self._failures = Failures(log)
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()  # (Zenoh calls back from several threads; the scene has one feeder)
        self._subscriber: zenoh.Subscriber | None = None

    @property
    def port(self) -> int:
        return self.server.port

    def start(self) -> None:
        """Listen, then ask for what is held (mission, estop, obstacles) as a late joiner does."""
        timing = Timing()
        self.clock.start()
        self._subscriber = self.session.declare_subscriber(self.keys.everything, self._on_sample)
        for sample in ask_everyone(self.session, self.keys.held, timing.query_timeout_s, timing.join_wait_s):
            self._on_sample(sample)

    def close(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
        self.clock.close()
        self.server.stop()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        found = self.keys.topic_of(key)
        if found is None or found[0] not in MESSAGES:
            return  # liveliness and foreign keys carry no message
        message = self.rejections.decode(sample, *found)
        if message is not None:
            self.log(key, message, time.time_ns())

    def log(self, key: str, message: Message, log_time_ns: int) -> None:
        """Log one message on its JSON channel, and whatever it changes in the scene."""
        with self._lock:
            self._json_channel(key, message.TOPIC).log(message.encode_json(), log_time=log_time_ns)
            try:
                scenes = self._scene.take(message)
            except Exception as exc:  # (a bug in the scene costs the scene, never the bridge)
                self._failures.report(f"the Foxglove scene failed on a {message.TOPIC}", exc)
                return
            for topic, scene in scenes:
                self._scene_channel(topic, type(scene)).log(scene, log_time=log_time_ns)

    def _json_channel(self, key: str, topic: str) -> foxglove.Channel:
        channel = self._channels.get(key)
        if channel is None:
            schema = foxglove.Schema(
                name=f"zenoh_swarm.{topic}",
                encoding="jsonschema",
                data=json.dumps(MESSAGES[topic].json_schema()).encode(),
            )
            channel = foxglove.Channel(key, schema=schema, message_encoding="json", context=self.context)
            self._channels[key] = channel
        return channel

    def _scene_channel(self, topic: str, kind: type) -> foxglove.Channel:
        channel = self._channels.get(topic)
        if channel is None:
            typed = getattr(foxglove.channels, f"{kind.__name__}Channel")
            channel = self._channels[topic] = typed(topic, context=self.context)
        return channel


def add_args(parser: argparse.ArgumentParser) -> None:
    from runtime.args import metres, port, swarm_name
    from runtime.net import add_net_args

    parser.add_argument("--swarm", type=swarm_name, default="demo", help="swarm name (default demo)")
    parser.add_argument("--port", type=port, default=8765, help="WebSocket port (default 8765)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1, this machine only)"
    )
    parser.add_argument(
        "--body-radius", type=metres, default=0.1, help="robot body radius to draw, m (default 0.1)"
    )
    add_net_args(parser)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM."""
    from runtime.net import net_options
    from runtime.program import Program
    from tools.dashboard import join_demo

    with Program(join_demo(net_options(args))) as program:
        try:
            bridge = Bridge(program.session, Keys(args.swarm), args.host, args.port, args.body_radius)
        except RuntimeError as exc:  # (the SDK raises RuntimeError when it cannot bind)
            print(f"swarm foxglove: error: cannot serve on {args.host}:{args.port}: {exc}", flush=True)
            return 2
        program.defer(bridge.close)
        bridge.start()
        print(
            f"Foxglove server for swarm {args.swarm!r} on ws://{args.host}:{bridge.port} "
            "(open Foxglove, connect to it; Ctrl-C stops it)",
            flush=True,
        )
        program.stop.wait()
    return 0
