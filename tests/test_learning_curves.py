"""Tests of experiments.learning_curves: reading the training logs, aggregating over seeds,
the reference lines (the board's scaled RMSE), legacy runs, and the files it writes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from experiments import learning_curves as lc

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def write_curve(path: Path, steps, rmse, column: str = lc.RMSE) -> None:
    """A ``learning_curve.csv`` as experiments.train writes it (``column``: the metric; the
    legacy runs have ``mean_rmse_true_mm`` instead)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["timesteps", "mean_return", "std_return", "mean_length", column,
                    "wall_time_s"])
        for t, r in zip(steps, rmse, strict=True):
            w.writerow([t, 600.0, 1.0, 700.0, r, 1.0])


def write_metadata(run: Path, **meta) -> None:
    run.mkdir(parents=True, exist_ok=True)
    (run / "metadata.json").write_text(json.dumps(meta))


def fake_board(**overrides) -> dict:
    """A board's paper track: scaled true RMSE per entry (and a per-axis RMSE in mm whose
    mean differs, so that a curve on the wrong metric would show)."""
    entries = {"mpc-incremental-point": 0.2, "mpc-positional-point": 0.3, "task-space-pd": 0.7,
               "computed-torque": 0.5, "zero": 9.0, "ppo": 1.0, **overrides}
    return {"tracks": {"paper": {n: {"rmse_true_scaled": v, "rmse_true_mm": [10 * v] * 3}
                                 for n, v in entries.items()}}}


@pytest.fixture
def agents(tmp_path):
    root = tmp_path / "agents"
    for k, final in enumerate([0.9, 1.1, 1.0]):  # three seeds, RL Zoo's layout
        write_curve(root / "sac" / f"PKMTrackRandomError-v0_{k + 1}" / "learning_curve.csv",
                    [10_000, 20_000, 30_000], [5.0, 2.0, final])
    # an earlier-format run directory with an extra evaluation step the others lack
    for k in range(2):
        write_curve(root / "td3" / f"seed{k}" / "learning_curve.csv",
                    [10_000, 20_000, 25_000][: 3 - k], [4.0 + k, 3.0, 2.0][: 3 - k])
    return root


def test_aggregate_is_the_mean_over_seeds_with_an_interval_around_it(agents):
    curves, _, legacy = lc.build(agents, fake_board())
    assert legacy == []
    sac = curves["sac"]
    assert sac["timesteps"] == [10_000, 20_000, 30_000]
    np.testing.assert_allclose(sac["mean"], [5.0, 2.0, 1.0])
    assert sac["ci_low"][-1] < 1.0 < sac["ci_high"][-1]
    assert 0.9 <= sac["ci_low"][-1] and sac["ci_high"][-1] <= 1.1  # inside the seeds' range
    assert sac["ci_low"][0] == sac["ci_high"][0] == 5.0  # identical seeds: no spread
    # only the steps every run evaluated
    assert curves["td3"]["timesteps"] == [10_000, 20_000]
    np.testing.assert_allclose(curves["td3"]["per_run"], [[4.0, 3.0], [5.0, 3.0]])


def test_reference_lines_pick_the_reference_exp1_and_the_best_classical():
    lines = lc.reference_lines(fake_board())
    assert list(lines.values()) == pytest.approx([0.2, 0.3, 0.45, 0.5])
    assert "computed-torque" in list(lines)[3]  # best classical by the mean of the axes
    lines = lc.reference_lines(fake_board(**{"computed-torque": 0.8}))
    assert "task-space-pd" in list(lines)[3]


def test_reference_lines_read_the_old_and_the_new_entry_names():
    """A board from before the naming grammar (fake_board) and one after give the same lines,
    each labelled with the board's own names."""
    old = lc.reference_lines(fake_board())
    board = fake_board()
    paper = board["tracks"]["paper"]
    paper["mpc-incremental-set-point"] = paper.pop("mpc-incremental-point")
    paper["mpc-positional-set-point"] = paper.pop("mpc-positional-point")
    new = lc.reference_lines(board)
    assert list(new.values()) == list(old.values())
    assert "mpc-positional-point" in list(old)[1] and "mpc-positional-set-point" in list(new)[1]


def test_a_board_without_the_needed_entries_is_refused():
    board = fake_board()
    del board["tracks"]["paper"]["mpc-positional-point"]
    with pytest.raises(ValueError, match="mpc-positional-point"):
        lc.reference_lines(board)
    with pytest.raises(ValueError, match="paper"):
        lc.reference_lines({"tracks": {}})


@pytest.mark.parametrize("content, message", [
    ("", "no evaluation rows"),
    ("timesteps,mean_return\n10,1.0\n", "missing column"),
    (f"timesteps,{lc.RMSE}\n10,abc\n", "not a number"),
    (f"timesteps,{lc.RMSE}\n10,nan\n", "finite"),
    (f"timesteps,{lc.RMSE}\n10,-1\n", "finite"),
    (f"timesteps,{lc.RMSE}\n20,1\n10,1\n", "increasing"),
])
def test_a_bad_curve_file_is_named_in_the_error(tmp_path, content, message):
    path = tmp_path / "learning_curve.csv"
    path.write_text(content)
    with pytest.raises(ValueError, match=message) as info:
        lc.read_curve(path)
    assert str(path) in str(info.value)


