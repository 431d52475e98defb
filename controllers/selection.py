"""Choice of the point estimate inside the set estimate (18), paper Sec. 4.3.

The loss vector of one MPC step is affine in the point, ``c_z(x) = z0 - Z x`` (eq. 37), so a
strategy only needs ``(Z, z0)`` and the box: it evaluates ``J = ||c_z||^2`` at candidate points
(``center``, ``vertices``, ``grid:k``, ``random:m``) or minimises it exactly (``optimal``, by
:func:`controllers.bvls.bvls`).  :meth:`controllers.mpc.MPCStep.select` is the usual entry.
"""

from __future__ import annotations

import functools

import numpy as np

from controllers.bvls import bvls_unchecked

__all__ = ["STRATEGIES", "parse_strategy", "select_point", "costs"]

STRATEGIES = ("center", "vertices", "grid:k", "random:m", "optimal")
_MAX_GRID = 1_000_000
_CHUNK = 1 << 15  # candidate points per cost block: bounds memory for large grids


@functools.lru_cache(maxsize=16)
def _sign_table(nx):
    """All 2^nx sign vectors, shape (2^nx, nx), entries +-1 (read-only)."""
    bits = (np.arange(1 << nx)[:, None] >> np.arange(nx)[None, :]) & 1
    table = 2.0 * bits - 1.0
    table.setflags(write=False)
    return table


_sign_table(6)  # the paper's nx = 6: built once at import


def parse_strategy(strategy, nx: int | None = None) -> tuple[str, int | None]:
    """``(name, count)`` of a strategy string (see :func:`select_point`), else ValueError.

    With ``nx`` given, a grid of more than 1e6 points is rejected here as well.
    """
    if not isinstance(strategy, str):
        raise ValueError(f"strategy must be a string; valid: {', '.join(STRATEGIES)}")
    name, sep, arg = strategy.partition(":")
    if name in ("center", "vertices", "optimal") and not sep:
        return name, None
    if name in ("grid", "random") and sep:
        try:
            count = int(arg)
        except ValueError:
            count = None
        if count is not None:
            if name == "grid" and count < 2:
                raise ValueError(f"strategy grid:k needs k >= 2, got {strategy!r}")
            if name == "random" and count < 1:
                raise ValueError(f"strategy random:m needs m >= 1, got {strategy!r}")
            if name == "grid" and nx is not None and count ** nx > _MAX_GRID:
                raise ValueError(f"strategy grid:{count} gives {count ** nx} points "
                                 f"> {_MAX_GRID}")
            return name, count
    raise ValueError(f"unknown strategy {strategy!r}; valid: {', '.join(STRATEGIES)}")


def _cost_block(ZT, z0, p):
    E = np.dot(p, ZT)  # = Z x for every row: the only product per candidate
    E -= z0
    return np.einsum("ij,ij->i", E, E)


def costs(ZT, z0, points):
    """``||z0 - Z x||^2`` for every row ``x`` of ``points`` (k, nx); ``ZT = Z.T`` contiguous."""
    k = points.shape[0]
    if k <= _CHUNK:
        return _cost_block(ZT, z0, points)
    out = np.empty(k)
    for start in range(0, k, _CHUNK):
        out[start:start + _CHUNK] = _cost_block(ZT, z0, points[start:start + _CHUNK])
    return out


def select_point(Z, z0, lo, hi, strategy, rng=None, ZT=None):
    """Point of the box ``[lo, hi]`` chosen by ``strategy`` and its cost ``||z0 - Z x||^2``.

    Parameters
    ----------
    Z : ndarray, shape (m, nx)
    z0 : ndarray, shape (m,)
        The affine loss vector ``c_z(x) = z0 - Z x`` (eq. 37).
    lo, hi : ndarray, shape (nx,)
        Validated box (eq. 18), ``lo <= hi``.
    strategy : str
        ``"center"`` (eq. 19), ``"vertices"`` (2^nx corners and the centre),
        ``"grid:k"`` (k points per axis including the bounds, k >= 2, k^nx <= 1e6),
        ``"random:m"`` (m uniform points from ``rng`` and the centre) or ``"optimal"``
        (exact minimiser over the box, :func:`controllers.bvls.bvls`).
    rng : numpy.random.Generator, optional
        Required by ``"random:m"``.
    ZT : ndarray, shape (nx, m), optional
        ``Z.T`` in C order, if the caller has it.

    Returns
    -------
    point : ndarray, shape (nx,)
    J : float
    """
    name, count = parse_strategy(strategy)
    nx = Z.shape[1]
    if name == "optimal":
        x = bvls_unchecked(Z, z0, lo, hi)
        r = z0 - np.dot(Z, x)
        return x, float(np.dot(r, r))
    c = 0.5 * (lo + hi)
    if name == "center":
        r = z0 - np.dot(Z, c)
        return c, float(np.dot(r, r))
    if ZT is None:
        ZT = np.ascontiguousarray(Z.T)
    if name == "vertices":
        # Corners are taken from lower/upper themselves: c +- rad can round out of the box.
        pts = np.vstack((c, np.where(_sign_table(nx) > 0, hi, lo)))
    elif name == "random":
        if rng is None:
            raise ValueError("rng (numpy.random.Generator) is required for 'random:m'")
        pts = np.vstack((c, rng.uniform(lo, hi, size=(count, nx))))
    else:
        return _select_grid(ZT, z0, lo, hi, count)
    J = costs(ZT, z0, pts)
    i = int(np.argmin(J))
    return pts[i].copy(), float(J[i])


def _select_grid(ZT, z0, lo, hi, k):
    nx = lo.shape[0]
    total = k ** nx
    if total > _MAX_GRID:
        raise ValueError(f"strategy grid:{k} gives {k}^{nx} = {total} points > {_MAX_GRID}")
    axis = lo + (hi - lo) * (np.arange(k) / (k - 1))[:, None]  # (k, nx), exact bounds
    axis[-1] = hi
    radix = k ** np.arange(nx)
    best_J = np.inf
    best = None
    # Mixed-radix enumeration in blocks keeps memory at O(_CHUNK nx) for large grids.
    for start in range(0, total, _CHUNK):
        digits = (np.arange(start, min(start + _CHUNK, total))[:, None] // radix) % k
        pts = axis[digits, np.arange(nx)]
        J = _cost_block(ZT, z0, pts)
        i = int(np.argmin(J))
        if J[i] < best_J:
            best_J = float(J[i])
            best = pts[i].copy()
    return best, best_J
