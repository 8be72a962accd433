"""The operator dashboard: its request validation (pure functions), and the page in a real browser
(Debian's Chromium through Playwright) against a live 3-peer swarm on a loopback Zenoh mesh."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh
from playwright.sync_api import Browser, Page, sync_playwright
from rig import ROOT, Rig

from runtime.files import formation_catalog, load_scenario, resolve
from runtime.net import local_endpoint
from shared.config import Arena
from shared.control.limit_cycle import Obstacle
from shared.geometry import RobotParams
from shared.protocol import MissionMsg, ProtocolError, decode
from tools.dashboard import actions
from tools.dashboard.actions import RequestError
from tools.dashboard.server import host_name

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]
SCENARIO = "swarm_obstacle"
DASHBOARD_ZENOH_OFFSET = 20  # the rig uses its block's ports 0 (seed), 1 (world) and 1 + id (peers)
DASHBOARD_HTTP_OFFSET = 30
ARENA = Arena(0.0, 0.0, 4.0, 3.0)
CATALOG = formation_catalog(3)


# ---------------------------------------------------------------------------------------------------
# Validation: pure functions, no network


def _mission(body: str) -> tuple[str, tuple[tuple[float, float], ...] | None]:
    data = actions.parse_body(body.encode(), actions.MISSION_KEYS, ("formation",))
    entry, route = actions.parse_mission_request(data, ARENA, CATALOG)
    actions.parse_heading(data)
    return entry.name, route


def test_a_valid_goal_or_path_becomes_a_route_ending_at_the_goal() -> None:
    assert _mission('{"formation": "line", "goal": [1, 2.5]}') == ("line", ((1.0, 2.5),))
    assert _mission('{"formation": "line"}') == ("line", None)  # (a formation on the route in force)
    data = actions.parse_body(
        b'{"formation": "line", "goal": [1, 1], "heading_deg": -90}', actions.MISSION_KEYS
    )
    assert actions.parse_heading(data) == pytest.approx(-math.pi / 2)
    assert actions.parse_heading({"goal": [1, 1], "heading_deg": None}) is None
    assert _mission('{"formation": "wedge", "waypoints": [[0.5, 0.5], [4, 3]]}') == (
        "wedge",
        ((0.5, 0.5), (4.0, 3.0)),
    )


@pytest.mark.parametrize(
    ("body", "problem"),
    [
        ('{"formation": "line", "goal": [4.5, 1]}', "outside the arena"),
        ('{"formation": "line", "goal": [1, -0.01]}', "outside the arena"),
        ('{"formation": "nosuch", "goal": [1, 1]}', "unknown formation 'nosuch'"),
        ('{"formation": "line", "goal": [NaN, 1]}', "NaN is not a number"),
        ('{"formation": "line", "goal": [1, Infinity]}', "Infinity is not a number"),
        ('{"formation": "line", "goal": [1e999, 1]}', "goal.x is not finite"),
        ('{"formation": "line", "goal": [true, 1]}', "goal.x must be a number"),
        ('{"formation": "line", "goal": ["1", 1]}', "goal.x must be a number"),
        ('{"formation": "line", "goal": [1, 1, 1]}', "goal must be [x, y]"),
        ('{"formation": "line", "goal": {"x": 1}}', "goal must be [x, y]"),
        ('{"formation": 3, "goal": [1, 1]}', "formation must be a name"),
        ('{"goal": [1, 1]}', "missing key 'formation'"),
        ('{"formation": "line", "goal": [1, 1], "waypoints": [[1, 1]]}', "either goal"),
        ('{"formation": "line", "waypoints": []}', "waypoints must be a list of 1 to 1000"),
        ('{"formation": "line", "waypoints": [[1, 1], [9, 9]]}', "waypoints[1] (9.00, 9.00) is outside"),
        ('{"formation": "line", "goal": [1, 1], "speed": 5}', "unknown key 'speed'"),
        ('{"formation": "line", "formation": "wedge", "goal": [1, 1]}', "appears twice"),
        ('{"formation": "line", "goal": ', "not JSON"),
        ('[["line", 1, 1]]', "must be a JSON object, got list"),
        ('{"formation": "line", "goal": [1, 1], "heading_deg": "north"}', "heading_deg must be a number"),
        ('{"formation": "line", "goal": [1, 1], "heading_deg": true}', "heading_deg must be a number"),
        ('{"formation": "line", "goal": [1, 1], "heading_deg": 400}', "outside -360..360"),
        ('{"formation": "line", "heading_deg": 90}', "give it with goal or waypoints"),
    ],
)
def test_a_bad_mission_request_is_refused_naming_the_problem(body: str, problem: str) -> None:
    with pytest.raises(RequestError) as caught:
        _mission(body)
    assert problem in str(caught.value)
    assert caught.value.status == 400


def test_an_oversize_or_binary_body_is_refused() -> None:
    with pytest.raises(RequestError) as caught:
        actions.parse_body(b" " * (actions.MAX_BODY_BYTES + 1), ("a",))
    assert caught.value.status == 413
    with pytest.raises(RequestError, match="not UTF-8"):
        actions.parse_body(b'{"a": "\xff"}', ("a",))


def test_flags_must_be_json_booleans() -> None:
    assert actions.parse_flag({"running": False}, "running") is False
    for value in (0, 1, "true", None):
        with pytest.raises(RequestError, match="must be true or false"):
            actions.parse_flag({"running": value}, "running")


OPEN = actions.Ground((), (0.0, 0.0, 4.0, 4.0), 3, RobotParams())
"""An empty 4 m floor: nothing a mission in these tests has to be moved for."""


def test_a_new_mission_supersedes_every_seq_seen_and_decodes_as_the_peers_will() -> None:
    msg, notes = actions.new_mission(
        CATALOG["wedge"], ((1.0, 2.0),), 0.12, highest_seq=6, now=1.8e9, ground=OPEN
    )
    assert notes == ()
    decoded = decode("mission", msg.encode())
    assert isinstance(decoded, MissionMsg)
    assert (decoded.seq, decoded.running, decoded.route, decoded.cruise_speed_mps) == (
        7,
        True,
        ((1.0, 2.0),),
        0.12,
    )
    assert decoded.formation["name"] == "wedge" and decoded.start_time_s == 1.8e9
    assert (
        actions.new_mission(CATALOG["line"], ((1.0, 2.0),), 0.1, highest_seq=-1, now=1.8e9, ground=OPEN)[
            0
        ].seq
        == 1
    )
    stopped = actions.reissue(msg, False, highest_seq=9, now=1.8e9 + 5)
    assert (stopped.seq, stopped.running, stopped.route, stopped.t) == (10, False, msg.route, 1.8e9 + 5)
    with pytest.raises(RequestError, match="no mission is known yet"):
        actions.reissue(None, True, 3, 1.8e9)


def test_a_mission_the_peers_would_drop_is_refused_before_it_is_sent() -> None:
    with pytest.raises(RequestError, match="the swarm would refuse"):
        actions.new_mission(
            CATALOG["line"], ((1.0, 2.0),), 50.0, highest_seq=1, now=1.8e9, ground=OPEN
        )  # > 10 m/s
    with pytest.raises(ProtocolError):  # the check is the protocol's own
        decode("mission", b"\x81\xa3ver\x01")


def test_a_mission_is_checked_as_the_leader_will_fly_it_before_it_is_sent() -> None:
    rock = Obstacle(2.0, 2.0, 0.2, 0.3, 0.08)
    ground = actions.Ground((rock,), (0.0, 0.0, 4.0, 4.0), 3, RobotParams())
    msg, notes = actions.new_mission(
        CATALOG["line"], ((2.1, 2.0),), 0.1, highest_seq=1, now=1.8e9, ground=ground
    )
    assert msg.route[0][0] > 2.1 and len(notes) == 1 and "too near obstacle 0's safety circle" in notes[0]
    inside, _ = actions.new_mission(
        CATALOG["line"], ((2.0, 2.05),), 0.1, highest_seq=1, now=1.8e9, ground=ground
    )  # inside the obstacle's body: moved out all the same, by the one check
    assert math.hypot(inside.route[0][0] - 2.0, inside.route[0][1] - 2.0) > 0.3 + 0.08
    tiny = actions.Ground((), (0.0, 0.0, 0.5, 0.5), 3, RobotParams())
    with pytest.raises(RequestError, match="cannot fly this mission: no place for the formation") as caught:
        actions.new_mission(CATALOG["line"], ((0.25, 0.25),), 0.1, highest_seq=1, now=1.8e9, ground=tiny)
    assert caught.value.status == 422


def test_the_active_waypoint_is_the_end_of_the_segment_the_leader_is_on() -> None:
    route = ((1.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0))
    assert actions.active_waypoint(route, (0.0, 0.0)) == 0  # before the first waypoint
    assert actions.active_waypoint(route, (1.5, 0.02)) == 1
    assert actions.active_waypoint(route, (2.01, 0.7)) == 2
    assert actions.active_waypoint(route, (0.3, 1.0)) == 3  # on the last leg, to the goal
    assert actions.active_waypoint(((3.0, 3.0),), (0.0, 0.0)) == 0


def test_host_name_strips_the_port() -> None:
    assert host_name("127.0.0.1:8080") == "127.0.0.1"
    assert host_name("[::1]:8080") == "[::1]"
    assert host_name("evil.example:80") == "evil.example"


# ---------------------------------------------------------------------------------------------------
# The page in a real browser against a live swarm


@pytest.fixture
def swarm(tmp_path: Path, port_block: int) -> Iterator[Rig]:
    rig = Rig(tmp_path, port_block, load_scenario(SCENARIO), str(resolve(SCENARIO)))
    yield rig
    rig.close()


class Dashboard:
    """`python -m tools.dashboard` as a process of its own, connected to the rig's seed peer."""

    def __init__(self, rig: Rig, tmp_path: Path) -> None:
        self.rig = rig
        self.port = rig.port + DASHBOARD_HTTP_OFFSET
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = tmp_path / "dashboard.log"
        with self.log_path.open("wb") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "tools.dashboard",
                    "--swarm",
                    rig.keys.swarm,
                    "--scenario",
                    rig.scenario_path,
                    "--port",
                    str(self.port),
                    "--connect",
                    rig.seed,
                    "--listen",
                    local_endpoint(rig.port + DASHBOARD_ZENOH_OFFSET),
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=dict(os.environ, PYTHONPATH=str(ROOT)),
                cwd=ROOT,
            )
        self.wait_for(lambda: f"on {self.url}/" in self.log(), 15.0, "the dashboard's URL line")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for(self, condition: Callable[[], bool], timeout_s: float, what: str) -> float:
        """`rig.wait_for`, and the dashboard must stay up too."""

        def check() -> bool:
            if self.proc.poll() is not None:
                raise AssertionError(f"the dashboard exited ({self.proc.returncode}):\n{self.log()[-2000:]}")
            return bool(condition())

        return self.rig.wait_for(check, timeout_s, what)

    def post(self, path: str, body: bytes, headers: dict[str, str]) -> tuple[int, dict]:
        request = urllib.request.Request(self.url + path, data=body, headers=headers, method="POST")
        try:
            with urllib.request.urlopen(request, timeout=5) as response:
                return response.status, json.loads(response.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read())

    def get_json(self, path: str) -> dict:
        with urllib.request.urlopen(self.url + path, timeout=5) as response:
            return json.loads(response.read())

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError("the dashboard did not exit within 5 s of SIGTERM") from None


