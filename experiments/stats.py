"""Aggregate statistics of the studies: the interquartile mean and rliable's stratified
bootstrap confidence intervals (Agarwal et al., "Deep RL at the edge of the statistical
precipice", NeurIPS 2021).

Scores are a matrix ``(runs, tasks)``.  rliable's convention, used by the leaderboard: one
track is one task, and a run's score on it is the mean over its evaluation episodes;

* a learned agent — runs are its independent **training seeds**;
* a controller without training randomness — runs are the **noise seeds** of its
  episodes (one episode each).

On one track (one task, ``scores[:, None]`` or a 1-D array) the stratified bootstrap is the
plain percentile bootstrap over the runs: the board's per-track intervals.  Over the tracks
(the board's overall section) the runs are resampled within each track.

The bootstrap resamples runs with replacement *independently within each task* (the
stratified bootstrap), applies ``statistic`` to the resampled matrix and reports the
percentile interval.  This is the resampling of rliable's ``StratifiedBootstrap``
(``task_bootstrap=False``: one run index drawn per (run, task) cell, the task kept) and of
its ``get_interval_estimates(..., method="percentile")``.  rliable itself is not used: it
builds on ``arch``, which fails to import with pandas 3 (arch 7.2.0 + pandas 3.1.2:
``TypeError: deprecate_kwarg() missing 1 required positional argument``); the tests check
this implementation against the exact bootstrap distribution (enumerated) and against
``scipy.stats.bootstrap``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["iqm", "stratified_bootstrap", "BOOTSTRAP_SAMPLES"]

#: Bootstrap replicates of the leaderboard's intervals.
BOOTSTRAP_SAMPLES = 2000


def _finite(values, name: str) -> np.ndarray:
    try:
        x = np.asarray(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numbers, got {values!r}") from exc
    if x.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contains NaN or inf")
    return x


def iqm(values, axis: int | None = None):
    """Interquartile mean: ``scipy.stats.trim_mean(x, 0.25)``, the mean of the middle 50 %
    (rliable's recommended aggregate) — of all values (a float), or along ``axis`` (an
    array).  ``ValueError`` on empty or non-finite values."""
    x = _finite(values, "values")
    if axis is None:
        return float(_trim_mean(x.ravel(), 0.25))
    return _trim_mean(x, 0.25, axis=axis)


def _trim_mean(*args, **kwargs):
    """``scipy.stats.trim_mean``, imported when first needed (scipy.stats takes ~1-2 s to
    import: every ``--help`` would pay it)."""
    from scipy.stats import trim_mean

    return trim_mean(*args, **kwargs)


#: Statistics with a form that reduces each row of a (replicates, values) stack at once.
_VECTORISED: dict = {np.mean: lambda a: a.mean(axis=1), iqm: lambda a: iqm(a, axis=1)}


def stratified_bootstrap(scores, statistic: Callable[[np.ndarray], float] = np.mean,
                         samples: int = BOOTSTRAP_SAMPLES, seed: int = 0,
                         confidence: float = 0.95) -> tuple[float, float]:
    """Percentile confidence interval of ``statistic`` by rliable's stratified bootstrap.

    Parameters
    ----------
    scores : array (runs, tasks) — or (runs,), read as one task.  Finite.
    statistic : maps a resampled (runs, tasks) matrix to a number (``np.mean`` and
        :func:`iqm` aggregate over all entries).
    samples : bootstrap replicates (≥ 1).
    seed : seed of the ``numpy.random.Generator`` that draws the replicates.
    confidence : in (0, 1); the interval is [(1-c)/2, (1+c)/2] percentiles.
    """
    x = _finite(scores, "scores")
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"scores must be (runs, tasks), got shape {x.shape}")
    if isinstance(samples, bool) or not isinstance(samples, int | np.integer) or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    runs, tasks = x.shape
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, runs, size=(samples, runs, tasks))  # runs resampled per task
    resampled = x[rows, np.arange(tasks)]  # (samples, runs, tasks)
    if statistic in _VECTORISED:  # one call over all replicates instead of `samples` calls
        stats = _VECTORISED[statistic](resampled.reshape(samples, -1))
    else:
        stats = np.array([statistic(r) for r in resampled], dtype=float)
    alpha = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(stats, [alpha, 100.0 - alpha])
    return float(lo), float(hi)
