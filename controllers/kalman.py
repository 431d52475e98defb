"""A Kalman filter for the LSU model: the Gaussian alternative to the uniform set filter.

The bounded noises of eq. (7–8) are replaced by Gaussians of the same variances
(``U(-b, b)`` has variance ``b^2 / 3``), as a designer who models noise as Gaussian would do.
The leaderboard compares it with the paper's set filter inside the same MPC.
"""

from __future__ import annotations

import numpy as np

from pkm_env.lsu import OUTPUT_MATRIX
from pkm_env.validation import box, finite_array

__all__ = ["KalmanFilter", "TUNED_PROCESS_SCALE", "process_scale_pair"]

#: Inflation ``(pose block, velocity block)`` of ``Q = diag(rho^2 / 3)`` used by
#: ``MPCPolicy(filter="kalman-tuned")``: the best of the log-grid search of
#: ``experiments/kalman_tuning.py`` on the ``paper`` track, training seeds 100-104
#: (``docs/tuning.md`` has the table).
TUNED_PROCESS_SCALE = (10.0, 1000.0)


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
        C = OUTPUT_MATRIX if C is None else finite_array(C, "C", (None, None))
        ny, nx = C.shape
        rho = finite_array(rho, "rho", (nx,), non_negative=True)
        r = finite_array(r, "r", (ny,), non_negative=True)
        self.C = C
        self.Q = np.diag(rho**2 / 3.0)
        self.R = np.diag(r**2 / 3.0)
        if not np.all(np.diag(self.R) > 0):
            raise ValueError(f"r must be positive (a zero measurement noise has no Kalman "
                             f"gain), got {r}")
        self.mean = finite_array(mean, "mean", (nx,)).copy()
        self.cov = finite_array(cov, "cov", (nx, nx)).copy()
        if not np.allclose(self.cov, self.cov.T) or np.any(np.linalg.eigvalsh(
                0.5 * (self.cov + self.cov.T)) < -1e-12 * max(1.0, np.abs(self.cov).max())):
            raise ValueError("cov must be symmetric positive semi-definite")
        self.process_scale = (1.0, 1.0)

    @classmethod
    def from_box(cls, rho, r, lower, upper, C=None, *, process_scale=(1.0, 1.0)) -> KalmanFilter:
        """Prior with the mean and the variances of the uniform density on ``[lower, upper]``.

        ``process_scale = (s_pose, s_vel)`` multiplies the process covariance
        ``Q = diag(rho^2 / 3)``: its first ``nx // 2`` (pose) diagonal entries by ``s_pose``,
        the others (velocity) by ``s_vel``.  ``(1, 1)`` is the textbook filter that believes
        the model to ``rho``; larger values tell it the model is worse (tuning, see
        ``experiments/kalman_tuning.py``).
        """
        lower, upper = box(lower, upper)
        scale = process_scale_pair(process_scale)
        kf = cls(rho, r, 0.5 * (lower + upper), np.diag((upper - lower) ** 2 / 12.0), C)
        nx = kf.Q.shape[0]
        kf.Q = kf.Q * np.diag(np.where(np.arange(nx) < nx // 2, scale[0], scale[1]))
        kf.process_scale = scale
        return kf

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
        """Predict through ``x_t = A x_{t-1} + B u_{t-1}``: ``A (nx, nx)``, ``B (nx, nu)``,
        ``u (nu,)``."""
        nx = self.mean.shape[0]
        A = finite_array(A, "A", (nx, nx))
        B = finite_array(B, "B", (nx, None))
        u = finite_array(u, "u", (B.shape[1],))
        self.mean = A @ self.mean + B @ u
        self.cov = A @ self.cov @ A.T + self.Q

    def data_update(self, y) -> None:
        """Condition on the measurement ``y (ny,)``."""
        y = finite_array(y, "y", (self.C.shape[0],))
        C = self.C
        innovation_cov = C @ self.cov @ C.T + self.R
        gain = np.linalg.solve(innovation_cov, C @ self.cov).T
        self.mean = self.mean + gain @ (y - C @ self.mean)
        # Joseph form keeps the covariance symmetric positive semi-definite.
        ikc = np.eye(len(self.mean)) - gain @ C
        self.cov = ikc @ self.cov @ ikc.T + gain @ self.R @ gain.T


def process_scale_pair(value) -> tuple[float, float]:
    """``(s_pose, s_vel)`` as two floats; a scalar means both.  ``ValueError`` unless finite
    and positive."""
    try:
        arr = np.asarray(value, dtype=float) if not isinstance(value, str) else np.array([])
    except (TypeError, ValueError):
        arr = np.array([])
    if arr.ndim == 0:
        arr = np.array([arr, arr])
    if arr.shape != (2,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(
            f"process_scale must be a positive number or a pair (pose, velocity) of positive "
            f"numbers, got {value!r}"
        )
    return float(arr[0]), float(arr[1])
