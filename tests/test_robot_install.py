"""A robot's install (docs/ROBOT-INSTALL.md): the project with its base dependencies alone, the robot
set, in a fresh venv.  It runs a real peer and the motor guard, and the commands that need an extra
say which in one line.  The module's tests share the venv: building it takes about 12 s here from
pip's cache, the module about 19 s in all.  A pip that cannot install fails the tests."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from runtime.net import NetOptions, local_endpoint, open_session
from shared.protocol import Keys

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "shared", "runtime", "peers", "camera_node", "tools", "configs")
EXTRAS_ONLY = ("cv2", "matplotlib", "mcap", "cryptography", "filterpy")
ROBOT_SET = {"eclipse-zenoh", "numpy", "scipy", "msgpack", "msgspec", "smbus2", "zenoh-swarm"}

pytestmark = pytest.mark.xdist_group("robot_install")  # one worker builds the venv, once


def _env() -> dict[str, str]:
    """This environment, less what would let the venv see this tree or the dev venv."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}


def _run(argv: list[str], cwd: Path, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)


def _reap(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def robot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The bin folder of a fresh venv holding the project installed from a copy of this tree (so the
    build leaves nothing in it), without extras."""
    base = tmp_path_factory.mktemp("robot")
    source = base / "src"
    source.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, source / name)
    made = _run([sys.executable, "-m", "venv", str(base / "venv")], base)
    assert made.returncode == 0, made.stderr
    bin_dir = base / "venv" / "bin"
    pip = [str(bin_dir / "python"), "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    installed = _run([*pip, str(source)], base, timeout=600.0)
    assert installed.returncode == 0, (
        f"pip could not install the robot set:\n{installed.stdout}{installed.stderr}"
    )
    return bin_dir


def test_the_robot_set_is_the_base_dependencies_and_no_extra(robot: Path) -> None:
    listed = _run(
        [
            str(robot / "python"),
            "-c",
            "import importlib.metadata as m; print(*(d.name for d in m.distributions()))",
        ],
        robot,
    )
    assert listed.returncode == 0, listed.stderr
    names = {name.lower().replace("_", "-") for name in listed.stdout.split()} - {"pip", "setuptools"}
    assert names == ROBOT_SET
    probe = "import importlib.util as u, sys; print(*(m for m in sys.argv[1:] if u.find_spec(m)))"
    found = _run([str(robot / "python"), "-c", probe, *EXTRAS_ONLY], robot)
    assert found.returncode == 0, found.stderr
    assert found.stdout.split() == []


def test_help_runs_without_extras(robot: Path) -> None:
    for argv, shows in (
        (["--help"], "motor-guard"),
        (["peer", "--help"], "--motors"),
        (["calibrate", "--help"], "wheels"),  # a robot's own step, which needs no OpenCV
    ):
        result = _run([str(robot / "swarm"), *argv], robot)
        assert (result.returncode, result.stderr) == (0, ""), result.stderr
        assert shows in result.stdout


def test_the_motor_guard_of_the_robot_set_runs_and_stops_on_sigterm(robot: Path, tmp_path: Path) -> None:
    socket = tmp_path / "motors.sock"
    argv = [
        str(robot / "swarm"),
        "motor-guard",
        "--socket",
        str(socket),
        "--board",
        f"log:{tmp_path / 'duty.log'}",
    ]
    with (tmp_path / "guard.err").open("wb") as err:
        guard = subprocess.Popen(argv, cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL, stderr=err)
    try:
        deadline = time.monotonic() + 20.0
        while not socket.exists() and guard.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        listening = socket.exists()
        guard.send_signal(signal.SIGTERM)
        code = guard.wait(10.0)
    finally:
        _reap(guard)
    stderr = (tmp_path / "guard.err").read_text(errors="replace")
    assert listening, stderr
    assert code == 0, stderr
    assert "Traceback" not in stderr


def test_a_peer_of_the_robot_set_joins_a_swarm_and_stops_on_sigterm(
    robot: Path, port_block: int, tmp_path: Path
) -> None:
    keys = Keys("robotinstall")
    seen = threading.Event()
    session = open_session(NetOptions("peer", listen=(local_endpoint(port_block),)))

    def on_alive(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr) == keys.alive(1):
            seen.set()

    token = session.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True)
    net = ["--listen", local_endpoint(port_block + 1), "--connect", local_endpoint(port_block)]
    argv = [str(robot / "swarm"), "peer", "--motors", "none", "--id", "1", "--swarm", keys.swarm, *net]
    with (tmp_path / "peer.err").open("wb") as err:
        peer = subprocess.Popen(argv, cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL, stderr=err)
    try:
        started = time.monotonic()
        joined = seen.wait(20.0)
        time.sleep(max(0.0, 2.0 - (time.monotonic() - started)))
        running = peer.poll() is None
        peer.send_signal(signal.SIGTERM)
        code = peer.wait(10.0)
    finally:
        _reap(peer)
        token.undeclare()
        session.close()
    stderr = (tmp_path / "peer.err").read_text(errors="replace")
    assert joined, f"no liveliness token from the peer in 20 s:\n{stderr}"
    assert running, stderr
    assert code == 0, stderr
    assert "Traceback" not in stderr


@pytest.mark.parametrize(
    ("argv", "command", "extra"),
    [
        (["report", "x.mcap"], "report", "station"),
        (["report", "--out", "d", "x.mcap"], "report", "station"),
        (["calibrate", "intrinsics", "a.png", "--out", "c.json"], "calibrate intrinsics", "camera"),
    ],
)
def test_a_command_that_needs_an_extra_names_it_in_one_line(
    robot: Path, argv: list[str], command: str, extra: str
) -> None:
    result = _run([str(robot / "swarm"), *argv], robot)
    assert result.returncode == 2
    hint = f"swarm {command} needs the '{extra}' extra: pip install 'zenoh-swarm[{extra}]'\n"
    assert (result.stdout, result.stderr) == ("", hint)
