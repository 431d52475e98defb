"""Constrained-zonotope set-membership filter for the LSU model, sound on the nonlinear machine.

The set estimate is a constrained zonotope (Scott, Raimondo, Marseglia & Braatz, *Constrained
zonotopes: a new tool for set-based estimation and fault detection*, Automatica 69, 2016)

    Z = {c + G xi : ||xi||_inf <= 1, A xi = b},   G (nx, m), A (p, m),

which, unlike the box of :class:`controllers.set_filter.UniformSetFilter`, keeps the
correlation between pose and velocity that the model creates, so the pose measurements
(``C = [I 0]``) bound the velocities.  One step (``docs/model.md``, "Constrained-zonotope
filter"):

* time update, exact: ``c+ = A c + B u``, ``G+ = [A G, diag(w)]``, constraints unchanged, with
  ``w = rho + model_error`` (:func:`controllers.model_error.model_error_bound`) widened
  outward by a rounding guard;
* data update: order reduction of the predicted set to ``max_generators - ny`` generators and
  ``max_constraints - ny`` constraints (:mod:`controllers.zonotope_reduction`: rescaling,
  constraint elimination by Scott et al.'s Hausdorff estimate, Girard's generator reduction
  of the lifted ``[G; A]``), then the exact (generalised) intersection with the strip
  ``|y - C x| <= r``: ``G = [G, 0]``, ``A = [[A, 0], [C G, -diag(r)]]``, ``b = [b; y - C c]``;
* interval hull ``lower``/``upper``: 2 nx LPs by a compiled dual simplex, every face a
  weak-duality bound (:mod:`controllers.zonotope_hull`): tight and sound;
* an empty intersection (the measurement contradicts the prediction) re-initialises the set
  to the measurement strip times the predicted velocity interval, widened.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.optimize import linprog

from controllers.bvls import bvls_unchecked
from controllers.kernels import (  # the set filters' status codes, the box filter's too
    FILTER_BAD_MEASUREMENT,
    FILTER_BAD_MODEL,
    FILTER_INCONSISTENT,
    FILTER_OK,
)
from controllers.set_filter import Dimensions, UniformSetFilter, time_update_arguments
from controllers.zonotope_hull import GUARD
from controllers.zonotope_hull import hull as _hull
from controllers.zonotope_reduction import normalise_rows as _normalise_rows
from controllers.zonotope_reduction import reduce as _reduce
from pkm_env.validation import box, finite_array, non_negative, positive_int, real_array

__all__ = ["ConstrainedZonotopeFilter", "DEFAULT_MAX_GENERATORS", "DEFAULT_MAX_CONSTRAINTS",
           "FLOAT32_ROUNDING", "reduce_order", "intersect_strip", "interval_hull", "lp_contains"]

#: Default budgets of the set after a data update (``docs/model.md``: the measured trade-off).
DEFAULT_MAX_GENERATORS = 24
DEFAULT_MAX_CONSTRAINTS = 6

# Half a float32 ulp relative: PKMTrack observations are float32, so the measured pose carries
# up to 2^-24 |y| of rounding on top of the noise.
FLOAT32_ROUNDING = 2.0 ** -24
#: Optimal point: weight of the rows ``A xi = b`` relative to the cost columns.  A heavy
#: penalty alone (1e6) left the cost resolved to ~1e-4 of itself (the BVLS sees the cost rows
#: 1e-12 below the penalty's): points of the set cost up to 2.4x less.  A moderate one with
#: multiplier updates (the method of multipliers) converges to the exact constrained optimum.
_PENALTY = 1e2
#: Multiplier updates at most, and the equality residual that ends them (``A`` has unit rows,
#: ``|xi| <= 1``).
_MULTIPLIER_STEPS = 60
_EQUALITY_TOL = 1e-11
_HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}



# ------------------------------------------------------------------------------ elementary
@njit(cache=True)
def _time_update(c, G, A, At, Bt, u, w):  # pragma: no cover - compiled
    """``(status, c+, G+, A+)``: ``c+ = At c + Bt u``, ``G+ = [At G, diag(w_guarded)]``."""
    n, m = G.shape
    p = A.shape[0]
    nu = u.shape[0]
    mag = np.empty(n)
    for k in range(n):
        s = abs(c[k])
        for j in range(m):
            s += abs(G[k, j])
        mag[k] = s
    cn = np.empty(n)
    Gn = np.zeros((n, m + n))
    total = 0.0
    for i in range(n):
        s = 0.0
        e = 0.0
        for k in range(n):
            s += At[i, k] * c[k]
            e += abs(At[i, k]) * mag[k]
        for k in range(nu):
            s += Bt[i, k] * u[k]
            e += abs(Bt[i, k] * u[k])
        cn[i] = s
        for j in range(m):
            t = 0.0
            for k in range(n):
                t += At[i, k] * G[k, j]
            Gn[i, j] = t
        Gn[i, m + i] = w[i] * (1.0 + GUARD) + GUARD * e
        total += e + abs(s)
    if not math.isfinite(total):
        return FILTER_BAD_MODEL, c, G, A
    An = np.zeros((p, m + n))
    An[:, :m] = A
    return FILTER_OK, cn, Gn, An


@njit(cache=True)
def _intersect(c, G, A, b, y, rg):  # pragma: no cover - compiled
    """Exact intersection with ``|y - x[:ny]| <= rg``: one generator and one constraint row
    per measured component (Scott et al., generalised intersection with ``{y, diag(rg)}``)."""
    n, m = G.shape
    p = A.shape[0]
    ny = y.shape[0]
    Gn = np.zeros((n, m + ny))
    Gn[:, :m] = G
    An = np.zeros((p + ny, m + ny))
    An[:p, :m] = A
    bn = np.empty(p + ny)
    bn[:p] = b
    for i in range(ny):
        for j in range(m):
            An[p + i, j] = G[i, j]
        An[p + i, m + i] = -rg[i]
        bn[p + i] = y[i] - c[i]
    return Gn, An, bn


# ------------------------------------------------------------------------------ one update
@njit(cache=True)
def _strip(c, y, r, rel):  # pragma: no cover - compiled
    """Half-widths of the strip: ``r`` widened by the measurement rounding ``rel |y|`` and
    the rounding guard (of ``r`` and of ``y - c``)."""
    ny = y.shape[0]
    rg = np.empty(ny)
    for i in range(ny):
        rg[i] = r[i] * (1.0 + GUARD) + (rel + GUARD) * abs(y[i]) + GUARD * abs(c[i])
    return rg


@njit(cache=True)
def _extent(lo, hi, w):  # pragma: no cover - compiled
    """The per-axis extent that weighs the next reduction: hull half-widths plus one step of
    noise, kept positive."""
    n = lo.shape[0]
    out = np.empty(n)
    for i in range(n):
        out[i] = max(0.5 * (hi[i] - lo[i]) + w[i], 1e-300)
    return out


@njit(cache=True)
def _data_update(c, G, A, b, y, r, rel, m_budget, p_budget, vrec, scale):  # pragma: no cover
    """Reduce (weighing the state axes by ``scale``), intersect with the strip, hull;
    recovery on an empty intersection.  Returns ``(status, c, G, A, b, lower, upper)``."""
    n = c.shape[0]
    ny = y.shape[0]
    for i in range(ny):
        if not math.isfinite(y[i]):
            return FILTER_BAD_MEASUREMENT, c, G, A, b, np.zeros(n), np.zeros(n)
    pc, pG, pA, pb = c, G, A, b
    empty, c, G, A, b = _reduce(c, G, A, b, m_budget - ny, p_budget - ny, scale)
    rg = _strip(c, y, r, rel)
    if not empty:
        G2, A2, b2 = _intersect(c, G, A, b, y, rg)
        empty, A2, b2 = _normalise_rows(A2, b2)
        if not empty:
            empty, lo, hi = _hull(c, G2, A2, b2)
            if not empty:
                return FILTER_OK, c, G2, A2, b2, lo, hi
    # Empty: the measurement strip times the predicted velocity interval, widened.
    pe, plo, phi = _hull(pc, pG, pA, pb)
    if pe:  # pragma: no cover - the prediction of a non-empty set is never empty
        pe, plo, phi = _hull(pc, pG, np.zeros((0, pG.shape[1])), np.zeros(0))
    lo = plo.copy()
    hi = phi.copy()
    for i in range(ny):
        lo[i] = y[i] - rg[i]
        hi[i] = y[i] + rg[i]
        if vrec >= 0.0 and n >= 2 * ny:
            v = n // 2 + i
            above = max(lo[i] - phi[i], 0.0)
            below = max(plo[i] - hi[i], 0.0)
            hi[v] += (above + 2.0 * rg[i]) * vrec
            lo[v] -= (below + 2.0 * rg[i]) * vrec
    c, G = _box_set(lo, hi)
    A0, b0 = np.zeros((0, G.shape[1])), np.zeros(0)
    _, lo, hi = _hull(c, G, A0, b0)  # the box, outward-rounded
    return FILTER_INCONSISTENT, c, G, A0, b0, lo, hi


@njit(cache=True)
def _box_set(lo, hi):  # pragma: no cover - compiled
    n = lo.shape[0]
    c = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    k = 0
    for i in range(n):
        if half[i] > 0.0:
            k += 1
    G = np.zeros((n, k))
    col = 0
    for i in range(n):
        if half[i] > 0.0:
            # Outward: c +- half can round inside lo/hi.
            G[i, col] = half[i] * (1.0 + GUARD) + GUARD * abs(c[i])
            col += 1
    return c, G


@njit(cache=True)
def _update(c, G, A, b, At, Bt, u, w, y, r, rel, m_budget, p_budget, vrec,
            scale):  # pragma: no cover - compiled
    """Time update then data update; ``(status, c, G, A, b, lower, upper, extent)``."""
    status, c1, G1, A1 = _time_update(c, G, A, At, Bt, u, w)
    if status != FILTER_OK:
        n = c.shape[0]
        return status, c, G, A, b, np.zeros(n), np.zeros(n), scale
    status, c, G, A, b, lo, hi = _data_update(c1, G1, A1, b, y, r, rel, m_budget, p_budget,
                                              vrec, scale)
    return status, c, G, A, b, lo, hi, _extent(lo, hi, w)


# ------------------------------------------------------------------------------ public helpers
def _as_set(c, G, A, b):
    f = np.float64
    G = np.ascontiguousarray(G, f)
    A = np.ascontiguousarray(A, f).reshape(-1, G.shape[1])
    return (np.ascontiguousarray(c, f), G, A, np.ascontiguousarray(b, f).reshape(-1))


def reduce_order(c, G, A, b, max_generators, max_constraints):
    """The order reduction of the filter on ``{c + G xi : |xi| <= 1, A xi = b}``: an outer
    approximation with at most ``max_generators`` generators and ``max_constraints``
    constraints (``max_generators >= nx + max_constraints``).  Returns ``(c, G, A, b)``, or
    ``None`` if interval propagation proves the set empty."""
    c, G, A, b = _as_set(c, G, A, b)
    if max_generators < c.shape[0] + max_constraints:
        raise ValueError("max_generators must be at least nx + max_constraints")
    empty, A, b = _normalise_rows(A.copy(), b.copy())
    if empty:
        return None
    _, lo, hi = _hull(c, G, A, b)
    scale = _extent(lo, hi, np.zeros_like(lo))
    empty, c, G, A, b = _reduce(c, G, A, b, int(max_generators), int(max_constraints), scale)
    return None if empty else (c, G, A, b)


def intersect_strip(c, G, A, b, y, r):
    """Exact intersection with ``{x : |y - x[:ny]| <= r}`` (``C = [I 0]``): ``(c, G, A, b)``."""
    c, G, A, b = _as_set(c, G, A, b)
    y = np.ascontiguousarray(y, np.float64)
    G, A, b = _intersect(c, G, A, b, y, np.ascontiguousarray(r, np.float64))
    return c, G, A, b


def interval_hull(c, G, A, b):
    """``(lower, upper)`` of the set (the filter's LPs), or ``None`` if it is empty."""
    c, G, A, b = _as_set(c, G, A, b)
    empty, A, b = _normalise_rows(A.copy(), b.copy())
    if empty:
        return None
    empty, lo, hi = _hull(c, G, A, b)
    return None if empty else (lo, hi)


def lp_contains(c, G, A, b, x, tol: float = 1e-9) -> bool:
    """Exact membership by LP (scipy HiGHS): is there ``|xi| <= 1`` with ``G xi = x - c`` and
    ``A xi = b``?  Posed as the always-feasible phase-one LP ``min ||s||_1`` s.t.
    ``M xi + s = rhs`` on the rows ``M = [G; A]`` scaled to unit absolute sum: ``x`` is in the
    set iff the least residual is at most ``tol`` (relative to the set's extent along each
    row; a state on the boundary is decided to round-off)."""
    c, G, A, b = _as_set(c, G, A, b)
    M = np.vstack([G, A])
    rhs = np.concatenate([np.asarray(x, float) - c, b])
    scale = np.abs(M).sum(axis=1)
    zero = scale == 0
    if np.any(np.abs(rhs[zero]) > tol * (1.0 + np.abs(c).max())):
        return False
    M = M[~zero] / scale[~zero, None]
    rhs = rhs[~zero] / scale[~zero]
    q, m = M.shape
    if q == 0:
        return True
    eye = np.eye(q)
    cost = np.concatenate([np.zeros(m), np.ones(2 * q)])
    bounds = [(-1.0, 1.0)] * m + [(0.0, None)] * (2 * q)
    for method in ("highs", "highs-ipm"):
        res = linprog(cost, A_eq=np.hstack([M, eye, -eye]), b_eq=rhs, bounds=bounds,
                      method=method, options=_HIGHS)
        if res.status == 0:
            return bool(res.fun <= tol)
    raise RuntimeError(f"linprog failed in the membership test: {res.message}")


# ------------------------------------------------------------------------------ the filter
class ConstrainedZonotopeFilter(Dimensions):
    """Sound set-membership filter with a constrained-zonotope set, ``C = [I 0]``.

    The interface of :class:`controllers.set_filter.UniformSetFilter` that
    :class:`controllers.policies.MPCPolicy` uses: :meth:`update`, :meth:`time_update`,
    :meth:`data_update`, ``lower``/``upper`` (interval hull), ``center``, ``inconsistencies``,
    :meth:`contains`, plus :meth:`optimal_point` (the point of the set of least MPC cost).

    Parameters
    ----------
    rho : array_like, shape (nx,)
        Half-widths of the process noise ``v_t`` (eq. 7), non-negative.
    r : array_like, shape (ny,)
        Half-widths of the measurement noise (eq. 8), non-negative; ``ny <= nx``.
    lower, upper : array_like, shape (nx,)
        Prior box (eq. 14).
    model_error : array_like, shape (nx,)
        Bound on the one-step error of the LSU model on the plant, added to ``rho``
        (:func:`controllers.model_error.model_error_bound`); zeros for a linear plant.
    max_generators, max_constraints : int
        Budget of the set after each data update (defaults 24 and 6; ``docs/model.md`` has
        the measured trade-off); ``max_constraints >= ny`` and
        ``max_generators >= nx + max_constraints``.
    velocity_recovery : float, optional
        Rate [1/s] (typically ``1/Ts``) of the velocity widening on an empty intersection;
        needs ``nx >= 2 ny``.  ``None``: the predicted velocity interval is kept as it is.
    relative_rounding : float
        The strip is widened by this times ``|y|``: the default, half a float32 ulp, covers
        the rounding of PKMTrack's float32 observations.

    Notes
    -----
    ``center`` is the paper filter's centre clipped into the interval hull (see
    :attr:`center`); it need not lie in the set.  An empty intersection (counted in
    ``inconsistencies``) re-initialises the set to the box: pose = the measurement strip,
    velocity = the predicted set's velocity interval widened on both sides by
    ``2 r velocity_recovery`` and, on the side of the measurement, by
    ``gap velocity_recovery`` (``gap``: distance between the predicted pose interval and the
    strip).  It contains the true state whenever the prediction did.
    """

    def __init__(self, rho, r, lower, upper, model_error, *,
                 max_generators: int = DEFAULT_MAX_GENERATORS,
                 max_constraints: int = DEFAULT_MAX_CONSTRAINTS,
                 velocity_recovery: float | None = None,
                 relative_rounding: float = FLOAT32_ROUNDING) -> None:
        rho = finite_array(rho, "rho", (None,), non_negative=True)
        nx = rho.shape[0]
        self._r = finite_array(r, "r", (None,), non_negative=True).copy()
        ny = self._r.shape[0]
        if nx == 0 or ny == 0:
            raise ValueError("rho and r must be non-empty")
        if ny > nx:
            raise ValueError(f"C = [I 0] needs len(r)={ny} <= len(rho)={nx}")
        error = finite_array(model_error, "model_error", (nx,), non_negative=True)
        self._w = np.ascontiguousarray(rho + error)
        self._mmax = positive_int(max_generators, "max_generators")
        self._pmax = positive_int(max_constraints, "max_constraints")
        if self._pmax < ny:
            raise ValueError(f"max_constraints must be at least ny={ny} (one data update), "
                             f"got {max_constraints}")
        if self._mmax < nx + self._pmax:
            raise ValueError(f"max_generators must be at least nx + max_constraints = "
                             f"{nx + self._pmax}, got {max_generators}")
        if velocity_recovery is not None:
            velocity_recovery = non_negative(velocity_recovery, "velocity_recovery")
            if nx < 2 * ny:
                raise ValueError("velocity_recovery needs nx >= 2 ny (pose and its velocity)")
        self._vrec = -1.0 if velocity_recovery is None else float(velocity_recovery)
        self._rel = non_negative(relative_rounding, "relative_rounding")
        self._nx, self._ny = nx, ny
        self._rho = rho.copy()
        self.inconsistencies = 0
        self.reset(lower, upper)

    # ------------------------------------------------------------------ state
    def reset(self, lower, upper) -> None:
        """Restart from the prior box (eq. 14); keeps the counter."""
        lo, hi = box(lower, upper, self._nx)
        self._c, self._G = _box_set(lo, hi)
        self._A = np.zeros((0, self._G.shape[1]))
        self._b = np.zeros(0)
        self._hull_cache = None
        self._scale = _extent(lo, hi, self._w)
        # The paper's filter (nominal rho) beside the set: its centre is the point estimate.
        self._paper = UniformSetFilter(self._rho, self._r, lo, hi, velocity_recovery=None
                                       if self._vrec < 0 else self._vrec)

    @property
    def sets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(c, G, A, b)`` of the set ``{c + G xi : |xi| <= 1, A xi = b}``, copies."""
        return self._c.copy(), self._G.copy(), self._A.copy(), self._b.copy()

    @property
    def n_generators(self) -> int:
        return self._G.shape[1]

    @property
    def n_constraints(self) -> int:
        return self._A.shape[0]

    def _current_hull(self):
        if self._hull_cache is None:
            empty, lo, hi = _hull(self._c, self._G, self._A, self._b)
            if empty:  # pragma: no cover - only after a failed recovery, never seen
                lo, hi = _hull(self._c, self._G, np.zeros((0, self._G.shape[1])),
                               np.zeros(0))[1:]
            self._hull_cache = (lo, hi)
        return self._hull_cache

    @property
    def lower(self) -> np.ndarray:
        """Lower corner of the interval hull, (nx,), a copy."""
        return self._current_hull()[0].copy()

    @property
    def upper(self) -> np.ndarray:
        """Upper corner of the interval hull, (nx,), a copy."""
        return self._current_hull()[1].copy()

    @property
    def center(self) -> np.ndarray:
        """The point estimate, (nx,): the paper filter's centre (eq. 19, nominal ``rho``, run
        beside the set on the same data) clipped into the interval hull.  The hull's own
        centre is a poor estimate (scaled RMSE 0.196 on the leaderboard's ``paper`` track
        against 0.018): widened by the model-error bound, the hull is centred on an
        open-loop velocity, while the paper filter's centre is the filtered one."""
        lo, hi = self._current_hull()
        return np.clip(self._paper.center, lo, hi)

    def contains(self, x) -> bool:
        """Exact LP membership test of the state ``x`` (nx,) (scipy HiGHS)."""
        x = finite_array(x, "x", (self._nx,))
        return lp_contains(self._c, self._G, self._A, self._b, x)

    # ------------------------------------------------------------------ operations
    def _model_args(self, A, B, u):
        """Shapes checked; finiteness is checked by the kernels (then :meth:`_reject`)."""
        A, B, u = time_update_arguments(A, B, u, self._nx)
        return np.ascontiguousarray(A), np.ascontiguousarray(B), np.ascontiguousarray(u)

    def _measurement(self, y):
        y = np.ascontiguousarray(real_array(y, "y"))
        if y.shape != (self._ny,):
            raise ValueError(f"y must have shape ({self._ny},), got {y.shape}")
        return y

    @staticmethod
    def _reject(status, A, B, u, y):
        """The ValueError of a status other than FILTER_OK/_INCONSISTENT (nothing changed)."""
        if status == FILTER_BAD_MEASUREMENT:
            raise ValueError("y must be finite")
        for name, arr in (("A", A), ("B", B), ("u", u)):
            if not np.isfinite(arr).all():
                raise ValueError(f"{name} must be finite")
        raise ValueError("time update overflowed (A, B, u too large for the set)")

    def time_update(self, A, B, u) -> None:
        """``x+ = A x + B u + w``, ``w`` in the box ``rho + model_error``: exact
        (``c+ = A c + B u``, ``G+ = [A G, diag(w)]``, widened by the rounding guard)."""
        A, B, u = self._model_args(A, B, u)
        status, c, G, Ac = _time_update(self._c, self._G, self._A, A, B, u, self._w)
        if status != FILTER_OK:
            self._reject(status, A, B, u, None)
        self._c, self._G, self._A = c, G, Ac
        self._hull_cache = None
        self._paper.time_update(A, B, u)

    def data_update(self, y) -> None:
        """Reduce the set to the budget less ``ny``, then intersect it exactly with the strip
        ``|y - C x| <= r``; an empty intersection re-initialises it (class notes)."""
        y = self._measurement(y)
        status, c, G, A, b, lo, hi = _data_update(self._c, self._G, self._A, self._b, y,
                                                  self._r, self._rel, self._mmax, self._pmax,
                                                  self._vrec, self._scale)
        if status > FILTER_INCONSISTENT:
            self._reject(status, None, None, None, y)
        self._store(status, c, G, A, b, lo, hi, _extent(lo, hi, self._w))
        self._paper.data_update(y)

    def update(self, A, B, u, y) -> None:
        """:meth:`time_update` then :meth:`data_update`, in one compiled call; the set is
        left unchanged when an argument is rejected (``ValueError``)."""
        A, B, u = self._model_args(A, B, u)
        y = self._measurement(y)
        out = _update(self._c, self._G, self._A, self._b, A, B, u, self._w, y, self._r,
                      self._rel, self._mmax, self._pmax, self._vrec, self._scale)
        if out[0] > FILTER_INCONSISTENT:
            self._reject(out[0], A, B, u, y)
        self._store(*out)
        self._paper.update(A, B, u, y)

    def _store(self, status, c, G, A, b, lo, hi, extent):
        if status == FILTER_INCONSISTENT:
            self.inconsistencies += 1
        self._c, self._G, self._A, self._b = c, G, A, b
        self._hull_cache = (lo, hi)
        self._scale = extent

    # ------------------------------------------------------------------ point selection
    def optimal_point(self, Z, z0) -> np.ndarray:
        """The point of the set minimising the MPC cost ``||z0 - Z x||^2`` (eq. 28), (nx,).

        ``x = c + G xi`` with ``xi`` from the compiled BVLS
        (:func:`controllers.kernels.bvls_box`) on ``[-1, 1]^m``, the equality constraints
        as penalty rows ``w (A xi - b + mu)``, ``w = 100`` times the largest column norm of
        ``Z G`` (the rows of ``A`` have unit max), with multiplier updates ``mu += A xi - b``
        until ``|A xi - b| <= 1e-11`` (the method of multipliers; elimination would turn the
        box on ``xi`` into general inequalities): the point lies in the set to that accuracy
        and its cost is at most that of any point of the set (tested against an independent
        solver).
        """
        Z = np.ascontiguousarray(real_array(Z, "Z"))
        z0 = np.ascontiguousarray(real_array(z0, "z0"))
        if Z.ndim != 2 or Z.shape[1] != self._nx or z0.shape != (Z.shape[0],):
            raise ValueError(f"Z must have shape (k, {self._nx}) and z0 shape (k,), got "
                             f"{Z.shape} and {z0.shape}")
        c, G, A, b = self._c, self._G, self._A, self._b
        ZG = Z @ G
        rhs = z0 - Z @ c
        ones = np.ones(G.shape[1])
        if not A.shape[0]:
            return c + G @ bvls_unchecked(ZG, rhs, -ones, ones)
        # min ||ZG xi - rhs||^2 + w^2 ||A xi - (b - mu)||^2 on the box, mu += A xi - b: the
        # method of multipliers, each step one BVLS; at convergence A xi = b and xi is the
        # constrained minimiser (KKT of the penalised problem with mu as the multiplier).
        weight = _PENALTY * max(float(np.sqrt((ZG * ZG).sum(axis=0)).max()), 1e-300)
        M = np.ascontiguousarray(np.vstack([weight * A, ZG]))
        mu = np.zeros(A.shape[0])
        for _ in range(_MULTIPLIER_STEPS):
            v = np.ascontiguousarray(np.concatenate([weight * (b - mu), rhs]))
            xi = bvls_unchecked(M, v, -ones, ones)
            residual = A @ xi - b
            if np.abs(residual).max() <= _EQUALITY_TOL:
                break
            mu += residual
        return c + G @ xi
