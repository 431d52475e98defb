"""Tests of experiments.kalman_tuning: the score, the search and its CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import kalman_tuning
from experiments.kalman_tuning import ERROR_SCALE, score, search


def test_score_normalises_each_axis_and_fails_on_termination():
    ok = [{"failed": False, "rmse_true": [5e-4, 1e-3, 2e-3]},
          {"failed": False, "rmse_true": [1e-3, 1e-3, 1e-3]}]
    # By hand: (0.1 + 0.2 + 0.2) and (0.2 + 0.2 + 0.1), mean 0.5.
    assert score(ok, ERROR_SCALE) == pytest.approx(0.5, rel=1e-12)
    assert score([*ok, {"failed": True, "rmse_true": [0, 0, 0]}], ERROR_SCALE) == float("inf")


def test_search_refines_around_the_best_point(monkeypatch):
    calls = []

    def fake(policy, scale, seeds):
        calls.append(scale)
        p, v = np.log10(scale)
        # A bowl with its minimum at (1, 3) exponents.
        return {"policy": policy, "process_scale": list(scale), "failures": 0,
                "score": (p - 1) ** 2 + (v - 3) ** 2, "rmse_true": [0.0, 0.0, 0.0]}

    monkeypatch.setattr(kalman_tuning, "_evaluate", fake)
    rows = search("mpc-positional-kalman-point", [0, 2], [2, 4], seeds=[100])
    best = min(rows, key=lambda r: r["score"])
    assert best["exponents"] == [1, 3]
    # 4 coarse points, then the 3 x 3 neighbourhood of a coarse best, without repeats.
    assert len(calls) == len(set(calls)) == len(rows)
    assert len(rows) == 4 + 9 - 1


def test_cli_validates_before_any_work(tmp_path, monkeypatch):
    monkeypatch.setattr(kalman_tuning, "search", lambda *a, **k: pytest.fail("ran"))
    for argv in (["--seeds", "20000-20000"], ["--seeds", "100,100"], ["--seeds", "100", "101"],
                 ["--seeds", "100"], ["--workers", "0"],
                 ["--pose-exponents", "a,b"], ["--velocity-exponents", ""],
                 ["--entries", "zero"], ["--entries", "mpc-incremental-kalman-point"]):
        with pytest.raises(SystemExit):
            kalman_tuning.main([*argv, "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_cli_runs_a_tiny_search_and_writes_both_files(tmp_path, capsys):
    out = tmp_path / "tuning"
    assert kalman_tuning.main(["--entries", "computed-torque", "--pose-exponents", "0",
                               "--velocity-exponents", "0,3", "--seeds", "100-100",
                               "--no-refine", "--out", str(out), "--no-progress"]) == 0
    data = json.loads((out / "kalman_tuning.json").read_text())
    rows = data["results"]["computed-torque"]
    assert [r["exponents"] for r in rows] == [[0, 0], [0, 3]]
    assert all(np.isfinite(r["score"]) and r["failures"] == 0 for r in rows)
    md = (out / "kalman_tuning.md").read_text()
    assert "| 1e0 |" in md and "Best:" in md
    assert not list(out.glob("*.tmp"))
    assert "computed-torque" in capsys.readouterr().out


@pytest.mark.slow
def test_the_search_runs_on_several_workers_with_the_same_rows(tmp_path):
    """--workers accepted only 1; the grid points are campaign jobs now."""
    argv = ["--entries", "computed-torque", "--pose-exponents", "0", "--velocity-exponents",
            "0,3", "--seeds", "100-100", "--no-refine", "--no-progress"]
    rows = []
    for workers in ("1", "2"):
        out = tmp_path / workers
        assert kalman_tuning.main([*argv, "--workers", workers, "--out", str(out)]) == 0
        rows.append(json.loads((out / "kalman_tuning.json").read_text())["results"])
    assert rows[0] == rows[1]


def test_the_tuned_mpc_is_the_positional_kalman_mpc_with_the_given_inflation():
    """The policy of docs/tuning.md, built by its registry name (or its old one)."""
    import gymnasium as gym

    from controllers import registry

    env = gym.make("PKMTrack-v1")
    obs, _ = env.reset(seed=100)
    policy = registry.make(kalman_tuning.POLICIES[0], env, seed=0, process_scale=(1e2, 1e4))
    assert (policy.algorithm, policy.estimate, policy.filter) == ("positional", "point",
                                                                  "kalman")
    policy.predict(obs)
    assert policy._rows[0].estimator.process_scale == (1e2, 1e4)
    ct = registry.make(kalman_tuning.POLICIES[1], env, seed=0, process_scale=(1e2, 1e4))
    assert ct.process_scale == (1e2, 1e4)


def test_the_untuned_mpc_reproduces_docs_tuning_md():
    """The (1, 1) cell of the MPC table in docs/tuning.md: score 0.1173, true RMSE 0.277,
    0.158, 0.303 (1e-3 m, m, rad) on seeds 100-104."""
    row = kalman_tuning._evaluate("mpc-kalman", (1.0, 1.0), [100, 101, 102, 103, 104])
    assert round(row["score"], 4) == 0.1173
    assert [round(1e3 * v, 3) for v in row["rmse_true"]] == [0.277, 0.158, 0.303]
