"""Tests of experiments.learning_curves: reading the training logs, aggregating over seeds,
the reference lines, and the files it writes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from experiments import learning_curves as lc

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def write_curve(path: Path, steps, rmse) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["timesteps", "mean_return", "std_return", "mean_length", lc.RMSE,
                    "wall_time_s"])
        for t, r in zip(steps, rmse, strict=True):
            w.writerow([t, 600.0, 1.0, 700.0, r, 1.0])


def fake_board(**overrides) -> dict:
    entries = {"mpc-incremental-point": [0.1, 0.1, 0.4], "mpc-positional-point": [0.2, 0.2, 0.5],
               "task-space-pd": [0.5, 0.5, 1.1], "computed-torque": [0.3, 0.3, 0.9],
               "zero": [9.0, 9.0, 9.0], "ppo": [1.0, 1.0, 1.0], **overrides}
    return {"tracks": {"paper": {n: {"rmse_true_mm": v} for n, v in entries.items()}}}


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
    curves, _ = lc.build(agents, fake_board())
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
    lines = lc.reference_lines(fake_board(**{"computed-torque": [0.6, 0.6, 1.2]}))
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
