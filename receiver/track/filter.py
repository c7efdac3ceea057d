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
# (value, rate) blocks of the 6 x 6 state: F = I + dt U, Q = psd (dt^3/3 B00 + dt^2/2 B01 + dt B11)
_I6 = np.eye(6)
_U = np.kron([[0.0, 1.0], [0.0, 0.0]], _EYE3)
_B00, _B01, _B11 = (np.kron(b, _EYE3) for b in ([[1.0, 0.0], [0.0, 0.0]], [[0.0, 1.0], [1.0, 0.0]],
                                                [[0.0, 0.0], [0.0, 1.0]]))


def transition(dt: float, accel_psd: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Q) over dt seconds for the (value, rate) state of three axes (from constant blocks:
    once per filter and frame, where building them entry by entry cost twice as much)."""
    F = _I6 + dt * _U
    Q = (accel_psd * (dt ** 3 / 3)) * _B00 + (accel_psd * (dt ** 2 / 2)) * _B01 + (accel_psd * dt) * _B11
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
        self._inverse: tuple | None = None      # ((t, Rz), S^-1), likewise

    @property
    def started(self) -> bool:
        return self.x is not None

    def start(self, t: float, z: np.ndarray, Rz: np.ndarray) -> None:
        self.x = np.r_[z, np.zeros(3)]
        self.P = np.zeros((6, 6))
        self.P[:3, :3] = Rz
        self.P[3:, 3:] = self.rate_sigma ** 2 * np.eye(3)
        self.t = float(t)
        self._predicted = self._inverse = None
        self.steps.append(Step(self.t, self.x.copy(), self.P.copy(), self.x.copy(), self.P.copy(), np.eye(6), True))

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, P, F) predicted at t (s) without changing the filter (arrays not to be written to)."""
        if self._predicted is not None and self._predicted[0] == t:
            return self._predicted[1]
        F, Q = transition(t - self.t, self.accel_psd)
        predicted = F @ self.x, F @ self.P @ F.T + Q, F
        self._predicted = (t, predicted)
        return predicted

    def _innovation_inverse(self, t: float, Rz: np.ndarray) -> np.ndarray:
        """S^-1 of a measurement at t with covariance Rz, S = P_pred[:3, :3] + Rz (kept: a frame
        is gated, then fused, with the same S)."""
        key = (t, np.asarray(Rz, float).tobytes())
        if self._inverse is None or self._inverse[0] != key:
            _, P, _ = self.predict(t)
            self._inverse = (key, np.linalg.inv(P[:3, :3] + Rz))
        return self._inverse[1]

    def innovation(self, t: float, z: np.ndarray, Rz: np.ndarray) -> tuple[np.ndarray, float]:
        """(z - predicted value, squared Mahalanobis distance) of a measurement at t."""
        x, _, _ = self.predict(t)
        y = z - x[:3]
        return y, float(y @ self._innovation_inverse(t, Rz) @ y)

    def step(self, t: float, z: np.ndarray | None = None, Rz: np.ndarray | None = None) -> None:
        """Advance to t; fuse the measurement z (covariance Rz) if given."""
        x_pred, P_pred, F = self.predict(t)
        x, P = x_pred, P_pred
        if z is not None:
            gain = (self._innovation_inverse(t, Rz) @ P_pred[:3, :]).T        # P H^T S^-1, H = [I 0]
            x = x_pred + gain @ (z - x_pred[:3])
            P = P_pred - gain @ P_pred[:3, :]
            P = 0.5 * (P + P.T)
        self.x, self.P, self.t = x, P, float(t)
        self._predicted = self._inverse = None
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
