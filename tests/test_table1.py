"""Tests of experiments.table1 (Table 1 of the paper reproduced) and experiments.figures.

The runs here use 2 noise seeds, enough to exercise the whole pipeline and the relation
between the measured and the true RMSE (eq. 40 is computed on the *measured* outputs, so it
cannot fall below the measurement noise's own standard deviation r / sqrt(3) = 0.577 mm).
"""

from __future__ import annotations

import json
import re
import time

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from controllers.mpc import MPCWeights
from controllers.policies import MPCPolicy
from experiments import table1
from experiments.io import atomic_outputs
from experiments.table1 import (
    EXPERIMENTS,
    PAPER_RMSE,
    PAPER_SETTINGS,
    band_summary,
    claims,
    env_kwargs,
    format_table,
    implied_true_rmse,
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


def _oracle_episode(algorithm, seed, **kwargs):
    """One episode of Table 1's setting by a plain loop over env.step (not run_episode, not
    containment_episode): measured and true RMSE, torque TV and max, containment per axis."""
    env = gym.make("PKMTrack-v1", **env_kwargs())
    policy = MPCPolicy(env.unwrapped.nominal_model, algorithm=algorithm, N=10,
                       weights=MPCWeights.paper(), seed=seed, **kwargs)
    obs, _ = env.reset(seed=seed)
    meas, true, torques, inside = [], [], [], []
    x = None
    while True:
        action, _ = policy.predict(obs, episode_start=x is None)
        if x is not None:
            d = policy.diagnostics()
            inside.append([d.lower[i] <= x[i] <= d.upper[i] for i in range(6)])
        obs, _, terminated, truncated, info = env.step(action)
        x = np.concatenate([info["true_pose"], info["true_velocity"]])
        meas.append(obs[:3].astype(float) - info["reference"])
        true.append(info["true_pose"] - info["reference"])
        torques.append(info["torque"])
        if terminated or truncated:
            break
    torques = np.array(torques)
    tv = sum(np.abs(torques[k] - (torques[k - 1] if k else 0)).sum() for k in range(len(torques)))
    return {"meas": np.sqrt(np.mean(np.square(meas), axis=0)),
            "true": np.sqrt(np.mean(np.square(true), axis=0)),
            "tv": tv, "max": np.abs(torques).max(),
            "inside": np.mean(inside, axis=0)}


def test_run_table_rows_against_an_independent_loop(small_table):
    assert list(small_table) == ["Exp.1", "Exp.3"]
    for name, row in small_table.items():
        exp = EXPERIMENTS[name]
        assert (row["algorithm"], row["estimate"], row["selection"]) == (
            exp.algorithm, exp.estimate, "center")
        assert row["seeds"] == 2 and row["failures"] == 0
        runs = [_oracle_episode(exp.algorithm, seed) for seed in (0, 1)]
        for key, oracle in (("rmse_measured", "meas"), ("rmse_true", "true")):
            values = np.array([r[oracle] for r in runs])
            np.testing.assert_allclose(row[key], values.mean(axis=0), rtol=1e-9)
            np.testing.assert_allclose(row[key + "_std"], values.std(axis=0, ddof=1), rtol=1e-6)
        assert row["tv_u"] == pytest.approx(np.mean([r["tv"] for r in runs]), rel=1e-9)
        assert row["max_abs_u"] == pytest.approx(np.mean([r["max"] for r in runs]), rel=1e-9)
        np.testing.assert_allclose(row["containment"], np.mean([r["inside"] for r in runs], 0),
                                   rtol=0, atol=1e-12)
        # Ratios and implied values from the paper's numbers, computed here by hand.
        paper = np.array(PAPER_RMSE[name])
        np.testing.assert_allclose(row["ratio"], np.array(row["rmse_measured"]) / paper)
        implied = np.sqrt(paper**2 - 1e-6 / 3)
        np.testing.assert_allclose(row["paper_implied_true"], implied, rtol=1e-12)
        np.testing.assert_allclose(row["ratio_true"], np.array(row["rmse_true"]) / implied)
        assert row["saturation"] == 0.0  # the torque limit is lifted in Table 1


def test_implied_true_rmse_removes_the_noise_floor():
    """Monte Carlo: a tracking error e plus independent U(-r, r) noise; the implied value of
    the measured RMSE recovers the RMSE of e."""
    rng = np.random.default_rng(0)
    e = 3e-4 * np.sin(np.linspace(0, 20, 400_000))[:, None] * np.array([1.0, 0.5, 2.0])
    measured = np.sqrt(np.mean((e + rng.uniform(-1e-3, 1e-3, e.shape)) ** 2, axis=0))
    # Squares: the Monte Carlo error of mean((e + n)^2) is about sqrt(var(n^2) / n_samples)
    # (plus the cross term), var(n^2) = r^4 (1/5 - 1/9) for U(-r, r); allow four of them.
    tol = 4 * np.sqrt((1e-12 * (1 / 5 - 1 / 9) + 4 * np.mean(e**2, axis=0) * 1e-6 / 3)
                      / len(e))
    np.testing.assert_array_less(np.abs(implied_true_rmse(measured) ** 2
                                        - np.mean(e**2, axis=0)), tol)
    # Exp.1 of the paper, by hand: sqrt(0.694^2 - 1/3) = 0.385 (1e-3).
    np.testing.assert_allclose(implied_true_rmse([0.694e-3]), [0.38511e-3], rtol=1e-4)
    assert implied_true_rmse([0.5e-3])[0] == 0.0  # below the noise floor


def test_band_summary_counts_entries():
    table = {n: {"ratio": [1.0, 1.0, 1.0], "incremental_form": "model"}
             for n in ("Exp.1", "Exp.2", "Exp.3", "Exp.4")}
    table["Exp.3"]["ratio"] = [1.2, 1.3, 0.9]  # 1.2 in the target band, 1.3 out, 0.9 in aim
    [line] = band_summary(table)
    assert "incremental model form" in line
    assert "11 of 12 entries within ±25 %" in line and "10 within ±15 %" in line


def test_measured_rmse_is_floored_by_the_measurement_noise(small_table):
    for name, row in small_table.items():
        meas = np.array(row["rmse_measured"])
        true = np.array(row["rmse_true"])
        # Noise std 0.577e-3: a 2-seed, 700-step mean cannot be far below it.
        assert np.all(meas >= 0.5e-3), (name, meas)
        assert np.all(meas > true), (name, meas, true)
        # n_t is drawn after x_t, independently: E[(e + n)^2] = E[e^2] + r^2 / 3.
        np.testing.assert_allclose(meas**2 - true**2, NOISE_VAR, rtol=0.2)


@pytest.mark.slow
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


def _cells(text, name, table_index):
    """The numeric cells of row ``name`` in the ``table_index``-th Markdown table, parsed."""
    tables = [t for t in text.split("\n\n") if t.startswith("| Exp.")]
    line = next(ln for ln in tables[table_index].splitlines() if ln.startswith(f"| {name} |"))
    return [[float(v) for v in re.findall(r"-?\d+\.\d+(?:e[+-]?\d+)?", cell)]
            for cell in line.strip("|").split("|")[1:]]


def test_format_table_reads_back_to_the_numbers(small_table):
    text = format_table(small_table)
    for name, row in small_table.items():
        first = _cells(text, name, 0)
        # RMSE x, y, phi cells: "mean ± std" in 1e-3.
        for axis in range(3):
            mean, std = first[2 + axis]
            assert mean == pytest.approx(1e3 * row["rmse_measured"][axis], abs=5e-4)
            assert std == pytest.approx(1e3 * row["rmse_measured_std"][axis], abs=5e-4)
        assert first[5] == pytest.approx(1e3 * np.array(PAPER_RMSE[name]), abs=5e-4)
        second = _cells(text, name, 1)
        assert second[0] == pytest.approx(1e3 * np.array(row["rmse_true"]), abs=5e-4)
        assert second[2] == pytest.approx(np.array(row["ratio_true"]), abs=5e-3)
        third = _cells(text, name, 2)
        assert [c[0] for c in third[:6]] == pytest.approx(
            100 * np.array(row["containment"]), abs=5e-3)
    # The paper-implied true RMSE of Exp.1, by hand: sqrt(0.694^2 - 1/3), sqrt(0.705^2 - 1/3).
    assert _cells(text, "Exp.1", 1)[1] == pytest.approx([0.385, 0.405, 0.405], abs=5e-4)


MAIN_ROWS = ["Exp.1", "Exp.2", "Exp.3", "Exp.4", "Exp.3p", "Exp.4p"]


def test_main_writes_json_and_markdown(tmp_path, capsys, small_table):
    out = tmp_path / "out"
    tic = time.perf_counter()
    assert table1.main(["--episodes", "2", "--workers", "1", "--out", str(out),
                        "--no-progress", "--experiments", ",".join(MAIN_ROWS)]) == 0
    wall = time.perf_counter() - tic
    printed = capsys.readouterr().out
    with capsys.disabled():
        print(f"\ntable1.main ({len(MAIN_ROWS)} experiments x 2 seeds): {wall:.1f} s")
    data = json.loads((out / "table1.json").read_text())
    assert set(MAIN_ROWS) <= set(data)
    assert len(data["claims"]) == 6
    assert all(isinstance(c["passed"], bool) for c in data["claims"])
    assert data["meta"]["seeds"] == 2 and data["meta"]["settings"]["N"] == 10
    # The JSON of main is the same computation as run_table.
    for name in ("Exp.1", "Exp.3"):
        for key, value in small_table[name].items():
            if key not in TIMING:
                exact = value is None or isinstance(value, str)
                expected = value if exact else pytest.approx(value, rel=1e-12)
                assert data[name][key] == expected, key
    # Claims in the JSON are recomputed from its own numbers.
    table = {k: v for k, v in data.items() if k in EXPERIMENTS}
    assert [c["passed"] for c in data["claims"]] == [ok for _, ok, _ in claims(table)]
    assert data["bands"] == band_summary(table)
    md = (out / "table1.md").read_text()
    for name in MAIN_ROWS:
        assert f"| {name} |" in md
    assert md.count("PASS") + md.count("FAIL") == 6
    assert "PASS" in printed or "FAIL" in printed
    assert sorted(p.name for p in out.iterdir()) == ["table1.json", "table1.md"]


def test_main_without_out_prints_the_table_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert table1.main(["--episodes", "2", "--experiments", "Exp.1", "--no-progress"]) == 0
    assert "| Exp.1 | positional | point |" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [
    ["--episodes", "1"], ["--episodes", "-3"], ["--workers", "0"], ["--experiments", "Exp.9"],
    ["--experiments", "Exp.1,Exp.1"], ["--experiments", "Exp.1", "Exp.2"], ["--seeds", "two"],
    ["--seeds", "20"], ["--seeds", "3-3"], ["--seeds", "0-3", "--episodes", "4"],
])
def test_main_validates_arguments_before_any_work(argv, tmp_path, monkeypatch):
    monkeypatch.setattr(table1, "run_table", lambda *a, **k: pytest.fail("work started"))
    with pytest.raises(SystemExit):
        table1.main([*argv, "--out", str(tmp_path / "o"), "--no-progress"])
    assert not (tmp_path / "o").exists()