def _held_missions(rig: Rig) -> list[MissionMsg]:
    """The mission every peer holds, asked of the peers themselves (each answers mission queries)."""
    held = []
    for reply in rig.session.get(rig.keys.mission, timeout=1.0, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            msg = decode("mission", reply.ok.payload.to_bytes())
            assert isinstance(msg, MissionMsg)
            held.append(msg)
    return held


@contextmanager
def chromium() -> Iterator[Browser]:
    """Debian's Chromium through Playwright, closed however the test ends."""
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)
        try:
            yield browser
        finally:
            browser.close()


def _new_page(browser: Browser) -> Page:
    # Playwright's waits evaluate strings, which the page's own CSP forbids; the test checks the CSP
    # header on the response instead, and watches every request for outside hosts.
    return browser.new_page(viewport={"width": 1440, "height": 900}, bypass_csp=True)


def _banner(page: Page) -> tuple[str, str]:
    return page.get_attribute("#banner", "class") or "", page.inner_text("#banner-text")


def _watch_missions(rig: Rig) -> tuple[list[MissionMsg], zenoh.Subscriber]:
    """Every mission published from now on, in order, so a step can tell whether anything went out."""
    missions: list[MissionMsg] = []

    def on_mission(sample: zenoh.Sample) -> None:
        try:
            msg = decode("mission", sample.payload.to_bytes())
        except ProtocolError:
            return
        if isinstance(msg, MissionMsg):
            missions.append(msg)

    return missions, rig.session.declare_subscriber(rig.keys.mission, on_mission)


