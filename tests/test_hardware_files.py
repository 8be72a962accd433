"""The systemd units in configs/systemd start commands that the CLI accepts, with the options
docs/HARDWARE.md promises (a restart policy, the guard before the peer)."""

from __future__ import annotations

import configparser
import shlex
from pathlib import Path

import pytest

from tools.cli import build_parser

UNITS = Path(__file__).resolve().parents[1] / "configs" / "systemd"


def _unit(name: str) -> configparser.ConfigParser:
    unit = configparser.ConfigParser(interpolation=None, strict=False)
    text = (UNITS / name).read_text(encoding="utf-8").replace("\\\n", " ")
    unit.read_string(text)
    return unit


@pytest.mark.parametrize(
    ("name", "command"), [("swarm-motor-guard.service", "motor-guard"), ("swarm-peer@.service", "peer")]
)
def test_each_unit_runs_a_command_the_cli_accepts_and_restarts_it(name: str, command: str) -> None:
    unit = _unit(name)
    service = unit["Service"]
    argv = shlex.split(service["ExecStart"].replace("%i", "3"))
    assert Path(argv[0]).name == "swarm" and argv[1] == command
    args = build_parser().parse_args(argv[1:])
    assert args.func is not None
    assert service["Restart"] == "always"
    if command == "peer":
        assert (args.id, args.motors) == (3, "guard")
        guard = shlex.split(_unit("swarm-motor-guard.service")["Service"]["ExecStart"])
        assert str(args.guard_socket) == guard[guard.index("--socket") + 1]  # the same socket
        assert "swarm-motor-guard.service" in unit["Unit"]["Requires"]
        assert service["KillSignal"] == "SIGTERM"
