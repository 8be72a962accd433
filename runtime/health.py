"""Small bookkeeping for the shells: message rates, and decoding samples with rate-limited logging of
what is rejected."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import zenoh

from shared.protocol import ProtocolError, decode, decode_robot


class RateMeter:
    """Messages per second over the last `window_s` (thread-safe)."""

    def __init__(self, window_s: float = 1.0) -> None:
        self._window = window_s
        self._stamps: deque[float] = deque()
        self._lock = threading.Lock()

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._stamps.append(now)
            self._trim(now)

    def _trim(self, now: float) -> None:
        while self._stamps and self._stamps[0] < now - self._window:
            self._stamps.popleft()

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        with self._lock:
            self._trim(now)
            return len(self._stamps) / self._window


class Rejections:
    """Counts dropped messages and logs them at most once per `interval_s` per topic, so a hostile or
    broken publisher cannot flood the log (nor slow the callbacks)."""

    def __init__(self, log: logging.Logger, interval_s: float = 2.0) -> None:
        self._log = log
        self._interval = interval_s
        self._lock = threading.Lock()
        self.total = 0
        self.by_topic: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.last = ""  # the newest rejection, "key: problem"

    def reject(self, topic: str, key: str, problem: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.last = f"{key}: {problem}"
            self.total += 1
            self.by_topic[topic] = self.by_topic.get(topic, 0) + 1
            if now - self._last_log.get(topic, -1e9) < self._interval:
                self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
                return
            self._last_log[topic] = now
            suppressed = self._suppressed.pop(topic, 0)
        more = f" (and {suppressed} more {topic} messages dropped)" if suppressed else ""
        self._log.warning("dropped a message on %s: %s%s", key, problem, more)

    def decode(self, sample: zenoh.Sample, topic: str, robot_id: int | None = None) -> Any:
        """The message of a sample on a key whose topic (and robot) the subscription knows, or None when
        it is malformed: counted and logged, never raised.  Typed Any: the caller knows the topic's
        message class."""
        try:
            payload = sample.payload.to_bytes()
            if robot_id is None:
                return decode(topic, payload)
            return decode_robot(topic, payload, robot_id)
        except ProtocolError as exc:
            self.reject(topic, str(sample.key_expr), str(exc))
            return None
