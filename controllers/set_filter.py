"""Approximate uniform Bayesian filter for the LSU model, paper eq. (12)-(19).

The state-space model of one step is (paper eq. 7-8)

    x_t = A x_{t-1} + B u_{t-1} + v_t,   v_t ~ U(-rho, rho)
    y_t = C x_t + n_t,                   n_t ~ U(-r, r)

and the filter propagates an orthotope (axis-aligned box) ``[lower, upper]`` that is the
support of the uniform approximation of the posterior ``f(x_t | d(t))`` (eq. 17-18).
:class:`SoundSetFilter` runs two of them, one with ``rho`` widened by the model-error bound of
:mod:`controllers.model_error`, for a box that holds the state of the nonlinear machine.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linprog

from controllers import kernels as _kernels
from pkm_env.validation import box, finite_array, non_negative, real_array

__all__ = ["UniformSetFilter", "SoundSetFilter", "polytope_bounding_box",
           "time_update_arguments"]

_EPS = np.finfo(float).eps
# Outward-rounding guard of the time update.  The interval image is exact in real arithmetic;
# rounding in [A B][c; u], |A| rad and c' -/+ rad' is below ~12 eps of |A||c| + |B||u| + rad'
# for nx + nu <= 10, so a 32 eps widening keeps the box sound in floating point and a true
# state sitting on a face is never lost to round-off.
ROUNDING_GUARD = 32.0 * _EPS
# HiGHS defaults to 1e-7 feasibility tolerances; the LPs below are posed in coordinates
# normalised to the box and to the noise bound, so 1e-10 is a relative accuracy.
_HIGHS_OPTIONS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
_MAX_ENLARGE = 30


def time_update_arguments(A, B, u, nx: int):
    """``(A, B, u)`` of a set filter's time update as real arrays, shapes ``(nx, nx)``,
    ``(nx, nu)`` and ``(nu,)`` checked (``ValueError`` naming the argument); finiteness is
    the filter's to check."""
    A = real_array(A, "A")
    B = real_array(B, "B")
    u = real_array(u, "u")
    if A.shape != (nx, nx):
        raise ValueError(f"A must have shape ({nx}, {nx}), got {A.shape}")
    if B.ndim != 2 or B.shape[0] != nx:
        raise ValueError(f"B must have shape ({nx}, nu), got {B.shape}")
    if u.shape != (B.shape[1],):
        raise ValueError(f"u must have shape ({B.shape[1]},), got {u.shape}")
    return A, B, u


def polytope_bounding_box(lower, upper, C, y, r):
    """Smallest orthotope containing ``{x : lower <= x <= upper, y - r <= C x <= y + r}``.

    This is the data update (17) for a general output matrix: the KL-optimal uniform
    approximation of a uniform pdf on a polytope is uniform on the polytope's bounding box
    (Jirsa et al., 2020).  Each face is found by one linear program (2 nx in total), solved by
    ``scipy.optimize.linprog(method="highs")``.

    Parameters
    ----------
    lower, upper : array_like, shape (nx,)
        Prior box (the time-update result, eq. 15), in state units.
    C : array_like, shape (ny, nx)
        Output matrix of eq. (8).
    y : array_like, shape (ny,)
        Measured output ``y_t``, in output units.
    r : array_like, shape (ny,)
        Half-widths of the output noise, ``n_t ~ U(-r, r)``, non-negative.

    Returns
    -------
    (lo, hi) : tuple of ndarray, each shape (nx,), or None
        Bounds of the posterior box, or ``None`` if the polytope is empty.

    Notes
    -----
    The LPs are solved in the normalised coordinates ``x = c + rad * s``, ``s in [-1, 1]``,
    with each output row divided by a scale of the row, so the solver's absolute tolerances
    act as relative ones whatever the units of the state.  The result is clipped to the prior
    box so that round-off can never enlarge it beyond the prior.
    """
    lo, hi = box(lower, upper)
    C = finite_array(C, "C", (None, lo.shape[0]))
    ny = C.shape[0]
    y = finite_array(y, "y", (ny,))
    r = finite_array(r, "r", (ny,), non_negative=True)
    return _lp_box(lo, hi, C, y, r)


