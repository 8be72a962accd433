"""Small bookkeeping for the shells: message rates, and decoding samples with rate-limited logging of
what is rejected."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from shared.protocol import ProtocolError, check_not_ahead, decode, decode_robot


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
    broken publisher cannot flood the log (nor slow the callbacks).  `clock` is the receiver's clock
    in epoch seconds, which no message may be dated ahead of (`check_not_ahead`)."""

    def __init__(
        self, log: logging.Logger, interval_s: float = 2.0, clock: Callable[[], float] = time.time
    ) -> None:
        self._log = log
        self._interval = interval_s
        self.clock = clock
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
            message = decode(topic, payload) if robot_id is None else decode_robot(topic, payload, robot_id)
            return check_not_ahead(message, self.clock())
        except ProtocolError as exc:
            self.reject(topic, str(sample.key_expr), str(exc))
            return None


class Failures:
    """Logs an exception with its traceback the first time it is met, and after that one line per
    `interval_s` with how many more there were: a control step that fails on every frame must not write
    a traceback 30 times a second."""

    MAX_KINDS = 64

    def __init__(self, log: logging.Logger, interval_s: float = 5.0) -> None:
        self._log, self._interval = log, interval_s
        self._seen: set[tuple[str, str]] = set()
        self._repeats = 0
        self._last = -math.inf

    def report(self, what: str, exc: BaseException) -> None:
        kind = (type(exc).__name__, str(exc)[:200])
        if kind not in self._seen:
            if len(self._seen) >= self.MAX_KINDS:
                self._seen.clear()
            self._seen.add(kind)
            self._log.error(what, exc_info=exc)
            return
        self._repeats += 1
        now = time.monotonic()
        if now - self._last >= self._interval:
            self._last = now
            self._log.error("%s: %s: %s (%d times since the traceback above)", what, *kind, self._repeats)
