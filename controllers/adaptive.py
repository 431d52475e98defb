"""Offset-free set estimation by a bounded mass scale (issue 27, item 2).

The set filter's error under model error is the model's (``docs/model.md``, section 16): fed
the machine's true masses it scores the nominal machine's level.  :class:`MassScaleEstimator`
estimates the one parameter a uniform mass error changes — the scale ``s`` of every mass and
inertia, ``M = s M0``, ``c = s c0`` (friction ``D`` is the drives', unchanged) — from the
measured poses and the applied torques, and hands the policy the nominal model with its
masses scaled by ``ŝ`` (``prediction_model``): the MPC predicts with it and the set filter's
time update propagates with it, the offset-free MPC's disturbance model (Pannocchia &
Rawlings 2003; Maeder, Borrelli & Morari 2009) in parametric form.

With ``θ = 1/s`` the machine's acceleration is linear in ``θ``:

    ÿ = θ a_F + a_c,   a_F = M0⁻¹ J_θᵀ (u − b J_θ ẏ),   a_c = −M0⁻¹ c0(y, ẏ)

(``a_F`` the acceleration the net drive torque gives the nominal machine, ``a_c`` the
velocity-product term, independent of ``s``), both evaluated at the filter's point and the
applied torque of each step.  Over a block of measured poses the pose is, per axis, an initial
pose and velocity plus ``θ`` times the double integral ``G`` of ``a_F`` plus that ``H`` of
``a_c``; the least-squares ``θ`` with the initial pose and velocity eliminated, its standard
error from the noise bound (uniform: ``r/√3``) or the residuals if larger, accumulated over
successive blocks (the mass is constant: memory only grows, so the estimate does not fall
back to 1 when the machine rests), is applied through a soft significance gate and clipped
into :data:`SCALE_BOUNDS`.  The same fit over the last ``window`` poses (with the applied
``θ``) measures the velocity: the filter's velocity interval is intersected with the fit's
``± recentre`` standard errors (replaced by it where they do not meet), since the set
filter's velocity interval never learns from the measured poses (``docs/model.md``,
section 4) and keeps the error the wrong model gave it before ``ŝ`` was known.  The
regressors are re-taken, to first order, along the fitted velocity trajectory rather than
the filter's (friction and velocity products depend on the velocity).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from controllers.estimators import SetEstimator, check_estimator
from pkm_env.nominal import NominalModel
from pkm_env.robot import UnassemblableError
from pkm_env.validation import finite_array

__all__ = ["MassScaleEstimator", "SCALE_BOUNDS", "WINDOW", "GATE", "RECENTRE"]

#: Bounds of the mass scale ``s`` [-] (docs/model.md, section 16): a factor two either way.
#: The heaviest machine of the robustness grid (mass ×1.5) and a 1 kg payload on the platform
#: (platform-space mass ×1.53 at home) lie inside with margin; a machine outside would not be
#: the one the nominal model describes (a link of twice its drawing's mass).
SCALE_BOUNDS = (0.5, 2.0)
#: Poses per block of the scale fit and of the velocity fit [periods]: 1.5 s, long enough
#: for the reference's acceleration to separate ``θ G`` from a straight line (chosen among
#: 70, 100, 150 on seeds 50000+ of the mass track, never the board's).
WINDOW = 150
#: The soft significance gate's threshold ``z0`` [standard errors]: the applied ``θ`` is
#: ``1 + (θ̂ − 1) max(0, 1 − (z0/z)²)`` with ``z = |θ̂ − 1| / σ_θ`` (positive-part
#: James-Stein shrinkage towards the nominal model).
GATE = 3.0
#: Half-width of the window fit's velocity interval [its standard errors, ~0.2 mm/s each]:
#: wide, because the fit inherits a bias from an early wrong ``ŝ`` (3, 5, 8 and 15 scored
#: alike on seeds 50000+; after step 200 of seed 0 the box held the true state in 61 %,
#: 95 % and 100 % of the steps for 3, 8 and 15 at a 100-pose window).
RECENTRE = 15.0
#: Fewest poses a fit uses: pose, velocity and θ per axis need three.
_MIN_POSES = 3
#: Velocity step of the forward difference of the drift [m/s, rad/s].
_VELOCITY_STEP = 1e-4
_PROBES = np.vstack([np.zeros(3), _VELOCITY_STEP * np.eye(3)])
_POSE = 3


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer, got {value!r:.80}")
    if value < 1:
        raise ValueError(f"{name} must be at least 1, got {value}")
    return int(value)


def _threshold(value, name: str) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.number):
        raise ValueError(f"{name} must be a number, got {value!r:.80}")
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be finite and non-negative, got {value!r}")
    return float(value)


def _bounds(value) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"bounds must be two numbers (s_min, s_max), got {value!r:.80}") from None
    if not (np.isfinite(lo) and np.isfinite(hi)) or not 0 < lo <= 1 <= hi:
        raise ValueError(f"bounds must be finite with 0 < s_min <= 1 <= s_max, got {value!r}")
    return lo, hi


class MassScaleEstimator:
    """An :class:`~controllers.estimators.Estimator`: a box set filter on the nominal model
    with its masses scaled by the estimated scale ``ŝ`` (module docstring).

    Parameters
    ----------
    model : the nominal model (the policy's).
    inner : the box filter prototype, a :class:`~controllers.estimators.SetEstimator`
        (default: ``SetEstimator(model)``); its point and box are this estimator's.
    window : poses per block of the scale fit and of the velocity fit (≥ 1; a fit needs 3).
    bounds : ``(s_min, s_max)`` of the applied scale, ``0 < s_min <= 1 <= s_max``.
    gate : the significance threshold ``z0`` (0: the raw least-squares estimate).
    recentre : half-width of the window fit's velocity interval in standard errors (a large
        value: the filter's own velocity interval).

    A started estimator has ``scale`` (the applied ``ŝ``), ``estimate`` (the least-squares
    ``1/θ̂``, unclipped, ungated; 1 before a fit), ``scale_std`` (the standard error of ``θ̂``,
    ``inf`` before a fit), ``recentred`` (steps whose velocity interval missed the fit's) and
    ``prediction_model`` (the nominal model with its masses times ``scale``).
    """

    name = "adaptive"

    def __init__(self, model: NominalModel, inner=None, *, window: int = WINDOW,
                 bounds=SCALE_BOUNDS, gate: float = GATE,
                 recentre: float = RECENTRE) -> None:
        if not isinstance(model, NominalModel):
            raise ValueError(f"model must be a NominalModel, got {type(model).__name__}")
        inner = SetEstimator(model) if inner is None else inner
        check_estimator(inner, "inner")
        if not isinstance(inner, SetEstimator):
            raise ValueError(f"inner must be a SetEstimator (the box filter whose velocity "
                             f"interval is re-centred), got {type(inner).__name__}")
        self.model, self.inner = model, inner
        self.window = _positive_int(window, "window")
        self.bounds = _bounds(bounds)
        self.gate = _threshold(gate, "gate")
        self.recentre = _threshold(recentre, "recentre")
        self.name_suffix = getattr(inner, "name_suffix", "")
        self._sigma = np.asarray(model.r, dtype=float) / np.sqrt(3.0)  # uniform noise's std
        self._friction = float(model.robot_params.drive_friction)
        self._est = None

    # ----------------------------------------------------------------- the protocol
    def start(self, y) -> MassScaleEstimator:
        """A started copy: the inner filter started from ``y`` (3,), ``ŝ = 1``."""
        y = finite_array(y, "y", (_POSE,))
        started = copy.copy(self)
        started._est = self.inner.start(y)
        n = self.window + 1
        started._y = np.empty((n, _POSE))
        started._y[0] = y
        # Per step between two poses: a_F, a_c, the filter's velocity they were taken at,
        # and their Jacobians in the velocity (3, 3 each), stacked (n - 1, 3, 9).
        started._terms = np.empty((n - 1, _POSE, 9))
        started._count = 1  # poses in the buffer
        started._block = 0  # buffer index of the current block's first pose
        started._info = np.zeros(2)  # (Σ num, Σ den) of the finished blocks
        started.scale, started.estimate, started.scale_std = 1.0, 1.0, np.inf
        started.recentred = 0
        started._models = {1.0: self.model}
        return started

    def _started(self):
        if self._est is None:
            raise RuntimeError("the adaptive estimator has not been started: call start(y) "
                               "and use the estimator it returns")
        return self._est

    def update(self, A, B, u, y) -> None:
        """The inner filter's update with the policy's (adapted) ``A``, ``B``, then the
        scale fit with the acceleration of ``u`` at the point before the update."""
        est = self._started()
        u = finite_array(u, "u", (4,))
        y = finite_array(y, "y", (_POSE,))
        x = np.array(est.point, dtype=float)
        est.update(A, B, u, y)  # refuses a bad A, B before anything here changed
        self._push(y, self._accelerations(x, u))
        self._fit()

    point = property(lambda self: self._started().point)
    lower = property(lambda self: self._started().lower)
    upper = property(lambda self: self._started().upper)
    inconsistencies = property(lambda self: getattr(self._est, "inconsistencies", 0))
    rejections = property(lambda self: getattr(self._est, "rejections", 0))

    def contains(self, x) -> bool:
        return self._started().contains(x)

    def kernel_box(self, selection: str):
        kernel_box = getattr(self._started(), "kernel_box", None)
        return None if kernel_box is None else kernel_box(selection)

    @property
    def prediction_model(self) -> NominalModel:
        """The nominal model with every mass and inertia times ``scale``."""
        self._started()
        model = self._models.get(self.scale)
        if model is None:
            params = self.model.robot_params.scaled_masses(self.scale)
            model = dataclasses.replace(self.model, robot_params=params)
            self._models = {1.0: self.model, self.scale: model}  # the last one only
        return model

    # ----------------------------------------------------------------- the fit
    def _accelerations(self, x, u) -> np.ndarray:
        """``[a_F, a_c, v, ∂a_F/∂v, ∂a_c/∂v]`` (3, 9) of the nominal machine at the state
        ``x`` (velocity ``v``) under ``u``; zeros where the pose cannot be assembled (an
        estimate far off: no information).  ``a_F = g (u − b J_θ v)``,
        ``a_c = f(v) + M0⁻¹ D v``; ``∂a_F/∂v = −b g J_θ``, ``∂a_c/∂v`` by a forward
        difference of ``f`` (a quadratic form plus friction: exact to ``_VELOCITY_STEP``)."""
        robot = self.model.robot()
        pose, v = x[:_POSE], x[_POSE:]
        out = np.zeros((_POSE, 9))
        try:
            drift, g = robot.drift_and_input(pose, v + _PROBES)
            jac = robot.actuator_jacobian(pose)
        except UnassemblableError:
            return out
        K = self._friction * (g @ jac)  # M0^-1 D
        out[:, 0] = g @ u - K @ v
        out[:, 1] = drift[0] + K @ v
        out[:, 2] = v
        out[:, 3:6] = -K
        out[:, 6:9] = (drift[1:] - drift[0]).T / _VELOCITY_STEP + K
        return out

    def _push(self, y, terms) -> None:
        n = self.window + 1
        if self._count == n:  # slide by one
            self._y[:-1], self._terms[:-1] = self._y[1:], self._terms[1:]
            self._count -= 1
            self._block -= 1
        k = self._count
        self._y[k], self._terms[k - 1] = y, terms
        self._count += 1

    def _corrected(self, theta: float):
        """``(a_F, a_c)`` (n - 1, 3) of the buffer re-taken (to first order) along the
        velocity trajectory the window's fit with ``θ`` gives instead of the filter's: the
        regressors do not inherit the filter's velocity error."""
        t = self._terms[: self._count - 1]
        aF, ac, v = t[:, :, 0], t[:, :, 1], t[:, :, 2]
        y, G, H, _ = self._regressors(0, aF, ac)
        fitted = self._line_velocity(y - theta * G - H)
        a = theta * aF + ac
        trajectory = fitted + self.model.Ts * np.vstack([np.zeros((1, _POSE)),
                                                         np.cumsum(a[:-1], axis=0)])
        delta = trajectory - v
        return (aF + np.einsum("kij,kj->ki", t[:, :, 3:6], delta),
                ac + np.einsum("kij,kj->ki", t[:, :, 6:9], delta))

    def _line_velocity(self, z) -> np.ndarray:
        """The slope (3,) [per s] of the least-squares line through ``z`` (n, 3)."""
        kc = np.arange(len(z), dtype=float)
        kc -= kc.mean()
        return (kc @ z) / (kc @ kc) / self.model.Ts

    def _regressors(self, first: int, aF, ac):
        """Poses from buffer index ``first`` on, the double integrals ``G``, ``H`` (n, 3) of
        ``aF``, ``ac`` (n - 1 from ``first``) from the first of them, and the orthonormal
        basis (n, 2) of the initial pose and velocity."""
        Ts = self.model.Ts
        y = self._y[first:self._count]
        n = len(y)
        k = np.arange(n, dtype=float)[:, None]
        out = []
        for a in (aF[first:], ac[first:]):
            s1 = np.zeros((n, _POSE))
            s2 = np.zeros((n, _POSE))
            np.cumsum(a, axis=0, out=s1[1:])
            np.cumsum(k[:-1] * a, axis=0, out=s2[1:])
            out.append(Ts * Ts * ((k - 0.5) * s1 - s2))  # Σ_{j<k} (k - j - 1/2) Ts² a_j
        Q, _ = np.linalg.qr(np.hstack([np.ones((n, 1)), k]))
        return y, out[0], out[1], Q

    def _block_terms(self, first: int, aF, ac):
        """``(num, den)`` of the scale fit on the poses from ``first`` on (per-axis weights
        ``1/σ²``, σ the noise's or the residuals' standard deviation if larger)."""
        y, G, H, Q = self._regressors(first, aF, ac)
        Pg = G - Q @ (Q.T @ G)
        Pz = (y - H) - Q @ (Q.T @ (y - H))
        gg = np.einsum("ij,ij->j", Pg, Pg)
        gz = np.einsum("ij,ij->j", Pg, Pz)
        theta = gz.sum() / gg.sum() if gg.sum() > 0 else 1.0
        dof = max(len(y) - 2, 1)
        residual = np.einsum("ij,ij->j", Pz - theta * Pg, Pz - theta * Pg) / dof
        w = 1.0 / np.maximum(self._sigma**2, residual)
        return float(w @ gz), float(w @ gg)

    def _fit(self) -> None:
        if self._count < _MIN_POSES:
            return
        aF, ac = self._corrected(1.0 / self.scale)
        if self._count - self._block >= _MIN_POSES:
            num, den = self._block_terms(self._block, aF, ac)
            if self._count - self._block == self.window + 1:  # the block is complete
                self._info += (num, den)
                self._block = self._count - 1  # the next block starts at this pose
                num = den = 0.0
            num, den = num + self._info[0], den + self._info[1]
            if den > 0:
                self._apply(num / den, 1.0 / np.sqrt(den))
        if self._count == self.window + 1:
            self._recentre(aF, ac)

    def _apply(self, theta: float, std: float) -> None:
        """The gated, clipped scale from ``θ̂`` and its standard error."""
        self.estimate = 1.0 / theta if theta > 0 else np.inf
        self.scale_std = std
        z = abs(theta - 1.0) / std
        shrink = max(0.0, 1.0 - (self.gate / z) ** 2) if z > 0 else 0.0
        applied = 1.0 + (theta - 1.0) * shrink
        lo, hi = self.bounds
        self.scale = hi if applied <= 1.0 / hi else float(min(max(1.0 / applied, lo), hi))

    def window_velocity(self, aF=None, ac=None) -> tuple[np.ndarray, np.ndarray]:
        """``(velocity, std)`` (3,) at the last pose from the fit of the buffer's poses with
        the applied ``θ`` (accelerations ``aF``, ``ac``; None: re-taken along the fit): the
        line's slope plus the integrated acceleration, and its standard error."""
        if aF is None:
            aF, ac = self._corrected(1.0 / self.scale)
        theta = 1.0 / self.scale
        y, G, H, Q = self._regressors(0, aF, ac)
        z = y - theta * G - H  # the initial pose and velocity's line, plus noise
        fit = Q @ (Q.T @ z)
        n = len(y)
        sigma = np.sqrt(np.maximum(self._sigma**2, ((z - fit) ** 2).sum(axis=0) / max(n - 2, 1)))
        kc = np.arange(n, dtype=float)
        kc -= kc.mean()
        Ts = self.model.Ts
        velocity = self._line_velocity(z) + Ts * (theta * aF + ac).sum(axis=0)
        return velocity, sigma / (Ts * np.sqrt(kc @ kc))

    def _recentre(self, aF, ac) -> None:
        """The window fit as a measurement of the velocity: the filter's velocity interval
        intersected with ``fit ± recentre·std`` on each axis, or replaced by it where they
        do not meet (counted in ``recentred``)."""
        velocity, std = self.window_velocity(aF, ac)
        est = self._est
        lo, hi = np.array(est.lower, dtype=float), np.array(est.upper, dtype=float)
        half = self.recentre * std
        vlo = np.maximum(lo[_POSE:], velocity - half)
        vhi = np.minimum(hi[_POSE:], velocity + half)
        apart = vlo > vhi
        if apart.any():
            vlo[apart], vhi[apart] = velocity[apart] - half[apart], velocity[apart] + half[apart]
            self.recentred += 1
        if np.any(vlo != lo[_POSE:]) or np.any(vhi != hi[_POSE:]):
            lo[_POSE:], hi[_POSE:] = vlo, vhi
            est.filter.reset(lo, hi)
