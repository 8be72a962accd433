"""Pose estimation per robot (ALGORITHMS.md section 7).

* `CommandEkf` (default): state [x, y, theta], predicted with S-4 and the command the robot broadcast,
  updated by camera poses with a wrapped innovation and Mahalanobis gating.  Its bandwidth follows the
  robot's model, not the noise, which is why it lowers the formation error (section 11).
* `ConstantVelocityKf`: the model-free alternative, [x, y, x_dot, y_dot] and [theta, theta_dot].
* `RawPose`: no filtering, the last measurement as it came.

Every estimator keeps its posterior at the time of the last accepted measurement and predicts to any
later "now" on request, so a pose that arrives late (camera latency) is still used at its capture time.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter

from shared.geometry import Pose, unicycle_step, wrap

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

    @property
    def initialised(self) -> bool:
        return self.time_s is not None

    def command(self, t: float, v: float, omega: float) -> None:
        """The command the robot broadcast at time t; it holds until the next one."""
        self._commands.append((t, v, omega))

    def _pieces(self, t0: float, t1: float) -> list[tuple[float, float, float]]:
        """(duration, v, omega) of the commands in force over [t0, t1]."""
        pieces: list[tuple[float, float, float]] = []
        v = omega = 0.0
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


PoseEstimator = CommandEkf | ConstantVelocityKf | RawPose


def make_estimator(kind: str, params: EstimatorParams | None = None) -> PoseEstimator:
    """`kind` is one of ESTIMATORS."""
    if kind == "ekf":
        return CommandEkf(params)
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

    def update(self, z: np.ndarray, t: float) -> None:
        for f, row in zip(self.filters, z.tolist(), strict=True):
            f.update(Pose(row[0], row[1], row[2]), t)

    def command(self, t: float, v: list[float], omega: list[float]) -> None:
        for f, cv, cw in zip(self.filters, v, omega, strict=True):
            f.command(t, cv, cw)

    def estimate(self, t: float) -> list[Pose]:
        return [f.estimate(t) for f in self.filters]  # type: ignore[misc]

    @property
    def rejected(self) -> list[int]:
        return [f.rejected for f in self.filters]


class BatchCommandEkf(_Base):
    """`CommandEkf` for N robots at once: the same equations (S-4 prediction, Joseph-form update,
    wrapped innovation, chi^2 gating, reset after repeated rejections) vectorised over robots with numpy.
    The tests hold it equal to N filterpy filters; the simulator uses it because it costs one set of
    array operations per tick instead of N."""

    def __init__(self, count: int, params: EstimatorParams | None = None) -> None:
        super().__init__(params or EstimatorParams())
        p = self.params
        self.count = count
        self.x = np.zeros((count, 3))
        self.P = np.zeros((count, 3, 3))
        self.R = np.diag([p.position_sigma_m**2, p.position_sigma_m**2, p.heading_sigma_rad**2])
        self.rejections = np.zeros(count, dtype=int)  # per robot (the base's `rejected` stays unused)
        self._streak = np.zeros(count, dtype=int)

    def _propagate(self, x: np.ndarray, P: np.ndarray | None, t0: float, t1: float) -> np.ndarray:
        px, py, th = x[:, 0].copy(), x[:, 1].copy(), x[:, 2].copy()
        for dt, v, omega in self._pieces(t0, t1):
            v, omega = np.asarray(v, dtype=float), np.asarray(omega, dtype=float)
            if P is not None:
                c, s = np.cos(th), np.sin(th)
                jac = np.zeros((self.count, 3, 3))
                jac[:, 0, 0] = jac[:, 1, 1] = jac[:, 2, 2] = 1.0
                jac[:, 0, 2] = -v * dt * s
                jac[:, 1, 2] = v * dt * c
                qv, qw = dt * self.params.speed_sigma_mps**2, dt * self.params.turn_sigma_rps**2
                process = np.zeros((self.count, 3, 3))
                process[:, 0, 0], process[:, 0, 1], process[:, 1, 1] = c * c * qv, c * s * qv, s * s * qv
                process[:, 1, 0] = process[:, 0, 1]
                process[:, 2, 2] = qw
                P[:] = jac @ P @ jac.transpose(0, 2, 1) + process
            turning = np.abs(omega) >= 1e-9
            safe = np.where(turning, omega, 1.0)
            th_next = th + omega * dt
            radius = v / safe
            straight_mid = th + 0.5 * omega * dt
            px = np.where(
                turning, px + radius * (np.sin(th_next) - np.sin(th)), px + v * dt * np.cos(straight_mid)
            )
            py = np.where(
                turning, py - radius * (np.cos(th_next) - np.cos(th)), py + v * dt * np.sin(straight_mid)
            )
            th = (th_next + np.pi) % (2.0 * np.pi) - np.pi
        return np.stack([px, py, th], axis=1)

    def update(self, z: np.ndarray, t: float) -> None:
        """Fuse one camera pose per robot (rows in robot order), all captured at time t."""
        if self.time_s is None:
            self.x = z.astype(float).copy()
            self.P = np.broadcast_to(self.R, (self.count, 3, 3)).copy()
            self.time_s = t
            return
        if t < self.time_s:
            self.rejections += 1
            return
        self.x = self._propagate(self.x, self.P, self.time_s, t)
        self.time_s = t
        y = z - self.x
        y[:, 2] = (y[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
        S = self.P + self.R
        distance_sq = np.einsum("ni,ni->n", y, np.linalg.solve(S, y[:, :, None])[:, :, 0])
        reset = self._streak >= RESET_AFTER_REJECTIONS
        accept = ~reset & (distance_sq <= GATE_CHI2_3DOF)
        K = self.P @ np.linalg.inv(S)
        I_KH = np.eye(3) - K
        P_new = I_KH @ self.P @ I_KH.transpose(0, 2, 1) + K @ self.R @ K.transpose(0, 2, 1)
        x_new = self.x + (K @ y[:, :, None])[:, :, 0]
        x_new[:, 2] = (x_new[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
        self.x = np.where(accept[:, None], x_new, np.where(reset[:, None], z, self.x))
        self.P = np.where(accept[:, None, None], P_new, np.where(reset[:, None, None], self.R, self.P))
        self.rejections += ~accept & ~reset
        self._streak = np.where(accept | reset, 0, self._streak + 1)

    def command(self, t: float, v: list[float], omega: list[float]) -> None:  # type: ignore[override]
        self._commands.append((t, v, omega))  # type: ignore[arg-type]

    def estimate(self, t: float) -> list[Pose]:
        if self.time_s is None:
            return []
        x = self._propagate(self.x, None, self.time_s, t) if t > self.time_s else self.x
        return [Pose(a, b, c) for a, b, c in x.tolist()]


def make_bank(
    kind: str, count: int, params: EstimatorParams | None = None
) -> EstimatorBank | BatchCommandEkf:
    """The estimators of `count` robots: vectorised for the EKF, one object per robot otherwise."""
    if kind == "ekf":
        return BatchCommandEkf(count, params)
    return EstimatorBank(kind, count, params)