def test_main_rejects_a_file_as_out(tmp_path, monkeypatch):
    monkeypatch.setattr(table1, "run_table", lambda *a, **k: pytest.fail("work started"))
    target = tmp_path / "file"
    target.write_text("keep")
    with pytest.raises(SystemExit):
        table1.main(["--out", str(target)])
    assert target.read_text() == "keep"


def _write_all(files: dict) -> None:
    """How table1.main writes its two files (experiments.io.atomic_outputs)."""
    with atomic_outputs(*files) as temps:
        for tmp, text in zip(temps, files.values(), strict=True):
            tmp.write_text(text)


def test_outputs_are_all_or_nothing(tmp_path):
    good = tmp_path / "table1.json"
    good.write_text("old")
    blocker = tmp_path / "sub"
    blocker.write_text("a file where a directory is needed")
    with pytest.raises(FileExistsError):  # a file stands where the folder must go
        _write_all({good: "new", blocker / "table1.md": "new"})
    assert good.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub", "table1.json"]
    _write_all({good: "new", tmp_path / "table1.md": "md"})
    assert good.read_text() == "new" and (tmp_path / "table1.md").read_text() == "md"


def test_printed_rows_ask_for_the_printed_form():
    for name, exp in EXPERIMENTS.items():
        kwargs = exp.policy_kwargs()
        if name.endswith("p"):
            assert kwargs["incremental_form"] == "printed" and exp.algorithm == "incremental"
        else:
            assert "incremental_form" not in kwargs  # the policy's default (model form)
    assert table1.paper_row("Exp.4p") == table1.paper_row("Exp.4*") == "Exp.4"


