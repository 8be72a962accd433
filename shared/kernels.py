"""The hand-optimised batch kernels that the lockstep simulator's speed needs, each the vectorised form
of a readable reference elsewhere in `shared/`, and tested equal to it (tests/test_core.py).

Nothing else in the project is written twice for speed: every other formula has one implementation.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi
STRAIGHT_RPS = 1e-9
"""|omega| below which the ZOH step takes the straight-line form (as `shared.geometry.unicycle_step`)."""


def zoh_substeps(
    pose: np.ndarray,
    v: np.ndarray,
    omega: np.ndarray,
    step_s: float,
    substeps: int,
    run_s: np.ndarray | None = None,
) -> np.ndarray:
    """The poses of N robots after each of `substeps` exact zero-order-hold steps of `step_s` (S-4):
    `shared.geometry.unicycle_step` over arrays.  `pose` is (N, 3); (v, omega) are held for the whole
    interval, except that robot i halts after `run_s[i]` seconds (its motor driver's timeout).
    Returns (substeps, N, 3)."""
    x, y, th = pose[:, 0].copy(), pose[:, 1].copy(), pose[:, 2].copy()
    straight = np.abs(omega) < STRAIGHT_RPS
    safe_omega = np.where(straight, 1.0, omega)
    radius = v / safe_omega
    out = np.empty((substeps, len(x), 3))
    for i in range(substeps):
        h = step_s if run_s is None else np.clip(run_s - i * step_s, 0.0, step_s)
        th_next = th + omega * h
        mid = th + 0.5 * omega * h
        run = v * h
        x = np.where(straight, x + run * np.cos(mid), x + radius * (np.sin(th_next) - np.sin(th)))
        y = np.where(straight, y + run * np.sin(mid), y - radius * (np.cos(th_next) - np.cos(th)))
        th = (th_next + math.pi) % TWO_PI - math.pi
        out[i, :, 0], out[i, :, 1], out[i, :, 2] = x, y, th
    return out
