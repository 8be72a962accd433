"""Command-line value types the programs share, so that a bad value is one line and exit code 2 from
argparse (``swarm peer: error: argument --swarm: ...``), never a traceback or a value taken silently."""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable

from shared.protocol import Keys

HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOST_PORT = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[^:\[\]/]+):(?P<port>[^:]*)$")


def swarm_name(text: str) -> str:
    """A swarm name that makes valid keys (`shared.protocol.Keys`)."""
    try:
        Keys(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _real(text: str, what: str, ok: Callable[[float], bool], give: str) -> float:
    """A finite number that `ok` accepts; otherwise the error says it is not `what`, or to `give`."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
    if not (math.isfinite(value) and ok(value)):
        raise argparse.ArgumentTypeError(f"{text!r}: give {give}")
    return value


def seconds(text: str) -> float:
    """A positive, finite number of seconds."""
    return _real(text, "a number of seconds", lambda v: v > 0.0, "a positive, finite number of seconds")


def metres(text: str) -> float:
    """A positive length up to 100 m."""
    return _real(
        text, "a length in metres", lambda v: 0.0 < v <= 100.0, "a length of more than 0 and at most 100 m"
    )


def rate(text: str) -> float:
    """A rate in Hz: 0 (off) or a positive, finite number up to 100."""
    return _real(text, "a rate in Hz", lambda v: 0.0 <= v <= 100.0, "a rate of 0 (off) to 100 Hz")


def _whole(text: str, low: int, high: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(f"{text!r}: {what}")
    return value


def port(text: str) -> int:
    """A TCP port, 1-65535."""
    return _whole(text, 1, 65535, "a port is 1-65535")


def positive_int(text: str) -> int:
    """A whole number of at least 1."""
    return _whole(text, 1, 2**63, "give 1 or more")


def image_width(text: str) -> int:
    """A picture's width, 64-4096 px."""
    return _whole(text, 64, 4096, "a picture is 64-4096 px wide")


def endpoint(text: str) -> str:
    """A Zenoh endpoint, PROTOCOL/ADDRESS; for tcp, udp, tls, quic and ws the address is HOST:PORT
    with a port of 0-65535 (0: any, when listening).  Metadata after ``?`` or ``#`` is kept."""
    protocol, slash, address = text.partition("/")
    if not slash or not protocol or not address:
        raise argparse.ArgumentTypeError(f"{text!r} is not an endpoint; write e.g. tcp/127.0.0.1:7447")
    if protocol in HOST_PORT_PROTOCOLS:
        found = _HOST_PORT.match(re.split(r"[?#]", address, maxsplit=1)[0])
        number = found["port"] if found else ""
        if not (number.isdigit() and int(number) <= 65535):
            raise argparse.ArgumentTypeError(
                f"{text!r}: a {protocol} endpoint is {protocol}/HOST:PORT with a port of 0-65535"
            )
    return text