def _lp_box(lo, hi, C, y, r):
    nx = lo.shape[0]
    c = 0.5 * (lo + hi)
    rad = 0.5 * (hi - lo)
    G = C * rad  # rows of C expressed in the normalised coordinates s
    off = C @ c
    h_lo = y - r - off
    h_hi = y + r - off
    scale = np.abs(G).sum(axis=1) + r
    keep = scale > 0
    # A row with C_i diag(rad) = 0 and r_i = 0 is a pure consistency check, not an LP row.
    if ((h_lo[~keep] > 0) | (h_hi[~keep] < 0)).any():
        return None
    G = G[keep] / scale[keep, None]
    A_ub = np.vstack([G, -G])
    b_ub = np.concatenate([h_hi[keep] / scale[keep], -h_lo[keep] / scale[keep]])
    new_lo = lo.copy()
    new_hi = hi.copy()
    if A_ub.shape[0] == 0:
        return new_lo, new_hi
    cost = np.zeros(nx)
    for j in range(nx):
        for sign in (1.0, -1.0):
            cost[j] = sign
            res = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=(-1.0, 1.0), method="highs",
                          options=_HIGHS_OPTIONS)
            cost[j] = 0.0
            if res.status == 2:
                return None
            if res.status != 0:
                raise RuntimeError(f"linprog failed in the data update: {res.message}")
            if sign > 0:
                new_lo[j] = c[j] + rad[j] * res.fun
            else:
                new_hi[j] = c[j] - rad[j] * res.fun
    np.maximum(new_lo, lo, out=new_lo)
    np.minimum(new_hi, hi, out=new_hi)
    # A face pair of a (numerically) flat polytope can cross by round-off; merge it.
    cross = new_lo > new_hi
    if cross.any():
        mid = 0.5 * (new_lo[cross] + new_hi[cross])
        new_lo[cross] = mid
        new_hi[cross] = mid
    return new_lo, new_hi


class Dimensions:
    """``nx`` and ``ny`` of a filter that keeps them as ``_nx`` and ``_ny``."""

    _nx: int
    _ny: int

    @property
    def nx(self) -> int:
        """State dimension."""
        return self._nx

    @property
    def ny(self) -> int:
        """Output dimension."""
        return self._ny


