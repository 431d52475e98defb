"""Tests of experiments.leaderboard: the board files, ``--check``, user policies, resuming from
the per-episode records, worker-count independence, and the statistics helpers (IQM and the
stratified bootstrap of rliable)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import trim_mean

from experiments import leaderboard
from experiments.leaderboard import TRACKS, iqm, stratified_bootstrap

REPO = Path(__file__).resolve().parents[1]
ENTRIES = ("zero", "random", "mpc-positional-point")
EPISODES = 2
USER_SPEC = "tests.test_leaderboard:make_policy"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: Per-entry summary fields that do not depend on timing.
DETERMINISTIC_SUMMARY = ("runs", "variants", "rmse_true_mm", "rmse_true_mean_mm",
                         "rmse_true_mean_ci", "rmse_measured_mm", "return_iqm",
                         "return_iqm_ci", "return_mean", "max_abs_u", "tv_u", "saturation",
                         "failure_rate")


class ZeroTorque:
    """A user policy: the smallest thing with stable-baselines3's predict."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        shape = (4,) if obs.ndim == 1 else (obs.shape[0], 4)
        return np.zeros(shape, dtype=np.float32), state


def make_policy(env):
    return ZeroTorque()


def run_main(out: Path, agents: Path, *extra, entries=ENTRIES, episodes=EPISODES) -> int:
    args = ["--out", str(out), "--agents", str(agents), "--tracks", "paper",
            "--episodes", str(episodes), "--workers", "1", "--no-progress", *extra]
    if entries is not None:
        args += ["--entries", ",".join(entries)]
    return leaderboard.main(args)


@pytest.fixture(scope="module")
def agents_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("no_agents")


@pytest.fixture(scope="module")
def board_dir(tmp_path_factory, agents_dir):
    out = tmp_path_factory.mktemp("board")
    assert run_main(out, agents_dir) == 0
    return out


@pytest.fixture(scope="module")
def board(board_dir):
    return json.loads((board_dir / "leaderboard.json").read_text())


def deterministic_view(board: dict) -> dict:
    return {
        "tracks": {t: {e: {k: s[k] for k in DETERMINISTIC_SUMMARY} for e, s in es.items()}
                   for t, es in board["tracks"].items()},
        "episodes": board["episodes"],
    }


# ----------------------------------------------------------------------------- outputs
def test_files_exist(board_dir):
    for name in ("leaderboard.json", "leaderboard.md", "leaderboard.png"):
        assert (board_dir / name).is_file(), name
    assert (board_dir / "leaderboard.png").read_bytes()[:8] == PNG_MAGIC
    records = sorted((board_dir / "leaderboard_runs").rglob("*.json"))
    assert len(records) == len(ENTRIES) * EPISODES
    assert not list(board_dir.rglob("*.tmp"))


def test_json_structure(board):
    assert list(board["tracks"]) == ["paper"]
    paper = board["tracks"]["paper"]
    assert set(paper) == set(ENTRIES)
    for name, s in paper.items():
        assert s["runs"] == EPISODES, name
        assert len(s["rmse_true_mm"]) == 3 and len(s["rmse_measured_mm"]) == 3
        assert s["rmse_true_mean_mm"] == pytest.approx(np.mean(s["rmse_true_mm"]))
        lo, hi = s["return_iqm_ci"]
        assert lo <= s["return_iqm"] <= hi
        lo, hi = s["rmse_true_mean_ci"]
        assert lo <= s["rmse_true_mean_mm"] <= hi
        assert 0.0 <= s["failure_rate"] <= 1.0 and 0.0 <= s["saturation"] <= 1.0
        assert s["median_compute_us"] > 0
        assert s["max_abs_u"] >= 0 and s["tv_u"] >= 0
    assert paper["zero"]["failure_rate"] == 1.0 and paper["random"]["failure_rate"] == 1.0
    assert paper["mpc-positional-point"]["failure_rate"] == 0.0
    assert max(paper["mpc-positional-point"]["rmse_true_mm"]) < 1.0
    assert paper["zero"]["max_abs_u"] == 0.0
    meta = board["meta"]
    assert {"python", "numpy", "gymnasium", "pkm_track"} <= set(meta["versions"])
    assert isinstance(meta["git_commit"], str) and meta["git_commit"]
    assert {"platform", "processor", "cpus"} <= set(meta["machine"])
    assert meta["episodes_per_seed"] == EPISODES
    assert set(meta["descriptions"]) == set(ENTRIES)


