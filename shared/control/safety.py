"""Control-barrier-function safety filter on a robot's off-axis point (ALGORITHMS.md S-24).

The desired P velocity u* is replaced by the solution of  min |u - u*|^2  s.t.  a_i . u >= b_i,
a 2-D quadratic programme solved exactly by enumerating active sets (at most two constraints are active
at a 2-D optimum).  An infeasible set stops P: standing still is the safe fallback.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

from shared.geometry import Pose

FEASIBILITY_TOL = 1e-9


@dataclass(frozen=True, slots=True)
class SafetyParams:
    """S-24 settings: decay rate alpha [1/s], extra margins, and the activation band for robots."""

    alpha: float = 1.0
    obstacle_margin_m: float = 0.02
    robot_margin_m: float = 0.02
    robot_activation_m: float = 0.15


@dataclass(frozen=True, slots=True)
class HalfPlane:
    """The constraint a . u >= b on the P velocity u."""

    ax: float
    ay: float
    b: float

    def slack(self, ux: float, uy: float) -> float:
        return self.ax * ux + self.ay * uy - self.b


def obstacle_constraint(
    px: float, py: float, qx: float, qy: float, keep_out_m: float, alpha: float
) -> HalfPlane | None:
    """n . u >= -alpha (|P - Q| - R_P), n = (P - Q)/|P - Q|."""
    dx, dy = px - qx, py - qy
    dist = math.hypot(dx, dy)
    if dist < 1e-9:
        return None
    return HalfPlane(dx / dist, dy / dist, -alpha * (dist - keep_out_m))


def robot_constraint(
    me: Pose, other: Pose, other_v: float, min_distance_m: float, alpha: float
) -> HalfPlane | None:
    """((n . e_j) e_j) . u >= -alpha (|C_j - C_k| - D_min) + n . C_k_dot, n = (C_j - C_k)/|C_j - C_k|.

    Only the centre's motion along the heading changes the distance (C_j_dot = (e_j . u) e_j)."""
    dx, dy = me.x - other.x, me.y - other.y
    dist = math.hypot(dx, dy)
    if dist < 1e-9:
        return None
    nx, ny = dx / dist, dy / dist
    ex, ey = math.cos(me.theta), math.sin(me.theta)
    along = nx * ex + ny * ey
    other_along = other_v * (nx * math.cos(other.theta) + ny * math.sin(other.theta))
    return HalfPlane(along * ex, along * ey, -alpha * (dist - min_distance_m) + other_along)


def _project(ux: float, uy: float, c: HalfPlane) -> tuple[float, float] | None:
    norm_sq = c.ax * c.ax + c.ay * c.ay
    if norm_sq < 1e-18:
        return None
    shift = (c.b - c.ax * ux - c.ay * uy) / norm_sq
    return ux + shift * c.ax, uy + shift * c.ay


def _intersect(c1: HalfPlane, c2: HalfPlane) -> tuple[float, float] | None:
    det = c1.ax * c2.ay - c1.ay * c2.ax
    if abs(det) < 1e-12:
        return None
    return (c1.b * c2.ay - c2.b * c1.ay) / det, (c1.ax * c2.b - c2.ax * c1.b) / det


def _feasible(ux: float, uy: float, constraints: list[HalfPlane]) -> bool:
    return all(c.slack(ux, uy) >= -FEASIBILITY_TOL for c in constraints)


def filter_velocity(ux: float, uy: float, constraints: list[HalfPlane]) -> tuple[float, float, bool]:
    """Solve the QP exactly.  Returns (u_x, u_y, modified); (0, 0, True) when infeasible."""
    if _feasible(ux, uy, constraints):
        return ux, uy, False
    best: tuple[float, float] | None = None
    best_cost = math.inf
    candidates: list[tuple[float, float] | None] = [_project(ux, uy, c) for c in constraints]
    candidates += [_intersect(a, b) for a, b in combinations(constraints, 2)]
    for candidate in candidates:
        if candidate is None:
            continue
        cost = (candidate[0] - ux) ** 2 + (candidate[1] - uy) ** 2
        if cost < best_cost and _feasible(candidate[0], candidate[1], constraints):
            best, best_cost = candidate, cost
    if best is None:
        return 0.0, 0.0, True
    return best[0], best[1], True
