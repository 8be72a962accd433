"""A loopback TCP relay with faults on demand, for the fault suite (tests/faults/) and for trying a
swarm on a bad link by hand (`swarm relay`).

A program that connects to the relay instead of its router (or seed peer) sends everything through
it; the relay forwards each direction in order, and can

* delay every chunk by `delay_s` plus a uniform jitter of up to `jitter_s` either way (order kept: a
  chunk never overtakes the one before it, as on one TCP stream);
* lose a chunk with probability `loss`: TCP resends it, so a loss shows as the time its fast retransmit
  takes (a round trip, twice `delay_s`, plus `DUPLICATE_ACKS_S` for the three duplicate
  acknowledgements that trigger it) added to that chunk and everything behind it;
* stall: hold everything until `resume()` (a link that freezes; the bytes come late, all of them);
* cut: drop every connection and refuse new ones until `restore()` (a link that goes away).

Only 127.0.0.1, only the ports it is given.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import random
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass

log = logging.getLogger(__name__)

DUPLICATE_ACKS_S = 0.03
"""Three segments' worth of a swarm's traffic (states at 30 Hz from a few robots), which a sender needs
back as duplicate acknowledgements before it resends a lost one."""
CHUNK_BYTES = 65536


@dataclass(slots=True)
class LinkFaults:
    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.delay_s <= 10.0 and 0.0 <= self.jitter_s <= self.delay_s + 1e-12):
            raise ValueError(
                f"delay {self.delay_s} s with jitter {self.jitter_s} s: give 0 <= jitter <= delay <= 10"
            )
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss {self.loss}: give a probability in [0, 1)")


class _Pipe:
    """One direction of one connection: a reader that timestamps chunks, a sender that sends each when
    it is due (and not while the relay stalls)."""

    def __init__(self, relay: Relay, source: socket.socket, sink: socket.socket, name: str) -> None:
        self.relay, self.source, self.sink = relay, source, sink
        self.queue: deque[tuple[float, bytes]] = deque()
        self.ready = threading.Condition()
        self.closed = False
        self.last_due = 0.0
        self.threads = [
            threading.Thread(target=self._read, name=f"relay-read-{name}", daemon=True),
            threading.Thread(target=self._send, name=f"relay-send-{name}", daemon=True),
        ]
        for thread in self.threads:
            thread.start()

    def _due(self, now: float) -> float:
        faults, rng = self.relay.faults, self.relay.rng
        delay = faults.delay_s + (rng.uniform(-faults.jitter_s, faults.jitter_s) if faults.jitter_s else 0.0)
        if faults.loss and rng.random() < faults.loss:
            delay += 2.0 * faults.delay_s + DUPLICATE_ACKS_S
        self.last_due = max(self.last_due, now + delay)
        return self.last_due

    def _read(self) -> None:
        try:
            while data := self.source.recv(CHUNK_BYTES):
                with self.ready:
                    self.queue.append((self._due(time.monotonic()), data))
                    self.ready.notify()
        except OSError:
            pass
        self.close()

    def _send(self) -> None:
        try:
            while True:
                with self.ready:
                    while not self.closed and (not self.queue or self.relay.stalled):
                        self.ready.wait(0.05)
                    if self.closed:
                        return
                    due, data = self.queue[0]
                    wait = due - time.monotonic()
                    if wait > 0.0:
                        self.ready.wait(wait)
                        continue
                    self.queue.popleft()
                self.sink.sendall(data)
        except OSError:
            self.close()

    def close(self) -> None:
        with self.ready:
            self.closed = True
            self.ready.notify_all()
        for sock in (self.source, self.sink):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                sock.close()


class Relay:
    """Listens on 127.0.0.1:`listen_port` and relays every connection to 127.0.0.1:`target_port`, with
    `faults` (changeable while it runs), stalls and cuts (see the module docstring)."""

    def __init__(
        self, listen_port: int, target_port: int, faults: LinkFaults | None = None, seed: int = 1
    ) -> None:
        self.target = ("127.0.0.1", target_port)
        self.faults = faults or LinkFaults()
        self.rng = random.Random(seed)
        self.stalled = False
        self.cut = False
        self._pipes: list[_Pipe] = []
        self._lock = threading.Lock()
        self._server = socket.create_server(("127.0.0.1", listen_port), reuse_port=False)
        self._server.settimeout(0.1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="relay-accept", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self._server.getsockname()[1])

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self.cut:
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=2.0)
            except OSError:
                client.close()
                continue
            for sock in (client, upstream):
                sock.settimeout(None)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._pipes += [_Pipe(self, client, upstream, "up"), _Pipe(self, upstream, client, "down")]

    def stall(self) -> None:
        self.stalled = True

    def resume(self) -> None:
        self.stalled = False
        self._poke()

    def cut_link(self) -> None:
        """Drop every connection; refuse new ones until `restore`."""
        self.cut = True
        with self._lock:
            pipes, self._pipes = self._pipes, []
        for pipe in pipes:
            pipe.close()

    def restore(self) -> None:
        self.cut = False

    def _poke(self) -> None:
        with self._lock:
            pipes = list(self._pipes)
        for pipe in pipes:
            with pipe.ready:
                pipe.ready.notify_all()

    def close(self) -> None:
        self._stop.set()
        self._server.close()
        self._thread.join(1.0)
        self.cut_link()


def add_relay_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen", type=int, required=True, metavar="PORT", help="127.0.0.1 port to listen on"
    )
    parser.add_argument("--to", type=int, required=True, metavar="PORT", help="127.0.0.1 port to relay to")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="added to every chunk, each way")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="uniform, either way, at most the delay")
    parser.add_argument("--loss", type=float, default=0.0, help="chunk loss probability (costs a resend)")


def run_relay(args: argparse.Namespace) -> int:
    """`swarm relay`: relay until Ctrl-C."""
    faults = LinkFaults(args.delay_ms / 1000.0, args.jitter_ms / 1000.0, args.loss)
    relay = Relay(args.listen, args.to, faults)
    print(f"relaying 127.0.0.1:{args.listen} -> 127.0.0.1:{args.to} ({faults}); Ctrl-C stops it", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        return 0
    finally:
        relay.close()
