"""The swarm's time base on Zenoh: the pose publisher's clock, and every peer's estimate of it.

Every time on the bus is on one clock, that of the host that publishes the poses (the camera node, or
the virtual world): pose capture times are, and a peer stamps its states and wheels with its estimate
of that clock, so that it ages poses, predicts its filters and dates what it sends on the camera's time
whatever its own clock says (a JetBot without NTP is commonly seconds off).  The publisher answers
queries on ``swarm/<name>/clock`` with its clock (`serve_clock`); `SwarmClock` asks, a burst at start
and then one question every `PERIOD_S`, and keeps the offset of the shortest exchange
(`shared.clock.OffsetFilter`).  It counts on the monotonic clock, so a step of this machine's own wall
clock (an NTP that comes up late) leaves the estimate alone.

Until the first answer it reads this machine's own clock and says so once; when nobody answers for
`GIVE_UP_S` (a camera node that predates the key) it warns and goes on with its own clock, the old
assumption that the clocks agree, and it keeps asking.  `probe_clock` is the one-shot form for
`swarm doctor`.  docs/PROTOCOL.md, "Clocks".
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import zenoh

from runtime.health import Rejections
from shared.clock import ClockSample, OffsetFilter
from shared.protocol import ClockMsg, Keys, ProtocolError, decode

log = logging.getLogger(__name__)

BURST = 8
"""Exchanges at start (and in `probe_clock`): a few fast ones give one with a short round trip."""
PERIOD_S = 2.0
"""One exchange this often once the clock is known: it follows the two clocks' drift."""
RETRY_S = 0.05
"""One exchange this often until the first answer."""
STARTUP_WAIT_S = 0.5
"""`start` waits this long at most for a first answer: a session's routes to the others take a few
milliseconds to form after it opens, and the poses that come meanwhile would be judged on the
machine's own clock."""
QUERY_TIMEOUT_S = 0.25
GIVE_UP_S = 5.0
"""No answer for this long: warn, and go on with this machine's clock."""
STEP_S = 0.05
"""A change of the estimate by more than this is a step (`SwarmClock.steps`): what was stamped on the
clock before it is off by that much."""
CONVERGED_SAMPLES = 4
NOTABLE_OFFSET_S = 0.1
"""An offset this large is said as a warning (its program flies on it all the same): on the machine's
own clock, poses would be that much older or younger than they are, a third of the pose watchdog."""
_QUIET = logging.getLogger(f"{__name__}.probe")  # (`probe_clock`'s caller prints the reading)
_QUIET.setLevel(logging.WARNING)


def serve_clock(session: zenoh.Session, keys: Keys, source: str) -> zenoh.Queryable[None]:
    """Answer queries on `keys.clock` with this host's clock (`ClockMsg`): what a pose publisher does,
    its capture times being on that clock.  The caller undeclares the queryable (or closes the
    session)."""
    key, name = keys.clock, source[:100]

    def answer(query: zenoh.Query) -> None:
        query.reply(key, ClockMsg(time.time(), name).encode())

    return session.declare_queryable(key, answer)


@dataclass(frozen=True, slots=True)
class ClockReading:
    """The pose publisher's clock against this machine's: what `swarm doctor` prints."""

    offset_s: float  # its clock minus this machine's (the wall clock, shifted by --clock-offset-s)
    error_s: float  # bound on the offset's error: half its exchange's round trip, and the drift since
    rtt_s: float
    samples: int  # exchanges answered
    source: str  # who answered: world, or a camera's frame source

    def describe(self) -> str:
        """E.g. "the clock of world is -2.0000 s from this machine's (± 0.1 ms, round trip 0.1 ms, 8
        exchanges)"."""
        bound, rtt = self.error_s * 1000.0, self.rtt_s * 1000.0
        return (
            f"the clock of {self.source or 'the camera'} is {self.offset_s:+.4f} s from this machine's "
            f"(± {bound:.1f} ms, round trip {rtt:.1f} ms, {self.samples} exchanges)"
        )