def _open_dashboard(browser: Browser, dashboard: Dashboard) -> tuple[Page, list[str]]:
    """The page loaded under its CSP, and the list of every request it makes to another host."""
    page = _new_page(browser)
    outside_requests: list[str] = []
    page.on(
        "request",
        lambda r: None if r.url.startswith(dashboard.url) else outside_requests.append(r.url),
    )
    response = page.goto(dashboard.url + "/")
    assert response is not None and "default-src 'self'" in response.headers["content-security-policy"]
    return page, outside_requests


def _floor_to_client(page: Page, x: float, y: float) -> dict[str, float]:
    return page.evaluate("([x, y]) => window.__dashboard.floorToClient(x, y)", [x, y])


def _check_the_live_swarm_is_shown(page: Page, rig: Rig) -> None:
    """Three robots appear and move, and the stream runs at 10 Hz or more."""
    ids = tuple(rig.scenario.robot_ids)
    page.wait_for_function("Object.keys(window.__dashboard.positions()).length === 3", timeout=10_000)
    before = page.evaluate("window.__dashboard.positions()")
    time.sleep(1.5)
    after = page.evaluate("window.__dashboard.positions()")
    moved = {rid: math.dist(before[rid][:2], after[rid][:2]) for rid in before}
    print(f"moved in 1.5 s on the page: { {k: round(v, 3) for k, v in moved.items()} } m")
    assert sorted(int(k) for k in after) == list(ids)
    assert all(d > 0.05 for d in moved.values()), f"robots did not move on the page: {moved}"
    assert page.locator("#health-body tr[data-robot-id]").count() == 3
    # The last minute's plots: a slot error for each follower, the leader's tracking error, every speed.
    points = page.evaluate("window.__dashboard.plotPoints()")
    leader = next(
        r["id"] for r in page.evaluate("window.__dashboard.ui.snap.robots") if r.get("role") == "leader"
    )
    assert points[str(leader)]["track"] > 10 and all(p["v"] > 10 for p in points.values()), points
    assert all(p["slot"] > 10 for rid, p in points.items() if rid != str(leader)), points
    rate = page.evaluate("window.__dashboard.eventRate()")
    print(f"SSE snapshots at {rate:.1f} Hz in the browser")
    assert rate >= 10.0, f"the page updates at {rate:.1f} Hz"
    assert page.inner_text("#mi-state") == "RUNNING"
    assert page.get_attribute("#mission-indicator", "data-seq") == "1"
    # The formation in force (the scenario's own, in no file) is on offer and selected, so that
    # moving only the goal keeps the swarm's shape.
    page.wait_for_function(
        "(name) => document.querySelector('#formation').value === name",
        arg=rig.scenario.mission.formation.name,
        timeout=5_000,
    )


