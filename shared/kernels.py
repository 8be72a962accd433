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
    """The poses of N robots at the end of each of `substeps` steps of `step_s` under a zero-order hold
    (S-4): `shared.geometry.unicycle_step` over arrays.  The command is constant over the interval,
    so sub-step k is the exact step of k * step_s from the start, all of them in one pass; robot i
    halts after `run_s[i]` seconds (its motor driver's timeout).  `pose` is (N, 3); returns
    (substeps, N, 3)."""
    x0, y0, th0 = pose[:, 0], pose[:, 1], pose[:, 2]
    dt = np.arange(1, substeps + 1)[:, None] * step_s  # (S, 1)
    if run_s is not None:
        dt = np.minimum(dt, np.maximum(run_s, 0.0)[None, :])  # (S, N)
    straight = np.abs(omega) < STRAIGHT_RPS
    radius = v / np.where(straight, 1.0, omega)
    th = th0 + omega * dt
    mid = th0 + 0.5 * omega * dt
    out = np.empty((substeps, len(x0), 3))
    out[..., 0] = np.where(straight, x0 + v * dt * np.cos(mid), x0 + radius * (np.sin(th) - np.sin(th0)))
    out[..., 1] = np.where(straight, y0 + v * dt * np.sin(mid), y0 - radius * (np.cos(th) - np.cos(th0)))
    out[..., 2] = (th + math.pi) % TWO_PI - math.pi
    return out
