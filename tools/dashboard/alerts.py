"""Live alerts for the operator: what happened, when and where, from the rows the page is sent.

Each alert fires once when its condition begins and not again until it has ended (hysteresis), so
that the log reads as a timeline, not as a condition repeated 15 times a second:

* collision (bodies touching: centres closer than two body radii) and near miss (within NEAR_M more);
* arena exit (a robot's position beyond the arena's bounds);
* blocked (the safety filter holds a driving robot back: mode ``blocked``, with its reason);
* a watchdog stop (mode ``stopped`` for any reason but the mission's own stop and the estop);
* leader change (the robot in the leader's role changed);
* refused goal (the server's own refusals, with their reason: `add`).

Only robots whose states are fresh count: a stale position is history, not an event.
"""

from __future__ import annotations

import itertools
import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

from shared.config import Arena

NEAR_M = 0.01
"""A near miss: bodies closer than this, not touching (formations fly bodies a few cm apart)."""
CLEAR_M = 0.02
"""A pair (or a robot and the arena's edge) must part by this much before the same alert fires again."""
KEEP = 200
"""Alerts kept for the page (the newest)."""
NOT_WATCHDOG = ("mission stopped", "estop")


@dataclass(frozen=True, slots=True)
class Alert:
    t: float  # the swarm's time, s since the epoch
    kind: str  # collision, near miss, arena exit, blocked, stopped, leader, refused
    text: str
    x: float | None = None  # where it happened, m (None: nowhere in particular)
    y: float | None = None
    severity: str = "warn"  # "bad" or "warn"

    def to_json(self) -> dict[str, Any]:
        return {
            "t": self.t,
            "kind": self.kind,
            "text": self.text,
            "x": self.x,
            "y": self.y,
            "severity": self.severity,
        }


class Alerts:
    def __init__(self, arena: Arena, body_radius_m: float) -> None:
        self.arena = arena
        self.touch_m = 2.0 * body_radius_m
        self._lock = threading.Lock()
        self._log: deque[Alert] = deque(maxlen=KEEP)
        self._active: set[tuple[Any, ...]] = set()  # the conditions in force (fired, not yet ended)
        self._leader: int | None = None

    def add(self, alert: Alert) -> None:
        with self._lock:
            self._log.append(alert)

    def recent(self) -> list[dict[str, Any]]:
        with self._lock:
            return [a.to_json() for a in self._log]

    def update(self, rows: list[dict[str, Any]], t: float) -> None:
        """Look at one snapshot's robot rows (fresh ones only) at swarm time t."""
        with self._lock:
            found: list[tuple[tuple[Any, ...], Alert]] = []
            holding: set[tuple[Any, ...]] = set()  # conditions not yet cleared by their margin
            found += self._pairs(rows, t, holding)
            for r in rows:
                found += self._robot(r, t, holding)
            for key, alert in found:
                if key not in self._active:
                    self._log.append(alert)
                self._active.add(key)
            now = {key for key, _ in found}
            self._active = {k for k in self._active if k in now or k in holding}
            self._leader_change(rows, t)

    def _pairs(
        self, rows: list[dict[str, Any]], t: float, holding: set[tuple[Any, ...]]
    ) -> list[tuple[tuple[Any, ...], Alert]]:
        """(hold `_lock`)  A pair that touched is not a near miss as it parts."""
        out = []
        for a, b in itertools.combinations(rows, 2):
            d = math.hypot(a["x"] - b["x"], a["y"] - b["y"])
            pair = (min(a["id"], b["id"]), max(a["id"], b["id"]))
            x, y = 0.5 * (a["x"] + b["x"]), 0.5 * (a["y"] + b["y"])
            who = f"robots {pair[0]} and {pair[1]}, {1000 * d:.0f} mm centre to centre"
            if d < self.touch_m:
                out.append((("collision", pair), Alert(t, "collision", f"collision: {who}", x, y, "bad")))
            elif d < self.touch_m + NEAR_M and ("collision", pair) not in self._active:
                out.append((("near miss", pair), Alert(t, "near miss", f"near miss: {who}", x, y)))
            if d < self.touch_m + NEAR_M + CLEAR_M:
                holding.update({("collision", pair), ("near miss", pair)})
        return out

    def _robot(
        self, r: dict[str, Any], t: float, holding: set[tuple[Any, ...]]
    ) -> list[tuple[tuple[Any, ...], Alert]]:
        out = []
        rid, x, y = r["id"], r["x"], r["y"]
        a = self.arena
        beyond = max(a.xmin - x, x - a.xmax, a.ymin - y, y - a.ymax)
        if beyond > 0.0:
            text = f"robot {rid} left the arena ({1000 * beyond:.0f} mm beyond its edge)"
            out.append((("arena", rid), Alert(t, "arena exit", text, x, y, "bad")))
        if beyond > -CLEAR_M:
            holding.add(("arena", rid))
        mode, reason = r.get("mode"), r.get("reason") or ""
        if mode == "blocked":
            out.append(
                (
                    ("blocked", rid),
                    Alert(t, "blocked", f"robot {rid} blocked: {reason or 'safety filter'}", x, y),
                )
            )
        if mode == "stopped" and not reason.startswith(NOT_WATCHDOG):
            out.append(
                (("stopped", rid, reason), Alert(t, "stopped", f"robot {rid} stopped: {reason}", x, y, "bad"))
            )
        return out

    def _leader_change(self, rows: list[dict[str, Any]], t: float) -> None:
        """(hold `_lock`)"""
        leaders = [r for r in rows if r.get("role") == "leader"]
        if len(leaders) != 1:
            return
        new = leaders[0]["id"]
        if self._leader is not None and new != self._leader:
            text = f"leader change: robot {new} leads (was robot {self._leader})"
            self._log.append(Alert(t, "leader", text, leaders[0]["x"], leaders[0]["y"]))
        self._leader = new