class SwarmClock:
    """This process's reading of the swarm's time base (see the module docstring).  `now()` is that
    time: this machine's wall clock until the first answer (or with `sync` off), then the monotonic
    clock plus the estimated offset.  `shift_s` runs this machine's own clock that far off
    (`swarm peer --clock-offset-s`, a trial tool): the one place a peer's own wall time comes from."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        *,
        shift_s: float = 0.0,
        sync: bool = True,
        logger: logging.Logger = log,
    ) -> None:
        self.session, self.keys, self.shift_s, self.sync_on = session, keys, shift_s, sync
        self._log = logger
        self._filter = OffsetFilter()
        self._rejections = Rejections(logger)
        self._lock = threading.Lock()
        self._mono_offset: float | None = None  # the time base minus time.monotonic(); None: unknown
        self._best: ClockSample | None = None
        self.steps = 0  # times the estimate stepped by more than STEP_S (the first answer included)
        self._started = time.monotonic()
        self._warned = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # Reading -----------------------------------------------------------------------------------------

    def local(self) -> float:
        """This machine's own wall clock (shifted by `shift_s`)."""
        return time.time() + self.shift_s

    def now(self) -> float:
        """The swarm's time, s since the epoch."""
        offset = self._mono_offset
        return self.local() if offset is None else time.monotonic() + offset

    @property
    def known(self) -> bool:
        return self._mono_offset is not None

    @property
    def converged(self) -> bool:
        """Known from enough exchanges that the shortest of them is a good one."""
        return self.known and len(self._filter) >= CONVERGED_SAMPLES

    @property
    def offset_s(self) -> float:
        """The time base minus this machine's own clock (0 until known)."""
        offset = self._mono_offset
        return 0.0 if offset is None else time.monotonic() + offset - self.local()

    def reading(self) -> ClockReading | None:
        """The estimate now, or None before the first answer."""
        best = self._best
        if best is None or self._mono_offset is None:
            return None
        error = best.error_s(time.monotonic())
        return ClockReading(self.offset_s, error, best.rtt_s, self._filter.accepted, best.source)

    # Asking ------------------------------------------------------------------------------------------

    def start(self) -> None:
        """The burst (before the caller subscribes, so that its first poses meet a known clock), then
        the background exchanges."""
        if not self.sync_on:
            self._log.info("clock: not synchronised: this machine's own clock is the swarm's time")
            return
        self.first_sync(BURST, STARTUP_WAIT_S)
        if not self.known:
            self._log.info(
                "clock: the camera's clock is not known yet (no answer on %s): this machine's own clock "
                "stands in until it answers",
                self.keys.clock,
            )
        self._thread = threading.Thread(target=self._run, name="swarm-clock", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0 * QUERY_TIMEOUT_S + 0.5)
            self._thread = None

    def first_sync(self, exchanges: int, wait_s: float) -> int:
        """`sync(exchanges)` until enough are answered to converge (or `exchanges`, if fewer), for up
        to `wait_s`, waiting RETRY_S after a burst that none answered: a session that has just opened
        has no routes to the others for a few milliseconds."""
        deadline, taken = time.monotonic() + wait_s, 0
        while True:
            got = self.sync(exchanges)
            taken += got
            if taken >= min(exchanges, CONVERGED_SAMPLES) or time.monotonic() >= deadline:
                return taken
            if not got:
                time.sleep(RETRY_S)

    def sync(self, exchanges: int = 1) -> int:
        """`exchanges` timed questions, one after the other; the estimate is updated from what they
        bring.  Returns how many answers were taken."""
        taken = 0
        for _ in range(exchanges):
            if self._stop.is_set():
                break
            for sample in self._exchange():
                taken += self._filter.add(sample)
        if taken:
            self._update()
        return taken

    def _exchange(self) -> list[ClockSample]:
        """One question; a sample per answer (a second server answers a little later: its longer round
        trip loses unless it is the better one)."""
        samples = []
        try:
            sent = time.monotonic()
            replies = self.session.get(
                self.keys.clock, timeout=QUERY_TIMEOUT_S, consolidation=zenoh.ConsolidationMode.NONE
            )
            for reply in replies:
                received = time.monotonic()
                if reply.ok is None:
                    continue
                try:
                    msg = decode("clock", reply.ok.payload.to_bytes())
                except ProtocolError as exc:
                    self._rejections.reject("clock", str(reply.ok.key_expr), str(exc))
                    continue
                assert isinstance(msg, ClockMsg)
                samples.append(ClockSample(sent, received, msg.t, msg.source))
        except zenoh.ZError as exc:  # (a session closing under the background thread)
            if not self._stop.is_set():
                self._log.warning("clock: the query on %s failed: %s", self.keys.clock, exc)
        return samples

    def _update(self) -> None:
        """The estimate from the best exchange kept; a change beyond STEP_S is a step, counted and said."""
        with self._lock:
            best = self._filter.best(time.monotonic())
            if best is None:
                return
            first, before = self._mono_offset is None, self.now()
            self._best, self._mono_offset = best, best.offset_s
            stepped = abs(self.now() - before) > STEP_S
            self.steps += stepped
        if first or stepped or self._warned:
            reading = self.reading()
            assert reading is not None
            notable = abs(reading.offset_s) >= NOTABLE_OFFSET_S or self._warned or not first
            self._warned = False
            self._log.log(
                logging.WARNING if notable else logging.INFO,
                "clock: %s; this program keeps the camera's time",
                reading.describe(),
            )

    def _run(self) -> None:
        while not self._stop.wait(PERIOD_S if self.converged else RETRY_S):
            try:
                self.sync(1 if self.converged else BURST)  # (a first answer is followed by a burst)
            except Exception:  # (the estimate in force stays; the next exchange tries again)
                self._log.exception("clock: an exchange on %s failed", self.keys.clock)
                self._stop.wait(PERIOD_S)
            if not self.known and not self._warned and time.monotonic() - self._started > GIVE_UP_S:
                self._warned = True
                self._log.warning(
                    "clock: no answer on %s for %g s (a camera node older than the key?): taking this "
                    "machine's clock for the camera's, as if they agreed; poses are aged on it",
                    self.keys.clock,
                    GIVE_UP_S,
                )


def probe_clock(
    session: zenoh.Session, swarm: str, exchanges: int = BURST, wait_s: float = STARTUP_WAIT_S
) -> ClockReading | None:
    """The pose publisher's clock against this machine's, from `exchanges` timed questions on
    ``swarm/<swarm>/clock``; None when nobody answers within `wait_s` (no camera, or one older than
    the key).  For `swarm doctor`: a few milliseconds when answered, `wait_s` when not."""
    clock = SwarmClock(session, Keys(swarm), logger=_QUIET)
    clock.first_sync(exchanges, wait_s)
    return clock.reading()