def _click_a_goal_and_check_every_peer_holds_it(
    page: Page, rig: Rig, dashboard: Dashboard, tmp_path: Path
) -> list[MissionMsg]:
    """Choose a formation, click a goal: every peer holds the new mission, which is returned."""
    ids = tuple(rig.scenario.robot_ids)
    goal = (5.6, 6.4)
    page.select_option("#formation", "line")
    where = _floor_to_client(page, *goal)
    clicked = time.monotonic()
    page.mouse.click(where["x"], where["y"])
    dashboard.wait_for(
        lambda: all(rig.latest_states()[rid].mission_seq == 2 for rid in ids),
        10.0,
        "every peer on mission 2",
    )
    took = time.monotonic() - clicked
    print(f"click to every peer's mission_seq 2: {took * 1000:.0f} ms")
    held = _held_missions(rig)
    assert len(held) == 3, f"{len(held)} peers answered the mission query"
    for msg in held:
        assert (msg.seq, msg.formation["name"], msg.running) == (2, "line", True)
        assert math.dist(msg.route[-1], goal) < 0.02, f"goal {msg.route[-1]}, clicked {goal}"  # (a pixel)
    # The banner says what the robots confirmed, not what was sent.
    page.wait_for_function(
        "document.querySelector('#banner-text').textContent.includes('Mission #2: ')",
        timeout=3000,
    )
    assert re.search(r"3/3 robots on mission #2 in \d+ ms", _banner(page)[1]), _banner(page)
    page.wait_for_function("document.querySelector('#mission-indicator').dataset.seq === '2'", timeout=3000)
    time.sleep(4.0)  # the new formation shows
    shot = tmp_path / "dashboard.png"
    page.screenshot(path=str(shot))
    artifacts = ROOT / "test-artifacts"
    artifacts.mkdir(exist_ok=True)
    shutil.copy(shot, artifacts / "dashboard.png")
    return held


def _stop_then_start(
    page: Page, rig: Rig, dashboard: Dashboard, missions: list[MissionMsg], held: list[MissionMsg]
) -> None:
    """Stop, then start: the mission in force again, with running false, then true."""
    ids = tuple(rig.scenario.robot_ids)
    page.click("#stop")
    dashboard.wait_for(
        lambda: all(
            (s.mission_seq, s.mode, s.reason) == (3, "stopped", "mission stopped")
            for s in (rig.latest_states()[rid] for rid in ids)
        ),
        5.0,
        "every peer stopped by mission 3",
    )
    page.wait_for_function("!document.querySelector('#start').disabled", timeout=3000)
    page.click("#start")
    dashboard.wait_for(
        lambda: all(
            s.mission_seq == 4 and s.mode != "stopped" for s in (rig.latest_states()[rid] for rid in ids)
        ),
        5.0,
        "every peer running mission 4",
    )
    assert all(m.formation["name"] == "line" and m.route == held[0].route for m in missions[-2:])


def _check_the_page_shows_each_refusal(page: Page, rig: Rig, tmp_path: Path) -> None:
    """A goal outside the arena, a body that is not JSON, an unknown formation: each a visible error."""
    arena = rig.scenario.arena
    outside = _floor_to_client(page, arena.xmax + 0.2, arena.ymin + 0.5)
    page.mouse.click(outside["x"], outside["y"])
    page.wait_for_function("document.querySelector('#banner').classList.contains('error')")
    assert "outside the arena" in _banner(page)[1]
    page.click("#banner-close")
    page.evaluate("window.__dashboard.send('/api/mission', '{\"formation\": ')")
    page.wait_for_function("document.querySelector('#banner').classList.contains('error')")
    assert "not JSON" in _banner(page)[1]
    page.evaluate(
        "() => { const s = document.querySelector('#formation');"
        " s.add(new Option('no_such_shape', 'no_such_shape')); s.value = 'no_such_shape'; }"
    )
    inside = _floor_to_client(page, 5.0, 6.0)
    page.mouse.click(inside["x"], inside["y"])
    page.wait_for_function("document.querySelector('#banner-text').textContent.includes('unknown formation')")
    page.screenshot(path=str(tmp_path / "dashboard-refused.png"))


def _check_the_api_refuses_bad_requests(dashboard: Dashboard) -> None:
    """Requests the page would never make: the wrong type, a foreign origin, oversize, bad fields."""
    json_headers = {"Content-Type": "application/json", "Origin": dashboard.url}
    good = json.dumps({"formation": "line", "goal": [5.0, 6.0]}).encode()
    refusals = {
        "text/plain": dashboard.post("/api/mission", good, {"Content-Type": "text/plain"}),
        "foreign origin": dashboard.post(
            "/api/mission", good, {**json_headers, "Origin": "http://evil.example"}
        ),
        "oversize": dashboard.post("/api/mission", b" " * 70_000, json_headers),
        "run flag": dashboard.post("/api/run", b'{"running": 1}', json_headers),
        "estop key": dashboard.post("/api/estop", b'{"active": true, "x": 1}', json_headers),
    }
    print({name: status for name, (status, _) in refusals.items()})
    assert {name: status for name, (status, _) in refusals.items()} == {
        "text/plain": 415,
        "foreign origin": 403,
        "oversize": 413,
        "run flag": 400,
        "estop key": 400,
    }
    assert all("error" in reply for _, reply in refusals.values())


