"""Tests of experiments.table1 (Table 1 of the paper reproduced) and experiments.figures.

The runs here use 2 noise seeds, enough to exercise the whole pipeline and the relation
between the measured and the true RMSE (eq. 40 is computed on the *measured* outputs, so it
cannot fall below the measurement noise's own standard deviation r / sqrt(3) = 0.577 mm).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from experiments import table1
from experiments.table1 import (
    EXPERIMENTS,
    PAPER_RMSE,
    PAPER_SETTINGS,
    claims,
    format_table,
    run_table,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
NOISE_VAR = PAPER_SETTINGS["r"] ** 2 / 3.0  # variance of U(-r, r)
TIMING = {"median_solve_time"}


@pytest.fixture(scope="module")
def small_table():
    tic = time.perf_counter()
    table = run_table(seeds=2, workers=1, names=("Exp.1", "Exp.3"), progress=False)
    print(f"\nrun_table(2 seeds, Exp.1 + Exp.3): {time.perf_counter() - tic:.1f} s")
    return table


def test_run_table_rows(small_table):
    assert list(small_table) == ["Exp.1", "Exp.3"]
    for name, row in small_table.items():
        algorithm, estimate, _ = EXPERIMENTS[name]
        assert row["algorithm"] == algorithm and row["estimate"] == estimate
        assert row["selection"] == "center"
        assert row["seeds"] == 2
        for key in ("rmse_measured", "rmse_true", "rmse_measured_std", "rmse_true_std"):
            assert len(row[key]) == 3 and all(np.isfinite(row[key])), key
        assert all(s >= 0 for s in row["rmse_measured_std"])
        assert row["paper"] == PAPER_RMSE[name]
        np.testing.assert_allclose(row["ratio"],
                                   np.array(row["rmse_measured"]) / np.array(PAPER_RMSE[name]),
                                   rtol=1e-12)
        assert row["failures"] == 0
        assert row["mean_cost"] >= 0 and row["median_solve_time"] > 0
        assert row["max_abs_u"] > 0 and row["tv_u"] > 0


def test_measured_rmse_is_floored_by_the_measurement_noise(small_table):
    for name, row in small_table.items():
        meas = np.array(row["rmse_measured"])
        true = np.array(row["rmse_true"])
        # Noise std 0.577e-3: a 2-seed, 700-step mean cannot be far below it.
        assert np.all(meas >= 0.5e-3), (name, meas)
        assert np.all(meas > true), (name, meas, true)
        # n_t is drawn after x_t, independently: E[(e + n)^2] = E[e^2] + r^2 / 3.
        np.testing.assert_allclose(meas**2 - true**2, NOISE_VAR, rtol=0.2)


def test_run_table_is_deterministic_across_worker_counts(small_table):
    again = run_table(seeds=2, workers=2, names=("Exp.1",), progress=False)["Exp.1"]
    for key, value in small_table["Exp.1"].items():
        if key not in TIMING:
            assert again[key] == value, key


def _row(meas, cost):
    return {"rmse_measured": list(meas), "mean_cost": cost}


def test_claims_follow_the_numbers():
    good = {
        "Exp.1": _row([0.70e-3, 0.71e-3, 0.72e-3], 2.0),
        "Exp.2": _row([0.71e-3, 0.72e-3, 0.73e-3], 1.0),
        "Exp.3": _row([0.62e-3, 0.63e-3, 0.66e-3], 3.0),
        "Exp.4": _row([0.63e-3, 0.64e-3, 0.67e-3], 2.5),
    }
    verdicts = claims(good)
    assert len(verdicts) == 6
    assert all(isinstance(ok, bool) and ok for _, ok, _ in verdicts), verdicts
    assert all(isinstance(c, str) and isinstance(why, str) for c, _, why in verdicts)

    bad = {
        # Exp.3 worse than Exp.1 on y: claim 1 fails; Exp.2 costs more than Exp.1: claim 3.
        "Exp.1": _row([0.70e-3, 0.71e-3, 0.72e-3], 1.0),
        "Exp.2": _row([0.90e-3, 0.72e-3, 0.73e-3], 2.0),  # x 29 % off Exp.1: claim 4 fails
        "Exp.3": _row([0.62e-3, 0.75e-3, 0.66e-3], 3.0),
        "Exp.4": _row([0.63e-3, 0.64e-3, 0.67e-3], 2.5),
    }
    result = [ok for _, ok, _ in claims(bad)]
    # Order: inc<pos (1 vs 3), inc<pos (2 vs 4), cost (2 vs 1), 5 % (2 vs 1), cost (4 vs 3),
    # 5 % (4 vs 3; Exp.3's y is 15 % above Exp.4's).
    assert result == [False, True, False, False, True, False]
    # Ties are not "below".
    tie = dict(good, **{"Exp.3": _row(good["Exp.1"]["rmse_measured"], 3.0)})
    assert claims(tie)[0][1] is False


def test_format_table(small_table):
    text = format_table(small_table)
    lines = text.splitlines()
    for name, row in small_table.items():
        first = next(ln for ln in lines if ln.startswith(f"| {name} | {row['algorithm']}"))
        assert f"{1e3 * row['rmse_measured'][0]:.3f}" in first
        assert ", ".join(f"{1e3 * v:.3f}" for v in PAPER_RMSE[name]) in first
        second = [ln for ln in lines if ln.startswith(f"| {name} |")][1]
        assert ", ".join(f"{1e3 * v:.3f}" for v in row["rmse_true"]) in second


def test_main_writes_json_and_markdown(tmp_path, capsys, small_table):
    out = tmp_path / "out"
    tic = time.perf_counter()
    assert table1.main(["--seeds", "2", "--workers", "1", "--out", str(out),
                        "--no-progress"]) == 0
    wall = time.perf_counter() - tic
    printed = capsys.readouterr().out
    with capsys.disabled():
        print(f"\ntable1.main (6 experiments x 2 seeds): {wall:.1f} s")
    data = json.loads((out / "table1.json").read_text())
    assert set(EXPERIMENTS) <= set(data)
    assert len(data["claims"]) == 6
    assert all(isinstance(c["passed"], bool) for c in data["claims"])
    assert data["meta"]["seeds"] == 2 and data["meta"]["settings"]["N"] == 10
    # The JSON of main is the same computation as run_table.
    for name in ("Exp.1", "Exp.3"):
        for key, value in small_table[name].items():
            if key not in TIMING:
                expected = value if isinstance(value, str) else pytest.approx(value, rel=1e-12)
                assert data[name][key] == expected, key
    # Claims in the JSON are recomputed from its own numbers.
    table = {k: v for k, v in data.items() if k in EXPERIMENTS}
    assert [c["passed"] for c in data["claims"]] == [ok for _, ok, _ in claims(table)]
    md = (out / "table1.md").read_text()
    for name in EXPERIMENTS:
        assert f"| {name} |" in md
    assert md.count("PASS") + md.count("FAIL") == 6
    assert "PASS" in printed or "FAIL" in printed
    assert not (out / "table1.md.tmp").exists()


def test_main_rejects_one_seed(tmp_path):
    with pytest.raises(SystemExit):
        table1.main(["--seeds", "1", "--out", str(tmp_path), "--no-progress"])
    assert not (tmp_path / "table1.json").exists()


# ----------------------------------------------------------------------------- figures
@pytest.fixture(scope="module")
def exp2_rollout():
    import matplotlib

    matplotlib.use("Agg")
    from experiments.figures import _rollout

    return _rollout("Exp.2", 0)


def test_rollout_data(exp2_rollout):
    from experiments.figures import COST_TIMES

    t, true_err, meas_err, torque, snapshots = exp2_rollout
    assert t.shape == (700,) and true_err.shape == meas_err.shape == (700, 3)
    assert torque.shape == (700, 4)
    np.testing.assert_allclose(np.diff(t), 0.01)
    assert sorted(snapshots) == pytest.approx(list(COST_TIMES))
    for costs, chosen, optimum in snapshots.values():
        assert costs.shape == (65,)  # the centre and the 2^6 box corners
        # Exp. 2 picks the best of these candidates; the BVLS box minimum is never above it.
        assert chosen == pytest.approx(costs.min(), rel=1e-9)
        assert optimum <= chosen * (1 + 1e-12)


def test_figures_are_pngs(exp2_rollout, tmp_path):
    from experiments.figures import cost_figure, history_figure

    paths = [history_figure("Exp.2", 4, exp2_rollout, tmp_path),
             cost_figure("Exp.2", 5, exp2_rollout, tmp_path)]
    assert [p.name for p in paths] == ["figure4_exp2.png", "figure5_exp2_cost.png"]
    for p in paths:
        assert p.parent == tmp_path
        head = p.read_bytes()[:8]
        assert head == PNG_MAGIC and p.stat().st_size > 10_000
