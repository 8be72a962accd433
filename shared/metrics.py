"""Run metrics with the definitions of ALGORITHMS.md section 8, computed from a `RunRecord`.

`compute_metrics` returns the exact keys of metrics.json (None where a metric does not apply) and a
`details` table with per-robot figures that the tests and reports also use.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shared.record import RunRecord

METRIC_KEYS = (
    "scenario",
    "robots",
    "duration_s",
    "reached_goal",
    "goal_error_m",
    "time_to_goal_s",
    "tracking_final_error_m",
    "tracking_time_to_converge_s",
    "formation_rms_error_m",
    "formation_max_error_m",
    "formation_time_to_form_s",
    "formation_shape_error_m",
    "min_safety_clearance_m",
    "min_body_clearance_m",
    "min_inter_robot_distance_m",
    "collisions",
    "wheel_saturation_fraction",
)
GOAL_TOLERANCE_M = 0.01
TRACK_POSITION_TOL_M = 0.01
TRACK_HEADING_TOL_RAD = math.radians(1.0)
FORM_DISTANCE_TOL_M = 0.02
FORM_BEARING_TOL_RAD = math.radians(2.0)


def wrap_array(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _holds_from(times: np.ndarray, ok: np.ndarray) -> float | None:
    """First time after which `ok` holds to the end (None if it does not hold at the end)."""
    if len(ok) == 0 or not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return float(times[0] if len(bad) == 0 else times[min(bad[-1] + 1, len(times) - 1)])


def _onsets(contact: np.ndarray) -> int:
    """Number of times a boolean series (along axis 0) switches on."""
    if contact.size == 0:
        return 0
    started = contact[0].astype(int).sum()
    return int(started + np.logical_and(contact[1:], ~contact[:-1]).sum())


def slot_columns(record: RunRecord) -> np.ndarray:
    """(K, S) robot column holding each slot at each tick, -1 where empty."""
    slots = max(record.offsets) + 1 if record.offsets else 1
    cols = np.full((len(record.t), slots), -1, dtype=int)
    for col in range(len(record.robot_ids)):
        s = record.slot[:, col].astype(int)
        ok = (s >= 0) & (s < slots)
        cols[np.flatnonzero(ok), s[ok]] = col
    return cols


def link_errors(record: RunRecord) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Distance errors and bearing errors (K,) of every link (NaN where a slot is empty)."""
    cols = slot_columns(record)
    pose = record.pose
    k_idx = np.arange(len(record.t))
    d = record.off_axis_m
    distances: list[np.ndarray] = []
    bearings: list[np.ndarray] = []

    def centre(slot: int) -> np.ndarray:
        c = cols[:, slot]
        out = pose[k_idx, np.maximum(c, 0)].copy()
        out[c < 0] = np.nan
        return out

    for link in record.links:
        child = centre(link.slot)
        px = child[:, 0] + d * np.cos(child[:, 2])
        py = child[:, 1] + d * np.sin(child[:, 2])
        first = centre(link.parents[0])
        l1 = np.hypot(px - first[:, 0], py - first[:, 1])
        distances.append(l1 - link.desired[0])
        if link.kind == "lpsi":
            psi = wrap_array(np.arctan2(py - first[:, 1], px - first[:, 0]) - first[:, 2])
            bearings.append(wrap_array(psi - link.desired[1]))
        else:
            second = centre(link.parents[1])
            distances.append(np.hypot(px - second[:, 0], py - second[:, 1]) - link.desired[1])
    return distances, bearings