def test_episodes_section_matches_the_records(board, board_dir):
    seed0 = TRACKS["paper"][2]
    episodes = board["episodes"]["paper"]
    assert set(episodes) == set(ENTRIES)
    for entry, recs in episodes.items():
        assert [r["job"] for r in recs] == [f"{entry}/paper/run-{seed0 + k}"
                                             for k in range(EPISODES)]
        for r in recs:
            on_disk = json.loads((board_dir / "leaderboard_runs" / f"{r['job']}.json")
                                 .read_text())
            for key in leaderboard.DETERMINISTIC:
                assert r[key] == on_disk[key], (r["job"], key)
        # The summary is computed from these episodes.
        s = board["tracks"]["paper"][entry]
        assert s["return_iqm"] == pytest.approx(iqm([r["return"] for r in recs]))
        assert s["rmse_true_mm"] == pytest.approx(
            1e3 * np.mean([r["rmse_true"] for r in recs], axis=0))
        assert s["failure_rate"] == pytest.approx(np.mean([r["failed"] for r in recs]))


def test_markdown_is_sorted_by_mean_true_rmse(board, board_dir):
    md = (board_dir / "leaderboard.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| ") and
            line.split("|")[1].strip().isdigit()]
    names = [row.split("|")[2].strip() for row in rows]
    ranks = [int(row.split("|")[1]) for row in rows]
    paper = board["tracks"]["paper"]
    assert sorted(names) == sorted(ENTRIES)
    assert ranks == list(range(1, len(ENTRIES) + 1))
    means = [paper[n]["rmse_true_mean_mm"] for n in names]
    assert means == sorted(means)
    assert names[0] == "mpc-positional-point"
    assert "## Track `paper`" in md


# ----------------------------------------------------------------------------- --check
def test_check_passes_on_an_untouched_board(board_dir, agents_dir, capsys):
    code = leaderboard.main(["--out", str(board_dir), "--agents", str(agents_dir),
                             "--tracks", "paper", "--check", "--check-episodes", "1",
                             "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "--check passed: 3 episodes" in out


def test_check_fails_on_a_tampered_number(board_dir, agents_dir, tmp_path, capsys):
    board = json.loads((board_dir / "leaderboard.json").read_text())
    first = board["episodes"]["paper"]["mpc-positional-point"][0]
    first["return"] += 1.0
    (tmp_path / "leaderboard.json").write_text(json.dumps(board))
    code = leaderboard.main(["--out", str(tmp_path), "--agents", str(agents_dir),
                             "--tracks", "paper", "--check", "--check-episodes", "1",
                             "--no-progress"])
    out = capsys.readouterr().out
    assert code == 1
    assert "--check FAILED: 1 difference" in out
    diff_lines = [line for line in out.splitlines() if first["job"] in line]
    assert len(diff_lines) == 1 and "return" in diff_lines[0]
    assert f"committed {first['return']}" in diff_lines[0]


def test_check_without_a_board_fails(tmp_path, agents_dir, capsys):
    code = leaderboard.main(["--out", str(tmp_path), "--agents", str(agents_dir), "--check",
                             "--no-progress"])
    assert code == 1


def test_unknown_entry_or_track_is_rejected(tmp_path, agents_dir):
    with pytest.raises(SystemExit):
        run_main(tmp_path, agents_dir, entries=("zero", "no-such-policy"))
    with pytest.raises(SystemExit):
        leaderboard.main(["--out", str(tmp_path), "--agents", str(agents_dir), "--tracks",
                          "moon", "--no-progress"])
    assert not (tmp_path / "leaderboard.json").exists()


# ----------------------------------------------------------------------------- user policy
def test_user_policy_is_ranked(tmp_path, agents_dir, board, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))  # make ``tests.test_leaderboard`` importable
    assert run_main(tmp_path, agents_dir, "--policy", USER_SPEC, entries=("zero",)) == 0
    result = json.loads((tmp_path / "leaderboard.json").read_text())
    paper = result["tracks"]["paper"]
    user = f"user:{USER_SPEC}"
    assert set(paper) == {"zero", user}
    assert paper[user]["runs"] == EPISODES
    assert paper[user]["variants"] == [USER_SPEC]
    # Zero torque is zero torque: the user's policy scores exactly like the built-in floor.
    for key in ("rmse_true_mm", "return_iqm", "failure_rate", "tv_u"):
        assert paper[user][key] == board["tracks"]["paper"]["zero"][key], key
    md = (tmp_path / "leaderboard.md").read_text()
    assert user in md


def test_user_policy_without_predict_is_rejected(tmp_path, agents_dir, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))
    with pytest.raises(ValueError, match="predict"):
        run_main(tmp_path, agents_dir, "--policy", "tests.test_leaderboard:make_no_policy",
                 entries=("zero",), episodes=1)


