"""`swarm peer --id N --swarm NAME`: parse the options, open the session, run the robot until a signal."""

from __future__ import annotations

import argparse
import logging
import tomllib
from pathlib import Path

from peers.motors import BACKENDS, make_motors
from peers.net import add_net_args, close_session, net_options, open_session, stop_on_signals
from peers.peer import Peer, PeerOptions
from shared.config import ConfigError, RobotConfig, parse_robot_config, robot_config_of

log = logging.getLogger("swarm.peer")


def add_peer_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", type=int, required=True, help="this robot's id (1..65535)")
    parser.add_argument("--swarm", default="demo", help="swarm name, the second part of every key")
    parser.add_argument("--motors", choices=BACKENDS, default="virtual", help="motor backend")
    config = parser.add_mutually_exclusive_group()
    config.add_argument("--robot-config", type=Path, help="robot file ([robot], [control], [motors])")
    config.add_argument("--scenario", help="take [robot] and [control] from this scenario")
    parser.add_argument(
        "--duration", type=float, help="stop after this many seconds (default: run until a signal)"
    )
    add_net_args(parser)


def load_robot_config(args: argparse.Namespace) -> RobotConfig:
    if args.scenario:
        from tools.scenarios import load_scenario

        return robot_config_of(load_scenario(args.scenario))
    if args.robot_config is None:
        return parse_robot_config({}, "<defaults>")
    path: Path = args.robot_config
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot be read ({exc.strerror})", "check the path") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(
            str(path), "", f"is not valid TOML ({exc})", "fix the syntax at that line"
        ) from None
    return parse_robot_config(data, str(path))


def run_peer(args: argparse.Namespace) -> int:
    if not 1 <= args.id <= 65535:
        raise ConfigError("--id", "", f"{args.id} is not a robot id", "give 1..65535")
    config = load_robot_config(args)
    options = PeerOptions(args.id, args.swarm, config)
    motors = make_motors(args.motors, config.agent.robot.max_wheel_speed_mps, config.motors)
    stop = stop_on_signals()
    session = open_session(net_options(args))
    try:
        peer = Peer(session, options, motors)
        stop.also_set(peer.wake)  # the control loop sleeps on its wake event, up to a watchdog deadline
        peer.start()
        peer.run(stop, args.duration)
        peer.close()
    finally:
        motors.close()
        close_session(session)
    return 0