def _check_bad_input_publishes_nothing(
    page: Page, rig: Rig, dashboard: Dashboard, missions: list[MissionMsg], tmp_path: Path
) -> None:
    """Bad input: a visible error, nothing published."""
    ids = tuple(rig.scenario.robot_ids)
    published = len(missions)
    _check_the_page_shows_each_refusal(page, rig, tmp_path)
    _check_the_api_refuses_bad_requests(dashboard)
    time.sleep(0.5)
    assert len(missions) == published, f"a refused request published {missions[published:]}"
    assert all(rig.latest_states()[rid].mission_seq == 4 for rid in ids)
    assert all("estop" not in rig.latest_states()[rid].reason for rid in ids), "a refused estop acted"


def _check_a_moved_goal_says_why(page: Page, rig: Rig, tmp_path: Path) -> None:
    """A goal inside a safety circle: the mission goes out with the goal moved clear, and the page
    says where to and why (the core's check, `shared.missions`)."""
    rock = rig.scenario.obstacles[0]
    inside_circle = _floor_to_client(page, rock.x, rock.y + 0.9 * rock.safety_radius_m)
    page.select_option("#formation", index=0)  # (the refusals left an unknown formation chosen)
    page.fill("#goal-heading", "90")  # (and a heading to arrive in: item 8)
    before = _banner(page)[1]
    page.mouse.click(inside_circle["x"], inside_circle["y"])
    page.wait_for_function(
        "b => document.querySelector('#banner-text').textContent !== b", arg=before, timeout=10000
    )
    kind, text = _banner(page)
    assert "warn" in kind, (kind, text)
    assert "moved" in text and "too near obstacle 0's safety circle for the formation" in text, (kind, text)
    assert "facing 90°" in text
    page.screenshot(path=str(tmp_path / "dashboard-moved.png"))


def _apply_a_formation_to_the_route_in_force(page: Page, rig: Rig) -> None:
    """Another formation, Apply, no new goal: every peer flies a new mission in it, to the same goal."""
    ids = tuple(rig.scenario.robot_ids)
    current = _held_missions(rig)[0]
    other = next(
        n
        for n in page.eval_on_selector_all("#formation option", "os => os.map(o => o.value)")
        if n != current.formation["name"]
    )
    page.select_option("#formation", other)
    page.click("#apply-formation")
    rig.wait_for(
        lambda: all(rig.latest_states()[rid].mission_seq == current.seq + 1 for rid in ids),
        5.0,
        "the applied formation",
    )
    held = _held_missions(rig)
    assert {m.formation["name"] for m in held} == {other}
    assert all(math.dist(m.route[-1], current.route[-1]) < 1e-6 for m in held)  # the same goal
    assert current.goal_heading == pytest.approx(math.pi / 2)  # (the click before set one)
    assert all(m.goal_heading == current.goal_heading for m in held)  # and the same heading there
    page.wait_for_function(
        "document.querySelector('#banner-text').textContent.includes('the route in force')"
    )


def _estop_and_check_every_wheel_stops(page: Page, rig: Rig, dashboard: Dashboard, tmp_path: Path) -> None:
    """ESTOP: every robot's wheels go to zero within 1 s."""
    ids = tuple(rig.scenario.robot_ids)
    page.click("#banner-close")
    pressed = time.monotonic()
    page.click("#estop")

    def all_zero() -> bool:
        with rig.lock:
            last = {}
            for seen in rig.wheels:
                if seen.rx > pressed:
                    last[seen.msg.id] = seen.msg
        return set(last) == set(ids) and all(w.left == 0.0 == w.right for w in last.values())

    dashboard.wait_for(all_zero, 1.0, "every robot's wheels at zero after ESTOP")
    took = time.monotonic() - pressed
    print(f"ESTOP click to every robot's wheels at zero: {took * 1000:.0f} ms")
    for rid in ids:
        assert "estop (dashboard)" in rig.last_wheels(rid).reason
    page.wait_for_function("document.body.classList.contains('estopped')", timeout=3000)
    page.wait_for_function("document.querySelector('#banner-text').textContent.includes('robots stopped')")
    text = _banner(page)[1]
    assert re.fullmatch(r"ESTOP: 3/3 robots stopped in \d+ ms", text), text
    print(f"the page's estop acknowledgement: {text!r}")
    assert page.is_visible("#estop-release")
    page.screenshot(path=str(tmp_path / "dashboard-estop.png"))


def test_the_page_shows_the_live_swarm_sends_a_mission_refuses_bad_input_and_estops(
    swarm: Rig, tmp_path: Path
) -> None:
    # One test, not five: each step starts from the swarm state the step before it left.
    rig = swarm
    rig.start_all()
    rig.publish_mission(seq=1)  # what the launcher does once every peer is up
    rig.wait_driving(tuple(rig.scenario.robot_ids))
    missions, watch = _watch_missions(rig)
    dashboard = Dashboard(rig, tmp_path)
    try:
        with chromium() as browser:
            page, outside_requests = _open_dashboard(browser, dashboard)
            _check_the_live_swarm_is_shown(page, rig)
            held = _click_a_goal_and_check_every_peer_holds_it(page, rig, dashboard, tmp_path)
            _stop_then_start(page, rig, dashboard, missions, held)
            _check_bad_input_publishes_nothing(page, rig, dashboard, missions, tmp_path)
            _check_a_moved_goal_says_why(page, rig, tmp_path)
            _apply_a_formation_to_the_route_in_force(page, rig)
            _estop_and_check_every_wheel_stops(page, rig, dashboard, tmp_path)
            assert not outside_requests, f"the page asked outside hosts: {outside_requests}"
    finally:
        watch.undeclare()
        code = dashboard.stop()
    assert code == 0, dashboard.log()[-2000:]


