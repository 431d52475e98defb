"""Output predictions and the square-root MPC solution, paper eq. (20)-(39).

Two algorithms are provided, both solved by an orthogonal-triangular (QR) decomposition of an
over-determined system whose right-hand side is affine in the chosen point estimate ``x_hat``
of the set estimate (18):

- *positional* (eq. 20, 26, 31, 33, 38): decision ``U_t = [u_t; ...; u_{t+N-1}]``;
- *incremental* (eq. 21-25, 27, 34, 35, 39): decision ``dU_t = [du_t; ...; du_{t+N-1}]``,
  with the free response in the *model form* (default: the nominal model's own increment into
  the candidate point) or as *printed* in eq. (25) (measured ``y_t``, difference of chosen
  points); see :class:`SquareRootMPC` and ``docs/model.md`` section 9.

Because the QR factors do not depend on ``x_hat``, :meth:`SquareRootMPC.setup` factorises once
per step and returns an :class:`MPCStep` in which the loss vector ``c_z`` (eq. 37) and the
control (eq. 38/39) are affine functions of ``x_hat``.  Choosing ``x_hat`` to minimise
``||c_z||`` over the box is a bounded-variable least-squares problem, solved by :func:`bvls`
(``controllers/bvls.py``); the other point-selection strategies live in
``controllers/selection.py``.

Shapes: ``nx`` states, ``ny`` outputs, ``nu`` inputs, horizon ``N``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.linalg import blas, lapack

from controllers.bvls import bvls, bvls_unchecked
from controllers.selection import STRATEGIES, costs, parse_strategy, select_point
from pkm_env.validation import box, choice, finite_array, positive_int, real_array, square_matrix

__all__ = [
    "positional_predictions",
    "incremental_predictions",
    "block_penalty",
    "MPCWeights",
    "SquareRootMPC",
    "MPCStep",
    "bvls",
    "STRATEGIES",
    "INCREMENTAL_FORMS",
    "parse_strategy",
]

_EPS = np.finfo(float).eps
_dgeqrf, _dormqr = lapack.get_lapack_funcs(("geqrf", "ormqr"), dtype=np.float64)
(_dtrsm,) = blas.get_blas_funcs(("trsm",), dtype=np.float64)


#: Largest prediction horizon accepted: the stacked system (33)/(35) has N^2 (ny + nu) nu
#: entries, 28 million at N = 1000 for the machine.
MAX_HORIZON = 1000


def horizon(N) -> int:
    """The prediction horizon ``N`` as an int in ``[1, MAX_HORIZON]``, else ValueError."""
    return positive_int(N, "N", MAX_HORIZON)


def _model_matrices(A, B, C):
    A = square_matrix(A, "A")
    nx = A.shape[0]
    return A, finite_array(B, "B", (nx, None)), finite_array(C, "C", (None, nx))


# ---------------------------------------------------------------------------- predictions
@functools.lru_cache(maxsize=64)
def _toeplitz_gather(N, p, q):
    """Flat gather index (N p, N q) building a lower block-Toeplitz matrix in one ``take``.

    Entry ``(j p + a, k q + b)`` points at element ``(a, b)`` of block ``M_{j-k}`` in
    ``[0, M_0.ravel(), ..., M_{N-1}.ravel()]`` for ``j >= k`` and at the leading zero above the
    block diagonal.
    """
    j = np.arange(N)[:, None, None, None]
    a = np.arange(p)[None, :, None, None]
    k = np.arange(N)[None, None, :, None]
    b = np.arange(q)[None, None, None, :]
    lag = j - k
    idx = np.where(lag >= 0, 1 + lag * (p * q) + a * q + b, 0).reshape(N * p, N * q)
    idx.setflags(write=False)
    return idx


def _block_toeplitz(M):
    """Lower block-Toeplitz matrix with first block column M (N, p, q) -> (N p, N q)."""
    N, p, q = M.shape
    flat = np.concatenate((np.zeros(1), M.ravel()))
    return np.take(flat, _toeplitz_gather(N, p, q))


def _output_powers(A, C, N):
    """Stack H_j = C A^j for j = 0..N, shape (N + 1, ny, nx), one product per step."""
    H = np.empty((N + 1,) + C.shape)
    H[0] = C
    for j in range(N):
        np.dot(H[j], A, out=H[j + 1])
    return H


def _positional(A, B, C, N):
    H = _output_powers(A, C, N)
    markov = np.matmul(H[:N], B)  # C A^j B, j = 0..N-1
    return H[1:].reshape(-1, A.shape[0]), _block_toeplitz(markov)


def _incremental_f2g2(A, B, C, N):
    H = _output_powers(A, C, N)
    markov = np.matmul(H[:N], B)
    # Eq. (24) sums the increments (23): row j of F2 is sum_{i<=j} C A^i and block (j, k) of
    # G2 is sum_{i=0}^{j-k} C A^i B, i.e. cumulative sums of the positional blocks.
    F2 = np.cumsum(H[1:], axis=0).reshape(-1, A.shape[0])
    G2 = _block_toeplitz(np.cumsum(markov, axis=0))
    return F2, G2


def _incremental(A, B, C, N):
    F2, G2 = _incremental_f2g2(A, B, C, N)
    F1 = np.tile(np.eye(C.shape[0]), (N, 1))
    return F1, F2, G2


def positional_predictions(A, B, C, N):
    """Prediction matrices of the positional algorithm, eq. (20).

    ``Y_hat = [y_{t+1}; ...; y_{t+N}] = F x_hat_t + G U_t`` (the paper's ``F_1``, ``G_1``).

    Parameters
    ----------
    A : array_like, shape (nx, nx)
    B : array_like, shape (nx, nu)
    C : array_like, shape (ny, nx)
    N : int
        Prediction horizon, ``N >= 1``.

    Returns
    -------
    F : ndarray, shape (N ny, nx)
        Rows ``C A^j``, ``j = 1..N``.
    G : ndarray, shape (N ny, N nu)
        Lower block-Toeplitz, block ``(j, k) = C A^{j-k} B`` for ``j >= k``.
    """
    A, B, C = _model_matrices(A, B, C)
    return _positional(A, B, C, horizon(N))


def incremental_predictions(A, B, C, N):
    """Prediction matrices of the incremental algorithm, eq. (21)-(25).

    ``Y_hat = F1 y_t + F2 dx_hat_t + G2 dU_t`` with ``dx_hat_t = x_hat_t - x_hat_{t-1}``.

    Parameters
    ----------
    A, B, C, N
        As in :func:`positional_predictions`.

    Returns
    -------
    F1 : ndarray, shape (N ny, ny)
        ``[I; ...; I]``.
    F2 : ndarray, shape (N ny, nx)
        Row block ``j`` is ``sum_{i=1}^{j} C A^i``.
    G2 : ndarray, shape (N ny, N nu)
        Block ``(j, k) = sum_{i=1}^{j-k+1} C A^{i-1} B`` for ``j >= k``.
    """
    A, B, C = _model_matrices(A, B, C)
    return _incremental(A, B, C, horizon(N))


def block_penalty(Q, N):
    """Block-diagonal penalty ``blkdiag(Q, ..., Q)`` (N blocks), eq. (32).

    Parameters
    ----------
    Q : array_like, shape (k, k)
        Square-root weight of one step (``Q_yw``, ``Q_u`` or ``Q_du``).
    N : int
        Number of blocks (the horizon).

    Returns
    -------
    ndarray, shape (N k, N k)
        ``Q_diamond`` with ``Q_diamond^T Q_diamond = blkdiag(Q^T Q, ...)``.
    """
    Q = square_matrix(Q, "Q")
    return np.kron(np.eye(horizon(N)), Q)


# ---------------------------------------------------------------------------- weights
#: Factor on the paper's input-increment weight ``Q_du`` of :meth:`MPCWeights.smooth`, chosen
#: with the torque constraint on the ``mismatch`` track (seeds 30000-30003; factors 1, 3.2,
#: 6.3, 8, 10, 20 tried): 8 is the smallest of them that halves TV(u) (2387 -> 899 N·m on
#: seeds 30000-30007, scaled RMSE 0.053); 20 costs 9 % of RMSE there.
SMOOTH_DU_SCALE = 8.0
#: Most outputs or inputs of the weights' presets (``MPCWeights.paper(ny, nu)``): far above
#: any machine's (3 and 4 here), far below a size whose identity matrices exhaust memory.
MAX_PRESET_DIM = 1000


def _preset_dims(ny, nu) -> tuple[int, int]:
    return (positive_int(ny, "ny", MAX_PRESET_DIM), positive_int(nu, "nu", MAX_PRESET_DIM))


@dataclass(frozen=True, eq=False)
class MPCWeights:
    """Square-root weights of the cost functions (26)/(27).

    The cost of one step is ``||q_yw (y - w)||^2 + ||q_u u||^2`` (positional) or
    ``||q_yw (y - w)||^2 + ||q_du du||^2`` (incremental).  Arrays are stored read-only;
    ``eq=False`` because element-wise array equality has no single truth value.

    Attributes
    ----------
    q_yw : ndarray, shape (ny, ny)
        Tracking-error weight ``Q_yw`` (1/output unit).
    q_u : ndarray, shape (nu, nu)
        Input weight ``Q_u`` (1/input unit).
    q_du : ndarray, shape (nu, nu)
        Input-increment weight ``Q_du`` (1/input unit).
    """

    q_yw: np.ndarray
    q_u: np.ndarray
    q_du: np.ndarray

    def __post_init__(self):
        for name in ("q_yw", "q_u", "q_du"):
            arr = square_matrix(getattr(self, name), name).copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if min(self.q_yw.shape[0], self.q_u.shape[0]) == 0:
            raise ValueError(f"q_yw and q_u must not be empty, got shapes {self.q_yw.shape} and "
                             f"{self.q_u.shape}")
        if self.q_u.shape != self.q_du.shape:
            raise ValueError(
                f"q_u and q_du must have the same shape, got {self.q_u.shape}, {self.q_du.shape}"
            )

    @classmethod
    def paper(cls, ny: int = 3, nu: int = 4) -> MPCWeights:
        """The paper's weights (Sec. 5.1): ``Q_yw = I``, ``Q_u = 1e-2 I``, ``Q_du = 2.5e-5 I``;
        ``ny`` and ``nu`` positive integers up to :data:`MAX_PRESET_DIM`."""
        ny, nu = _preset_dims(ny, nu)
        return cls(np.eye(ny), 1e-2 * np.eye(nu), 2.5e-5 * np.eye(nu))

    @classmethod
    def smooth(cls, ny: int = 3, nu: int = 4) -> MPCWeights:
        """The paper's weights with ``Q_du`` :data:`SMOOTH_DU_SCALE` times larger
        (``2e-4 I``: 64 times the increment cost), the ``-smooth`` entries.  With the torque
        constraint this halves TV(u) under a 20 % mass mismatch at no loss of tracking
        (docs/model.md, section 11)."""
        paper = cls.paper(ny, nu)
        return cls(paper.q_yw, paper.q_u, SMOOTH_DU_SCALE * paper.q_du)

    def is_preset(self, preset: str) -> bool:
        """Whether these are exactly the weights of ``MPCWeights.<preset>()``."""
        other = getattr(MPCWeights, preset)(self.ny, self.nu)
        return all(np.array_equal(getattr(self, n), getattr(other, n))
                   for n in ("q_yw", "q_u", "q_du"))

    @property
    def ny(self) -> int:
        """Output dimension."""
        return self.q_yw.shape[0]

    @property
    def nu(self) -> int:
        """Input dimension."""
        return self.q_u.shape[0]


# ---------------------------------------------------------------------------- step
class MPCStep:
    """Per-step solution of eq. (33)/(35), affine in the point estimate ``x_hat``.

    Created by :meth:`SquareRootMPC.setup`.  With ``Q^T b(x_hat) = [c1; c_z]`` (eq. 36-37)::

        c_z(x_hat)  = z0 - Z x_hat                  loss vector, J_t = ||c_z||^2
        U(x_hat)    = U0 - KU x_hat                 solution of R1 U = c1
        u_t(x_hat)  = u0 - K x_hat                  eq. (38) / (39)

    Attributes
    ----------
    algorithm : str
        ``"positional"`` (``U`` is ``U_t``) or ``"incremental"`` (``U`` is ``dU_t``).
    z0 : ndarray, shape (m,)
        Loss offset, ``m = N ny`` (read-only).
    Z : ndarray, shape (m, nx)
        Loss sensitivity to ``x_hat`` (read-only).
    U0 : ndarray, shape (N nu,)
        Decision at ``x_hat = 0`` (read-only).
    KU : ndarray, shape (N nu, nx)
        Decision sensitivity to ``x_hat`` (read-only).
    """

    __slots__ = ("algorithm", "N", "nx", "nu", "z0", "Z", "U0", "KU", "_ZT", "_u0", "_K",
                 "_u_prev")

    def __init__(self, algorithm, N, z0, Z, U0, KU, u_prev=None):
        self.algorithm = algorithm
        self.N = N
        self.nx = Z.shape[1]
        self.nu = U0.shape[0] // N
        for arr in (z0, Z, U0, KU):
            arr.setflags(write=False)
        self.z0 = z0
        self.Z = Z
        self.U0 = U0
        self.KU = KU
        self._ZT = np.ascontiguousarray(Z.T)
        nu = self.nu
        self._K = np.ascontiguousarray(KU[:nu])
        # Eq. (39): u_t = u_{t-1} + M dU_t; u_{t-1} is folded into the offset once.
        self._u0 = U0[:nu] + (u_prev if u_prev is not None else 0.0)
        self._u_prev = u_prev

    def _point(self, point):
        p = real_array(point, "point")
        if p.shape != (self.nx,):
            raise ValueError(f"point must have shape ({self.nx},), got {p.shape}")
        return p

    def cost(self, points):
        """Cost ``J_t = ||c_z||^2`` (eq. 37) of candidate point estimates.

        Parameters
        ----------
        points : array_like, shape (k, nx) or (nx,)

        Returns
        -------
        ndarray, shape (k,), or float for a single point.
        """
        p = real_array(points, "points")
        if p.ndim == 1:
            r = self.z0 - np.dot(self.Z, self._point(p))
            return float(np.dot(r, r))
        if p.ndim != 2 or p.shape[1] != self.nx:
            raise ValueError(f"points must have shape (k, {self.nx}), got {p.shape}")
        return costs(self._ZT, self.z0, p)

    def loss_vector(self, point):
        """Loss vector ``c_z = z0 - Z x_hat``, shape (m,) (eq. 37)."""
        return self.z0 - np.dot(self.Z, self._point(point))

    def control(self, point):
        """Control ``u_t`` for the point estimate, shape (nu,) (eq. 38 or 39)."""
        return self._u0 - np.dot(self._K, self._point(point))

    def sequence(self, point):
        """Planned inputs ``u_t, ..., u_{t+N-1}``, shape (N, nu).

        Positional: ``U_t`` reshaped; incremental: ``u_{t-1} + cumsum(dU_t)``.
        """
        U = (self.U0 - np.dot(self.KU, self._point(point))).reshape(self.N, self.nu)
        if self._u_prev is None:
            return U
        return self._u_prev + np.cumsum(U, axis=0)

    def optimal_point(self, lower, upper):
        """Point of the box ``[lower, upper]`` (eq. 18) minimising ``||c_z||``, shape (nx,)."""
        lo, hi = box(lower, upper, self.nx)
        return bvls_unchecked(self.Z, self.z0, lo, hi)

    def select(self, lower, upper, strategy="optimal", rng=None):
        """Choose the point estimate from the box by a strategy (Sec. 4.3).

        Parameters
        ----------
        lower, upper : array_like, shape (nx,)
            Set estimate (18).
        strategy : str
            ``"center"`` (eq. 19), ``"vertices"`` (2^nx corners and the centre),
            ``"grid:k"`` (k points per axis including the bounds, k >= 2, k^nx <= 1e6),
            ``"random:m"`` (m uniform points from ``rng`` and the centre) or ``"optimal"``
            (exact minimiser over the box, :func:`bvls`); see
            :func:`controllers.selection.select_point`.
        rng : numpy.random.Generator, optional
            Required by ``"random:m"``.

        Returns
        -------
        point : ndarray, shape (nx,)
        J : float
            Its cost ``||c_z||^2``.
        """
        name, _ = parse_strategy(strategy, self.nx)
        lo, hi = box(lower, upper, self.nx)
        if name == "random" and not isinstance(rng, np.random.Generator):
            raise ValueError(
                f"rng must be a numpy.random.Generator for 'random:m', got {rng!r:.80}"
            )
        return select_point(self.Z, self.z0, lo, hi, strategy, rng, self._ZT)


INCREMENTAL_FORMS = ("model", "printed")


class SquareRootMPC:
    """Square-root (QR) solution of the positional or incremental MPC, eq. (30)-(39).

    Parameters
    ----------
    N : int
        Prediction horizon, ``N >= 1``.
    weights : MPCWeights
        Square-root weights; ``q_u`` is used by ``"positional"``, ``q_du`` by
        ``"incremental"``.
    algorithm : {"positional", "incremental"}
    incremental_form : {"model", "printed"}
        How the incremental free response (eq. 25) is formed; ignored by ``"positional"``.

        - ``"model"`` (default): the nominal parts of model (7)-(8) in incremental form
          (eq. 21), started from the candidate point itself:
          ``Y_hat = F1 C x_hat + F2 dx_hat(x_hat) + G2 dU`` with the model's own increment
          ``dx_hat(x_hat) = A^-1 [(A - I) x_hat + B u_{t-1}]`` (the step that leads to
          ``x_hat``).  Telescoping the sums gives ``F1 C + F2 A^-1 (A - I) = F`` (rows
          ``C A^j``, eq. 20) and ``F2 A^-1 B = [sum_{i<j} C A^i B]_j``, so no inverse of
          ``A`` is formed: ``Y_hat = F x_hat + S u_{t-1} + G2 dU``.  The loss stays affine in
          ``x_hat`` and every selection strategy applies unchanged.
        - ``"printed"``: eq. (25) as printed, ``Y_hat = F1 y_t + F2 (x_hat - x_{t-1}) +
          G2 dU`` with the measured ``y_t`` and the previously chosen point ``x_{t-1}``.

        Both coincide when the estimates follow the nominal model
        (``x_hat = A x_{t-1} + B u_{t-1}``, ``y_t = C x_hat``); see ``docs/model.md``.

    Notes
    -----
    The stacked system (33)/(35) is ``A_s U = b(x_hat)`` with
    ``A_s = [[Q_YW G], [Q_in]]`` and ``b(x_hat) = b0 - Bx x_hat`` (:meth:`stack`).  It is
    factorised by a complete QR held in LAPACK's Householder form (``?geqrf``); ``Q^T`` is
    applied to the ``1 + nx`` columns ``[b0 Bx]`` with ``?ormqr``, which yields ``[c1; c_z]``
    of eq. (36)-(37) for every ``x_hat`` at once without forming the square ``Q`` explicitly
    (:meth:`factor`).

    *Kick bound.*  ``dU = 0`` is feasible, so at the optimum
    ``||Q_dU dU||^2 <= J_free(x_hat)``, the cost (27) of the free response.  Hence the first
    incremental move obeys ``||u_t - u_{t-1}||_2 <= sqrt(J_free) / sigma_min(q_du)``; for the
    first step after a reset (``x_hat`` = measured pose at rest, ``u_{t-1} = 0``) ``J_free`` is
    ``sum_j ||Q_yw (w_{t+j} - y_t)||^2``.
    """

    def __init__(self, N, weights, algorithm="positional", incremental_form="model"):
        self.N = horizon(N)
        if not isinstance(weights, MPCWeights):
            raise ValueError("weights must be an MPCWeights instance")
        choice(algorithm, ("positional", "incremental"), "algorithm")
        choice(incremental_form, INCREMENTAL_FORMS, "incremental_form")
        self.weights = weights
        self.algorithm = algorithm
        self.incremental_form = incremental_form
        N = self.N
        ny = weights.ny
        nu = weights.nu
        q_in = weights.q_u if algorithm == "positional" else weights.q_du
        self._ny = ny
        self._nu = nu
        self._q_yw = weights.q_yw
        self._q_ywT = np.ascontiguousarray(weights.q_yw.T)
        # The lower block Q_U / Q_dU of the stacked matrix does not change between steps.
        template = np.zeros((N * (ny + nu), N * nu), order="F")
        template[N * ny:] = block_penalty(q_in, N)
        self._template = template

    @property
    def needs(self) -> tuple[str, ...]:
        """Keyword inputs :meth:`setup` requires besides ``A, B, C, W``."""
        if self.algorithm == "positional":
            return ()
        return ("u_prev",) if self.incremental_form == "model" else ("y", "x_prev", "u_prev")

    def setup(self, A, B, C, W, *, y=None, x_prev=None, u_prev=None) -> MPCStep:
        """Stack and factorise the step's least-squares problem, eq. (33) or (35).

        Parameters
        ----------
        A : array_like, shape (nx, nx)
        B : array_like, shape (nx, nu)
        C : array_like, shape (ny, nx)
            Model of the step (eq. 7-8).
        W : array_like, shape (N, ny)
            References ``w_{t+1}, ..., w_{t+N}`` (eq. 29), in output units.
        y : array_like, shape (ny,)
            Incremental ``"printed"`` form only: measured output ``y_t``.
        x_prev : array_like, shape (nx,)
            Incremental ``"printed"`` form only: the point estimate chosen at the previous
            step, ``x_hat_{t-1}`` (``dx_hat_t = x_hat_t - x_prev``).
        u_prev : array_like, shape (nu,)
            Incremental only: the applied input ``u_{t-1}``.

        Returns
        -------
        MPCStep
            Inputs the algorithm does not use (:attr:`needs`) are ignored.
        """
        stacked, rhs, inputs, u_prev = self.stack(A, B, C, W, y=y, x_prev=x_prev, u_prev=u_prev)
        return self.factor(stacked, rhs, inputs, u_prev)

    def _previous(self, y, x_prev, u_prev, nx: int):
        """``(y, x_prev, u_prev)`` validated for the algorithm: the incremental one needs
        ``u_prev`` (and the printed form ``y`` and ``x_prev`` too); the positional one none."""
        if self.algorithm != "incremental":
            return y, x_prev, None
        missing = [n for n, v in (("y", y), ("x_prev", x_prev), ("u_prev", u_prev))
                   if n in self.needs and v is None]
        if missing:
            raise ValueError(
                f"the incremental algorithm ({self.incremental_form} form) needs "
                + ", ".join(self.needs) + "; missing " + ", ".join(missing)
            )
        u_prev = finite_array(u_prev, "u_prev", (self._nu,))
        if self.incremental_form == "printed":
            y = finite_array(y, "y", (self._ny,))
            x_prev = finite_array(x_prev, "x_prev", (nx,))
        return y, x_prev, u_prev

    def stack(self, A, B, C, W, *, y=None, x_prev=None, u_prev=None):
        """The stacked system of eq. (33)/(35): ``(A_s, [b0 Bx], inputs, u_prev)``.

        ``A_s`` has shape ``(N (ny + nu), N nu)`` (Fortran order) and the right-hand side
        ``(N (ny + nu), 1 + nx)`` with ``b(x_hat) = b0 - Bx x_hat``; ``inputs`` are the
        named arrays (for the finiteness report of :meth:`factor`), ``u_prev`` the validated
        ``u_{t-1}`` (None for the positional algorithm).
        """
        # Shapes are checked here; finiteness once, on the factorised result (factor).
        A = real_array(A, "A")
        B = real_array(B, "B")
        C = real_array(C, "C")
        W = real_array(W, "W")
        N, ny, nu = self.N, self._ny, self._nu
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square (nx, nx), got {A.shape}")
        nx = A.shape[0]
        if B.shape != (nx, nu):
            raise ValueError(f"B must have shape ({nx}, {nu}), got {B.shape}")
        if C.shape != (ny, nx):
            raise ValueError(f"C must have shape ({ny}, {nx}), got {C.shape}")
        if W.shape != (N, ny):
            raise ValueError(f"W must have shape ({N}, {ny}), got {W.shape}")
        inputs = [("A", A), ("B", B), ("C", C), ("W", W)]
        algorithm = self.algorithm
        printed = algorithm == "incremental" and self.incremental_form == "printed"
        y, x_prev, u_prev = self._previous(y, x_prev, u_prev, nx)
        H = _output_powers(A, C, N)
        markov = np.matmul(H[:N], B)  # C A^j B, j = 0..N-1
        if algorithm == "positional":
            F, G = H[1:].reshape(-1, nx), _block_toeplitz(markov)
        else:
            # Eq. (24) sums the increments (23): block (j, k) of G2 is sum_{i=0}^{j-k} C A^i B.
            S = np.cumsum(markov, axis=0)
            G = _block_toeplitz(S)
            # Printed: row j of F2 is sum_{i<=j} C A^i.  Model: F1 C + F2 A^-1 (A - I) = C A^j.
            F = np.cumsum(H[1:], axis=0).reshape(-1, nx) if printed else H[1:].reshape(-1, nx)
        nrow = N * ny
        nU = N * nu
        q = self._q_yw
        # Q_YW is block diagonal: apply q_yw block by block instead of a dense (N ny)^2 product.
        stacked = self._template.copy(order="F")
        stacked[:nrow] = np.matmul(q, G.reshape(N, ny, nU)).reshape(nrow, nU)
        rhs = np.zeros((stacked.shape[0], 1 + nx), order="F")
        QF = np.matmul(q, F.reshape(N, ny, nx)).reshape(nrow, nx)
        rhs[:nrow, 1:] = QF
        if algorithm == "positional":
            rhs[:nrow, 0] = np.dot(W, self._q_ywT).ravel()
        elif printed:
            # Z = W - F1 y - F2 (x_hat - x_prev): the x_hat-free part goes into b0.
            rhs[:nrow, 0] = np.dot(W - y, self._q_ywT).ravel() + np.dot(QF, x_prev)
            inputs += [("y", y), ("x_prev", x_prev), ("u_prev", u_prev)]
        else:
            # Z = W - F x_hat - F2 A^-1 B u_{t-1}, with F2 A^-1 B = S (telescoped, no inverse).
            rhs[:nrow, 0] = np.dot(W - np.dot(S, u_prev), self._q_ywT).ravel()
            inputs.append(("u_prev", u_prev))
        return stacked, rhs, inputs, u_prev

    def factor(self, stacked, rhs, inputs=(), u_prev=None) -> MPCStep:
        """QR of the stacked system (eq. 36-37) and the affine solution, an :class:`MPCStep`.

        ``stacked`` and ``rhs`` come from :meth:`stack` and are overwritten.
        """
        nU = self.N * self._nu
        nx = rhs.shape[1] - 1
        qr, tau, _, info = _dgeqrf(stacked, lwork=8 * nU, overwrite_a=1)
        if info != 0:  # pragma: no cover
            raise np.linalg.LinAlgError(f"dgeqrf failed (info={info})")
        qtb, _, info = _dormqr("L", "T", qr, tau, rhs, lwork=64 * (1 + nx), overwrite_c=1)
        if info != 0:  # pragma: no cover
            raise np.linalg.LinAlgError(f"dormqr failed (info={info})")
        # Every input reaches Q^T b through the Householder vectors or b itself, and NaN/inf
        # propagate through them, so one test here replaces a test per argument.
        if not np.isfinite(qtb).all():
            for name, arr in inputs:
                if not np.isfinite(arr).all():
                    raise ValueError(f"{name} must be finite")
            raise ValueError("setup overflowed: the model or references are too large")
        diag = np.abs(np.diagonal(qr)[:nU])
        if not diag.min() > 1e3 * _EPS * qr.shape[0] * diag.max():
            incremental = self.algorithm == "incremental"
            raise ValueError(
                "the stacked system (33)/(35) is rank deficient: the input weight "
                f"({'q_du' if incremental else 'q_u'}) must make it full column rank"
            )
        # R1 U = c1 (eq. 36) by BLAS ?trsm on the upper triangle of qr (the Householder
        # vectors below it are not read).  Not LAPACK ?trtrs: OpenBLAS runs that one
        # multi-threaded even at this size, and waking its threads costs milliseconds on a
        # loaded machine.
        sol = _dtrsm(1.0, np.asfortranarray(qr[:nU, :nU]), qtb[:nU])
        # b(x_hat) = b0 - Bx x_hat, so Q^T b = [c1; c_z] is affine with these two columns.
        z0 = qtb[nU:, 0].copy()
        Z = np.ascontiguousarray(qtb[nU:, 1:])
        U0 = sol[:nU, 0].copy()
        KU = np.ascontiguousarray(sol[:nU, 1:])
        return MPCStep(self.algorithm, self.N, z0, Z, U0, KU, u_prev)