class UniformSetFilter(Dimensions):
    """Approximate uniform Bayesian (set-membership) filter, paper eq. (15)-(19).

    The posterior is kept as the box ``[lower, upper]`` (eq. 17-18).  ``time_update`` maps
    it through the model (eq. 15-16) and ``data_update`` intersects it with the measurement
    strip and takes the bounding box (eq. 17).

    Parameters
    ----------
    rho : array_like, shape (nx,)
        Half-widths of the state noise ``v_t ~ U(-rho, rho)`` (eq. 7), in state units,
        non-negative.
    r : array_like, shape (ny,)
        Half-widths of the output noise ``n_t ~ U(-r, r)`` (eq. 8), in output units,
        non-negative.
    lower, upper : array_like, shape (nx,)
        Initial box of the prior ``f(x_0) = U(lower, upper)`` (eq. 14).
    C : array_like, shape (ny, nx), optional
        Output matrix.  ``None`` means ``[I 0]`` (pose measured, velocities not).  A matrix
        that is exactly ``[I 0]`` is detected and uses the same closed-form data update;
        any other matrix uses :func:`polytope_bounding_box` (2 nx linear programs).
    velocity_recovery : float, optional
        Rate in 1/s (typically ``1/Ts``) used when a measurement is inconsistent with the
        prior, see below.  Only valid with ``C = [I 0]`` and ``nx >= 2 ny``.
    outlier_gate : bool, optional
        If True, a measurement inconsistent with the prior is first set aside as a possible
        outlier (the box keeps its time update; counted in :attr:`rejections`); only a second
        inconsistent measurement in a row is resolved as below.  One measurement cannot tell
        an outlier (beyond ``r``: the noise assumption broken) from a model error; two in a
        row are taken as the model's fault.  Default False: the paper's filter.
    model_error : array_like, shape (nx,), optional
        Non-negative bound on the one-step error of the linear model on the real plant, in
        state units, added to ``rho`` in the time update (the *sound* mode; see
        :func:`controllers.model_error.model_error_bound`).  ``None`` means zero: the box is
        then guaranteed for the linear model only.

    Notes
    -----
    *Inconsistent data.*  The real plant is nonlinear while the model is linear, so the strip
    ``y - r <= C x <= y + r`` may miss the predicted box.  This is counted in
    :attr:`inconsistencies` and resolved so that the box stays finite and contains every
    state compatible with the measurement:

    - ``C = [I 0]``: each measured component whose prior interval misses its strip
      ``[y_i - r_i, y_i + r_i]`` is set to that strip; consistent components are intersected
      as usual.  If ``velocity_recovery`` is given, the velocity component ``nx // 2 + i``
      (the derivative of measured component ``i``) is extended on the side of the measurement
      by ``gap * velocity_recovery``, where ``gap`` is the distance between the prior interval
      and the strip: the model under-predicted the motion, so the velocity was likely
      under-predicted as well.
    - general ``C``: the prior box is enlarged about its centre by doubling its radius (a
      zero radius starts from a small fraction of the box / noise scale), up to 30 times,
      until the polytope is non-empty, and the data update is applied to the enlarged box.
      The event is counted once.  If it is still empty (e.g. a zero row of ``C`` contradicts
      ``y``) the prior box is kept.

    With ``outlier_gate``, the first inconsistent measurement of a run is not used at all
    (``inconsistencies`` still counts it).

    *Soundness.*  The time update widens the exact interval image by a few ulps, so a state
    that satisfies the model is never excluded by round-off.
    """

    def __init__(self, rho, r, lower, upper, C=None, *, velocity_recovery=None,
                 model_error=None, outlier_gate=False):
        if not isinstance(outlier_gate, bool | np.bool_):
            raise ValueError(f"outlier_gate must be a bool, got {outlier_gate!r:.80}")
        self._gate = bool(outlier_gate)
        self._rejected_last = False
        self.rejections = 0
        self._rho = finite_array(rho, "rho", (None,), non_negative=True).copy()
        if model_error is not None:
            self._rho += finite_array(model_error, "model_error", self._rho.shape,
                                      non_negative=True)
        self._r = finite_array(r, "r", (None,), non_negative=True).copy()
        nx = self._rho.shape[0]
        ny = self._r.shape[0]
        if nx == 0 or ny == 0:
            raise ValueError("rho and r must be non-empty")
        if C is None:
            if ny > nx:
                raise ValueError(f"C=None means [I 0], which needs len(r)={ny} <= len(rho)={nx}")
            Cm = np.hstack([np.eye(ny), np.zeros((ny, nx - ny))])
        else:
            Cm = finite_array(C, "C", (ny, nx)).copy()
        # Structural test: only an exact [I 0] may take the interval-intersection shortcut.
        self._closed_form = ny <= nx and bool(
            np.array_equal(Cm[:, :ny], np.eye(ny)) and not Cm[:, ny:].any()
        )
        self._C = Cm
        self._C.setflags(write=False)
        if velocity_recovery is not None:
            velocity_recovery = non_negative(velocity_recovery, "velocity_recovery")  # [1/s]
            if not self._closed_form:
                raise ValueError("velocity_recovery is only defined for C = [I 0]")
            if nx // 2 < ny:
                raise ValueError("velocity_recovery needs nx >= 2 ny (pose and its velocity)")
        self._vrec = velocity_recovery
        self._nx = nx
        self._ny = ny
        self._vel_idx = nx // 2 + np.arange(ny)
        self._lo, self._hi = box(lower, upper, nx)
        self._rho_g = self._rho * (1.0 + ROUNDING_GUARD)
        self.inconsistencies = 0

    # ------------------------------------------------------------------ properties
    @property
    def uses_closed_form(self) -> bool:
        """True if ``C`` is exactly ``[I 0]`` and the data update is interval intersection."""
        return self._closed_form

    @property
    def C(self) -> np.ndarray:
        """Output matrix, shape (ny, nx), read-only."""
        return self._C

    @property
    def lower(self) -> np.ndarray:
        """Lower corner of the posterior box (eq. 18), shape (nx,), a copy."""
        return self._lo.copy()

    @property
    def upper(self) -> np.ndarray:
        """Upper corner of the posterior box (eq. 18), shape (nx,), a copy."""
        return self._hi.copy()

    @property
    def center(self) -> np.ndarray:
        """Centre of the posterior box, the point estimate of eq. (19), shape (nx,)."""
        return 0.5 * (self._lo + self._hi)

    # ------------------------------------------------------------------ operations
    def reset(self, lower, upper) -> None:
        """Restart from the prior box ``U(lower, upper)`` (eq. 14); keeps the counter."""
        self._lo, self._hi = box(lower, upper, self._nx)

    def contains(self, x) -> bool:
        """True if the state ``x`` (shape (nx,)) lies in the closed posterior box."""
        x = finite_array(x, "x", (self._nx,))
        return bool(((x >= self._lo) & (x <= self._hi)).all())

    def time_update(self, A, B, u) -> None:
        """Propagate the box through ``x_t = A x_{t-1} + B u_{t-1} + v_t``, eq. (15)-(16).

        Parameters
        ----------
        A : array_like, shape (nx, nx)
            State matrix ``A_t``.
        B : array_like, shape (nx, nu)
            Input matrix ``B_t``.
        u : array_like, shape (nu,)
            Applied input ``u_{t-1}``.

        Notes
        -----
        In centre/radius form the exact interval image is ``c' = A c + B u``,
        ``rad' = |A| rad``, then widened by ``rho`` (eq. 15).  Eq. (16) prints ``B_i u``
        inside the sum over ``j``; it is a shift of the whole row and is added once.
        """
        nx = self._nx
        A, B, u = time_update_arguments(A, B, u, nx)
        lo = self._lo
        hi = self._hi
        # Packed form [A B] [2c; 2u] keeps the hot path at a handful of small numpy calls
        # (np.dot is cheaper than @ for tiny operands); the factor 2 saves the halving of
        # lo + hi and is removed once, on the result.
        M = np.concatenate((A, B), axis=1)
        v = np.concatenate((lo + hi, u + u))
        cn = np.dot(M, v)
        cn *= 0.5
        # Weights of |[A B]|: the radius |A| rad of eq. (16) plus the round-off bound
        # ROUNDING_GUARD (|A||c| + |B||u|); the (1 + ROUNDING_GUARD) factor covers round-off
        # relative to rad'.
        w = np.abs(v)
        w *= ROUNDING_GUARD
        w[:nx] += hi - lo
        radn = np.dot(np.abs(M), w)
        radn *= 0.5 * (1.0 + ROUNDING_GUARD)
        radn += self._rho_g
        # radn is a sum of non-negative terms that include |A|, |B| and |u|, so its sum is
        # finite iff A, B, u are finite and nothing overflowed: one check instead of three.
        if not math.isfinite(radn.sum()):
            for name, arr in (("A", A), ("B", B), ("u", u)):
                if not np.isfinite(arr).all():
                    raise ValueError(f"{name} must be finite")
            raise ValueError("time update overflowed (A, B, u too large for the box)")
        np.subtract(cn, radn, out=lo)
        np.add(cn, radn, out=hi)

    def update(self, A, B, u, y) -> None:
        """:meth:`time_update` with ``(A, B, u)``, then :meth:`data_update` with ``y``.

        For ``C = [I 0]`` both run in one compiled call (:func:`controllers.kernels.filter_update`,
        the same arithmetic to rounding); the box is left unchanged when an argument is rejected.
        """
        if not self._closed_form:
            self.time_update(A, B, u)
            self.data_update(y)
            return
        nx, ny = self._nx, self._ny
        A = np.ascontiguousarray(real_array(A, "A"))
        B = np.ascontiguousarray(real_array(B, "B"))
        u = np.ascontiguousarray(real_array(u, "u"))
        y = np.ascontiguousarray(real_array(y, "y"))
        if A.shape != (nx, nx) or B.ndim != 2 or B.shape[0] != nx or u.shape != (B.shape[1],):
            self.time_update(A, B, u)  # raises the shape error
        if y.shape != (ny,):
            raise ValueError(f"y must have shape ({ny},), got {y.shape}")
        vrec = -1.0 if self._vrec is None else self._vrec
        gate = self._gate and not self._rejected_last
        if gate:
            saved = self._lo.copy(), self._hi.copy()
        status = _kernels.filter_update(self._lo, self._hi, A, B, u, y, self._r, self._rho_g,
                                        ROUNDING_GUARD, vrec)
        self._rejected_last = False
        if status == _kernels.FILTER_INCONSISTENT:
            self.inconsistencies += 1
            if gate:  # set the measurement aside: the time update alone
                self._lo[:], self._hi[:] = saved
                self.time_update(A, B, u)
                self.rejections += 1
                self._rejected_last = True
        elif status == _kernels.FILTER_BAD_MODEL:
            self.time_update(A, B, u)  # raises the finiteness / overflow error
            raise AssertionError("unreachable")  # pragma: no cover
        elif status == _kernels.FILTER_BAD_MEASUREMENT:
            raise ValueError("y must be finite")

    def data_update(self, y) -> None:
        """Condition the box on ``y_t - r <= C x_t <= y_t + r``, eq. (17).

        Parameters
        ----------
        y : array_like, shape (ny,)
            Measured output ``y_t``, in output units.

        Notes
        -----
        The posterior support is the polytope ``{x in box : |y - C x| <= r}``; its smallest
        enclosing orthotope is the KL-optimal uniform approximation.  For ``C = [I 0]`` this
        is the interval intersection of the measured components; otherwise see
        :func:`polytope_bounding_box`.  Empty intersections are handled as described in the
        class notes.
        """
        y = finite_array(y, "y", (self._ny,))
        if self._closed_form:
            self._data_update_closed(y)
        else:
            self._data_update_lp(y)

    def _data_update_closed(self, y):
        ny = self._ny
        lo = self._lo
        hi = self._hi
        ylo = y - self._r
        yhi = y + self._r
        plo = lo[:ny]
        phi = hi[:ny]
        nlo = np.maximum(plo, ylo)
        nhi = np.minimum(phi, yhi)
        bad = nlo > nhi
        gate = self._gate and not self._rejected_last
        self._rejected_last = False
        if bad.any():
            self.inconsistencies += 1
            if gate:  # set the measurement aside (see outlier_gate)
                self.rejections += 1
                self._rejected_last = True
                return
            above = bad & (ylo > phi)
            below = bad & ~above
            if self._vrec is not None:
                # Read the gaps before the measured intervals are overwritten below.
                vi = self._vel_idx
                hi[vi[above]] += (ylo[above] - phi[above]) * self._vrec
                lo[vi[below]] -= (plo[below] - yhi[below]) * self._vrec
            nlo[bad] = ylo[bad]
            nhi[bad] = yhi[bad]
        lo[:ny] = nlo
        hi[:ny] = nhi

    def _data_update_lp(self, y):
        box = _lp_box(self._lo, self._hi, self._C, y, self._r)
        gate = self._gate and not self._rejected_last
        self._rejected_last = False
        if box is None:
            self.inconsistencies += 1
            if gate:  # set the measurement aside (see outlier_gate)
                self.rejections += 1
                self._rejected_last = True
                return
            c = 0.5 * (self._lo + self._hi)
            rad = 0.5 * (self._hi - self._lo)
            # Doubling a zero radius would stay zero; start such axes from a small fraction
            # of the largest scale around so that the enlargement can reach the data.
            floor = 1e-6 * max(float(rad.max()), float(self._r.max()), float(np.abs(c).max()),
                               1e-12)
            rad = np.where(rad > 0, rad, floor)
            for _ in range(_MAX_ENLARGE):
                rad = 2.0 * rad
                box = _lp_box(c - rad, c + rad, self._C, y, self._r)
                if box is not None:
                    break
            if box is None:
                return
        self._lo, self._hi = box


