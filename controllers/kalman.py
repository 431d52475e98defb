"""A Kalman filter for the LSU model: the Gaussian alternative to the uniform set filter.

The bounded noises of eq. (7–8) are replaced by Gaussians of the same variances
(``U(-b, b)`` has variance ``b^2 / 3``), as a designer who models noise as Gaussian would do.
The leaderboard compares it with the paper's set filter inside the same MPC.
"""

from __future__ import annotations

import numpy as np

from pkm_env.lsu import OUTPUT_MATRIX

__all__ = ["KalmanFilter"]


class KalmanFilter:
    """Linear Kalman filter ``x_t = A x_{t-1} + B u_{t-1} + v``, ``y = C x + n``.

    Parameters
    ----------
    rho : (nx,) process-noise bound; covariance ``Q = diag(rho^2 / 3)``.
    r : (ny,) measurement-noise bound; covariance ``R = diag(r^2 / 3)``.
    mean : (nx,) prior mean.  cov : (nx, nx) prior covariance.
    C : (ny, nx) output matrix, default ``[I 0]``.

    ``lower``/``upper`` are ``mean ± sqrt(3 diag(P))``: the box of the uniform density with
    the same marginal variances, so diagnostics read like the set filter's.
    """

    def __init__(self, rho, r, mean, cov, C=None) -> None:
        self.C = OUTPUT_MATRIX if C is None else np.asarray(C, dtype=float)
        rho, r = np.asarray(rho, dtype=float), np.asarray(r, dtype=float)
        nx, ny = self.C.shape[1], self.C.shape[0]
        if rho.shape != (nx,) or r.shape != (ny,) or np.any(rho < 0) or np.any(r < 0):
            raise ValueError("rho must be (nx,) and r (ny,), both non-negative")
        self.Q = np.diag(rho**2 / 3.0)
        self.R = np.diag(r**2 / 3.0)
        self.mean = np.array(mean, dtype=float)
        self.cov = np.array(cov, dtype=float)
        if self.mean.shape != (nx,) or self.cov.shape != (nx, nx):
            raise ValueError(f"mean must be ({nx},) and cov ({nx}, {nx})")

    @classmethod
    def from_box(cls, rho, r, lower, upper, C=None) -> KalmanFilter:
        """Prior with the mean and the variances of the uniform density on ``[lower, upper]``."""
        lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        return cls(rho, r, 0.5 * (lower + upper), np.diag((upper - lower) ** 2 / 12.0), C)

    @property
    def center(self) -> np.ndarray:
        return self.mean.copy()

    @property
    def lower(self) -> np.ndarray:
        return self.mean - np.sqrt(3.0 * np.diag(self.cov))

    @property
    def upper(self) -> np.ndarray:
        return self.mean + np.sqrt(3.0 * np.diag(self.cov))

    def time_update(self, A, B, u) -> None:
        A, B, u = (np.asarray(v, dtype=float) for v in (A, B, u))
        self.mean = A @ self.mean + B @ u
        self.cov = A @ self.cov @ A.T + self.Q

    def data_update(self, y) -> None:
        y = np.asarray(y, dtype=float)
        C = self.C
        innovation_cov = C @ self.cov @ C.T + self.R
        gain = np.linalg.solve(innovation_cov, C @ self.cov).T
        self.mean = self.mean + gain @ (y - C @ self.mean)
        # Joseph form keeps the covariance symmetric positive semi-definite.
        ikc = np.eye(len(self.mean)) - gain @ C
        self.cov = ikc @ self.cov @ ikc.T + gain @ self.R @ gain.T
