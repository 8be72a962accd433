"""Pose estimation per robot (ALGORITHMS.md section 7).

* `CommandEkf` (default): state [x, y, theta], predicted with S-4 and the command the robot broadcast,
  updated by camera poses with a wrapped innovation and Mahalanobis gating.  Its bandwidth follows the
  robot's model, not the noise, which is why it lowers the formation error (section 11).  It runs on
  filterpy, the reference; `FloatCommandEkf` is the same filter in closed form on plain floats (the
  tests hold the two equal), which is what `make_estimator("ekf")` gives the live peers: a peer filters
  several robots 30 times a second, and filterpy's numpy/scipy calls cost it ~0.14 ms per update.
* `ConstantVelocityKf`: the model-free alternative, [x, y, x_dot, y_dot] and [theta, theta_dot].
* `RawPose`: no filtering, the last measurement as it came.

Every estimator keeps its posterior at the time of the last accepted measurement and predicts to any
later "now" on request, so a pose that arrives late (camera latency) is still used at its capture time.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from shared.geometry import TWO_PI, Pose, unicycle_step, wrap

if TYPE_CHECKING:  # filterpy imports scipy (a second of start-up): only the filters that use it load it
    from filterpy.kalman import KalmanFilter

ESTIMATORS = ("ekf", "cv", "none")
GATE_CHI2_3DOF = 16.27  # 99.9 % of chi^2 with 3 degrees of freedom
GATE_CHI2_2DOF = 13.82
RESET_AFTER_REJECTIONS = 5
"""Consecutive gated-out poses after which the filter re-initialises: the robot was moved by hand."""


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    """Noise model of the estimators (section 7 defaults)."""

    position_sigma_m: float = 0.005
    heading_sigma_rad: float = math.radians(1.0)
    speed_sigma_mps: float = 0.01  # EKF process noise on v
    turn_sigma_rps: float = 0.05  # EKF process noise on omega
    accel_psd: float = 0.05  # CV: q_a [m^2/s^3]
    turn_accel_psd: float = 1.0  # CV: q_w [rad^2/s^3]


class _Base:
    """Bookkeeping shared by the estimators: filter time, command history, counters."""

    def __init__(self, params: EstimatorParams) -> None:
        self.params = params
        self.time_s: float | None = None
        self.rejected = 0
        self.accepted = 0
        self._consecutive_rejections = 0
        self._commands: deque[tuple[float, float, float]] = deque(maxlen=32)
        self._at_rest: tuple = (0.0, 0.0)  # the command in force before the first one: standing still
        self._in_order = True  # every command so far stamped no earlier than the one before

    @property
    def initialised(self) -> bool:
        return self.time_s is not None

    def command(self, t: float, v: float, omega: float) -> None:
        """The command the robot broadcast at time t; it holds until the next one."""
        commands = self._commands
        if commands and t < commands[-1][0]:
            self._in_order = False
        commands.append((t, v, omega))

    def _pieces(self, t0: float, t1: float) -> list[tuple[float, float, float]]:
        """(duration, v, omega) of the commands in force over [t0, t1]."""
        commands = self._commands
        if self._in_order and commands and commands[-1][0] <= t0:
            # The common case (the last command is older than t0): one piece, without the scan below.
            _, v, omega = commands[-1]
            return [(t1 - t0, v, omega)] if t1 > t0 else []
        pieces: list[tuple[float, float, float]] = []
        v, omega = self._at_rest
        start = t0
        for stamp, cv, cw in self._commands:
            if stamp <= t0:
                v, omega = cv, cw
                continue
            if stamp >= t1:
                break
            if stamp > start:
                pieces.append((stamp - start, v, omega))
                start = stamp
            v, omega = cv, cw
        if t1 > start:
            pieces.append((t1 - start, v, omega))
        return pieces

    def _reset(self, z: Pose, t: float) -> None:
        raise NotImplementedError

    def _admit(self, z: Pose, t: float) -> bool | None:
        """The cases every filter handles alike: the first pose (or one after repeated rejections)
        re-initialises, a pose older than the filter is rejected.  None: go on and fuse it."""
        if self.time_s is None or self._consecutive_rejections >= RESET_AFTER_REJECTIONS:
            self._reset(z, t)
            self.accepted += 1
            return True
        if t < self.time_s:
            self.rejected += 1
            return False
        return None

    def _gate(self, distance_sq: float, threshold: float) -> bool:
        """True when the innovation is plausible; repeated rejections force a reset."""
        if distance_sq <= threshold:
            self._consecutive_rejections = 0
            return True
        self.rejected += 1
        self._consecutive_rejections += 1
        return False


class CommandEkf(_Base):
    """Input-driven EKF on filterpy (section 7)."""

    def __init__(self, params: EstimatorParams | None = None) -> None:
        from filterpy.kalman import ExtendedKalmanFilter

        super().__init__(params or EstimatorParams())
        p = self.params
        self._ekf = ExtendedKalmanFilter(dim_x=3, dim_z=3)
        self._ekf.R = np.diag([p.position_sigma_m**2, p.position_sigma_m**2, p.heading_sigma_rad**2])
        self._identity = np.eye(3)

    def _reset(self, z: Pose, t: float) -> None:
        self._ekf.x = np.array([[z.x], [z.y], [z.theta]])
        self._ekf.P = self._ekf.R.copy()
        self.time_s = t
        self._consecutive_rejections = 0

    def _predict(self, t: float) -> None:
        x = self._ekf.x
        px, py, th = float(x[0, 0]), float(x[1, 0]), float(x[2, 0])
        cov = self._ekf.P
        for dt, v, omega in self._pieces(self.time_s, t):  # type: ignore[arg-type]
            jac = np.array(
                [[1.0, 0.0, -v * dt * math.sin(th)], [0.0, 1.0, v * dt * math.cos(th)], [0.0, 0.0, 1.0]]
            )
            c, s = math.cos(th), math.sin(th)
            qv, qw = dt * self.params.speed_sigma_mps**2, dt * self.params.turn_sigma_rps**2
            process = np.array([[c * c * qv, c * s * qv, 0.0], [c * s * qv, s * s * qv, 0.0], [0.0, 0.0, qw]])
            cov = jac @ cov @ jac.T + process
            px, py, th = unicycle_step(px, py, th, v, omega, dt)
        self._ekf.x = np.array([[px], [py], [th]])
        self._ekf.P = cov
        self.time_s = t

    def update(self, z: Pose, t: float) -> bool:
        """Fuse a camera pose captured at time t.  False when it was rejected (late or an outlier)."""
        admitted = self._admit(z, t)
        if admitted is not None:
            return admitted
        self._predict(t)
        x = self._ekf.x
        innovation = np.array([[z.x - x[0, 0]], [z.y - x[1, 0]], [wrap(z.theta - x[2, 0])]])
        s_matrix = self._ekf.P + self._ekf.R
        if not self._gate((innovation.T @ np.linalg.solve(s_matrix, innovation)).item(), GATE_CHI2_3DOF):
            return False
        self._ekf.update(
            np.array([[z.x], [z.y], [z.theta]]),
            HJacobian=lambda _x: self._identity,
            Hx=lambda state: state,
            residual=_wrapped_residual,
        )
        self._ekf.x[2, 0] = wrap(self._ekf.x[2, 0])
        self.accepted += 1
        return True

    def estimate(self, t: float) -> Pose | None:
        """The mean predicted to time t with the commands in force (no covariance needed)."""
        if self.time_s is None:
            return None
        x = self._ekf.x
        px, py, th = float(x[0, 0]), float(x[1, 0]), float(x[2, 0])
        if t > self.time_s:
            for dt, v, omega in self._pieces(self.time_s, t):
                px, py, th = unicycle_step(px, py, th, v, omega, dt)
        return Pose(px, py, th)


def _wrapped_residual(z: np.ndarray, hx: np.ndarray) -> np.ndarray:
    y = z - hx
    y[2, 0] = wrap(y[2, 0])
    return y


def _cv_filter(sigma: float, psd: float, dims: int) -> KalmanFilter:
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=2 * dims, dim_z=dims)
    kf.H = np.hstack([np.eye(dims), np.zeros((dims, dims))])
    kf.R = np.eye(dims) * sigma**2
    kf.Q = np.zeros((2 * dims, 2 * dims))
    kf._psd = psd  # type: ignore[attr-defined]
    return kf


def _cv_predict(kf: KalmanFilter, dims: int, dt: float) -> None:
    eye = np.eye(dims)
    kf.F = np.block([[eye, dt * eye], [np.zeros((dims, dims)), eye]])
    q = kf._psd  # type: ignore[attr-defined]
    kf.Q = q * np.block([[dt**3 / 3.0 * eye, dt**2 / 2.0 * eye], [dt**2 / 2.0 * eye, dt * eye]])
    kf.predict()


class ConstantVelocityKf(_Base):
    """Constant-velocity Kalman filters for position and heading (section 7), on filterpy."""

    def __init__(self, params: EstimatorParams | None = None) -> None:
        super().__init__(params or EstimatorParams())
        p = self.params
        self._pos = _cv_filter(p.position_sigma_m, p.accel_psd, 2)
        self._head = _cv_filter(p.heading_sigma_rad, p.turn_accel_psd, 1)

    def _reset(self, z: Pose, t: float) -> None:
        p = self.params
        self._pos.x = np.array([[z.x], [z.y], [0.0], [0.0]])
        self._pos.P = np.diag([p.position_sigma_m**2] * 2 + [0.1**2] * 2)
        self._head.x = np.array([[z.theta], [0.0]])
        self._head.P = np.diag([p.heading_sigma_rad**2, 1.0])
        self.time_s = t
        self._consecutive_rejections = 0

    def update(self, z: Pose, t: float) -> bool:
        admitted = self._admit(z, t)
        if admitted is not None:
            return admitted
        dt = t - self.time_s
        if dt > 0.0:
            _cv_predict(self._pos, 2, dt)
            _cv_predict(self._head, 1, dt)
            self.time_s = t
        pos = self._pos
        innovation = np.array([[z.x], [z.y]]) - pos.H @ pos.x
        s_matrix = pos.H @ pos.P @ pos.H.T + pos.R
        if not self._gate((innovation.T @ np.linalg.solve(s_matrix, innovation)).item(), GATE_CHI2_2DOF):
            return False
        pos.update(np.array([[z.x], [z.y]]))
        # Unwrap the measured heading next to the estimate so the innovation is the wrapped difference.
        theta = float(self._head.x[0, 0])
        self._head.update(np.array([[theta + wrap(z.theta - theta)]]))
        self._head.x[0, 0] = wrap(self._head.x[0, 0])
        self.accepted += 1
        return True

    def estimate(self, t: float) -> Pose | None:
        if self.time_s is None:
            return None
        dt = max(t - self.time_s, 0.0)
        x, h = self._pos.x, self._head.x
        return Pose(
            float(x[0, 0] + dt * x[2, 0]), float(x[1, 0] + dt * x[3, 0]), wrap(float(h[0, 0] + dt * h[1, 0]))
        )


class RawPose(_Base):
    """No filtering: the last measurement, as measured (the baseline the filters are judged against)."""

    def __init__(self, params: EstimatorParams | None = None) -> None:
        super().__init__(params or EstimatorParams())
        self._last: Pose | None = None

    def update(self, z: Pose, t: float) -> bool:
        if self.time_s is not None and t < self.time_s:
            self.rejected += 1
            return False
        self._last, self.time_s = z, t
        self.accepted += 1
        return True

    def estimate(self, t: float) -> Pose | None:
        return self._last


def make_estimator(kind: str, params: EstimatorParams | None = None) -> PoseEstimator:
    """`kind` is one of ESTIMATORS ("ekf" is the closed-form `FloatCommandEkf`)."""
    if kind == "ekf":
        return FloatCommandEkf(params)
    if kind == "cv":
        return ConstantVelocityKf(params)
    if kind == "none":
        return RawPose(params)
    raise ValueError(f"unknown estimator {kind!r}; choose one of {', '.join(ESTIMATORS)}")


# ---------------------------------------------------------------------------------------------------
# Banks: one estimator per robot, updated together (the lockstep simulator's view of the camera)


class EstimatorBank:
    """Per-robot estimators behind one array interface: poses in, poses out, rows in robot order."""

    def __init__(self, kind: str, count: int, params: EstimatorParams | None = None) -> None:
        self.filters = [make_estimator(kind, params) for _ in range(count)]

    def update(self, z: np.ndarray | list[list[float]], t: float) -> None:
        rows = z.tolist() if isinstance(z, np.ndarray) else z
        for f, row in zip(self.filters, rows, strict=True):
            f.update(Pose(row[0], row[1], row[2]), t)

    def command(self, t: float, v: list[float], omega: list[float]) -> None:
        for f, cv, cw in zip(self.filters, v, omega, strict=True):
            f.command(t, cv, cw)

    def estimate(self, t: float) -> list[Pose]:
        return [f.estimate(t) for f in self.filters]  # type: ignore[misc]

    @property
    def rejected(self) -> list[int]:
        return [f.rejected for f in self.filters]


VECTOR_MIN_ROBOTS = 64
"""From this many robots `BatchCommandEkf` runs on numpy arrays; below it plain floats are cheaper."""

_Cov = tuple[float, float, float, float, float, float]  # P00 P01 P02 P11 P12 P22 of a symmetric 3x3


class BatchCommandEkf(_Base):
    """`CommandEkf` for N robots at once: the same equations (S-4 prediction, wrapped innovation,
    chi^2 gating, reset after repeated rejections) with the 3x3 algebra written out in closed form.

    Each robot's state is three floats and the six distinct entries of its symmetric covariance;
    S^-1 is the cofactor inverse and P+ = P - K P with K = P S^-1 (the Joseph form's value for this
    optimal gain).  A small swarm runs the formulas on plain floats (a few microseconds per robot, far
    below numpy's per-call overhead); from VECTOR_MIN_ROBOTS robots the same formulas run once per tick
    on numpy arrays over all robots.  The tests hold both paths equal to N filterpy filters."""

    def __init__(self, count: int, params: EstimatorParams | None = None) -> None:
        super().__init__(params or EstimatorParams())
        p = self.params
        self.count = count
        self._at_rest = ([0.0] * count, [0.0] * count)
        self.vectorised = count >= VECTOR_MIN_ROBOTS
        self._r = (p.position_sigma_m**2, p.position_sigma_m**2, p.heading_sigma_rad**2)
        # Float path: one tuple per robot.  Array path: rows of a (3, count) and a (6, count) array.
        self._x: list[tuple[float, float, float]] = []
        self._cov: list[_Cov] = []
        self._xa = np.zeros((3, count))
        self._ca = np.zeros((6, count))
        self._rejections = [0] * count
        self._streak = [0] * count
        self._streak_a = np.zeros(count, dtype=int)
        self._rejections_a = np.zeros(count, dtype=int)
        self._poses: list[Pose] | None = None  # estimate(time_s), built once per update

    @property
    def rejections(self) -> np.ndarray:
        """Gated-out or late poses per robot (the base's `rejected` stays unused)."""
        if self.vectorised:
            return self._rejections_a.copy()
        return np.array(self._rejections, dtype=int)

    @property
    def x(self) -> np.ndarray:
        """Posterior means, one row [x, y, theta] per robot."""
        if self.vectorised:
            return self._xa.T.copy()
        return np.array(self._x, dtype=float).reshape(-1, 3)

    @property
    def P(self) -> np.ndarray:
        """Posterior covariances, shape (count, 3, 3)."""
        if self.vectorised:
            a, b, c, d, e, f = self._ca
            return np.stack([np.stack([a, b, c], 1), np.stack([b, d, e], 1), np.stack([c, e, f], 1)], 1)
        full = [((a, b, c), (b, d, e), (c, e, f)) for a, b, c, d, e, f in self._cov]
        return np.array(full, dtype=float).reshape(-1, 3, 3)

    def update(self, z: np.ndarray | list[list[float]], t: float) -> None:
        """Fuse one camera pose per robot (rows in robot order), all captured at time t."""
        if self.time_s is None:
            r0, r1, r2 = self._r
            if self.vectorised:
                self._xa = np.array(z, dtype=float).reshape(self.count, 3).T.copy()
                self._ca = np.array([[r0], [0.0], [0.0], [r1], [0.0], [r2]]).repeat(self.count, axis=1)
            else:
                self._x = [(a, b, c) for a, b, c in (z.tolist() if isinstance(z, np.ndarray) else z)]
                self._cov = [(r0, 0.0, 0.0, r1, 0.0, r2)] * self.count
            self.time_s = t
            self._poses = None
            return
        if t < self.time_s:
            if self.vectorised:
                self._rejections_a += 1
            else:
                self._rejections = [r + 1 for r in self._rejections]
            return
        pieces = self._pieces(self.time_s, t)
        if self.vectorised:
            self._fuse_arrays(np.asarray(z, dtype=float), pieces)
        else:
            self._fuse_floats(z.tolist() if isinstance(z, np.ndarray) else z, pieces)
        self.time_s = t
        self._poses = None

    def _fuse_floats(self, rows: list[list[float]], pieces: list[tuple[float, float, float]]) -> None:
        qv_rate, qw_rate = self.params.speed_sigma_mps**2, self.params.turn_sigma_rps**2
        r0, r1, r2 = self._r
        sin, cos, pi, two_pi = math.sin, math.cos, math.pi, TWO_PI
        rr00, rr01, rr02, rr11, rr12, rr22 = r0 * r0, r0 * r1, r0 * r2, r1 * r1, r1 * r2, r2 * r2
        xs, covs, rejections, streak = self._x, self._cov, self._rejections, self._streak
        new_x: list[tuple[float, float, float]] = []
        new_cov: list[_Cov] = []
        for i, (z0, z1, z2) in enumerate(rows):
            if streak[i] >= RESET_AFTER_REJECTIONS:
                new_x.append((z0, z1, z2))
                new_cov.append((r0, 0.0, 0.0, r1, 0.0, r2))
                streak[i] = 0
                continue
            px, py, th = xs[i]
            p00, p01, p02, p11, p12, p22 = covs[i]
            for dt, vs, ws in pieces:
                v, omega = vs[i], ws[i]  # type: ignore[index]
                c, s = cos(th), sin(th)
                # P <- J P J^T + Q with J = I + a e0 e2^T + b e1 e2^T (S-4 linearised about theta).
                a, b = -v * dt * s, v * dt * c
                qv = dt * qv_rate
                p00, p01, p11 = (
                    p00 + 2.0 * a * p02 + a * a * p22 + c * c * qv,
                    p01 + a * p12 + b * p02 + a * b * p22 + c * s * qv,
                    p11 + 2.0 * b * p12 + b * b * p22 + s * s * qv,
                )
                p02, p12, p22 = p02 + a * p22, p12 + b * p22, p22 + dt * qw_rate
                # The mean: exact zero-order hold (geometry.unicycle_step, inlined).
                th_next = th + omega * dt
                if abs(omega) < 1e-9:
                    mid = th + 0.5 * omega * dt
                    px, py = px + v * dt * cos(mid), py + v * dt * sin(mid)
                else:
                    radius = v / omega
                    px, py = px + radius * (sin(th_next) - s), py - radius * (cos(th_next) - c)
                th = (th_next + pi) % two_pi - pi
            y0, y1, y2 = z0 - px, z1 - py, (z2 - th + pi) % two_pi - pi
            # S = P + R; its inverse by cofactors, C / det (S is symmetric).
            s00, s11, s22 = p00 + r0, p11 + r1, p22 + r2
            c00, c01, c02 = s11 * s22 - p12 * p12, p02 * p12 - p01 * s22, p01 * p12 - p02 * s11
            c11, c12, c22 = s00 * s22 - p02 * p02, p01 * p02 - s00 * p12, s00 * s11 - p01 * p01
            inv_det = 1.0 / (s00 * c00 + p01 * c01 + p02 * c02)
            w0 = (c00 * y0 + c01 * y1 + c02 * y2) * inv_det  # w = S^-1 y
            w1 = (c01 * y0 + c11 * y1 + c12 * y2) * inv_det
            w2 = (c02 * y0 + c12 * y1 + c22 * y2) * inv_det
            if y0 * w0 + y1 * w1 + y2 * w2 > GATE_CHI2_3DOF:
                rejections[i] += 1
                streak[i] += 1
                new_x.append((px, py, th))
                new_cov.append((p00, p01, p02, p11, p12, p22))
                continue
            streak[i] = 0
            # K = P S^-1: x+ = x + K y = x + P w, and (H = I) P+ = (I - K) P = R - R S^-1 R.
            th += p02 * w0 + p12 * w1 + p22 * w2
            new_x.append(
                (
                    px + p00 * w0 + p01 * w1 + p02 * w2,
                    py + p01 * w0 + p11 * w1 + p12 * w2,
                    (th + pi) % two_pi - pi,
                )
            )
            new_cov.append(
                (
                    r0 - rr00 * c00 * inv_det,
                    -rr01 * c01 * inv_det,
                    -rr02 * c02 * inv_det,
                    r1 - rr11 * c11 * inv_det,
                    -rr12 * c12 * inv_det,
                    r2 - rr22 * c22 * inv_det,
                )
            )
        self._x, self._cov = new_x, new_cov

    def _fuse_arrays(self, z: np.ndarray, pieces: list[tuple[float, float, float]]) -> None:
        """`_fuse_floats` on arrays over all robots (the same formulas, line for line)."""
        qv_rate, qw_rate = self.params.speed_sigma_mps**2, self.params.turn_sigma_rps**2
        r0, r1, r2 = self._r
        sin, cos, pi, two_pi = np.sin, np.cos, np.pi, TWO_PI
        px, py, th = self._xa
        p00, p01, p02, p11, p12, p22 = self._ca
        for dt, vs, ws in pieces:
            v, omega = np.asarray(vs, dtype=float), np.asarray(ws, dtype=float)
            c, s = cos(th), sin(th)
            a, b = -v * dt * s, v * dt * c
            qv = dt * qv_rate
            p00, p01, p11 = (
                p00 + 2.0 * a * p02 + a * a * p22 + c * c * qv,
                p01 + a * p12 + b * p02 + a * b * p22 + c * s * qv,
                p11 + 2.0 * b * p12 + b * b * p22 + s * s * qv,
            )
            p02, p12, p22 = p02 + a * p22, p12 + b * p22, p22 + dt * qw_rate
            th_next = th + omega * dt
            straight = np.abs(omega) < 1e-9
            if straight.any():
                mid = th + 0.5 * omega * dt
                radius = v / np.where(straight, 1.0, omega)
                px = np.where(straight, px + v * dt * cos(mid), px + radius * (sin(th_next) - s))
                py = np.where(straight, py + v * dt * sin(mid), py - radius * (cos(th_next) - c))
            else:
                radius = v / omega
                px, py = px + radius * (sin(th_next) - s), py - radius * (cos(th_next) - c)
            th = (th_next + pi) % two_pi - pi
        z0, z1, z2 = z[:, 0], z[:, 1], z[:, 2]
        y0, y1, y2 = z0 - px, z1 - py, (z2 - th + pi) % two_pi - pi
        s00, s11, s22 = p00 + r0, p11 + r1, p22 + r2
        c00, c01, c02 = s11 * s22 - p12 * p12, p02 * p12 - p01 * s22, p01 * p12 - p02 * s11
        c11, c12, c22 = s00 * s22 - p02 * p02, p01 * p02 - s00 * p12, s00 * s11 - p01 * p01
        inv_det = 1.0 / (s00 * c00 + p01 * c01 + p02 * c02)
        w0 = (c00 * y0 + c01 * y1 + c02 * y2) * inv_det
        w1 = (c01 * y0 + c11 * y1 + c12 * y2) * inv_det
        w2 = (c02 * y0 + c12 * y1 + c22 * y2) * inv_det
        fused_th = th + (p02 * w0 + p12 * w1 + p22 * w2)
        fused_x = np.stack(
            [
                px + p00 * w0 + p01 * w1 + p02 * w2,
                py + p01 * w0 + p11 * w1 + p12 * w2,
                (fused_th + pi) % two_pi - pi,
            ]
        )
        rr = np.array([[r0 * r0], [r0 * r1], [r0 * r2], [r1 * r1], [r1 * r2], [r2 * r2]])
        fused_cov = (
            np.array([[r0], [0.0], [0.0], [r1], [0.0], [r2]])
            - rr * np.stack([c00, c01, c02, c11, c12, c22]) * inv_det
        )
        predicted_x = np.stack([px, py, th])
        predicted_cov = np.stack([p00, p01, p02, p11, p12, p22])
        reset = self._streak_a >= RESET_AFTER_REJECTIONS
        accept = ~reset & (y0 * w0 + y1 * w1 + y2 * w2 <= GATE_CHI2_3DOF)
        if reset.any():
            reset_cov = np.array([[r0], [0.0], [0.0], [r1], [0.0], [r2]])
            predicted_x = np.where(reset, z.T, predicted_x)
            predicted_cov = np.where(reset, reset_cov, predicted_cov)
        self._xa = np.where(accept, fused_x, predicted_x)
        self._ca = np.where(accept, fused_cov, predicted_cov)
        rejected = ~accept & ~reset
        self._rejections_a += rejected
        self._streak_a = np.where(rejected, self._streak_a + 1, 0)

    def command(self, t: float, v: list[float], omega: list[float]) -> None:  # type: ignore[override]
        super().command(t, v, omega)  # type: ignore[arg-type]

    def estimate(self, t: float) -> list[Pose]:
        if self.time_s is None:
            return []
        if t <= self.time_s and self._poses is not None:
            return self._poses
        means = self._xa.T.tolist() if self.vectorised else self._x
        if t <= self.time_s:
            self._poses = [Pose(a, b, c) for a, b, c in means]
            return self._poses
        pieces = self._pieces(self.time_s, t)
        out = []
        for i, (px, py, th) in enumerate(means):
            for dt, vs, ws in pieces:
                px, py, th = unicycle_step(px, py, th, vs[i], ws[i], dt)  # type: ignore[index]
            out.append(Pose(px, py, th))
        return out


class FloatCommandEkf:
    """`CommandEkf` for one robot on plain floats: a one-robot `BatchCommandEkf` (its float path) behind
    the single-robot interface."""

    def __init__(self, params: EstimatorParams | None = None) -> None:
        self._bank = BatchCommandEkf(1, params)
        self.params = self._bank.params
        self.accepted = 0

    @property
    def time_s(self) -> float | None:
        return self._bank.time_s

    @property
    def initialised(self) -> bool:
        return self._bank.time_s is not None

    @property
    def rejected(self) -> int:
        return self._bank._rejections[0]  # the float path's counter (no array for one robot)

    def command(self, t: float, v: float, omega: float) -> None:
        self._bank.command(t, [v], [omega])

    def update(self, z: Pose, t: float) -> bool:
        before = self.rejected
        self._bank.update([[z.x, z.y, z.theta]], t)
        if self.rejected != before:
            return False
        self.accepted += 1
        return True

    def estimate(self, t: float) -> Pose | None:
        poses = self._bank.estimate(t)
        return poses[0] if poses else None


def make_bank(
    kind: str, count: int, params: EstimatorParams | None = None
) -> EstimatorBank | BatchCommandEkf:
    """The estimators of `count` robots: vectorised for the EKF, one object per robot otherwise."""
    if kind == "ekf":
        return BatchCommandEkf(count, params)
    return EstimatorBank(kind, count, params)


PoseEstimator = FloatCommandEkf | CommandEkf | ConstantVelocityKf | RawPose
