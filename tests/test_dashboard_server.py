"""The dashboard's server answers everything with JSON (issue 13, item 9): other methods 405, bodies
nested too deep 400, too big 413, shorter than announced 408 (in seconds, not the connection's
timeout), the standard library's own errors too; and a page's first event is a full snapshot.  A real
`swarm dashboard` process on loopback, spoken to over raw sockets as a careless or hostile client would."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from runtime.net import local_endpoint

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def port(port_block: int) -> Iterator[int]:
    net = ["--listen", local_endpoint(port_block + 1), "--connect", local_endpoint(port_block + 2)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "dashboard", "--port", str(port_block), *net],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert f"127.0.0.1:{port_block}" in line, (line, proc.stderr.read() if proc.poll() else "")
        yield port_block
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
        assert "Traceback" not in err, err


def exchange(port: int, raw: bytes, *, half_close: bool = False) -> tuple[int, dict, bytes, float]:
    """(status, JSON body, head, seconds to the answer) of one raw request."""
    started = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=15) as conn:
        conn.sendall(raw)
        if half_close:
            conn.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := conn.recv(65536):
            data += chunk
    elapsed = time.monotonic() - started
    head, _, body = data.partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    assert b"application/json" in head, head
    return status, json.loads(body) if body else {}, head, elapsed  # (HEAD: no body)


def post(path: str, body: bytes, length: int | None = None) -> bytes:
    size = len(body) if length is None else length
    return (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"Content-Length: {size}\r\nConnection: close\r\n\r\n"
    ).encode() + body


def test_every_answer_is_json_with_the_right_status(port: int) -> None:
    for method in ("PUT", "DELETE", "PATCH", "OPTIONS", "HEAD", "BREW"):
        status, body, head, _ = exchange(port, f"{method} / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
        assert status == 405 and (method == "HEAD" or "use GET or POST" in body["error"]), method
        assert b"Allow: GET, POST" in head
    deep = b'{"goal":' + b"[" * 1000 + b"]" * 1000 + b"}"
    status, body, _, _ = exchange(port, post("/api/mission", deep))
    assert status == 400 and "nests deeper than" in body["error"]
    status, body, _, _ = exchange(port, post("/api/estop", b"{}", length=10**6))
    assert status == 413 and "exceeds" in body["error"]
    status, body, _, _ = exchange(port, b"GET / HTTP/1.1 and more\r\n\r\n")  # (the library's own 400)
    assert status == 400 and "Bad request" in body["error"]
    status, body, _, _ = exchange(port, b"GET / HTTP/7.0\r\nHost: 127.0.0.1\r\n\r\n")
    assert status == 505 and body["error"]
    status, body, _, _ = exchange(port, post("/api/estop", b'{"active": maybe}'))
    assert status == 400 and "not JSON" in body["error"]


def test_a_body_shorter_than_announced_is_answered_408_in_seconds(port: int) -> None:
    for half_close in (False, True):  # the client waits, or it has closed its side
        status, body, _, elapsed = exchange(
            port, post("/api/estop", b'{"active"', length=200), half_close=half_close
        )
        assert status == 408 and "did not arrive" in body["error"]
        assert elapsed < 5.0, f"answered after {elapsed:.1f} s"


def test_the_first_event_is_a_full_snapshot(port: int) -> None:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as conn:
        conn.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        data = b""
        while b"\ndata: " not in data or not data.rstrip(b"\n").endswith(b"}"):
            data += conn.recv(65536)
    first = data.split(b"\ndata: ", 1)[1].split(b"\n\n", 1)[0]
    snapshot = json.loads(first)
    assert {"t", "swarm", "robots", "obstacles"} <= set(snapshot)
