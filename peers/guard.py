"""The motor guard: a small process that owns the motor board and zeroes it when the peer's commands stop
coming (issue 14, item 2).  A thread inside the peer cannot do that: a peer frozen by SIGSTOP, stalled by
the OS or killed by SIGKILL leaves its last duty on the board.

`swarm motor-guard --socket PATH` listens on a Unix datagram socket.  Each command is one datagram,
``!Idd`` (a sequence number, the left and right duty in [-1, 1]).  The guard applies it and answers with
what it applied, in the same form.  When no command has come for `timeout_s` (0.2 s: six frames, and
inside the 0.3 s a frozen or killed peer's motors have to stop in), it releases the motors; it does
so also on SIGTERM, SIGINT and any exit.
A malformed or out-of-range datagram is dropped, and the motors stay as they were until the timeout.

The peer's side is `GuardClient` (``swarm peer --motors guard``), which sends every duty and reads back
what was applied.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

from peers.boards import Board

log = logging.getLogger(__name__)

COMMAND = struct.Struct("!Idd")
TIMEOUT_S = 0.2
POLL_S = 0.01
REPLY_WAIT_S = 0.05


class GuardError(RuntimeError):
    """The guard cannot start, or the peer cannot reach it."""


class LogBoard:
    """A board that only appends what it is given to a file, one ``t left right`` line each (a dry run
    of the guard, and what the tests read)."""

    name = "log"
    address = 0

    def __init__(self, path: Path) -> None:
        self._file = path.open("a", buffering=1, encoding="utf-8")

    def set(self, left: float, right: float) -> None:
        self._file.write(f"{time.time():.6f} {left:.6f} {right:.6f}\n")

    def release(self) -> None:
        self.set(0.0, 0.0)

    def close(self) -> None:
        self.release()
        self._file.close()


def serve(board: Board, path: Path, timeout_s: float = TIMEOUT_S, stop: threading.Event | None = None) -> int:
    """Run the guard on `board` at the socket `path` until SIGTERM, SIGINT or `stop`; 0 on a clean exit."""
    stop = stop or threading.Event()
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        sock.bind(str(path))
    except OSError as exc:
        raise GuardError(f"cannot listen on {path}: {exc.strerror}") from None
    os.chmod(path, 0o660)  # (the peer's user, or its group)
    sock.settimeout(POLL_S)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    board.release()
    moving, last = False, -math.inf
    log.info(
        "motor guard on %s, board %s at %#04x, timeout %.2f s", path, board.name, board.address, timeout_s
    )
    try:
        while not stop.is_set():
            try:
                data, sender = sock.recvfrom(64)
            except TimeoutError:
                data, sender = b"", None
            now = time.monotonic()
            command = _command(data)
            if command is not None:
                seq, left, right = command
                board.set(left, right)
                moving, last = left != 0.0 or right != 0.0, now
                if sender:
                    with contextlib.suppress(OSError):  # (a peer that is gone gets no answer)
                        sock.sendto(COMMAND.pack(seq, left, right), sender)
            elif moving and now - last > timeout_s:
                board.release()
                moving = False
                log.warning("no motor command for %.2f s: motors released", now - last)
    finally:
        board.close()
        sock.close()
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
    return 0


def _command(data: bytes) -> tuple[int, float, float] | None:
    if len(data) != COMMAND.size:
        return None
    seq, left, right = COMMAND.unpack(data)
    if not (math.isfinite(left) and math.isfinite(right) and abs(left) <= 1.0 and abs(right) <= 1.0):
        return None
    return seq, left, right


class GuardClient:
    """The peer's end: `set(left, right)` sends the duties and returns what the guard applied."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind("")  # (an abstract address of its own, for the answers)
        self._sock.settimeout(REPLY_WAIT_S)
        self._seq = 0
        try:
            self.set(0.0, 0.0)
        except GuardError as exc:
            self._sock.close()
            raise GuardError(f"no motor guard answers on {path} ({exc}); start `swarm motor-guard`") from None

    def set(self, left: float, right: float) -> tuple[float, float]:
        self._seq = (self._seq + 1) % 2**32
        try:
            self._sock.sendto(COMMAND.pack(self._seq, left, right), self.path)
            while True:
                seq, applied_left, applied_right = COMMAND.unpack(self._sock.recv(64))
                if seq == self._seq:
                    return applied_left, applied_right
        except (OSError, struct.error) as exc:
            raise GuardError(f"the motor guard did not answer: {exc}") from None

    def close(self) -> None:
        with contextlib.suppress(GuardError):
            self.set(0.0, 0.0)
        self._sock.close()


def add_guard_args(parser: Any) -> None:
    parser.add_argument("--socket", type=Path, required=True, help="the Unix socket the peer sends to")
    parser.add_argument("--board", default="auto", help="auto, pca9685, scmd, or log:FILE (a dry run)")
    parser.add_argument("--bus", type=int, default=1, help="I2C bus number (default 1)")
    parser.add_argument("--address", type=lambda text: int(text, 0), help="the board's address, e.g. 0x60")
    parser.add_argument(
        "--timeout", type=float, default=TIMEOUT_S, help="release after this long without a command"
    )


def run_guard(args: Any) -> int:
    from peers.boards import BoardError, find_board, open_bus

    try:
        if args.board.startswith("log:"):
            board: Board = LogBoard(Path(args.board[len("log:") :]))
        else:
            board = find_board(open_bus(args.bus), args.board, args.address)
        print(f"motor guard: {board.name} on {args.socket}", flush=True)
        return serve(board, args.socket, args.timeout)
    except (BoardError, GuardError, OSError) as exc:
        print(f"swarm motor-guard: error: {exc}", flush=True)
        return 2