def test_with_no_robots_the_estop_says_so_and_escape_in_a_menu_only_closes_it(
    swarm: Rig, tmp_path: Path
) -> None:
    """Joined to no swarm at all, the estop banner claims nothing: it says no robot confirmed.  Escape
    with the formation menu focused closes the menu; anywhere else it presses the estop."""
    dashboard = Dashboard(swarm, tmp_path)
    estops: list[bytes] = []
    watch = swarm.session.declare_subscriber(swarm.keys.estop, lambda s: estops.append(s.payload.to_bytes()))
    try:
        with chromium() as browser:
            page, _ = _open_dashboard(browser, dashboard)
            page.wait_for_function("window.__dashboard.eventRate() > 0", timeout=10_000)
            page.focus("#formation")
            page.keyboard.press("Escape")
            time.sleep(0.5)
            assert not estops, "Escape in the formation menu pressed the estop"
            page.evaluate("document.activeElement.blur()")
            page.keyboard.press("Escape")
            page.wait_for_function("document.querySelector('#banner-text').textContent.includes('no robots')")
            text = _banner(page)[1]
            assert text == "ESTOP: no robots: none is live on this swarm", text
            assert len(estops) == 1
    finally:
        watch.undeclare()
        assert dashboard.stop() == 0, dashboard.log()[-2000:]


@pytest.mark.xdist_group("heavy")
def test_the_page_marks_what_is_stale_a_frozen_peer_camera_and_server(swarm: Rig, tmp_path: Path) -> None:
    """Truthful state (issue 13, item 1): a frozen peer's row keeps its last values as history with no
    green chip; a frozen world (the camera) shows as no fresh poses; a frozen dashboard server turns
    the whole view NOT LIVE.  Each comes back when the process continues."""
    rig = swarm
    rig.start_all()
    rig.publish_mission(seq=1)
    rig.wait_driving(tuple(rig.scenario.robot_ids))
    dashboard = Dashboard(rig, tmp_path)
    try:
        with chromium() as browser:
            page, _ = _open_dashboard(browser, dashboard)
            page.wait_for_function("window.__dashboard.eventRate() >= 10", timeout=10_000)
            row = "#health-body tr[data-robot-id='3']"
            page.wait_for_selector(f"{row}:not(.stale)", timeout=3000)  # live
            rig.signal("peer 3", signal.SIGSTOP)
            page.wait_for_selector(f"{row}.stale", timeout=3000)
            assert page.locator(f"{row} .chip.good").count() == 0
            assert page.inner_text(f"{row} td.mode").startswith("last: ")
            assert "no state for" in page.inner_text(f"{row} td.warnings")
            page.screenshot(path=str(tmp_path / "stale-peer.png"))
            rig.signal("peer 3", signal.SIGCONT)
            page.wait_for_function(f"!document.querySelector(\"{row}\").classList.contains('stale')")

            rig.signal("world", signal.SIGSTOP)
            page.wait_for_function(
                "document.querySelector('#f-camera').textContent.startsWith('no fresh poses')",
                timeout=3000,
            )
            assert page.get_attribute("#f-camera", "class") == "bad"
            rig.signal("world", signal.SIGCONT)
            page.wait_for_function(
                "!document.querySelector('#f-camera').textContent.startsWith('no fresh poses')",
                timeout=5000,
            )

            dashboard.proc.send_signal(signal.SIGSTOP)
            page.wait_for_function(
                "document.querySelector('#not-live').textContent.includes('dashboard server')",
                timeout=4000,
            )
            assert page.evaluate("document.body.classList.contains('view-not-live')")
            assert "NOT LIVE · no data from the dashboard server for" in page.inner_text("#not-live")
            assert page.inner_text("#mi-state") == "NOT LIVE"
            assert page.locator("#health-body .chip.good").count() == 0
            page.screenshot(path=str(tmp_path / "not-live.png"))
            dashboard.proc.send_signal(signal.SIGCONT)
            page.wait_for_function("!document.body.classList.contains('view-not-live')", timeout=5000)
            assert page.inner_text("#mi-state") == "RUNNING"
    finally:
        dashboard.proc.send_signal(signal.SIGCONT)
        assert dashboard.stop() == 0, dashboard.log()[-2000:]


