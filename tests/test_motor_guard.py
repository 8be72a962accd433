"""The motor guard (issue 14, item 2): a process of its own owns the board, and the motors go to zero
within 0.3 s when the peer that drives them is frozen or killed, which no thread inside the peer can
promise.  Real processes: `swarm motor-guard` with the log board (it appends every duty it puts on
the motors), a world and a real `swarm peer --motors guard` flying a mission."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rig import Rig, short_scenario_file

from peers.guard import COMMAND, GuardClient, LogBoard, serve
from runtime.files import load_scenario

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = 0.3


def applied(log: Path) -> list[tuple[float, float, float]]:
    """(time, left, right) of every duty the guard put on the motors."""
    if not log.exists():
        return []
    rows = []
    for line in log.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3:
            rows.append((float(parts[0]), float(parts[1]), float(parts[2])))
    return rows


def wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.xdist_group("heavy")  # (the 0.3 s budget wants its core)
@pytest.mark.parametrize("how", [signal.SIGSTOP, signal.SIGKILL], ids=["frozen", "killed"])
def test_the_motors_stop_within_0_3_s_of_a_peer_frozen_or_killed(
    tmp_path: Path, port_block: int, how: int
) -> None:
    sock, log = tmp_path / "motors.sock", tmp_path / "applied.log"
    guard = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "motor-guard", "--socket", str(sock), "--board", f"log:{log}"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    path = short_scenario_file(tmp_path, duration_s=40.0)
    rig = Rig(tmp_path, port_block, load_scenario(path), str(path), swarm="guarded")
    try:
        wait_for(sock.exists, 20.0, "the guard's socket")
        rig.start_world()
        peer = rig.start_peer(1, "--motors", "guard", "--guard-socket", str(sock))
        rig.wait_for(lambda: 1 in rig.live(), 20.0, "the peer's token")
        rig.publish_mission(seq=1)
        wait_for(
            lambda: any(abs(left) + abs(right) > 0.05 for _, left, right in applied(log)),
            15.0,
            "the guard driving",
        )
        peer.send_signal(how)
        stopped_at = time.time()
        wait_for(
            lambda: any(t > stopped_at and left == right == 0.0 for t, left, right in applied(log)),
            2.0,
            "the release",
        )
        released = next(t for t, left, right in applied(log) if t > stopped_at and left == right == 0.0)
        moving_after = [row for row in applied(log) if row[0] > released and row[1:] != (0.0, 0.0)]
        print(
            f"released {1e3 * (released - stopped_at):.0f} ms after the peer was {signal.Signals(how).name}"
        )
        assert released - stopped_at <= BUDGET_S
        assert not moving_after
        rig.forget("peer 1")
    finally:
        if how == signal.SIGSTOP and rig.procs.get("dead peer 1") is not None:
            rig.procs["dead peer 1"].send_signal(signal.SIGKILL)
        rig.close()
        guard.send_signal(signal.SIGTERM)
        out, _ = guard.communicate(timeout=10)
    assert guard.returncode == 0, out
    assert applied(log)[-1][1:] == (0.0, 0.0)  # and released on its own way out


def test_the_guard_answers_what_it_applied_and_drops_what_is_malformed(tmp_path: Path) -> None:
    sock, log = tmp_path / "g.sock", tmp_path / "applied.log"
    stop = threading.Event()
    server = threading.Thread(target=serve, args=(LogBoard(log), sock, 0.2, stop), daemon=True)
    server.start()
    try:
        wait_for(sock.exists, 5.0, "the socket")
        client = GuardClient(sock)
        assert client.set(0.4, -0.2) == (0.4, -0.2)
        import socket

        raw = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        for bad in (b"", b"x" * 7, COMMAND.pack(1, 2.0, 0.0), COMMAND.pack(1, float("nan"), 0.0)):
            raw.sendto(bad, str(sock))
        raw.close()
        time.sleep(0.1)
        assert applied(log)[-1][1:] == (0.4, -0.2)  # (the bad ones changed nothing)
        wait_for(lambda: applied(log)[-1][1:] == (0.0, 0.0), 1.0, "the timeout's release")
        client.close()
    finally:
        stop.set()
        server.join(2.0)
