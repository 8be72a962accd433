"""The dashboard's HTTP side (standard library only): the page, its live data and its actions.

* ``GET /`` and ``/static/<file>``: the page, from the package (no CDN, no internet);
* ``GET /api/info``: swarm, arena and the formations an operator may choose for the live robot count;
* ``GET /events``: Server-Sent Events, one JSON snapshot of the swarm per event at `rate_hz`;
* ``GET /api/image.jpg``: the camera's newest picture (its marks are in the snapshot's ``image``);
* ``GET /api/replay``, ``POST /api/replay`` ``{"op": "pause"|"play"|"speed"|"seek", "value": x}``: the
  status of `swarm replay`, and its controls (404 when no replay answers);
* ``POST /api/mission``, ``/api/run``, ``/api/estop``: validated by `actions`, then one message on
  Zenoh, or HTTP 4xx ``{"error": ...}`` and nothing published.

The shell holds no control logic.  It also refuses what a browser may be tricked into sending: the
actions need ``Content-Type: application/json`` (a cross-site page cannot send that without a CORS
preflight, which this server never grants), a foreign ``Origin`` is refused, and on a loopback address
the ``Host`` must be a loopback name (against DNS rebinding).

Served on any other address (`Remote`), every request needs the token, over TLS: a browser opens
``https://HOST:PORT/?token=TOKEN`` once and keeps it in a cookie (HttpOnly, Secure, SameSite=Strict);
other clients send ``Authorization: Bearer TOKEN``.
"""

from __future__ import annotations

import contextlib
import hmac
import json
import logging
import math
import ssl
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from shared.config import Arena, ConfigError, FormationFile
from shared.protocol import MissionMsg
from tools.dashboard import actions
from tools.dashboard.actions import RequestError
from tools.dashboard.alerts import Alert, Alerts
from tools.dashboard.live import SwarmView, estop_confirmed, mission_confirmed

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
DRAIN_LIMIT_BYTES = 1024 * 1024
BODY_TIMEOUT_S = 2.0
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")
SECURITY_HEADERS = {
    # Nothing but this server: the page cannot load (or leak to) any outside URL, even by mistake.
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Cache-Control": "no-store",
}


TOKEN_COOKIE = "swarm_token"
REPLAY_OPS = ("pause", "play", "speed", "seek")


@dataclass(frozen=True, slots=True)
class Remote:
    """What serving beyond this machine takes: the token every request must carry, and the TLS
    certificate and key the page is served with (an operator's, from `swarm keys issue --operator`)."""

    token: str
    certificate: Path
    key: Path

    def context(self) -> ssl.SSLContext:
        context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
        context.minimum_version = ssl.TLSVersion.TLSv1_2
        context.load_cert_chain(self.certificate, self.key)
        return context


def host_name(header: str) -> str:
    """The name part of a Host header: `127.0.0.1:8080` -> `127.0.0.1`, `[::1]:8080` -> `[::1]`."""
    if header.startswith("["):
        return header.split("]", 1)[0] + "]"
    return header.rsplit(":", 1)[0]


