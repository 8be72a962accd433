"""Playing a scenario's operator session live (`[[events]]`, docs/CONFIG.md), for `swarm launch`.

The launcher plays what an operator does at the dashboard: a new mission (formation, goal, route, stop,
start) goes out on the mission key with a seq one higher, the estop on the estop key, and a kill or a
freeze is a signal to that robot's peer process (SIGKILL, and the same command started again after
`for_s`; SIGSTOP, then SIGCONT).  The obstacles are the world's floor: the world plays those events
itself (`tools.world`), from the same file and the same session clock, the mission's start.  Both go
through `shared.events.Operator`, as `swarm sim` does, so a session means the same thing in lockstep
and live.
"""

from __future__ import annotations

import heapq
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

from shared.events import ESTOP_KINDS, ESTOP_SOURCE, MISSION_KINDS, Event, Operator
from shared.protocol import EstopMsg, MissionMsg
from tools.procs import Children

log = logging.getLogger(__name__)


def peer_name(robot_id: int) -> str:
    """The launcher's name of robot `robot_id`'s peer process."""
    return f"peer {robot_id}"


@dataclass(frozen=True, slots=True, order=True)
class _Due:
    """Something to do at session time `t_s`: an event, or the end of a kill or a freeze."""

    t_s: float
    order: int
    event: Event
    resume: bool = False  # the end of the event's kill (restart) or freeze (carry on)


class SessionPlayer:
    """The events of one session, played as their times come (`poll`).  `start` is the wall time of the
    session's first mission (its time origin); `send` puts a message on the swarm."""

    def __init__(
        self,
        start: Operator,
        events: tuple[Event, ...],
        session_start: float,
        send: Callable[[MissionMsg | EstopMsg], None],
        children: Children,
    ) -> None:
        self.state = start
        self.session_start = session_start
        self.send = send
        self.children = children
        self._due = [_Due(e.t_s, k, e) for k, e in enumerate(events)]
        heapq.heapify(self._due)
        self.played: list[str] = []  # what was played, for the log

    @property
    def done(self) -> bool:
        """Every event has been played (and every kill or freeze has ended)."""
        return not self._due

    def mission_msg(self, now: float) -> MissionMsg:
        """The mission in force, on the wall clock (its path's time origin moved to the session's)."""
        mission = self.state.mission
        return MissionMsg.of(replace(mission, start_time_s=self.session_start + mission.start_time_s), now)

    def poll(self, now: float) -> None:
        """Play everything due by wall time `now`."""
        while self._due and self.session_start + self._due[0].t_s <= now:
            due = heapq.heappop(self._due)
            self._play(due, now)

    def _play(self, due: _Due, now: float) -> None:
        event = due.event
        if event.kind in MISSION_KINDS:
            self.state = self.state.apply(event)
            self.send(self.mission_msg(now))
        elif event.kind in ESTOP_KINDS:
            self.state = self.state.apply(event)
            self.send(EstopMsg(now, self.state.estop, ESTOP_SOURCE))
        elif event.kind in ("kill", "freeze"):
            self._program(due)
        else:  # obstacles: the world's own (tools.world)
            self.state = self.state.apply(event)
        what = f"end of {event.describe()}" if due.resume else event.describe()
        self.played.append(what)
        log.info("session t %.1f s: %s", now - self.session_start, what)

    def _program(self, due: _Due) -> None:
        event, name = due.event, peer_name(due.event.robot)
        if event.kind == "kill":
            if due.resume:
                self.children.restart(name)
            else:
                self.children.kill(name)
        else:
            self.children.freeze(name, not due.resume)
        if not due.resume and event.for_s < float("inf"):
            heapq.heappush(self._due, _Due(event.t_s + event.for_s, due.order, event, resume=True))
