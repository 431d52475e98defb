"""A bounded-noise moving-horizon estimator: a minimax fit of the last ``W`` measurements.

Each control step solves one linear program (``docs/model.md``, "Moving-horizon estimator"):
the state ``x_t`` whose trajectory through the window, on the nominal machine's exact step
(RK4 of eq. 1, linearised about the estimates along the window), explains every measured pose
of the window with the smallest worst residual relative to the noise bounds,

    min_{x_t, s}  s   s.t.  |y_k,i - (C x_k(x_t))_i| <= r_i s + q_k,i   for every k, i,

with ``q_k`` the worst-case effect of the process noise ``|v| <= rho`` between ``k`` and ``t``
(summed exactly through the linearised model) and, while the window still holds the first
measurement, the prior box of eq. (14) on ``x_0`` as six more rows of the same form.  The
true state of the nominal machine makes ``s <= 1`` (up to the linearisation error, second
order in the estimation error), so ``s* > 1`` flags data the model and bounds do not explain.
For uniform noise this Chebyshev fit converges as ``1/W`` (least squares as ``1/sqrt(W)``).

The LP has seven variables and ``6 (3 W + 6)`` rows; :func:`minimax_lp` solves it by a
primal active-set method in compiled code, warm-started from the previous step's active set
(the same measurements one step later), in 1–4 iterations most steps.  A step the kernel
does not finish (iteration cap, unbounded) is solved by scipy's HiGHS and counted.

:class:`MovingHorizonEstimator` implements :class:`controllers.estimators.Estimator`: the
paper's MPC fed its point is ``MPCPolicy(model, estimator=MovingHorizonEstimator(model))``
(registry: ``mpc-incremental-mhe-point`` and ``...-constrained``).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.optimize import linprog

from controllers import kernels as _kernels
from controllers.estimators import INITIAL_VELOCITY_BOUND, prior_box, prior_velocity_bound
from controllers.zonotope import FLOAT32_ROUNDING
from pkm_env.nominal import NominalModel
from pkm_env.params import N_DRIVES, POSE_DIM, STATE_DIM
from pkm_env.robot import UnassemblableError
from pkm_env.validation import bound, choice, positive_int, real_array

__all__ = ["DEFAULT_WINDOW", "MovingHorizonEstimator", "MHEDiagnostics", "minimax_lp",
           "highs_minimax", "LP_OPTIMAL", "LP_UNBOUNDED", "LP_ITERATION_CAP"]

#: Measurements in the window: 300 steps (3 s at Ts = 10 ms) halve the set filter's
#: tracking-phase error on ``paper``; the trade-off against shorter windows is in
#: docs/model.md.
DEFAULT_WINDOW = 300
#: How the process noise between a measurement and now widens its row: ``"none"`` (the
#: window's trajectory is the model's; the noise's real effect, a random walk, is ~2 % of
#: ``r`` at the oldest of 300 rows and is left to the objective), ``"hoeffding"``, the bound
#: its sum exceeds with probability at most :data:`HOEFFDING_DELTA` (independent zero-mean
#: terms), or ``"worst-case"``, the sum of the terms' magnitudes (every ``v_j`` at a corner
#: of its box at once: the truth then satisfies every row with ``s <= 1``, up to the
#: linearisation error).  Measured trade-off: docs/model.md.
PROCESS_BOUNDS = ("none", "hoeffding", "worst-case")
#: Probability that one row's process-noise effect exceeds its Hoeffding bound.
HOEFFDING_DELTA = 1e-6
#: ``sqrt(2 ln(2 / delta))``: Hoeffding's ``P(|sum_j c_j v_j| >= k sqrt(sum_j (c_j rho_j)^2))
#: <= 2 exp(-k^2 / 2)`` for independent ``|v_j| <= rho_j`` with zero mean.
HOEFFDING_FACTOR = float(np.sqrt(2.0 * np.log(2.0 / HOEFFDING_DELTA)))
#: Status codes of :func:`minimax_lp`.
LP_OPTIMAL, LP_UNBOUNDED, LP_ITERATION_CAP = 0, 1, 2
#: Iterations of :func:`minimax_lp` before HiGHS takes over (a warm start takes 1–4).
MAX_ITERATIONS = 200
#: Central-difference step of the Jacobian of the RK4 step, per unit of the state [m, rad,
#: m/s, rad/s]: the truncation error (~h^2) and the rounding (~eps / h) both stay below 1e-10.
_JACOBIAN_STEP = 1e-6
_NVAR = STATE_DIM + 1  # the state deviation (scaled) and s
_TOL = 1e-11  # normalised units: a residual of 1 is one noise bound
#: Smallest half-width of the prior box in the LP's rows [m, rad, m/s, rad/s]: a zero
#: velocity bound would be a division by zero; 1e-9 m/s is far below any estimate's error.
_MIN_PRIOR_HALF_WIDTH = 1e-9


@njit(cache=True)
def _factor(G, work, k, Q, R):
    """Thin QR of the working set's constraint normals (rows ``G[work[:k]]``) by modified
    Gram-Schmidt, twice; False if they are (numerically) dependent."""
    for i in range(k):
        v = G[work[i]].copy()
        norm0 = np.sqrt(np.sum(v * v))
        for j in range(i + 1):
            R[j, i] = 0.0
        for _ in range(2):
            for j in range(i):
                c = np.sum(Q[:, j] * v)
                R[j, i] += c
                v -= c * Q[:, j]
        nv = np.sqrt(np.sum(v * v))
        if nv <= 1e-10 * norm0:
            return False
        R[i, i] = nv
        Q[:, i] = v / nv
    return True


@njit(cache=True)
def minimax_lp(a, b, q, z, work, n_work, max_iter):  # noqa: C901 - @njit kernel, exempt (docs/kernels.md)
    """``min s`` over ``z = (xi, s)`` (7,) s.t. ``|a_j xi - b_j| <= s + q_j`` for every row.

    ``a`` (m, 6), ``b`` (m,), ``q`` (m,) >= 0.  Constraint ``c`` is row ``c // 2`` with sign
    ``+`` (even ``c``: ``a xi - s <= b + q``) or ``-`` (odd: ``-a xi - s <= -b + q``).
    ``z[:6]`` is the start; ``work[:n_work]`` a warm working set (7 constraints of the
    previous optimum, or fewer), used if its vertex is feasible.  Primal active-set method:
    steepest descent projected on the working set's null space, ratio test, the most
    negative multiplier dropped at a stationary point.  Returns ``(status, iterations,
    n_work)`` with ``z`` and ``work[:n_work]`` the optimum and its active set.
    """
    m = a.shape[0]
    G = np.empty((2 * m, _NVAR))
    h = np.empty(2 * m)
    for j in range(m):
        G[2 * j, :6] = a[j]
        G[2 * j + 1, :6] = -a[j]
        G[2 * j, 6] = -1.0
        G[2 * j + 1, 6] = -1.0
        h[2 * j] = b[j] + q[j]
        h[2 * j + 1] = -b[j] + q[j]
    gnorm = np.sqrt(np.sum(G * G, axis=1))
    Q = np.zeros((_NVAR, _NVAR))
    R = np.zeros((_NVAR, _NVAR))
    k = n_work
    if k == _NVAR and _factor(G, work, k, Q, R):
        # The vertex of the warm set: G_W z = h_W with G_W^T = Q R, so z = Q R^-T h_W.
        w = _kernels.forward_substitution(R.T, h, work, k)
        vertex = Q @ w
        if np.max(G @ vertex - h) <= _TOL * (1.0 + np.max(np.abs(h))):
            z[:] = vertex
        else:
            z[:6] = vertex[:6]
            k = 0
    else:
        k = 0
    in_work = np.zeros(2 * m, dtype=np.bool_)
    if k == 0:  # s as small as the start's residuals allow: one tight constraint
        z[6] = 0.0
        slack = G @ z - h
        c0 = np.argmax(slack)
        z[6] = slack[c0]
        work[0] = c0
        k = 1
    for i in range(k):
        in_work[work[i]] = True
    for it in range(max_iter):
        if not _factor(G, work, k, Q, R):
            return LP_ITERATION_CAP, it, k
        # Projected steepest descent of the objective c = e_s.
        p = Q[:, :k] @ Q[6, :k]
        p[6] -= 1.0  # p = -(I - Q Q^T) e_s
        pn = np.sqrt(np.sum(p * p))
        if pn > 1e-12:
            gp = G @ p
            slack = h - G @ z
            best, blocking = np.inf, -1
            for c in range(2 * m):
                if not in_work[c] and gp[c] > 1e-12 * pn * gnorm[c]:
                    alpha = max(slack[c], 0.0) / gp[c]
                    if alpha < best:
                        best, blocking = alpha, c
            if blocking < 0:
                return LP_UNBOUNDED, it, k
            z += best * p
            work[k] = blocking
            in_work[blocking] = True
            k += 1
            continue
        # Stationary on the working set: multipliers of G_W^T mu = -e_s (R mu = -Q^T e_s).
        mu = np.empty(k)
        for i in range(k - 1, -1, -1):
            acc = -Q[6, i]
            for j in range(i + 1, k):
                acc -= R[i, j] * mu[j]
            mu[i] = acc / R[i, i]
        drop = np.argmin(mu)
        if mu[drop] >= -1e-12:
            return LP_OPTIMAL, it + 1, k
        in_work[work[drop]] = False
        for i in range(drop, k - 1):
            work[i] = work[i + 1]
        k -= 1
    return LP_ITERATION_CAP, max_iter, k


def highs_minimax(a, b, q) -> tuple[np.ndarray, float]:
    """The same LP as :func:`minimax_lp` by scipy's HiGHS (its fallback): ``(xi, s)``."""
    m = a.shape[0]
    ones = np.ones((m, 1))
    A_ub = np.block([[a, -ones], [-a, -ones]])
    b_ub = np.concatenate([b + q, -b + q])
    c = np.zeros(_NVAR)
    c[6] = 1.0
    res = linprog(c, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * _NVAR, method="highs")
    if res.status != 0:
        raise RuntimeError(f"HiGHS could not solve the window's LP: {res.message}")
    return res.x[:6], float(res.x[6])