def _reflect(
    point: tuple[float, float], a: tuple[float, float], b: tuple[float, float]
) -> tuple[float, float]:
    """Mirror image of `point` across the line through a and b."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    norm_sq = dx * dx + dy * dy
    if norm_sq == 0.0:
        return point
    t = ((point[0] - a[0]) * dx + (point[1] - a[1]) * dy) / norm_sq
    fx, fy = a[0] + t * dx, a[1] + t * dy
    return 2.0 * fx - point[0], 2.0 * fy - point[1]


def compute_metrics(record: RunRecord) -> tuple[dict[str, Any], dict[str, Any]]:
    t = record.t
    n = len(record.robot_ids)
    cols = slot_columns(record)
    k_idx = np.arange(len(t))
    leader_col = cols[:, 0]
    leader = record.pose[k_idx, np.maximum(leader_col, 0)]
    metrics: dict[str, Any] = dict.fromkeys(METRIC_KEYS)
    details: dict[str, Any] = {"robots": {}}
    metrics["scenario"] = record.scenario
    metrics["robots"] = n
    metrics["duration_s"] = float(t[-1] - t[0]) if len(t) else 0.0

    if record.goal is not None:
        gap = np.hypot(leader[:, 0] - record.goal[0], leader[:, 1] - record.goal[1])
        metrics["goal_error_m"] = float(gap[-1])
        metrics["reached_goal"] = bool(gap[-1] < GOAL_TOLERANCE_M)
        metrics["time_to_goal_s"] = _holds_from(t, gap < GOAL_TOLERANCE_M)

    ref = record.reference
    has_ref = np.isfinite(ref[:, 0])
    if has_ref.any():
        dx, dy = ref[:, 0] - leader[:, 0], ref[:, 1] - leader[:, 1]
        c, s = np.cos(leader[:, 2]), np.sin(leader[:, 2])
        e1, e2 = c * dx + s * dy, -s * dx + c * dy
        e3 = wrap_array(ref[:, 2] - leader[:, 2])
        position = np.hypot(e1, e2)
        last = np.flatnonzero(has_ref)[-1]
        metrics["tracking_final_error_m"] = float(position[last])
        ok = has_ref & (position < TRACK_POSITION_TOL_M) & (np.abs(e3) < TRACK_HEADING_TOL_RAD)
        metrics["tracking_time_to_converge_s"] = _holds_from(t, ok)
        details["tracking_final_heading_error_deg"] = math.degrees(abs(float(e3[last])))

    if record.links:
        distances, bearings = link_errors(record)
        dist = np.stack(distances, axis=1)
        formed = np.all(np.abs(dist) < FORM_DISTANCE_TOL_M, axis=1)
        if bearings:
            formed &= np.all(np.abs(np.stack(bearings, axis=1)) < FORM_BEARING_TOL_RAD, axis=1)
        start = np.flatnonzero(formed)
        t_form = float(t[start[0]]) if len(start) else None
        window = dist[start[0] :] if len(start) else dist
        window = window[np.isfinite(window)]
        metrics["formation_time_to_form_s"] = t_form
        metrics["formation_rms_error_m"] = float(np.sqrt(np.mean(window**2))) if window.size else None
        metrics["formation_max_error_m"] = float(np.max(np.abs(window))) if window.size else None
        details["formation_time_to_settle_s"] = _holds_from(t, formed)
        # Shape error at the end: world-frame centres against the slots around the leader.
        final = record.pose[-1]
        lead = final[leader_col[-1]]
        worst = 0.0
        spread = []
        mirrored = {link.slot: link.parents for link in record.links if link.kind == "ll"}
        for slot, (a, b) in record.offsets.items():
            col = cols[-1, slot]
            if col < 0:
                continue
            # An l-l link fixes two distances of P only: its slot is equally met with P mirrored across
            # the line through the parents' centres (section 4.4), so the nearer of the two counts.
            candidates = [(a, b)]
            if slot in mirrored:
                d = record.off_axis_m
                pa, pb = _reflect((a + d, b), *(record.offsets[p] for p in mirrored[slot]))
                candidates.append((pa - d, pb))
            gaps = []
            for ca, cb in candidates:
                cx = lead[0] + math.cos(lead[2]) * ca - math.sin(lead[2]) * cb
                cy = lead[1] + math.sin(lead[2]) * ca + math.cos(lead[2]) * cb
                gaps.append(math.hypot(final[col, 0] - cx, final[col, 1] - cy))
            worst = max(worst, min(gaps))
            spread.append(final[col, 2])
        metrics["formation_shape_error_m"] = worst
        headings = np.array(spread)
        mean = math.atan2(np.sin(headings).mean(), np.cos(headings).mean())
        details["heading_spread_deg"] = math.degrees(float(np.max(np.abs(wrap_array(headings - mean)))))
        followers = record.slot > 0
        if followers.any() and len(t) > 2:
            dw = np.diff(record.command[:, :, 1], axis=0)[followers[1:]]
            details["follower_command_jitter_rps"] = float(np.std(dw))

    fine = record.fine_pose
    per_robot: dict[int, dict[str, float]] = {rid: {} for rid in record.robot_ids}
    if record.obstacles:
        safety = np.full((len(record.fine_t), n), np.inf)
        body = np.full_like(safety, np.inf)
        cycle = np.full_like(safety, np.inf)
        contacts = 0
        for ob in record.obstacles:
            dist = np.hypot(fine[:, :, 0] - ob.x, fine[:, :, 1] - ob.y)
            safety = np.minimum(safety, dist - (ob.safety_radius_m + ob.robot_radius_m))
            ob_body = dist - (ob.radius_m + ob.robot_radius_m)
            body = np.minimum(body, ob_body)
            cycle = np.minimum(cycle, dist - ob.cycle_radius_m)
            contacts += _onsets(ob_body < 0.0)
        metrics["min_safety_clearance_m"] = float(safety.min())
        metrics["min_body_clearance_m"] = float(body.min())
        for col, rid in enumerate(record.robot_ids):
            per_robot[rid].update(
                min_safety_clearance_m=float(safety[:, col].min()),
                min_body_clearance_m=float(body[:, col].min()),
                min_cycle_clearance_m=float(cycle[:, col].min()),
            )
        if record.cycles:
            own = np.full(len(record.fine_t), np.inf)
            steps = np.arange(len(record.fine_t))
            fine_leader = leader_col[steps * len(t) // len(steps)]  # the tick each sub-step belongs to
            lead_pose = fine[steps, np.maximum(fine_leader, 0)]
            for cx, cy, radius in record.cycles:
                own = np.minimum(own, np.hypot(lead_pose[:, 0] - cx, lead_pose[:, 1] - cy) - radius)
            details["leader_min_own_cycle_clearance_m"] = float(own.min())
    else:
        contacts = 0

    if n > 1:
        a, b = np.triu_indices(n, 1)
        gaps = np.hypot(fine[:, a, 0] - fine[:, b, 0], fine[:, a, 1] - fine[:, b, 1])
        metrics["min_inter_robot_distance_m"] = float(gaps.min())
        contacts += _onsets(gaps < 2.0 * record.body_radius_m)
    metrics["collisions"] = contacts
    metrics["wheel_saturation_fraction"] = float(record.saturated.mean()) if record.saturated.size else 0.0
    details["robots"] = {str(rid): v for rid, v in per_robot.items()}
    return metrics, details
