"""The EKF's state and covariance and the two textbook steps the filter takes from a
library: the prediction and the (linear, gated) autopilot update.

Until 2026-12 this was filterpy's ``ExtendedKalmanFilter``. Importing filterpy imports
every one of its filters and ``filterpy.stats``, which imports ``scipy.stats``: 0.55 s
of the daemon's start-up (bench/startup.py), for two methods. :class:`Kalman` does
exactly their arithmetic (the same products in the same order, ``scipy.linalg.inv`` for
the innovation's inverse), so the numbers are filterpy's to the last bit; the fixes'
update was never filterpy's (measurement.batch_update).

``x`` (DIM,) and ``P`` (DIM x DIM) in the state's units (filters/state.py), set by the
filter when its track starts (before that, filterpy's zeros (DIM x 1) and identity);
``F``, ``Q``: the transition and process noise of the next :meth:`predict`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg

__all__ = ["Kalman"]


class Kalman:
    """x, P and filterpy's ``predict`` and ``update`` (see the module docstring)."""

    __slots__ = ("x", "P", "F", "Q", "_I")

    def __init__(self, dim_x: int):
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self._I = np.eye(dim_x)

    def predict(self) -> None:
        """x <- F x, P <- F P F^T + Q (filterpy's, without a control input: its
        ``dot(B, u)`` with B = u = 0 adds zero)."""
        self.x = np.dot(self.F, self.x) + 0.0
        self.P = np.dot(self.F, self.P).dot(self.F.T) + self.Q

    def update(self, z: np.ndarray, H: np.ndarray, hx: Callable[[np.ndarray], np.ndarray],
               R: np.ndarray, residual: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> None:
        """The EKF update with measurement ``z``, its Jacobian ``H`` at x, ``hx(x)`` the
        predicted measurement, noise ``R`` and ``residual(z, h)`` (angles wrapped); the
        covariance in Joseph form."""
        PHT = np.dot(self.P, H.T)
        S = np.dot(H, PHT) + R
        K = PHT.dot(scipy.linalg.inv(S))
        y = residual(z, hx(self.x))
        self.x = self.x + np.dot(K, y)
        I_KH = self._I - np.dot(K, H)
        self.P = np.dot(I_KH, self.P).dot(I_KH.T) + np.dot(K, R).dot(K.T)