@dataclass
class MHEDiagnostics:
    """What the estimator did so far (since :meth:`MovingHorizonEstimator.start`)."""

    objective: float = 0.0  # s* of the last step: largest residual in units of the bounds
    inconsistencies: int = 0  # steps with s* > 1: data the model and bounds do not explain
    iterations: int = 0  # active-set iterations of the last step
    highs_fallbacks: int = 0  # steps the compiled LP did not finish, solved by HiGHS
    model_fallbacks: int = 0  # steps whose RK4 step failed: the LSU model (A, B) was used
    solve_time: float = 0.0  # wall time of the last update [s]


class MovingHorizonEstimator:
    """Minimax moving-horizon estimate of the state from the last ``window`` measurements.

    Parameters
    ----------
    model : the nominal model (its machine's exact RK4 step, ``Ts``, ``rho``, ``r``).
    window : measurements in the fit, an integer >= 2 (one pose does not determine the
        velocity).  Default :data:`DEFAULT_WINDOW`.
    rho, r : process- and measurement-noise bounds (6,) and (3,) (default: the model's);
        ``r`` must be positive (the residuals are measured in units of it).
    initial_velocity_bound : half-width of the prior velocity box of ``x_0`` (eq. 14)
        [m/s, m/s, rad/s], a scalar or (3,); the prior pose box is ``y_0 ± r``.

    Per step (:meth:`update`): linearise the RK4 step at the last estimate and the applied
    torque, move the window's rows to the new state (``P_k <- P_k J^-1``), add the new
    measurement, drop the oldest, solve the LP.  The model ``(A, B)`` of the protocol (the
    LSU model at the estimate) is used only where the RK4 step fails (counted).
    """

    def __init__(self, model: NominalModel, window: int = DEFAULT_WINDOW, rho=None, r=None,
                 initial_velocity_bound=INITIAL_VELOCITY_BOUND,
                 process_bound: str = "none") -> None:
        if not isinstance(model, NominalModel):
            raise ValueError(f"model must be a NominalModel, got {type(model).__name__}")
        self.window = positive_int(window, "window")
        if self.window < 2:
            raise ValueError(f"window must be an integer >= 2 (one measured pose does not "
                             f"determine the velocity), got {window!r}")
        self.rho = bound(model.rho if rho is None else rho, STATE_DIM, "rho")
        self.r = bound(model.r if r is None else r, POSE_DIM, "r")
        if np.any(self.r <= 0):
            raise ValueError(f"r must be positive (residuals are in units of it), got {self.r}")
        self.velocity_bound = prior_velocity_bound(initial_velocity_bound)
        self.process_bound = choice(process_bound, PROCESS_BOUNDS, "process_bound")
        self._rho2 = self.rho ** 2
        self.model = model
        self._robot = model.robot()
        # Variable scaling: pose in units of r, velocity in units of r over the window.
        self._scale = np.concatenate([self.r, self.r / (model.Ts * self.window)])
        self.diagnostics = MHEDiagnostics()
        self._point = None

    @property
    def name(self) -> str:
        """``mhe`` (default window) or ``mhe<W>``."""
        return "mhe" if self.window == DEFAULT_WINDOW else f"mhe{self.window}"

    @property
    def point(self) -> np.ndarray:
        """The state estimate ``x_t`` (6,) after the last update."""
        return self._started()

    # No set: the protocol's box is the point twice.
    lower = upper = point

    @property
    def inconsistencies(self) -> int:
        """Steps this episode whose optimum ``s* > 1``: the window's measurements are not
        explained by the model within the bounds (a wrong model, an outlier)."""
        return self.diagnostics.inconsistencies

    def kernel_box(self, selection: str):
        """The compiled MPC step at the point (a one-point box)."""
        point = self._started()
        return point, point, _kernels.CENTER, False

    def start(self, y) -> MovingHorizonEstimator:
        """A started copy for the episode whose first measured pose is ``y`` (3,): the prior
        box of eq. (14) (``y ± r``, velocity ``± initial_velocity_bound``) on ``x_0``; its
        point is the box's centre.  The receiver (a prototype) is not changed."""
        y = _vector(y, "y", POSE_DIM)
        lower, upper = prior_box(y, self.r, self.velocity_bound)
        est = copy.copy(self)
        W = self.window
        center = 0.5 * (lower + upper)
        est._P = np.zeros((W, POSE_DIM, STATE_DIM))  # C x_k = P_k xi + p_k, xi = x_t - xbar
        est._p = np.zeros((W, POSE_DIM))
        est._q = np.zeros((W, POSE_DIM))  # the process noise's effect: _bound_of(_q) bounds it
        est._y = np.zeros((W, POSE_DIM))
        est._bound = np.zeros((W, POSE_DIM))  # r + the float32 rounding of y
        est._n = 0
        est._oldest = 0  # time index of row 0
        est._append(y, center)
        # x_0 = P0 xi + p0 while the window holds the first measurement.
        est._P0, est._p0, est._q0 = np.eye(STATE_DIM), center.copy(), np.zeros(STATE_DIM)
        est._prior = (center, np.maximum(0.5 * (upper - lower), _MIN_PRIOR_HALF_WIDTH))
        est._xi = np.zeros(STATE_DIM)  # the estimate's deviation from the prediction
        est._work = np.zeros(_NVAR, dtype=np.int64)
        est._work_ids = []
        est._point = center
        est.diagnostics = MHEDiagnostics()
        return est

    def _started(self) -> np.ndarray:
        if self._point is None:
            raise RuntimeError("the mhe estimator has not been started: call start(y) and "
                               "use the estimator it returns")
        return self._point

    def update(self, A, B, u, y) -> None:
        """One step: the torque ``u`` (4,) [N·m] applied since the last measurement, the new
        measured pose ``y`` (3,); ``A`` (6, 6), ``B`` (6, 4) the LSU model at the last
        estimate (used only if the RK4 step fails).  Everything is checked before any
        state changes."""
        self._started()
        A = _matrix(A, "A", (STATE_DIM, STATE_DIM))
        B = _matrix(B, "B", (STATE_DIM, N_DRIVES))
        u = _vector(u, "u", N_DRIVES)
        y = _vector(y, "y", POSE_DIM)
        tic = time.perf_counter()
        xbar, J = self._linearise(A, B, u)
        Jinv = np.linalg.inv(J)
        n = self._n
        old = self._P[:n]
        self._p[:n] += old @ self._xi
        self._P[:n] = old @ Jinv
        self._q[:n] += self._bound_terms(self._P[:n])
        self._p0 += self._P0 @ self._xi
        self._P0 = self._P0 @ Jinv
        self._q0 += self._bound_terms(self._P0)
        self._append(y, xbar)
        self._solve()
        self._point = xbar + self._xi
        self.diagnostics.solve_time = time.perf_counter() - tic

    # -- internals ---------------------------------------------------------------------------

    def _linearise(self, A, B, u):
        """``(f(x, u), df/dx)`` of the RK4 step at the last estimate; the LSU model ``(A x +
        B u, A)`` where the step fails (the estimate a pose the machine cannot take)."""
        x = self._point
        h = _JACOBIAN_STEP * np.maximum(1.0, np.abs(x))
        states = np.vstack([x, x + np.diag(h), x - np.diag(h)])
        try:
            out = self._robot.step(states, np.broadcast_to(u, (len(states), N_DRIVES)),
                                   self.model.Ts)
        except (UnassemblableError, ValueError):
            out = None
        if out is None or not np.isfinite(out).all():
            self.diagnostics.model_fallbacks += 1
            return A @ x + B @ u, A
        J = (out[1:1 + STATE_DIM] - out[1 + STATE_DIM:]).T / (2.0 * h)
        return out[0], J

    def _bound_terms(self, P):
        """This step's process noise ``v`` (``|v| <= rho``) as it reaches the rows ``P``:
        ``|P| rho`` (worst case), ``(P rho)^2`` summed (Hoeffding), nothing (none)."""
        if self.process_bound == "worst-case":
            return np.abs(P) @ self.rho
        if self.process_bound == "none":
            return 0.0
        return (P * P) @ self._rho2

    def _bound_of(self, acc):
        """The bound on the process noise's effect from its accumulator ``acc``."""
        if self.process_bound == "worst-case":
            return acc
        if self.process_bound == "none":
            return acc  # zeros
        return HOEFFDING_FACTOR * np.sqrt(acc)

    def _append(self, y, xbar) -> None:
        if self._n == self.window:  # drop the oldest row
            for arr in (self._P, self._p, self._q, self._y, self._bound):
                arr[:-1] = arr[1:]
            self._n -= 1
            self._oldest += 1
        i = self._n
        self._P[i] = 0.0
        self._P[i, :, :POSE_DIM] = np.eye(POSE_DIM)
        self._p[i] = xbar[:POSE_DIM]
        self._q[i] = 0.0
        self._y[i] = y
        self._bound[i] = self.r + FLOAT32_ROUNDING * np.abs(y)
        self._n += 1

    def rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The window's LP in :func:`minimax_lp`'s normalised form ``(a, b, q)``: measurement
        rows (oldest first, axis by axis), then the prior's six rows while the window holds
        the first measurement.  The variable is ``xi / scale`` (``scale``: ``r`` for the pose,
        ``r / (Ts W)`` for the velocity), ``xi = x_t - xbar_t`` the deviation from the
        prediction of the last estimate."""
        n, D = self._n, self._scale
        bnd = self._bound[:n]
        a = (self._P[:n] * D / bnd[:, :, None]).reshape(-1, STATE_DIM)
        b = ((self._y[:n] - self._p[:n]) / bnd).ravel()
        q = (self._bound_of(self._q[:n]) / bnd).ravel()
        if self._oldest == 0:
            center, half = self._prior
            a = np.vstack([a, self._P0 * D / half[:, None]])
            b = np.concatenate([b, (center - self._p0) / half])
            q = np.concatenate([q, self._bound_of(self._q0) / half])
        return a, b, q

    def objective_at(self, x) -> float:
        """The smallest ``s`` with which the state ``x`` (6,) at the current time satisfies
        every row of the window's LP (``s*`` at the point; at most 1 for the true state of
        the nominal machine under ``process_bound="worst-case"``, up to the linearisation
        error).  Privileged evaluation: tests give it the simulator's state."""
        x = _vector(x, "x", STATE_DIM)
        a, b, q = self.rows()
        xi = (x - self._reference()) / self._scale
        return float(np.max(np.abs(a @ xi - b) - q))

    def _reference(self) -> np.ndarray:
        """``xbar_t``: the prediction the rows' variable is measured from."""
        return self._started() - self._xi

    def _ids_to_work(self) -> int:
        """The previous active set in this step's row numbering (0 if a row left)."""
        m = 3 * self._n
        for i, cid in enumerate(self._work_ids):
            sign = cid & 1
            row = cid >> 1
            if row >= 0:  # a measurement: 3 * time + axis
                local = row - 3 * self._oldest
                if local < 0:
                    return 0
            else:  # the prior's component -1 - row
                if self._oldest != 0:
                    return 0
                local = m + (-1 - row)
            self._work[i] = 2 * local + sign
        return len(self._work_ids)

    def _solve(self) -> None:
        a, b, q = self.rows()
        z = np.zeros(_NVAR)
        n_work = self._ids_to_work()
        diag = self.diagnostics
        status, iterations, k = minimax_lp(a, b, q, z, self._work, n_work, MAX_ITERATIONS)
        if status == LP_OPTIMAL:
            m = 3 * self._n
            ids = []
            for c in self._work[:k]:
                local, sign = int(c) >> 1, int(c) & 1
                row = local + 3 * self._oldest if local < m else -1 - (local - m)
                ids.append(2 * row + sign)
            self._work_ids = ids
            xi, s = z[:6], z[6]
        else:
            xi, s = highs_minimax(a, b, q)
            diag.highs_fallbacks += 1
            self._work_ids = []
        self._xi = xi * self._scale
        diag.objective, diag.iterations = float(s), int(iterations)
        diag.inconsistencies += bool(s > 1.0)


def _vector(value, name: str, size: int) -> np.ndarray:
    arr = real_array(value, name)
    if arr.shape != (size,) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r:.80}")
    return arr


def _matrix(value, name: str, shape) -> np.ndarray:
    arr = real_array(value, name)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a finite {shape} array, got shape {arr.shape}")
    return arr