class Broadcaster:
    """Builds one snapshot per period, shared by every open event stream (however many tabs are open,
    the swarm is read and encoded once), and only while someone listens."""

    def __init__(self, view: SwarmView, rate_hz: float, stop: threading.Event) -> None:
        self.view = view
        self.period_s = 1.0 / rate_hz
        self.stop = stop
        self._cond = threading.Condition()
        self._version = 0
        self._data = b""
        self._listeners = 0
        self._thread = threading.Thread(target=self._run, name="dashboard-broadcast", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self.stop.is_set():
            with self._cond:
                listening = self._listeners > 0
            if listening:
                try:
                    data = json.dumps(self.view.snapshot(), separators=(",", ":")).encode()
                except Exception:  # a bug must not end the stream for good: log it, try next period
                    log.exception("snapshot failed")
                else:
                    with self._cond:
                        self._version += 1
                        self._data = data
                        self._cond.notify_all()
            next_t += self.period_s
            self.stop.wait(max(0.0, next_t - time.monotonic()))
            next_t = max(next_t, time.monotonic() - self.period_s)  # no burst after a stall
        with self._cond:
            self._cond.notify_all()

    @property
    def version(self) -> int:
        with self._cond:
            return self._version

    def listen(self, delta: int) -> None:
        with self._cond:
            self._listeners += delta

    def wait_next(self, version: int, timeout_s: float) -> tuple[int, bytes] | None:
        """The snapshot after `version`, or None after `timeout_s` (or at shutdown)."""
        with self._cond:
            self._cond.wait_for(lambda: self._version != version or self.stop.is_set(), timeout_s)
            if self._version == version or self.stop.is_set():
                return None
            return self._version, self._data


class DashboardServer(ThreadingHTTPServer):
    daemon_threads = True  # an open event stream must not hold the process at exit

    def __init__(
        self,
        address: tuple[str, int],
        view: SwarmView,
        arena: Arena,
        rate_hz: float = 15.0,
        remote: Remote | None = None,
    ) -> None:
        super().__init__(address, Handler)
        self.remote = remote
        if remote is not None:  # every connection is TLS from its first byte; the handshake runs in the
            # request's thread, under its timeout, not in the one that accepts
            context = remote.context()
            self.socket = context.wrap_socket(self.socket, server_side=True, do_handshake_on_connect=False)
        self.view = view
        self.arena = arena
        view.alerts = Alerts(arena, view.robot.body_radius_m)
        self.stop = threading.Event()
        self.broadcaster = Broadcaster(view, rate_hz, self.stop)
        self.loopback = address[0] in ("127.0.0.1", "::1", "localhost") or address[0].startswith("127.")

    @property
    def port(self) -> int:
        return int(self.server_address[1])

    def serve(self) -> None:
        self.broadcaster.start()
        threading.Thread(target=self.serve_forever, name="dashboard-http", daemon=True).start()

    def close(self) -> None:
        self.stop.set()
        self.shutdown()
        self.server_close()

    # Actions: validate, then publish exactly one message --------------------------------------------

    def _catalog(self, count: int) -> dict[str, FormationFile]:
        """The formations on offer: the one in force first (a scenario's own formation is in no file, and
        an operator who only moves the goal must not reshape the swarm), then the catalog."""
        try:
            catalog = self.view.catalog(count)
        except ConfigError as exc:  # a file edited while the dashboard runs
            raise RequestError(f"the formation files cannot be read: {exc}", 500) from None
        mission = self.view.mission()
        if mission is not None:
            current = mission.to_mission().formation
            if current.name not in catalog and current.size >= count:
                entry = FormationFile(current.name, "the formation of the mission in force", current)
                catalog = {current.name: entry, **catalog}
        return catalog

    def info(self) -> dict[str, Any]:
        count = self.view.robot_count()
        catalog = self._catalog(count)
        mission = self.view.mission()
        return {
            "swarm": self.view.keys.swarm,
            "arena": list(self.arena.bounds),
            "robot_count": count,
            "robot_radius_m": self.view.robot.body_radius_m,
            "cruise_speed_mps": self.view.cruise_speed_mps(),
            "current_formation": None if mission is None else mission.formation["name"],
            "formations": [
                {"name": f.name, "description": f.description, "offsets": f.formation.offsets}
                for f in catalog.values()
            ],
        }

    def post_mission(self, body: bytes) -> dict[str, Any]:
        """A new mission; a refused one is also an alert, where the goal was (when it is a point)."""
        data = actions.parse_body(body, actions.MISSION_KEYS, ("formation",))
        try:
            return self._mission(data)
        except RequestError as exc:
            goal = data.get("goal")
            where = goal if isinstance(goal, list) and len(goal) == 2 else None
            x, y = (
                (float(where[0]), float(where[1]))
                if where and all(_finite(v) for v in where)
                else (None, None)
            )
            assert self.view.alerts is not None
            self.view.alerts.add(Alert(self.view.clock.now(), "refused", f"goal refused: {exc}", x, y))
            raise

    def _refuse_in_replay(self) -> None:
        if self.view.replaying:
            raise RequestError(
                "a recording is being replayed on this swarm: the robots shown are recorded, and a mission "
                "would reach only live ones; stop the replay first (the estop still works)",
                409,
            )

    def _mission(self, data: dict[str, Any]) -> dict[str, Any]:
        self._refuse_in_replay()
        view = self.view
        with view.action_lock:
            catalog = self._catalog(view.robot_count())
            obstacles = view.obstacles()
            entry, route = actions.parse_mission_request(data, self.arena, catalog)
            heading = actions.parse_heading(data)
            if route is None:  # a new formation on the route in force, from the waypoint it heads for
                route = self._remaining_route()
                held = view.mission()
                heading = None if held is None else held.goal_heading
            ground = actions.Ground(obstacles, self.arena.bounds, max(view.robot_count(), 1), view.robot)
            message, notes = actions.new_mission(
                entry, route, view.cruise_speed_mps(), view.highest_seq(), view.clock.now(), ground, heading
            )
            sent = time.monotonic()
            view.publish(view.keys.mission, message)
        return self._published(message, sent) | {"notes": list(notes)}

    def _remaining_route(self) -> tuple[tuple[float, float], ...]:
        mission = self.view.mission()
        if mission is None or not mission.route:
            raise RequestError("no route is in force to apply a formation to: set a goal or a path", 409)
        route = tuple((float(x), float(y)) for x, y in mission.route)
        return route[self.view.active_waypoint(mission) :]

    def post_run(self, body: bytes) -> dict[str, Any]:
        running = actions.parse_flag(actions.parse_body(body, ("running",), ("running",)), "running")
        self._refuse_in_replay()
        view = self.view
        with view.action_lock:
            message = actions.reissue(view.mission(), running, view.highest_seq(), view.clock.now())
            sent = time.monotonic()
            view.publish(view.keys.mission, message)
        return self._published(message, sent)

    def post_replay(self, body: bytes) -> dict[str, Any]:
        """Pause, play, speed or seek the replay (`swarm replay`'s control queryable)."""
        data = actions.parse_body(body, ("op", "value"), ("op",))
        op, value = data["op"], data.get("value")
        if op not in REPLAY_OPS:
            raise RequestError(f"op: {str(op)[:40]!r} is not one of {', '.join(REPLAY_OPS)}")
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise RequestError("value: give a number")
        return self.replay_status(op, value)

    def replay_status(self, op: str = "status", value: float | None = None) -> dict[str, Any]:
        status = self.view.replay_command(op, value)
        if status is None:
            raise RequestError("no replay answers on this swarm (is `swarm replay` running?)", 404)
        if not status.get("ok"):
            raise RequestError(str(status.get("error", "the replay refused the command")))
        return status

    def post_estop(self, body: bytes) -> dict[str, Any]:
        """Publish at once; then (the lock released, so that a second press is never held up) wait for
        what the robots confirm: each one's next state or wheels message, stopped by the estop."""
        active = actions.parse_flag(actions.parse_body(body, ("active",), ("active",)), "active")
        message = actions.estop(active, self.view.clock.now())
        with self.view.action_lock:
            sent = time.monotonic()
            self.view.publish(self.view.keys.estop, message)
        log.info("estop %s", "pressed" if active else "released")
        ack = self.view.confirm(sent, estop_confirmed(active))
        return {"ok": True, "active": active, "ack": ack.to_json("stopped" if active else "released")}

    def _published(self, message: MissionMsg, sent: float) -> dict[str, Any]:
        """The reply to a mission action, with what the robots confirmed (each one's next state on it)."""
        log.info(
            "mission %d published (%s, running %s)", message.seq, message.formation["name"], message.running
        )
        ack = self.view.confirm(sent, mission_confirmed(message.seq))
        return {
            "ok": True,
            "ack": ack.to_json(f"on mission #{message.seq}"),
            "seq": message.seq,
            "running": message.running,
            "formation": message.formation["name"],
            "route": message.route,
        }


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


class Handler(BaseHTTPRequestHandler):
    server: DashboardServer
    server_version = "zenoh-swarm-dashboard"
    timeout = 10.0  # a client that stops reading cannot hold a thread for ever

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def _send(self, status: int, body: bytes, content_type: str, extra: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        for name, value in {**SECURITY_HEADERS, **(extra or {})}.items():
            self.send_header(name, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, data: dict[str, Any]) -> None:
        self._send(status, json.dumps(data).encode(), "application/json")

    def _error(self, status: int, message: str, extra: dict[str, str] | None = None) -> None:
        # (a request line too malformed to parse leaves no method and no path)
        log.info("refused %s %s: %s", self.command, getattr(self, "path", "")[:100], message)
        self._send(status, json.dumps({"error": message}).encode(), "application/json", extra)

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """What the standard library answers itself (a malformed request line, an unknown method, a
        header too long), as JSON like every other answer rather than its HTML page."""
        self.close_connection = True
        if self.request_version == "HTTP/0.9":  # (what an unparsable request line is taken for)
            self.request_version = "HTTP/1.1"  # so the answer gets its status line and headers
        try:
            status = HTTPStatus(code)
        except ValueError:
            status = HTTPStatus.BAD_REQUEST
        if status == HTTPStatus.NOT_IMPLEMENTED:  # a method nobody serves
            self._not_allowed()
            return
        self._error(status, message or status.phrase)

    def _not_allowed(self) -> None:
        self._error(
            HTTPStatus.METHOD_NOT_ALLOWED,
            f"{str(self.command)[:20]} is not served here: use GET or POST",
            {"Allow": "GET, POST"},
        )

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_HEAD = _not_allowed

    def _guarded(self, handle: Callable[[], None]) -> None:
        """A bug answers 500 with JSON and is logged; it never leaves a request unanswered."""
        try:
            handle()
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True
        except Exception:
            log.exception("%s %s failed", self.command, self.path[:100])
            self.close_connection = True
            with contextlib.suppress(OSError):  # (the client may be gone too)
                self._error(
                    HTTPStatus.INTERNAL_SERVER_ERROR, "the dashboard failed on this request; see its log"
                )

    def _host_ok(self) -> bool:
        """On loopback, only loopback names (a DNS-rebinding page would arrive with its own name)."""
        if not self.server.loopback:
            return True
        return host_name(self.headers.get("Host") or "") in LOOPBACK_HOSTS

    def _authorised(self) -> bool:
        """Served beyond this machine, the request carries the token (cookie or bearer header)."""
        remote = self.server.remote
        if remote is None:
            return True
        given = ""
        bearer = self.headers.get("Authorization") or ""
        if bearer.startswith("Bearer "):
            given = bearer[len("Bearer ") :].strip()
        for part in (self.headers.get("Cookie") or "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == TOKEN_COOKIE:
                given = given or value
        return hmac.compare_digest(given.encode(), remote.token.encode())

    def _log_in(self) -> bool:
        """``/?token=TOKEN``: the right token becomes a cookie and the page loads without it in the URL."""
        remote = self.server.remote
        query = self.path.split("?", 1)[1] if "?" in self.path else ""
        token = next((v for k, _, v in (p.partition("=") for p in query.split("&")) if k == "token"), None)
        if remote is None or token is None or not hmac.compare_digest(token.encode(), remote.token.encode()):
            return False
        cookie = f"{TOKEN_COOKIE}={remote.token}; HttpOnly; Secure; SameSite=Strict; Path=/"
        self._send(HTTPStatus.SEE_OTHER, b"", "text/plain", {"Location": "/", "Set-Cookie": cookie})
        return True

    def do_GET(self) -> None:
        self._guarded(self._get)

    def do_POST(self) -> None:
        self._guarded(self._post)

    def _get(self) -> None:
        if not self._host_ok():
            self._error(HTTPStatus.FORBIDDEN, "this dashboard answers only to its loopback address")
            return
        if not self._authorised():
            if not self._log_in():
                self._error(HTTPStatus.UNAUTHORIZED, "open the link with the token the dashboard printed")
            return
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            self._static("index.html")
        elif path.startswith("/static/"):
            self._static(path[len("/static/") :])
        elif path == "/api/info":
            try:
                self._json(HTTPStatus.OK, self.server.info())
            except RequestError as exc:
                self._error(exc.status, str(exc))
        elif path == "/events":
            self._events()
        elif path == "/api/image.jpg":
            self._picture()
        elif path == "/api/replay":
            try:
                self._json(HTTPStatus.OK, self.server.replay_status())
            except RequestError as exc:
                self._error(exc.status, str(exc))
        else:
            self._error(HTTPStatus.NOT_FOUND, f"no such page: {path[:100]}")

    def _picture(self) -> None:
        picture = self.server.view.picture()
        if picture is None:
            self._error(HTTPStatus.NOT_FOUND, "no camera picture yet (`swarm camera --image-hz N` sends one)")
            return
        self._send(HTTPStatus.OK, picture.jpeg, "image/jpeg")

    def _static(self, name: str) -> None:
        # Only the files that ship in the package: no path from the request reaches the file system.
        files = {p.name: p for p in STATIC_DIR.iterdir() if p.is_file()}
        found = files.get(name)
        if found is None or found.suffix not in CONTENT_TYPES:
            self._error(HTTPStatus.NOT_FOUND, f"no such file: {name[:100]}")
            return
        self._send(HTTPStatus.OK, found.read_bytes(), CONTENT_TYPES[found.suffix])

    def _events(self) -> None:
        """One `data:` line of JSON per snapshot; a comment line when nothing changed for a second, so
        that a dead connection is noticed on both sides."""
        broadcaster = self.server.broadcaster
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        for name, value in SECURITY_HEADERS.items():
            self.send_header(name, value)
        self.end_headers()
        broadcaster.listen(+1)
        try:
            # The first event is this client's own full snapshot: the shared one may not exist yet.
            version = broadcaster.version
            first = json.dumps(self.server.view.snapshot(), separators=(",", ":")).encode()
            self.wfile.write(b"retry: 1000\n\ndata: " + first + b"\n\n")
            self.wfile.flush()
            while not self.server.stop.is_set():
                got = broadcaster.wait_next(version, 1.0)
                if got is None:
                    self.wfile.write(b": idle\n\n")
                else:
                    version, data = got
                    self.wfile.write(b"data: " + data + b"\n\n")
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass  # the page went away (or reloaded)
        finally:
            broadcaster.listen(-1)
            self.close_connection = True

    def _post(self) -> None:
        routes: dict[str, Callable[[bytes], dict[str, Any]]] = {
            "/api/mission": self.server.post_mission,
            "/api/run": self.server.post_run,
            "/api/estop": self.server.post_estop,
            "/api/replay": self.server.post_replay,
        }
        action = routes.get(self.path)
        if action is None:
            self._error(HTTPStatus.NOT_FOUND, f"no such action: {self.path[:100]}")
            return
        problem = self._refuse_post()
        if problem is not None:
            self._drain()
            self._error(*problem)
            return
        body = self._body(int(self.headers.get("Content-Length", "0")))
        if body is None:
            return
        try:
            result = action(body)
        except RequestError as exc:
            self._error(exc.status, str(exc))
            return
        self._json(HTTPStatus.OK, result)

    def _body(self, length: int) -> bytes | None:
        """The body, or None after answering 408: a client that promised more bytes than it sends gets
        its answer in BODY_TIMEOUT_S, not the connection's whole timeout in silence."""
        self.connection.settimeout(BODY_TIMEOUT_S)
        try:
            body = self.rfile.read(length)
        except TimeoutError:
            body = None
        finally:
            self.connection.settimeout(self.timeout)
        if body is None or len(body) < length:
            self.close_connection = True
            got = "" if body is None else f" ({len(body)} arrived)"
            self._error(
                HTTPStatus.REQUEST_TIMEOUT,
                f"the body of {length} bytes did not arrive in {BODY_TIMEOUT_S:g} s{got}",
            )
            return None
        return body

    def _drain(self) -> None:
        """Read (and drop) a refused body of reasonable size: closing a socket with unread data resets
        the connection, and the client would see a reset instead of our error."""
        length = self.headers.get("Content-Length") or ""
        if length.isdigit() and int(length) <= DRAIN_LIMIT_BYTES:
            self.connection.settimeout(BODY_TIMEOUT_S)  # (a body that never comes is not waited for)
            try:
                self.rfile.read(int(length))
            except TimeoutError:
                self.close_connection = True
            finally:
                self.connection.settimeout(self.timeout)

    def _refuse_post(self) -> tuple[int, str] | None:
        """Why this POST is refused before its body is read, or None."""
        if not self._host_ok():
            return HTTPStatus.FORBIDDEN, "this dashboard answers only to its loopback address"
        if not self._authorised():
            return HTTPStatus.UNAUTHORIZED, "send the dashboard's token (Authorization: Bearer TOKEN)"
        origin = self.headers.get("Origin")
        scheme = "http" if self.server.remote is None else "https"
        if origin is not None and origin != f"{scheme}://{self.headers.get('Host')}":
            return HTTPStatus.FORBIDDEN, f"requests from {origin[:100]} may not control this swarm"
        content_type = (self.headers.get("Content-Type") or "").split(";", 1)[0].strip().lower()
        if content_type != "application/json":
            return HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send the request as Content-Type: application/json"
        length_text = self.headers.get("Content-Length")
        if length_text is None or not length_text.isdigit():
            return HTTPStatus.LENGTH_REQUIRED, "the request needs a Content-Length"
        if int(length_text) > actions.MAX_BODY_BYTES:
            return (
                HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                f"request body of {length_text} bytes exceeds {actions.MAX_BODY_BYTES}",
            )
        return None