def make_no_policy(env):
    return object()


# ----------------------------------------------------------------------------- resume
def test_resume_from_records(board_dir, board, agents_dir, tmp_path):
    out = tmp_path / "board"
    shutil.copytree(board_dir, out)
    records = sorted((out / "leaderboard_runs").rglob("*.json"))
    removed, kept = records[::2], records[1::2]
    stamps = {p: p.stat().st_mtime_ns for p in kept}
    for p in removed:
        p.unlink()
    (out / "leaderboard.json").unlink()
    time.sleep(0.01)
    assert run_main(out, agents_dir) == 0
    again = json.loads((out / "leaderboard.json").read_text())
    assert deterministic_view(again) == deterministic_view(board)
    assert all(p.is_file() for p in removed)
    assert {p: p.stat().st_mtime_ns for p in kept} == stamps  # read back, not recomputed


def test_resume_reads_the_records_on_disk(board_dir, agents_dir, tmp_path):
    """A kept record is used as stored: edit one, and the summary follows the edit."""
    out = tmp_path / "board"
    shutil.copytree(board_dir, out)
    seed0 = TRACKS["paper"][2]
    path = out / "leaderboard_runs" / "zero" / "paper" / f"run-{seed0}.json"
    record = json.loads(path.read_text())
    record["return"] = 1234.5
    path.write_text(json.dumps(record))
    assert run_main(out, agents_dir) == 0
    again = json.loads((out / "leaderboard.json").read_text())
    assert again["episodes"]["paper"]["zero"][0]["return"] == 1234.5


def test_two_workers_give_the_same_numbers(board, agents_dir, tmp_path):
    tic = time.perf_counter()
    code = leaderboard.main(["--out", str(tmp_path), "--agents", str(agents_dir), "--tracks",
                             "paper", "--episodes", str(EPISODES), "--workers", "2",
                             "--entries", ",".join(ENTRIES), "--no-progress"])
    print(f"\nleaderboard --workers 2: {time.perf_counter() - tic:.1f} s")
    assert code == 0
    parallel = json.loads((tmp_path / "leaderboard.json").read_text())
    assert deterministic_view(parallel) == deterministic_view(board)


# ----------------------------------------------------------------------------- statistics
def test_iqm_known_values():
    assert iqm(np.arange(1, 9)) == 4.5  # middle half of 1..8: 3, 4, 5, 6
    assert iqm(np.arange(1, 11)) == 5.5  # floor(2.5) = 2 .. ceil(7.5) = 8: 3..8
    assert iqm([7.0]) == 7.0
    assert iqm([1.0, 3.0]) == 2.0
    assert iqm([5.0, 1.0, 100.0, 2.0, 3.0, 4.0, -50.0, 6.0]) == 3.5  # outliers ignored


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=60))
def test_iqm_is_the_25_percent_trimmed_mean(values):
    v = np.array(values)
    assert iqm(v) == pytest.approx(trim_mean(v, 0.25), rel=1e-9, abs=1e-6)
    assert iqm(v[::-1]) == pytest.approx(iqm(v), rel=1e-12, abs=1e-9)
    slack = 1e-12 * np.abs(v).max()  # the mean of equal values may round by an ulp
    assert v.min() - slack <= iqm(v) <= v.max() + slack


def test_stratified_bootstrap():
    rng = np.random.default_rng(0)
    data = rng.normal(10.0, 2.0, 40)
    lo, hi = stratified_bootstrap([data], np.mean, samples=500)
    assert lo < data.mean() < hi
    assert hi - lo < 4 * 2.0 / np.sqrt(40) * 1.5  # about 2 x 1.96 standard errors
    # Reproducible for a seed.
    assert stratified_bootstrap([data], np.mean, samples=500) == (lo, hi)
    # Constant data: zero width.
    assert stratified_bootstrap([np.full(7, 3.25)], iqm, samples=200) == (3.25, 3.25)
    # Resampling is within strata: each stratum keeps its size, so the pooled mean of a
    # constant-per-stratum pair never moves (an unstratified bootstrap would spread it).
    strata = [np.zeros(5), np.ones(5)]
    assert stratified_bootstrap(strata, np.mean, samples=300) == (0.5, 0.5)
    lo, hi = stratified_bootstrap([np.r_[np.zeros(5), np.ones(5)]], np.mean, samples=300)
    assert lo < 0.5 < hi