def test_main_writes_one_figure_per_algorithm_and_a_combined_one(agents, tmp_path, capsys):
    board = tmp_path / "board.json"
    board.write_text(json.dumps(fake_board()))
    out = tmp_path / "out"
    assert lc.main(["--agents", str(agents), "--board", str(board), "--out", str(out)]) == 0
    for name in ("sac.png", "td3.png", "learning_curves.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    data = json.loads((out / "learning_curves.json").read_text())
    assert set(data["curves"]) == {"sac", "td3"}
    assert data["curves"]["sac"]["runs"][0] == "sac/PKMTrackRandomError-v0_1"
    assert not list(out.glob(".*.tmp"))
    assert "sac" in capsys.readouterr().out


def test_main_reports_missing_inputs_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert lc.main(["--agents", str(tmp_path), "--board", str(tmp_path / "no.json"),
                    "--out", str(out)]) == 2
    board = tmp_path / "board.json"
    board.write_text(json.dumps(fake_board()))
    assert lc.main(["--agents", str(tmp_path / "empty"), "--board", str(board),
                    "--out", str(out)]) == 2
    assert "no agent runs" in capsys.readouterr().err
    assert not out.exists()


def test_a_board_without_the_scaled_rmse_is_refused():
    board = fake_board()
    del board["tracks"]["paper"]["computed-torque"]["rmse_true_scaled"]
    with pytest.raises(ValueError, match="rmse_true_scaled"):
        lc.reference_lines(board)


def test_a_legacy_curve_is_named_as_such(tmp_path):
    path = tmp_path / "learning_curve.csv"
    write_curve(path, [10, 20], [3.0, 2.0], column=lc.LEGACY_RMSE)
    with pytest.raises(lc.LegacyCurve, match="legacy") as info:
        lc.read_curve(path)
    assert str(path) in str(info.value)


def test_legacy_runs_are_left_out_with_a_warning_never_mixed(agents, capsys):
    """A run that logs only the mean of mm, mm and mrad is not averaged with the scaled ones:
    left out of its folder's curve (named on stderr and in the result), and a folder of
    legacy runs only has no curve."""
    write_curve(agents / "sac" / "PKMTrackRandomError-v0_4" / "learning_curve.csv",
                [10_000, 20_000, 30_000], [50.0, 40.0, 30.0], column=lc.LEGACY_RMSE)
    for k in range(2):
        write_curve(agents / "ppo" / f"PKMTrackRandomError-v0_{k + 1}" / "learning_curve.csv",
                    [10_000, 20_000], [5.0, 4.0], column=lc.LEGACY_RMSE)
    curves, _, legacy = lc.build(agents, fake_board())
    assert set(curves) == {"sac", "td3"}
    np.testing.assert_allclose(curves["sac"]["mean"], [5.0, 2.0, 1.0])  # the 3 scaled runs
    assert len(curves["sac"]["runs"]) == 3
    assert legacy == ["ppo/PKMTrackRandomError-v0_1", "ppo/PKMTrackRandomError-v0_2",
                      "sac/PKMTrackRandomError-v0_4"]
    err = capsys.readouterr().err
    assert err.count("warning: skipping") == 3 and "legacy run" in err


def test_only_legacy_runs_is_an_error(tmp_path, capsys):
    write_curve(tmp_path / "agents" / "ppo" / "seed0" / "learning_curve.csv", [10, 20],
                [3.0, 2.0], column=lc.LEGACY_RMSE)
    board = tmp_path / "board.json"
    board.write_text(json.dumps(fake_board()))
    out = tmp_path / "out"
    assert lc.main(["--agents", str(tmp_path / "agents"), "--board", str(board),
                    "--out", str(out)]) == 2
    assert "only legacy runs" in capsys.readouterr().err
    assert not out.exists()


def test_every_agent_folder_gets_its_curve_and_family(tmp_path):
    """The folders the board ranks, whatever their names, each with its family from the
    runs' metadata."""
    root = tmp_path / "agents"
    folders = {"ppo-filtered": ("ppo", "filtered", "RL with estimator"),
               "ppo-lstm": ("ppo_lstm", "tracking_error", "RL with memory"),
               "residual-ref": ("residual_ref", "tracking_error", "residual RL"),
               "tqc": ("tqc", "tracking_error", "model-free RL")}
    for name, (algo, observation, _) in folders.items():
        for k in range(2):
            run = root / name / f"PKMTrackRandomFiltered-v0_{k + 1}"
            write_metadata(run, algo=algo, observation=observation, timesteps=1000, seed=k)
            write_curve(run / "learning_curve.csv", [500, 1000], [0.5 + k, 0.4 + k])
    (root / "notes").mkdir()  # not a run folder: ignored
    curves, lines, legacy = lc.build(root, fake_board())
    assert list(curves) == sorted(folders) and legacy == []
    assert {n: c["family"] for n, c in curves.items()} == {n: f for n, (_, _, f)
                                                           in folders.items()}
    np.testing.assert_allclose(curves["tqc"]["mean"], [1.0, 0.9])
    paths = lc.write(curves, lines, tmp_path / "out")
    assert sorted(p.name for p in paths) == sorted(
        [f"{n}.png" for n in folders] + ["learning_curves.png", "learning_curves.json"])
    data = json.loads((tmp_path / "out" / "learning_curves.json").read_text())
    assert data["metric"] == "rmse_true_scaled" and data["legacy_runs"] == []