class SoundSetFilter:
    """The set filter with a guaranteed box and the paper's point estimate.

    Two :class:`UniformSetFilter` run on the same data: the *sound*
    one with ``rho + model_error`` and the *nominal* one with the paper's ``rho``.
    ``lower``/``upper`` are the sound box (it holds the true state while the motion stays in
    the bound's envelope); ``center`` — the point estimate and the linearisation point of
    the MPC — is the nominal filter's centre clipped into the sound box.  Any point of the box
    is a valid estimate (eq. 18); this one keeps the paper's filtering of the velocity, which
    the sound box alone loses (``docs/model.md``, section 10: with ``C = [I 0]`` its velocity
    intervals never shrink, so its own centre is the raw measurement and an open-loop
    velocity).

    Parameters are those of ``UniformSetFilter`` (``C = [I 0]``) plus ``model_error`` (nx,)
    (e.g. :func:`controllers.model_error.model_error_bound`).  ``inconsistencies`` counts the
    sound filter's empty intersections (the box the policy reports);
    ``nominal_inconsistencies`` the paper's.
    """

    def __init__(self, rho, r, lower, upper, model_error, *, velocity_recovery=None,
                 outlier_gate=False) -> None:
        self.sound = UniformSetFilter(rho, r, lower, upper, velocity_recovery=velocity_recovery,
                                      model_error=model_error, outlier_gate=outlier_gate)
        self.nominal = UniformSetFilter(rho, r, lower, upper,
                                        velocity_recovery=velocity_recovery,
                                        outlier_gate=outlier_gate)

    @property
    def lower(self) -> np.ndarray:
        """Lower corner of the sound box, (nx,)."""
        return self.sound.lower

    @property
    def upper(self) -> np.ndarray:
        """Upper corner of the sound box, (nx,)."""
        return self.sound.upper

    @property
    def center(self) -> np.ndarray:
        """The nominal filter's centre clipped into the sound box, (nx,)."""
        return np.clip(self.nominal.center, self.sound.lower, self.sound.upper)

    @property
    def inconsistencies(self) -> int:
        return self.sound.inconsistencies

    @property
    def nominal_inconsistencies(self) -> int:
        return self.nominal.inconsistencies

    @property
    def rejections(self) -> int:
        return self.sound.rejections

    def contains(self, x) -> bool:
        """True if ``x`` lies in the sound box."""
        return self.sound.contains(x)

    def time_update(self, A, B, u) -> None:
        """Both filters through ``x_t = A x_{t-1} + B u_{t-1}`` (eq. 15–16)."""
        self.sound.time_update(A, B, u)
        self.nominal.time_update(A, B, u)

    def data_update(self, y) -> None:
        """Both filters conditioned on ``y_t`` (eq. 17)."""
        self.sound.data_update(y)
        self.nominal.data_update(y)
