"""Zenoh sessions for every swarm program: one set of options (--zenoh-config, --listen, --connect,
--mode) and one way to open a session with safe defaults (ZENOH-NOTES.md: explicit listen endpoints,
multicast scouting off, gossip on, a 1 s lease)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import zenoh

log = logging.getLogger(__name__)

ZENOH_CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs" / "zenoh"
DEFAULT_PORT = 7447
MODES = ("peer", "client", "router")


class NetError(RuntimeError):
    """A Zenoh configuration or connection problem, with the fix in the message."""


@dataclass(frozen=True, slots=True)
class NetOptions:
    mode: str | None = None  # None: as the config file says
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    bundled: str = "peer"  # the bundled config used without a file and without --mode

    def with_defaults(self, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> NetOptions:
        """Fill in endpoints the user did not give (a launcher hands out ports this way)."""
        return replace(self, listen=self.listen or listen, connect=self.connect or connect)


def add_net_args(parser: argparse.ArgumentParser, mode: str = "peer") -> None:
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--zenoh-config",
        type=Path,
        help=f"a Zenoh JSON5 config (default: configs/zenoh/{mode}.json5); --listen/--connect override it",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint of a seed peer or router, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--mode",
        dest="zenoh_mode",
        choices=MODES,
        help=f"Zenoh session mode (default: the config's, else {mode})",
    )
    parser.set_defaults(zenoh_bundled=mode)


def net_options(args: argparse.Namespace) -> NetOptions:
    return NetOptions(
        args.zenoh_mode, tuple(args.listen), tuple(args.connect), args.zenoh_config, args.zenoh_bundled
    )


def build_config(opts: NetOptions) -> zenoh.Config:
    """The Zenoh config of `opts`: the file (or the bundled one for the mode), then the overrides."""
    path = opts.config_file or ZENOH_CONFIG_DIR / f"{opts.mode or opts.bundled}.json5"
    try:
        conf = zenoh.Config.from_json5(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise NetError(f"{path}: cannot read the Zenoh config ({exc.strerror})") from None
    except zenoh.ZError as exc:
        raise NetError(f"{path}: not a valid Zenoh config: {exc}") from None
    overrides = {} if opts.mode is None else {"mode": json.dumps(opts.mode)}
    if opts.listen:
        overrides["listen/endpoints"] = json.dumps(list(opts.listen))
    if opts.connect:
        overrides["connect/endpoints"] = json.dumps(list(opts.connect))
    for key, value in overrides.items():
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise NetError(f"{path}: cannot set {key} = {value}: {exc}") from None
    mode = json.loads(conf.get_json("mode"))
    if mode == "client" and not opts.listen:
        conf.insert_json5("listen/endpoints", "[]")  # a client dials out only
    if json.loads(conf.get_json("scouting/multicast/enabled")) is not False:
        log.warning("%s: multicast scouting is on; parallel swarms on this network will merge", path)
    return conf


def open_session(opts: NetOptions) -> zenoh.Session:
    conf = build_config(opts)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = ", ".join(opts.connect or opts.listen) or "the configured endpoints"
        raise NetError(
            f"cannot open a Zenoh {opts.mode or 'configured'} session on {where}: {exc} "
            "(is the port free? is the router running?)"
        ) from None


def local_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


SIGNAL_POLL_S = 0.2


class StopEvent(threading.Event):
    """An Event whose untimed `wait` wakes every `SIGNAL_POLL_S`.  Python runs signal handlers in the
    main thread only; a signal the kernel hands to one of the Zenoh runtime's threads cannot interrupt
    a main thread asleep in an untimed wait, and the handler would run only when it next woke, i.e.
    never (a likely cause of the router that once outlasted a 5 s SIGTERM grace)."""

    def __init__(self) -> None:
        super().__init__()
        self._also: list[threading.Event] = []

    def wait(self, timeout: float | None = None) -> bool:
        if timeout is not None:
            return super().wait(timeout)
        while not super().wait(SIGNAL_POLL_S):
            pass
        return True

    def also_set(self, event: threading.Event) -> None:
        """Set `event` too when this one is set (a loop that sleeps on its own event wakes at once)."""
        self._also.append(event)
        if self.is_set():
            event.set()

    def set(self) -> None:
        super().set()
        for event in self._also:
            event.set()


def stop_on_signals() -> StopEvent:
    """An Event set by SIGINT or SIGTERM.  The main loop watches it and then closes its session: a
    process with Zenoh callbacks that never calls `close()` hangs at exit (ZENOH-NOTES.md)."""
    stop = StopEvent()

    def handler(signum: int, _frame: object) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


CLOSE_TIMEOUT_S = 1.0


def close_session(session: zenoh.Session, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
    """Close a session, waiting at most `timeout_s`: a program that is exiting (its motors already
    stopped) must not hang on a close that waits for the network; `swarm bench scale` once saw a router
    outlast a 5 s SIGTERM grace.  False when the close did not finish (the caller exits anyway; the
    closing thread is a daemon)."""
    closer = threading.Thread(target=session.close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(timeout_s)
    if closer.is_alive():
        log.warning("the Zenoh session did not close within %.1f s; exiting anyway", timeout_s)
        return False
    return True