def test_the_camera_picture_updates_with_its_detections_drawn_and_goes_grey_when_stale(
    swarm: Rig, tmp_path: Path
) -> None:
    """Item 4: the render camera's picture at 5 Hz, each robot's id and floor pose drawn where its tags
    are, new frames as they come; a frozen camera's picture is marked NOT LIVE with its age."""
    rig = swarm
    rig.start_world(camera="none")
    rig.start_camera(image_hz=5.0)
    dashboard = Dashboard(rig, tmp_path)
    try:
        with chromium() as browser:
            page, _ = _open_dashboard(browser, dashboard)
            page.wait_for_selector("#cam-view.has-picture", timeout=20_000)
            first = page.evaluate("window.__dashboard.picture().frame")
            page.wait_for_function(f"window.__dashboard.picture().frame > {first}", timeout=3000)
            shown = page.evaluate("window.__dashboard.picture()")
            assert page.evaluate("document.querySelector('#cam-img').naturalWidth") == shown["width"]
            truth = {t.id: t for t in rig.latest_truth().values()}
            assert sorted(r[0] for r in shown["robots"]) == sorted(rig.scenario.robot_ids)
            for rid, u, v, _, _, x, y, _ in shown["robots"]:
                assert 0 <= u <= shown["width"] and 0 <= v <= shown["height"]
                assert math.hypot(x - truth[rid].x, y - truth[rid].y) < 0.01
            assert page.locator("#cam-stale.hidden").count() == 1
            assert f"{len(shown['robots'])} robots" in page.inner_text("#cam-caption")
            page.locator(".camera-card").screenshot(path=str(tmp_path / "camera.png"))
            rig.signal("camera", signal.SIGSTOP)
            page.wait_for_selector("#cam-stale:not(.hidden)", timeout=5000)
            assert page.inner_text("#cam-stale").startswith("NOT LIVE · picture ")
            assert page.evaluate("document.querySelector('#cam-view').classList.contains('stale')")
    finally:
        assert dashboard.stop() == 0, dashboard.log()[-2000:]


def test_a_replay_is_marked_and_its_mission_controls_are_off(swarm: Rig, tmp_path: Path) -> None:
    """While `swarm replay`'s token is up on the swarm, the page says REPLAY, the formation and run
    controls are off and a goal click is refused with the reason; the ESTOP stays.  When it goes, so
    does the marking."""
    dashboard = Dashboard(swarm, tmp_path)
    token = swarm.session.liveliness().declare_token(swarm.keys.replaying)
    try:
        with chromium() as browser:
            page, _ = _open_dashboard(browser, dashboard)
            page.wait_for_selector("#replay-pill:not(.hidden)", timeout=10_000)
            assert page.evaluate("document.body.classList.contains('replaying')")
            assert page.is_disabled("#formation") and page.is_disabled("#start")
            assert page.is_enabled("#estop")
            inside = _floor_to_client(page, 4.0, 6.5)
            page.mouse.click(inside["x"], inside["y"])
            page.wait_for_function("document.querySelector('#banner-text').textContent.includes('replayed')")
            page.screenshot(path=str(tmp_path / "replay.png"))
            token.undeclare()
            page.wait_for_selector("#replay-pill.hidden", state="attached", timeout=5_000)
            assert page.is_enabled("#formation")
    finally:
        assert dashboard.stop() == 0, dashboard.log()[-2000:]


@pytest.mark.xdist_group("heavy")
def test_the_replay_bar_pauses_seeks_and_speeds_up_swarm_replay(swarm: Rig, tmp_path: Path) -> None:
    """Item 7: with `swarm replay` playing a lockstep run, the page's bar pauses it (the robots stop
    where they are), seeks back to the start (the robots jump back) and sets its speed."""
    from dataclasses import replace

    from tools.recording import write_sim_recording
    from tools.sim import run

    scenario = replace(swarm.scenario, sim=replace(swarm.scenario.sim, duration_s=20.0))
    recording = write_sim_recording(run(scenario), scenario, tmp_path / "sim.mcap", swarm=swarm.keys.swarm)
    swarm.spawn("replay", ["replay", str(recording), "--connect", swarm.seed,
                           "--listen", local_endpoint(swarm.port + 16)])  # fmt: skip
    dashboard = Dashboard(swarm, tmp_path)
    try:
        with chromium() as browser:
            page, _ = _open_dashboard(browser, dashboard)
            page.wait_for_selector("#replay-bar:not(.hidden)", timeout=10_000)
            page.wait_for_function("Object.keys(window.__dashboard.positions()).length === 3", timeout=5000)
            page.wait_for_function("document.querySelector('#replay-time').textContent.includes('/ 20.0 s')")
            time.sleep(2.0)  # (the robots move)
            page.click("#replay-toggle")
            page.wait_for_function("document.querySelector('#replay-toggle').textContent.includes('Play')")
            paused_at = dashboard.get_json("/api/replay")["position_s"]
            # (a robot's row falls back from its state to its truth once the state is stale: wait that out)
            time.sleep(0.8)
            held = page.evaluate("window.__dashboard.positions()")
            time.sleep(0.8)
            assert page.evaluate("window.__dashboard.positions()") == held  # paused: nothing new
            assert dashboard.get_json("/api/replay")["position_s"] == paused_at
            assert "paused" in page.inner_text("#replay-time")
            at = float(page.inner_text("#replay-time").split(" / ")[0])
            assert at > 1.5
            page.evaluate(
                "(() => { const s = document.querySelector('#replay-seek'); s.value = '0';"
                " s.dispatchEvent(new Event('change')); })()"
            )
            page.wait_for_function("parseFloat(document.querySelector('#replay-time').textContent) < 0.5")
            page.click("#replay-toggle")  # play from the start: the leader is back where it began
            start = dict(scenario.robots)[1]
            page.wait_for_function(
                f"(() => {{ const p = window.__dashboard.positions()[1];"
                f" return p && Math.hypot(p[0] - {start.x}, p[1] - {start.y}) < 0.1; }})()",
                timeout=5000,
            )
            page.select_option("#replay-speed", "4")
            page.wait_for_function("document.querySelector('#replay-time').textContent.length > 0")
            status = dashboard.get_json("/api/replay")
            assert status["speed"] == 4 and not status["paused"]
            page.screenshot(path=str(tmp_path / "replay-bar.png"))
            code, reply = dashboard.post(
                "/api/replay", b'{"op": "speed", "value": 1000}', {"Content-Type": "application/json"}
            )
            assert code == 400 and "speed" in reply["error"]
    finally:
        assert dashboard.stop() == 0, dashboard.log()[-2000:]


