"""The offset of another host's clock from ours, from timed question-and-answer exchanges (pure).

A peer asks the pose publisher for its clock and times the exchange on its own clock: the question
leaves at `sent`, the answer (the server's clock, `remote`) arrives at `received`.  If the answer was
read halfway through, the server's clock is ahead of ours by

    offset = remote - (sent + received) / 2

and the error is at most half the round trip (the whole trip one way, none the other), as in NTP.  So
`OffsetFilter` keeps the last few exchanges and trusts the one with the shortest round trip: a
delayed question or answer (a busy Wi-Fi, a scheduler hiccup) only lengthens its own exchange, which
then loses.  Each exchange's bound grows with its age at `DRIFT`, two crystals' typical disagreement,
so that a fresh exchange replaces an old one of about the same round trip; and one whose bounds miss
those of the best exchange kept means a clock stepped, and replaces them all.  Exchanges whose round
trip is negative (a clock that stepped in between) or above `max_rtt_s` are refused.
runtime/clock.py does the exchanges on Zenoh.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from shared.geometry import slot_init

DRIFT = 50e-6
"""How fast two free-running clocks part (s per s): the growth of an old exchange's error bound."""
MAX_RTT_S = 0.2
"""An exchange slower than this is refused: its error bound (half of it) is a large part of the
0.3 s pose watchdog."""
KEEP = 8
"""Exchanges kept: the burst at start, then one every few seconds replaces the oldest."""


@slot_init
@dataclass(frozen=True, slots=True)
class ClockSample:
    """One timed exchange: `sent` and `received` on our clock, `remote` the server's clock between."""

    sent: float
    received: float
    remote: float
    source: str = ""

    @property
    def rtt_s(self) -> float:
        return self.received - self.sent

    @property
    def offset_s(self) -> float:
        """The server's clock minus ours."""
        return self.remote - 0.5 * (self.sent + self.received)

    def error_s(self, now: float) -> float:
        """The bound on this exchange's offset error at our time `now`."""
        return 0.5 * self.rtt_s + DRIFT * max(0.0, now - self.received)


class OffsetFilter:
    """The offset of the shortest exchange among the last `keep` accepted (see the module docstring)."""

    def __init__(self, keep: int = KEEP, max_rtt_s: float = MAX_RTT_S) -> None:
        self.max_rtt_s = max_rtt_s
        self._samples: deque[ClockSample] = deque(maxlen=keep)
        self.accepted = 0
        self.refused = 0
        self.steps = 0  # exchanges that disagreed with all before them (a clock stepped)

    def add(self, sample: ClockSample) -> bool:
        """Keep `sample`; False (and it is counted) when its round trip is negative or too long.  An
        exchange whose offset lies outside the bounds of the best one kept says that a clock stepped
        (both bounds hold the true offset, unless it moved): the older exchanges go."""
        if not 0.0 <= sample.rtt_s <= self.max_rtt_s:
            self.refused += 1
            return False
        best = self.best(sample.received)
        if best is not None and abs(sample.offset_s - best.offset_s) > (
            sample.error_s(sample.received) + best.error_s(sample.received)
        ):
            self._samples.clear()
            self.steps += 1
        self._samples.append(sample)
        self.accepted += 1
        return True

    def best(self, now: float) -> ClockSample | None:
        """The exchange with the smallest error bound at our time `now` (None before the first)."""
        return min(self._samples, key=lambda s: s.error_s(now), default=None)

    def __len__(self) -> int:
        return len(self._samples)
