"""A constant-velocity Kalman filter for one 3-vector and its Rauch-Tung-Striebel smoother.

The state is (value (3), rate (3)); between frames the rate takes white-noise acceleration of
spectral density ``accel_psd`` per axis ((unit/s^2)^2 / Hz).  The tracker runs one for the
position (world frame, m) and one for the Euler angles (pitch, roll, azimuth, rad; the azimuth
measurement is unwrapped against the prediction).  Measurements are the full value with its
covariance.  Every step is kept so that :func:`smooth` can run backwards over the stream.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Step:
    """One frame of the filter: prediction (x_pred, P_pred) and estimate (x, P) at time t (s)."""
    t: float
    x_pred: np.ndarray
    P_pred: np.ndarray
    x: np.ndarray
    P: np.ndarray
    F: np.ndarray
    measured: bool


_EYE3 = np.eye(3)


def transition(dt: float, accel_psd: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) over dt seconds for the (value, rate) state of three axes."""
    F = np.eye(6)
    F[:3, 3:] = dt * _EYE3
    Q = np.empty((6, 6))
    for i, j, v in ((0, 0, dt ** 3 / 3), (0, 1, dt ** 2 / 2), (1, 0, dt ** 2 / 2), (1, 1, dt)):
        Q[3 * i:3 * i + 3, 3 * j:3 * j + 3] = (accel_psd * v) * _EYE3
    return F, Q


class ConstantVelocity:
    """See the module docstring.  ``rate_sigma``: 1-sigma of the rate when the track starts."""

    def __init__(self, accel_psd: float, rate_sigma: float):
        self.accel_psd, self.rate_sigma = float(accel_psd), float(rate_sigma)
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t: float | None = None
        self.steps: list[Step] = []
        self._predicted: tuple | None = None    # (t, predict(t)): a frame is gated, then fused

    @property
    def started(self) -> bool:
        return self.x is not None

    def start(self, t: float, z: np.ndarray, Rz: np.ndarray) -> None:
        self.x = np.r_[z, np.zeros(3)]
        self.P = np.zeros((6, 6))
        self.P[:3, :3] = Rz
        self.P[3:, 3:] = self.rate_sigma ** 2 * np.eye(3)
        self.t = float(t)
        self._predicted = None
        self.steps.append(Step(self.t, self.x.copy(), self.P.copy(), self.x.copy(), self.P.copy(), np.eye(6), True))

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, P, F) predicted at t (s) without changing the filter (arrays not to be written to)."""
        if self._predicted is not None and self._predicted[0] == t:
            return self._predicted[1]
        F, Q = transition(t - self.t, self.accel_psd)
        predicted = F @ self.x, F @ self.P @ F.T + Q, F
        self._predicted = (t, predicted)
        return predicted

    def innovation(self, t: float, z: np.ndarray, Rz: np.ndarray) -> tuple[np.ndarray, float]:
        """(z - predicted value, squared Mahalanobis distance) of a measurement at t."""
        x, P, _ = self.predict(t)
        y = z - x[:3]
        S = P[:3, :3] + Rz
        return y, float(y @ np.linalg.solve(S, y))

    def step(self, t: float, z: np.ndarray | None = None, Rz: np.ndarray | None = None) -> None:
        """Advance to t; fuse the measurement z (covariance Rz) if given."""
        x_pred, P_pred, F = self.predict(t)
        x, P = x_pred, P_pred
        if z is not None:
            S = P_pred[:3, :3] + Rz
            gain = np.linalg.solve(S, P_pred[:3, :]).T             # P H^T S^-1, H = [I 0]
            x = x_pred + gain @ (z - x_pred[:3])
            P = P_pred - gain @ P_pred[:3, :]
            P = 0.5 * (P + P.T)
        self.x, self.P, self.t = x, P, float(t)
        self._predicted = None
        self.steps.append(Step(self.t, x_pred, P_pred, x.copy(), P.copy(), F, z is not None))


def smooth(steps: list[Step]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rauch-Tung-Striebel: (x, P) per step given every measurement of the run, same order."""
    if not steps:
        return []
    out = [(steps[-1].x, steps[-1].P)]
    for k in range(len(steps) - 2, -1, -1):
        s, nxt = steps[k], steps[k + 1]
        gain = np.linalg.solve(nxt.P_pred.T, (s.P @ nxt.F.T).T).T   # P F^T P_pred^-1
        xs, Ps = out[-1]
        out.append((s.x + gain @ (xs - nxt.x_pred), s.P + gain @ (Ps - nxt.P_pred) @ gain.T))
    return out[::-1]
