"""The dashboard beyond this machine (issue 16, item 3): it will not serve another address without TLS,
and there it answers only to the token, over HTTPS with the operator's certificate.  A real `swarm
dashboard` process bound to every address, reached on loopback only."""

from __future__ import annotations

import http.client
import json
import signal
import ssl
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from runtime.net import local_endpoint
from tools import keys

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "a-token-for-the-test-0123456789"


def dashboard(port: int, zenoh_port: int, *extra: str) -> subprocess.Popen[str]:
    net = ["--listen", local_endpoint(zenoh_port), "--connect", local_endpoint(zenoh_port + 1)]
    argv = ["dashboard", "--host", "0.0.0.0", "--port", str(port), *net, *extra]
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", *argv],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_another_address_without_tls_is_refused(port_block: int) -> None:
    proc = dashboard(port_block, port_block + 1)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "exposes the robots' controls beyond this machine" in err and "--tls-cert" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.fixture
def served(tmp_path: Path, port_block: int) -> Iterator[tuple[int, ssl.SSLContext]]:
    site = tmp_path / "keys"
    keys.init(site)
    keys.issue(site, keys.identity(operator="console"))
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    tls = ["--tls-cert", str(site / "operator-console.pem"), "--tls-key", str(site / "operator-console.key")]
    proc = dashboard(port_block, port_block + 1, *tls, "--token-file", str(token_file))
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert f"https://0.0.0.0:{port_block}/?token={TOKEN}" in line, (
            line,
            proc.stderr.read() if proc.poll() else "",
        )
        context = ssl.create_default_context(cafile=str(site / "ca.pem"))
        yield port_block, context
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=10)


def request(
    port: int, context: ssl.SSLContext, method: str, path: str, **headers: str
) -> http.client.HTTPResponse:
    connection = http.client.HTTPSConnection("127.0.0.1", port, context=context, timeout=10)
    body = headers.pop("body", None)
    connection.request(method, path, body=body, headers=headers)
    return connection.getresponse()


def test_over_tls_only_the_token_gets_in(served: tuple[int, ssl.SSLContext]) -> None:
    port, context = served
    for path in ("/", "/api/info", "/events"):
        answer = request(port, context, "GET", path)
        assert answer.status == 401 and "token" in json.loads(answer.read())["error"], path
    wrong = request(port, context, "GET", "/?token=not-the-token")
    assert wrong.status == 401
    login = request(port, context, "GET", f"/?token={TOKEN}")
    cookie = login.getheader("Set-Cookie") or ""
    assert login.status == 303 and login.getheader("Location") == "/"
    assert cookie.startswith(f"swarm_token={TOKEN};") and all(
        f in cookie for f in ("HttpOnly", "Secure", "SameSite=Strict")
    )
    page = request(port, context, "GET", "/", Cookie=f"swarm_token={TOKEN}")
    assert page.status == 200 and b"<html" in page.read().lower()
    post = {"Content-Type": "application/json", "body": json.dumps({"active": True})}
    refused = request(port, context, "POST", "/api/estop", **post)
    assert refused.status == 401
    pressed = request(port, context, "POST", "/api/estop", Authorization=f"Bearer {TOKEN}", **post)
    assert pressed.status == 200, pressed.read()
    plain = http.client.HTTPConnection("127.0.0.1", port, timeout=5)  # no TLS: no answer in the clear
    with pytest.raises((http.client.HTTPException, ConnectionError, OSError)):
        plain.request("GET", "/")
        plain.getresponse().read()
        raise AssertionError("answered in the clear")


def test_a_token_file_too_short_is_refused(tmp_path: Path, port_block: int) -> None:
    site = tmp_path / "keys"
    keys.init(site)
    keys.issue(site, keys.identity(operator="console"))
    short = tmp_path / "token"
    short.write_text("short")
    tls = ["--tls-cert", str(site / "operator-console.pem"), "--tls-key", str(site / "operator-console.key")]
    proc = dashboard(port_block, port_block + 1, *tls, "--token-file", str(short))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "holds no usable token" in err, err
