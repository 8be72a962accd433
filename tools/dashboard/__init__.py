"""`swarm dashboard [--port 8080] [--connect ...]`: the operator's web page over Zenoh.

A local page (127.0.0.1 by default, every asset in the package) shows the live arena, each robot's
health and the mission in force, and sends missions and the estop on Zenoh.  The process is a thin
shell: it reads the wire protocol and publishes validated messages, and decides nothing for the robots.
The same page therefore works against the virtual world, a replay and real hardware.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import math
import secrets
import ssl
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.args import port, swarm_name
from runtime.net import DEFAULT_PORT, NetError, NetOptions, add_net_args, local_endpoint, net_options
from runtime.program import Program
from shared.config import Arena, ConfigError
from shared.protocol import Keys

if TYPE_CHECKING:
    from tools.dashboard.server import Remote

log = logging.getLogger(__name__)
MIN_TOKEN_CHARS = 16

DEFAULT_SCENARIO = "swarm_obstacle_noisy"
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
DESCRIPTION = (
    "The operator's web page for a live swarm: the arena, each robot's health, missions and the estop. "
    "Without --connect or --zenoh-config it joins the mesh of `swarm demo` (tcp/127.0.0.1:7447)."
)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", type=port, default=8080, help="HTTP port of the page (default 8080)")
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to serve on (default 127.0.0.1, this machine only). Any other address serves "
        "over TLS (--tls-cert, --tls-key) to holders of the token only",
    )
    parser.add_argument("--tls-cert", type=Path, help="certificate to serve with beyond this machine")
    parser.add_argument("--tls-key", type=Path, help="its private key")
    parser.add_argument(
        "--token-file", type=Path, help="the token a remote page must give (default: a new one, printed)"
    )
    parser.add_argument(
        "--swarm", type=swarm_name, default="demo", help="swarm name, the second part of every key"
    )
    parser.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        help=f"scenario name or file for the arena and the default cruise speed (default {DEFAULT_SCENARIO})",
    )
    parser.add_argument(
        "--arena",
        nargs=4,
        type=float,
        metavar=("XMIN", "YMIN", "XMAX", "YMAX"),
        help="floor rectangle in metres, overriding the scenario's (for hardware: the camera's view)",
    )
    parser.add_argument("--rate", type=float, default=15.0, help="snapshots per second to the page (5-30)")
    add_net_args(parser)


def _arena(args: argparse.Namespace, scenario_arena: Arena) -> Arena:
    if args.arena is None:
        return scenario_arena
    xmin, ymin, xmax, ymax = args.arena
    if not all(math.isfinite(v) for v in args.arena) or xmin >= xmax or ymin >= ymax:
        raise ConfigError(
            "--arena",
            "",
            f"{xmin:g} {ymin:g} {xmax:g} {ymax:g} is not a rectangle",
            "give XMIN YMIN XMAX YMAX with XMIN < XMAX and YMIN < YMAX, in metres",
        )
    return Arena(xmin, ymin, xmax, ymax)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _remote(args: argparse.Namespace) -> Remote | None:
    """Beyond loopback, the token and the TLS certificate the page is served with; ConfigError naming
    what is missing, so that the dashboard never serves the robots' controls in the clear."""
    from tools.dashboard.server import Remote

    if is_loopback(args.host):
        return None
    if args.tls_cert is None or args.tls_key is None:
        raise ConfigError(
            "--host",
            "",
            f"serving on {args.host} exposes the robots' controls beyond this machine",
            "give --tls-cert and --tls-key (e.g. from `swarm keys issue DIR --operator NAME --host HOST`)",
        )
    token = secrets.token_urlsafe(24)
    if args.token_file is not None:
        try:
            token = args.token_file.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(
                str(args.token_file), "", f"cannot be read ({exc})", "give a text file"
            ) from None
        if len(token) < MIN_TOKEN_CHARS or not token.isprintable() or ";" in token:
            raise ConfigError(
                str(args.token_file), "", f"holds no usable token (at least {MIN_TOKEN_CHARS} characters)", ""
            )
    remote = Remote(token, args.tls_cert, args.tls_key)
    try:
        remote.context()
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(
            "--tls-cert", "", f"{args.tls_cert} and {args.tls_key} do not load ({exc})", ""
        ) from None
    return remote


def join_demo(opts: NetOptions) -> NetOptions:
    """Without a config file, an operator's tool joins the demo's mesh (`swarm demo` seeds on port
    7447) and listens on a port the kernel picks: the bundled peer config listens on 7447 itself,
    which the demo's seed already holds."""
    if opts.config_file is not None:
        return opts
    listen = () if opts.mode == "client" else (DEFAULT_LISTEN,)  # a client only dials out
    return opts.with_defaults(listen=listen, connect=(local_endpoint(DEFAULT_PORT),))


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM, then close the HTTP server and the Zenoh session."""
    from runtime.files import load_scenario
    from tools.dashboard.live import SwarmView
    from tools.dashboard.server import DashboardServer

    if not 5.0 <= args.rate <= 30.0:
        raise ConfigError("--rate", "", f"{args.rate:g} is outside 5..30", "give snapshots per second")
    keys = Keys(args.swarm)  # (checked by the argument's type)
    remote = _remote(args)
    scenario = load_scenario(args.scenario)
    arena = _arena(args, scenario.arena)
    with Program(join_demo(net_options(args))) as program:
        robot, cruise = scenario.agent.robot, scenario.mission.cruise_speed_mps
        view = SwarmView(program.session, keys, robot, cruise, scenario.timing)
        view.catalog(len(scenario.robots))  # a broken formation file fails here, not on a click
        try:
            server = DashboardServer((args.host, args.port), view, arena, args.rate, remote)
        except OSError as exc:
            print(
                f"swarm dashboard: error: cannot serve on {args.host}:{args.port}: {exc.strerror or exc}; "
                "give a free port with --port",
                file=sys.stderr,
            )
            return 2
        program.defer(view.close)
        view.start()
        program.defer(server.close)
        server.serve()
        host = f"[{args.host}]" if ":" in args.host else args.host
        where = (
            f"http://{host}:{server.port}/"
            if remote is None
            else f"https://{host}:{server.port}/?token={remote.token}"
        )
        print(f"dashboard for swarm {keys.swarm!r} on {where} (Ctrl-C stops it)", flush=True)
        program.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m tools.dashboard`: the same as `swarm dashboard`."""
    parser = argparse.ArgumentParser(prog="swarm dashboard", description=DESCRIPTION)
    parser.add_argument("-v", "--verbose", action="store_true", help="log every request")
    add_args(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING, format="%(name)s: %(message)s"
    )
    try:
        return run(args)
    except (ConfigError, NetError) as exc:
        print(f"swarm dashboard: error: {exc}", file=sys.stderr)
        return 2