def test_printed_row_equals_the_printed_policy_and_default_is_model_form():
    row = run_table(seeds=2, workers=1, names=("Exp.3p",), progress=False)["Exp.3p"]
    assert row["incremental_form"] == "printed"
    runs = [_oracle_episode("incremental", seed, incremental_form="printed") for seed in (0, 1)]
    np.testing.assert_allclose(row["rmse_measured"], np.mean([r["meas"] for r in runs], 0),
                               rtol=1e-9)
    env = gym.make("PKMTrack-v1", **env_kwargs())
    assert table1.make_policy(env, "Exp.3").incremental_form == "model"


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


def test_figures_main_writes_every_png_and_no_scratch(tmp_path, capsys):
    from experiments import figures

    out = tmp_path / "figs"
    assert figures.main(["--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        [f"figure{n}_{e.replace('.', '').lower()}.png" for e, n in figures.HISTORY_FIGURES.items()]
        + [f"figure{n}_{e.replace('.', '').lower()}_cost.png"
           for e, n in figures.COST_FIGURES.items()])
    assert all((out / n).read_bytes()[:8] == PNG_MAGIC for n in names)
    with pytest.raises(SystemExit):
        figures.main(["--out", str(out / names[0])])  # a file, not a directory


def test_figures_are_pngs(exp2_rollout, tmp_path):
    from experiments.figures import cost_figure, history_figure

    paths = [history_figure("Exp.2", 4, exp2_rollout, tmp_path),
             cost_figure("Exp.2", 5, exp2_rollout, tmp_path)]
    assert [p.name for p in paths] == ["figure4_exp2.png", "figure5_exp2_cost.png"]
    for p in paths:
        assert p.parent == tmp_path
        head = p.read_bytes()[:8]
        assert head == PNG_MAGIC and p.stat().st_size > 10_000
