"""Tests of experiments.stats against independent oracles: scipy's trimmed mean, the exact
bootstrap distribution of small samples (enumerated), and scipy.stats.bootstrap."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps
from scipy.stats import trim_mean

from experiments.stats import iqm, stratified_bootstrap


def test_iqm_known_values():
    assert iqm(np.arange(1, 9)) == 4.5  # middle half of 1..8: 3, 4, 5, 6
    assert iqm(np.arange(1, 11)) == 5.5  # 2 cut from each end: 3..8
    assert iqm([7.0]) == 7.0
    assert iqm([1.0, 3.0]) == 2.0
    assert iqm([5.0, 1.0, 100.0, 2.0, 3.0, 4.0, -50.0, 6.0]) == 3.5  # outliers ignored


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=60))
def test_iqm_is_the_25_percent_trimmed_mean(values):
    v = np.array(values)
    assert iqm(v) == trim_mean(v, 0.25)
    assert iqm(v[::-1]) == pytest.approx(iqm(v), rel=1e-12, abs=1e-9)
    slack = 1e-12 * np.abs(v).max()
    assert v.min() - slack <= iqm(v) <= v.max() + slack


@pytest.mark.parametrize("bad", [[], [1.0, np.nan], [np.inf], ["a"], None])
def test_iqm_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="values"):
        iqm(bad)


def _exact_percentiles(scores: np.ndarray, statistic, q) -> np.ndarray:
    """Percentiles of the exact stratified-bootstrap distribution: every way of drawing the
    runs of each task with replacement, enumerated (feasible for tiny matrices)."""
    runs, tasks = scores.shape
    draws = list(itertools.product(range(runs), repeat=runs))  # one task's resamples
    values = [statistic(np.column_stack([scores[list(d), t] for t, d in enumerate(combo)]))
              for combo in itertools.product(draws, repeat=tasks)]
    return np.percentile(values, q)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stratified_bootstrap_matches_the_exact_distribution(seed):
    rng = np.random.default_rng(seed)
    scores = rng.normal(size=(3, 2)) * [1.0, 5.0]  # 3 runs x 2 tasks: 27^2 = 729 resamples
    exact = _exact_percentiles(scores, np.mean, [2.5, 97.5])
    lo, hi = stratified_bootstrap(scores, np.mean, samples=20_000, seed=seed)
    width = exact[1] - exact[0]
    assert lo == pytest.approx(exact[0], abs=0.03 * width)
    assert hi == pytest.approx(exact[1], abs=0.03 * width)


def test_stratified_bootstrap_resamples_within_tasks_only():
    # Every task constant across runs: any within-task resample keeps every value, so the
    # interval has zero width however different the tasks are; a bootstrap that pooled the
    # cells would spread it.
    scores = np.array([[0.0, 10.0], [0.0, 10.0], [0.0, 10.0]])
    assert stratified_bootstrap(scores, np.mean, samples=300) == (5.0, 5.0)
    # One run per task: nothing to resample.
    assert stratified_bootstrap(np.array([[1.0, 2.0, 9.0]]), np.mean, samples=50) == (4.0, 4.0)


def test_one_task_agrees_with_scipy_bootstrap():
    data = np.random.default_rng(3).normal(10.0, 2.0, 40)
    lo, hi = stratified_bootstrap(data[:, None], np.mean, samples=20_000, seed=1)
    ref = sps.bootstrap((data,), np.mean, n_resamples=20_000, method="percentile",
                        random_state=np.random.default_rng(2)).confidence_interval
    se = data.std(ddof=1) / np.sqrt(len(data))
    assert lo == pytest.approx(ref.low, abs=0.1 * se)
    assert hi == pytest.approx(ref.high, abs=0.1 * se)
    assert stratified_bootstrap(data, np.mean, samples=500) == \
        stratified_bootstrap(data[:, None], np.mean, samples=500)  # (runs,) is one task
    assert stratified_bootstrap(data, np.mean, samples=500, seed=7) == \
        stratified_bootstrap(data, np.mean, samples=500, seed=7)  # seeded


def test_runs_are_the_unit_of_resampling():
    """With training seeds as runs the spread between seeds sets the interval; resampling
    episodes within fixed seeds (the transposed matrix) gives an interval that only reflects
    the episode noise.  (The board goes further and bootstraps the per-seed means, one task
    per track: tests/test_board_stats.py.)"""
    rng = np.random.default_rng(0)
    seed_means = np.array([4.86, 2.11, 1.44])
    runs, tasks = 3, 20
    scores = seed_means[:, None] + 0.05 * rng.normal(size=(runs, tasks))
    lo, hi = stratified_bootstrap(scores, np.mean, samples=5000)
    lo_t, hi_t = stratified_bootstrap(scores.T, np.mean, samples=5000)
    # Normal theory: each task's resampled mean has variance var_pop(runs) / runs, and the
    # tasks are resampled independently.
    half = 1.96 * np.sqrt(np.mean(scores.var(axis=0)) / (runs * tasks))
    assert lo == pytest.approx(scores.mean() - half, abs=0.1 * half)
    assert hi == pytest.approx(scores.mean() + half, abs=0.1 * half)
    assert hi_t - lo_t < 0.1 * (hi - lo)


@pytest.mark.parametrize("kwargs, match", [
    ({"scores": np.zeros((2, 2, 2))}, "shape"),
    ({"scores": [[1.0, np.nan]]}, "NaN"),
    ({"scores": []}, "empty"),
    ({"scores": [1.0, 2.0], "samples": 0}, "samples"),
    ({"scores": [1.0, 2.0], "samples": 2.5}, "samples"),
    ({"scores": [1.0, 2.0], "confidence": 1.0}, "confidence"),
])
def test_stratified_bootstrap_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        stratified_bootstrap(statistic=np.mean, **kwargs)


def test_issue_10_fixture_interval():
    """SAC's committed per-episode RMSEs (3 training seeds x 20 episodes): resampling seeds
    independently within each episode gives [2.42, 3.19]; the transposed unit gave the
    committed [2.796, 2.809]; the board's unit now — one task, the per-seed means
    resampled — spans the seeds' means, as wide as their spread."""
    import json
    from pathlib import Path

    data = json.loads((Path(__file__).parent / "data" / "sac_paper_rmse_mm.json").read_text())
    scores = np.array(data["scores"])
    assert scores.shape == (3, 20)
    lo, hi = stratified_bootstrap(scores, np.mean, samples=20_000)
    assert lo == pytest.approx(2.42, abs=0.03) and hi == pytest.approx(3.19, abs=0.03)
    lo_t, hi_t = stratified_bootstrap(scores.T, np.mean, samples=20_000)
    assert lo_t == pytest.approx(2.796, abs=0.003) and hi_t == pytest.approx(2.809, abs=0.003)
    seeds = scores.mean(axis=1)
    assert stratified_bootstrap(seeds, np.mean) == (seeds.min(), seeds.max())


@pytest.mark.parametrize("shape", [(20, 1), (3, 7), (1, 5)])
def test_vectorised_statistics_equal_the_generic_path(shape):
    """np.mean and iqm reduce all replicates in one call; a wrapper takes the generic
    per-replicate path: the intervals are identical."""
    x = np.random.default_rng(5).normal(size=shape)
    assert stratified_bootstrap(x, np.mean) == stratified_bootstrap(x, lambda m: np.mean(m))
    assert stratified_bootstrap(x, iqm) == stratified_bootstrap(x, lambda m: iqm(m))
    np.testing.assert_array_equal(iqm(x, axis=0), trim_mean(x, 0.25, axis=0))
