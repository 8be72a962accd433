"""Robots that are seen but not alive.

A robot the camera still sees but whose liveliness token has gone (its program crashed, froze or lost
the network) cannot get out of the way, and a halted motor driver leaves it where it stopped.  For the
others it is just a round obstacle: the leader's limit cycle takes the formation around it and the
followers' barriers keep clear of it.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping

from shared.control.limit_cycle import Obstacle
from shared.geometry import Pose, RobotParams

STRAY_MARGIN_M = 0.05
"""Safety circle of a stray robot beyond its body (delta - r_o)."""
STRAY_QUANTUM_M = 0.002
"""Stray centres are rounded to this, so camera noise does not rebuild the leader's cycles every frame."""


def _snap(value: float) -> float:
    return round(value / STRAY_QUANTUM_M) * STRAY_QUANTUM_M


def stray_obstacles(
    seen: Mapping[int, Pose], live: Collection[int], robot: RobotParams
) -> tuple[Obstacle, ...]:
    """One obstacle per robot in `seen` (recent camera poses) that is not in `live`, in id order."""
    r = robot.body_radius_m
    return tuple(
        Obstacle(_snap(p.x), _snap(p.y), r, r + STRAY_MARGIN_M, r)
        for rid, p in sorted(seen.items())
        if rid not in live
    )
