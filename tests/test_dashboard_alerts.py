"""Live alerts (issue 13, item 3): each condition fires once when it begins, and again only after it
has ended; and in a real browser, a collision, an arena exit and a refused goal injected on Zenoh
appear in the page's event log."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from rig import Rig
from test_dashboard import Dashboard, chromium, swarm  # noqa: F401  (the fixture)

from shared.config import Arena
from shared.protocol import StateMsg
from tools.dashboard.alerts import Alerts

ARENA = Arena(0.0, 0.0, 4.0, 3.0)


def row(
    rid: int, x: float, y: float, mode: str = "formation", role: str = "follower", reason: str = ""
) -> dict:
    return {"id": rid, "x": x, "y": y, "mode": mode, "role": role, "reason": reason}


def kinds(alerts: Alerts) -> list[str]:
    return [a["kind"] for a in alerts.recent()]


def test_each_alert_fires_once_per_occurrence() -> None:
    alerts = Alerts(ARENA, 0.08)
    far = [row(1, 1.0, 1.0, role="leader"), row(2, 2.0, 1.0)]
    touching = [row(1, 1.0, 1.0, role="leader"), row(2, 1.139, 1.0)]
    parting = [row(1, 1.0, 1.0, role="leader"), row(2, 1.165, 1.0)]  # within near-miss range as it parts
    for t, rows in enumerate([far, touching, touching, parting, far, far, touching]):
        alerts.update(rows, 100.0 + t)
    assert kinds(alerts) == ["collision", "collision"]  # twice: it parted and touched again
    first = alerts.recent()[0]
    assert first["text"] == "collision: robots 1 and 2, 139 mm centre to centre"
    assert (first["x"], first["y"], first["t"]) == pytest.approx((1.0695, 1.0, 101.0))

    alerts = Alerts(ARENA, 0.08)
    near = [row(1, 1.0, 1.0), row(2, 1.165, 1.0)]
    apart = [row(1, 1.0, 1.0), row(2, 1.18, 1.0)]  # 20 mm between the bodies: a formation, no alert
    for t in range(3):
        alerts.update(apart, float(t))
    for t in range(3, 6):
        alerts.update(near, float(t))
    assert kinds(alerts) == ["near miss"]


def test_arena_exits_blocks_watchdog_stops_and_leader_changes() -> None:
    alerts = Alerts(ARENA, 0.08)
    alerts.update(
        [row(1, 4.215, 1.0, role="leader"), row(2, 2.0, 2.0, mode="blocked", reason="robot 1")], 1.0
    )
    alerts.update(
        [row(1, 4.215, 1.0, role="leader"), row(2, 2.0, 2.0, mode="blocked", reason="robot 1")], 2.0
    )
    alerts.update(
        [row(1, 3.9, 1.0, mode="stopped", reason="estop (dashboard)"), row(2, 2.0, 2.0, role="leader")], 3.0
    )
    alerts.update(
        [row(1, 3.9, 1.0, mode="stopped", reason="mission stopped"), row(2, 2.0, 2.0, role="leader")], 4.0
    )
    alerts.update(
        [row(1, 3.9, 1.0, mode="stopped", reason="leader 2 state stale"), row(2, 2.0, 2.0, role="leader")],
        5.0,
    )
    texts = [a["text"] for a in alerts.recent()]
    assert texts == [
        "robot 1 left the arena (215 mm beyond its edge)",
        "robot 2 blocked: robot 1",
        "leader change: robot 2 leads (was robot 1)",
        "robot 1 stopped: leader 2 state stale",
    ]


def _state(rid: int, t: float, x: float, y: float) -> bytes:
    health = {"pose_age_s": 0.01, "pose_hz": 30.0, "state_hz": 30.0, "steps": 1, "rejected": 0,
              "overruns": 0, "errors": 0, "stale": ()}  # fmt: skip
    return StateMsg(
        rid, t, t, x, y, 0.0, 0.0, 0.0, "formation", "follower", 1, 1, 1, False, False, "", None, health
    ).encode()


def test_the_page_lists_a_collision_an_arena_exit_and_a_refused_goal(swarm: Rig, tmp_path: Path) -> None:  # noqa: F811
    rig = swarm
    arena = rig.scenario.arena
    dashboard = Dashboard(rig, tmp_path)
    stop = threading.Event()

    def publish() -> None:  # robots 7 and 8 in one place, robot 9 beyond the arena's right edge
        while not stop.is_set():
            t = time.time()
            rig.session.put(rig.keys.state(7), _state(7, t, 3.0, 6.0))
            rig.session.put(rig.keys.state(8), _state(8, t, 3.1, 6.0))
            rig.session.put(rig.keys.state(9), _state(9, t, arena.xmax + 0.1, 6.0))
            stop.wait(0.05)

    feeder = threading.Thread(target=publish, daemon=True)
    feeder.start()
    try:
        with chromium() as browser:
            page = browser.new_page(viewport={"width": 1440, "height": 900}, bypass_csp=True)
            page.goto(dashboard.url + "/")
            page.wait_for_selector("#events li[data-kind='collision']", timeout=10_000)
            page.wait_for_selector("#events li[data-kind='arena exit']", timeout=5_000)
            log = page.inner_text("#events")
            assert "collision: robots 7 and 8, 100 mm centre to centre" in log
            assert "robot 9 left the arena (100 mm beyond its edge)" in log
            outside = page.evaluate(
                "([x, y]) => window.__dashboard.floorToClient(x, y)", [arena.xmax + 0.3, arena.ymin + 0.5]
            )
            page.mouse.click(outside["x"], outside["y"])
            page.wait_for_selector("#events li[data-kind='refused']", timeout=5_000)
            assert "goal refused:" in page.inner_text("#events li[data-kind='refused']")
            assert page.locator("#events li[data-kind='collision']").count() == 1  # once, not per frame
            page.screenshot(path=str(tmp_path / "alerts.png"))
    finally:
        stop.set()
        feeder.join()
        assert dashboard.stop() == 0, dashboard.log()[-2000:]