def _inside_viewport(page: Page, selector: str) -> bool:
    return page.evaluate(
        """(sel) => { const r = document.querySelector(sel).getBoundingClientRect();
           return r.width > 0 && r.left >= 0 && r.top >= 0
             && r.right <= innerWidth && r.bottom <= innerHeight; }""",
        selector,
    )


def test_the_layout_fits_a_phone_with_the_estop_always_in_view_and_uses_a_big_screen(
    swarm: Rig, tmp_path: Path
) -> None:
    """390x844: nothing wider than the screen, the arena most of it, the ESTOP in view at the top and
    scrolled to the bottom.  1920x1080: the map takes the space."""
    dashboard = Dashboard(swarm, tmp_path)
    try:
        with chromium() as browser:
            phone = browser.new_page(viewport={"width": 390, "height": 844}, bypass_csp=True)
            phone.goto(dashboard.url + "/")
            phone.wait_for_function("window.__dashboard.eventRate() > 0", timeout=10_000)
            width = phone.evaluate("document.documentElement.scrollWidth")
            assert width <= 390, f"the page is {width} px wide on a 390 px phone"
            assert _inside_viewport(phone, "#estop")
            phone.screenshot(path=str(tmp_path / "phone.png"))
            phone.evaluate("window.scrollTo(0, document.body.scrollHeight)")
            assert _inside_viewport(phone, "#estop"), "the ESTOP scrolled out of view"
            canvas = phone.evaluate(
                "(() => { const r = map.getBoundingClientRect(); return [r.width, r.height]; })()"
            )
            assert canvas[0] >= 0.88 * 390 and canvas[1] >= 0.5 * 844, canvas
            phone.click("#estop")
            phone.wait_for_function(
                "document.querySelector('#banner-text').textContent.includes('no robots')"
            )
            desk = browser.new_page(viewport={"width": 1920, "height": 1080}, bypass_csp=True)
            desk.goto(dashboard.url + "/")
            desk.wait_for_function("window.__dashboard.eventRate() > 0", timeout=10_000)
            canvas = desk.evaluate(
                "(() => { const r = map.getBoundingClientRect(); return [r.width, r.height]; })()"
            )
            assert canvas[0] >= 1300 and canvas[1] >= 600, canvas
            assert desk.evaluate("document.documentElement.scrollWidth") <= 1920
            desk.screenshot(path=str(tmp_path / "desktop.png"))
    finally:
        assert dashboard.stop() == 0, dashboard.log()[-2000:]


def make_docs_screenshot(out: Path, port: int) -> None:
    """docs/dashboard.png: the demo's scenario live (three peers, the render camera and its picture),
    mid-way round the obstacle, with a trail behind every robot; and docs/dashboard-phone.png, the
    same on a phone."""
    import tempfile

    name = "swarm_obstacle_noisy"
    with tempfile.TemporaryDirectory() as tmp:
        rig = Rig(Path(tmp), port, load_scenario(name), str(resolve(name)), swarm="demo")
        dashboard = None
        try:
            rig.start_world(camera="none")  # the demo's own set-up: the render camera finds the robots
            rig.start_camera(image_hz=2.0)
            for rid in rig.scenario.robot_ids:
                rig.start_peer(rid)
            rig.wait_for(lambda: set(rig.scenario.robot_ids) <= rig.live(), 20.0, "every peer's token")
            rig.publish_mission(seq=1)
            dashboard = Dashboard(rig, Path(tmp))
            with chromium() as browser:
                page = _new_page(browser)
                page.goto(dashboard.url + "/")
                page.wait_for_function("Object.keys(window.__dashboard.positions()).length === 3")
                centre = page.evaluate("window.__dashboard.floorToClient(4.5, 6.9)")
                page.mouse.move(centre["x"], centre["y"])
                page.mouse.wheel(0, -100)  # zoom in 1.16 times about the obstacle
                page.mouse.move(5, 5)
                dashboard.wait_for(
                    lambda: rig.latest_states()[1].x > 5.0, 40.0, "the leader round the obstacle"
                )
                page.screenshot(path=str(out), full_page=True)
                phone = browser.new_page(viewport={"width": 390, "height": 844}, bypass_csp=True)
                phone.goto(dashboard.url + "/")
                phone.wait_for_function("Object.keys(window.__dashboard.positions()).length === 3")
                time.sleep(1.0)
                phone.screenshot(path=str(out.with_name(f"{out.stem}-phone{out.suffix}")))
        finally:
            if dashboard is not None:
                dashboard.stop()
            rig.close()


if __name__ == "__main__":
    # .venv/bin/python tests/test_dashboard.py docs/dashboard.png [PORT]
    make_docs_screenshot(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 23_000)
