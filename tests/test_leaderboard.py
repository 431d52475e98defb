"""Tests of experiments.leaderboard: the board files, ``--check``, user policies, resuming from
the per-episode records and worker-count independence (statistics: tests/test_stats.py; bad
input and damaged records: tests/test_bad_input_cli.py)."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from scipy.stats import trim_mean

from experiments import leaderboard
from experiments.leaderboard import TRACKS

REPO = Path(__file__).resolve().parents[1]
#: The reference policy (MPCPolicy's defaults) and its name before the naming grammar.
REFERENCE, OLD_REFERENCE = "mpc-incremental-set-point", "mpc-incremental-point"
ENTRIES = ("zero", "random", REFERENCE)
EPISODES = 2
USER_SPEC = "tests.test_leaderboard:make_policy"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: Per-entry summary fields that do not depend on timing.
DETERMINISTIC_SUMMARY = ("family", "episodes", "n", "unit", "variants", "rmse_true_mm",
                         "rmse_true_scaled", "rmse_true_scaled_ci", "rmse_true_scaled_per_run",
                         "rmse_true_scaled_per_variant", "rmse_tracking_scaled",
                         "rmse_tracking_scaled_ci", "rmse_transient_scaled", "settling_time_s",
                         "score", "score_ci", "gap_closed",
                         "rmse_measured_mm", "return_iqm", "return_iqm_ci", "return_mean",
                         "max_abs_u", "tv_u", "saturation", "failure_rate")


class ZeroTorque:
    """A user policy: the smallest thing with stable-baselines3's predict."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        shape = (4,) if obs.ndim == 1 else (obs.shape[0], 4)
        return np.zeros(shape, dtype=np.float32), state


def make_policy(env):
    return ZeroTorque()


def board_args(out: Path, agents: Path, *extra, entries=ENTRIES,
               episodes=EPISODES) -> list[str]:
    """The arguments of this module's board (``board_dir``, tests/conftest.py)."""
    args = ["--out", str(out), "--agents", str(agents), "--tracks", "paper",
            "--episodes", str(episodes), "--workers", "1", "--no-progress", *extra]
    if entries is not None:
        args += ["--entries", ",".join(entries)]
    return args


def run_main(out: Path, agents: Path, *extra, entries=ENTRIES, episodes=EPISODES) -> int:
    return leaderboard.main(board_args(out, agents, *extra, entries=entries,
                                       episodes=episodes))


@pytest.fixture(scope="module")
def board(board_dir):
    return json.loads((board_dir / "leaderboard.json").read_text())


def deterministic_view(board: dict) -> dict:
    return {
        "tracks": {t: {e: {k: s[k] for k in DETERMINISTIC_SUMMARY} for e, s in es.items()}
                   for t, es in board["tracks"].items()},
        "episodes": {t: {e: [{k: v for k, v in r.items() if k != "median_compute"}
                             for r in rs] for e, rs in es.items()}
                     for t, es in board["episodes"].items()},
    }


def zero_torque_oracle(seed: int) -> dict:
    """The ``zero`` entry's episode computed without ``experiments``: a bare Gymnasium loop."""
    env = gym.make("PKMTrack-v1")
    env.reset(seed=seed)
    errors, rewards = [], []
    while True:
        _, reward, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
        errors.append(info["tracking_error"])
        rewards.append(reward)
        if terminated or truncated:
            break
    e = np.array(errors)
    return {"rmse_true": np.sqrt((e**2).mean(axis=0)), "return": float(np.sum(rewards)),
            "length": len(rewards), "failed": bool(terminated)}


def containment_oracle(seed: int) -> list[float]:
    """The MPC entry's containment computed without ``experiments``: a bare loop holding the
    true state of ``info`` against the box the policy reports for the next observation."""
    from controllers.policies import MPCPolicy

    env = gym.make("PKMTrack-v1")
    policy = MPCPolicy.from_env(env, seed=seed)
    obs, _ = env.reset(seed=seed)
    inside, state = [], None
    while True:
        action, _ = policy.predict(obs, episode_start=np.array([state is None]))
        if state is not None:
            diag = policy.diagnostics(0)
            inside.append((diag.lower <= state) & (state <= diag.upper))
        obs, _, terminated, truncated, info = env.step(action)
        state = np.concatenate([info["true_pose"], info["true_velocity"]])
        if terminated or truncated:
            break
    inside = np.array(inside)
    return [*inside.mean(axis=0), float(inside[:, :3].all(axis=1).mean()),
            float(inside.all(axis=1).mean())]


def test_containment_of_the_mpc_entry_is_the_independent_figure(board):
    paper = board["tracks"]["paper"]
    assert paper["zero"]["containment"] is None and paper["random"]["containment"] is None
    seed0 = TRACKS["paper"][2]
    oracle = np.mean([containment_oracle(seed0 + k) for k in range(EPISODES)], axis=0)
    np.testing.assert_allclose(paper[REFERENCE]["containment"], oracle,
                               rtol=0, atol=1e-12)
    for record in board["episodes"]["paper"]["zero"]:
        assert record["containment"] == []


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
    seed0 = TRACKS["paper"][2]
    # The zero entry against a bare env loop (a different code path from run_episode).
    oracle = [zero_torque_oracle(seed0 + k) for k in range(EPISODES)]
    zero = paper["zero"]
    assert zero["episodes"] == EPISODES
    np.testing.assert_allclose(zero["rmse_true_mm"],
                               1e3 * np.mean([o["rmse_true"] for o in oracle], axis=0),
                               rtol=1e-12)
    assert zero["return_mean"] == pytest.approx(np.mean([o["return"] for o in oracle]),
                                                rel=1e-12)
    assert zero["failure_rate"] == np.mean([o["failed"] for o in oracle]) == 1.0
    assert [r["length"] for r in board["episodes"]["paper"]["zero"]] == \
        [o["length"] for o in oracle]
    assert zero["max_abs_u"] == 0.0 and zero["tv_u"] == 0.0
    for name, s in paper.items():
        assert s["episodes"] == s["n"] == EPISODES and s["variants"] == [""], name
        assert s["unit"] == "episode", name  # a controller's runs are its noise seeds
        assert len(s["rmse_true_mm"]) == 3 and len(s["rmse_measured_mm"]) == 3
        assert 0.0 <= s["failure_rate"] <= 1.0 and 0.0 <= s["saturation"] <= 1.0
        assert s["median_compute_us"] > 0
    assert paper["random"]["failure_rate"] == 1.0
    assert paper[REFERENCE]["failure_rate"] == 0.0
    # The score of the ranking metric: 100 x the reference's scaled tracking-phase RMSE /
    # the entry's; the whole-episode RMSE stays a column.
    scale = np.array([5e-3, 5e-3, 1e-2])  # the env's documented default error_scale
    scaled = {e: np.mean([np.mean(np.array(r["rmse_tracking"]) / scale)
                          for r in board["episodes"]["paper"][e]]) for e in paper}
    whole = {e: np.mean([np.mean(np.array(r["rmse_true"]) / scale)
                         for r in board["episodes"]["paper"][e]]) for e in paper}
    assert paper[REFERENCE]["score"] == 100.0
    for name, s in paper.items():
        assert s["rmse_true_scaled"] == pytest.approx(whole[name], rel=1e-12)
        assert s["score"] == pytest.approx(100 * scaled[REFERENCE] / scaled[name], rel=1e-12)
        lo, hi = s["rmse_tracking_scaled_ci"]
        assert s["score_ci"] == pytest.approx([100 * scaled[REFERENCE] / hi,
                                               100 * scaled[REFERENCE] / lo], rel=1e-12)
    # The floors fail every episode: their tracking phase counts the bound after the end.
    assert paper["zero"]["rmse_tracking_scaled"] > 1.0
    assert board["score_anchors"] == {"paper": {"entry": REFERENCE,
                                                "rmse_tracking_scaled": paper[REFERENCE][
                                                    "rmse_tracking_scaled"]}}
    assert {e: s["family"] for e, s in paper.items()} == {"zero": "floor", "random": "floor",
                                                          REFERENCE: "MPC"}
    assert board["schema"] == leaderboard.SCHEMA == 3
    assert max(paper[REFERENCE]["rmse_true_mm"]) < 1.0
    meta = board["meta"]
    assert {"python", "numpy", "gymnasium", "pkm_track"} <= set(meta["versions"])
    assert meta["git_commit"] == "unknown" or len(meta["git_commit"]) == 40
    assert meta["git_dirty"] in (True, False, None)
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
        # The summary against independent oracles computed from the record files.
        s = board["tracks"]["paper"][entry]
        disk = [json.loads((board_dir / "leaderboard_runs" / f"{r['job']}.json").read_text())
                for r in recs]
        returns = [d["return"] for d in disk]
        assert s["return_iqm"] == pytest.approx(trim_mean(returns, 0.25), rel=1e-12)
        assert s["rmse_true_mm"] == pytest.approx(
            [1e3 * np.mean([d["rmse_true"][i] for d in disk]) for i in range(3)], rel=1e-12)
        assert s["failure_rate"] == sum(d["failed"] for d in disk) / len(disk)
        # With two noise seeds a and b the bootstrap distribution of the mean (and of the
        # IQM, which is the mean of two values) is {a, (a+b)/2, b} with probabilities
        # 1/4, 1/2, 1/4: its 2.5 and 97.5 percentiles are min and max (P(miss) ~ 2000 * 2^-2000).
        scale = np.array([5e-3, 5e-3, 1e-2])  # the env's documented default error_scale
        per_episode = [np.mean(np.array(d["rmse_true"]) / scale) for d in disk]
        assert s["rmse_true_scaled"] == pytest.approx(np.mean(per_episode), rel=1e-12)
        assert s["rmse_true_scaled_ci"] == pytest.approx([min(per_episode), max(per_episode)],
                                                       rel=1e-12)
        assert s["return_iqm_ci"] == pytest.approx([min(returns), max(returns)], rel=1e-12)


def markdown_sections(md: str) -> dict[str, list[list[str]]]:
    """The ranked rows of every ``## `` section of a board's Markdown, as lists of cells."""
    sections: dict[str, list[list[str]]] = {}
    title = None
    for line in md.splitlines():
        if line.startswith("## "):
            title = line[3:]
            sections[title] = []
        elif title and line.startswith("| ") and line.split("|")[1].strip().isdigit():
            sections[title].append([c.strip() for c in line.strip("|").split("|")])
    return sections


def test_markdown_is_sorted_by_the_tracking_phase_rmse(board, board_dir):
    md = (board_dir / "leaderboard.md").read_text()
    rows = markdown_sections(md)["Track `paper`"]
    names = [row[1] for row in rows]
    ranks = [int(row[0]) for row in rows]
    paper = board["tracks"]["paper"]
    assert sorted(names) == sorted(ENTRIES)
    assert ranks == list(range(1, len(ENTRIES) + 1))
    means = [paper[n]["rmse_tracking_scaled"] for n in names]
    assert means == sorted(means)
    assert names[0] == REFERENCE
    # The family column, the score falling with the rank, n shown.
    header = next(line for line in md.splitlines()
                  if line.startswith("| # | entry | family") and "score" in line)
    columns = [c.strip() for c in header.strip("|").split("|")]
    score, n = columns.index("score [95 % CI]"), columns.index("n")
    assert [row[2] for row in rows] == [paper[name]["family"] for name in names]
    scores = [float(row[score].split(" [")[0]) for row in rows]
    assert scores == sorted(scores, reverse=True) and scores[0] == 100.0
    assert [int(row[n]) for row in rows] == [EPISODES] * len(ENTRIES)
    assert "*score* = 100 × (tracking of" in md


def test_markdown_has_the_overall_section(board, board_dir):
    md = (board_dir / "leaderboard.md").read_text()
    rows = markdown_sections(md)["Overall (IQM of the score over tracks)"]
    assert [row[1] for row in rows] == sorted(board["overall"],
                                              key=lambda e: -board["overall"][e]["iqm"])
    for row in rows:
        summary = board["overall"][row[1]]
        assert row[2] == summary["family"] and int(row[4]) == summary["n"] == EPISODES
        assert row[3] == (f"{summary['iqm']:.1f} [{summary['iqm_ci'][0]:.1f}, "
                          f"{summary['iqm_ci'][1]:.1f}]")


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
    first = board["episodes"]["paper"][REFERENCE][0]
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


def test_check_of_a_board_of_an_older_schema_says_so_first(board_dir, agents_dir, tmp_path,
                                                            capsys):
    """A board written before schema 2 (no ``schema`` field, the D4RL score, no ``n``)
    cannot agree with this version's summaries: --check says that first, still compares
    its episodes, and lists the rest briefly instead of crashing."""
    board = json.loads((board_dir / "leaderboard.json").read_text())
    del board["schema"], board["overall"]
    for s in board["tracks"]["paper"].values():
        s["runs"] = s.pop("episodes")
        for key in ("n", "unit", "family", "score_ci", "rmse_true_scaled_per_run"):
            del s[key]
    board["score_anchors"] = {"paper": {"zero": 90.0, "reference": 697.0}}
    (tmp_path / "leaderboard.json").write_text(json.dumps(board))
    shutil.copy(board_dir / "leaderboard.md", tmp_path)
    code = leaderboard.main(["--out", str(tmp_path), "--agents", str(agents_dir), "--check",
                             "--no-progress"])
    out = capsys.readouterr().out
    assert code == 1
    lines = out.splitlines()
    assert lines[0].startswith("--check FAILED")
    assert lines[1].startswith("  schema: the committed board has no 'schema' field")
    assert "tracks.paper.zero.n: recomputed, missing from the committed file" in out
    assert all(len(line) < 400 for line in lines)
    # An episode that differs is still found (and reported before any summary).
    board["episodes"]["paper"]["zero"][0]["return"] += 1.0
    (tmp_path / "leaderboard.json").write_text(json.dumps(board))
    assert leaderboard.main(["--out", str(tmp_path), "--agents", str(agents_dir), "--check",
                             "--no-progress"]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert "schema" in lines[1] and "zero/paper/run-20000: return committed" in lines[2]
    assert len(lines) == 3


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


# ----------------------------------------------------------------------------- old names
def board_with_old_names(board_dir: Path, out: Path) -> Path:
    """``board_dir``'s board as written before the naming grammar: the reference under its
    old name in the JSON (summaries, episodes, job keys, descriptions) and the Markdown."""
    out.mkdir(parents=True, exist_ok=True)
    text = (board_dir / "leaderboard.json").read_text()
    (out / "leaderboard.json").write_text(text.replace(f'"{REFERENCE}', f'"{OLD_REFERENCE}'))
    md = (board_dir / "leaderboard.md").read_text()
    (out / "leaderboard.md").write_text(md.replace(REFERENCE, OLD_REFERENCE))
    return out


def test_check_passes_on_a_board_with_the_old_names(board_dir, agents_dir, tmp_path, capsys):
    old = board_with_old_names(board_dir, tmp_path / "old")
    board = json.loads((old / "leaderboard.json").read_text())
    assert OLD_REFERENCE in board["tracks"]["paper"] and REFERENCE not in board["tracks"]["paper"]
    assert f"100 = `{OLD_REFERENCE}`" in (old / "leaderboard.md").read_text()
    check = ["--out", str(old), "--agents", str(agents_dir), "--check", "--no-progress"]
    assert leaderboard.main(check) == 0, capsys.readouterr().out
    assert "--check passed: 3 episodes" in capsys.readouterr().out
    # --entries takes either name of an entry.
    for name in (REFERENCE, OLD_REFERENCE):
        assert leaderboard.main([*check, "--entries", name]) == 0
        assert "--check passed: 1 episodes" in capsys.readouterr().out
    # One entry under both names is a board no run writes.
    for section in ("tracks", "episodes"):
        board[section]["paper"][REFERENCE] = board[section]["paper"][OLD_REFERENCE]
    (old / "leaderboard.json").write_text(json.dumps(board))
    assert leaderboard.main(check) == 1
    assert f"{REFERENCE}/paper: the same entry as {OLD_REFERENCE}/paper" in \
        capsys.readouterr().out


def test_old_names_run_under_the_new_ones(board_dir, board, agents_dir, tmp_path, counting):
    """``--entries`` with an old name resumes from, and writes, the records of the new name."""
    out = tmp_path / "board"
    shutil.copytree(board_dir, out)
    assert run_main(out, agents_dir, entries=("zero", "random", OLD_REFERENCE)) == 0
    assert counting.ran == []
    assert deterministic_view(json.loads((out / "leaderboard.json").read_text())) == \
        deterministic_view(board)
    with pytest.raises(SystemExit):  # the same entry twice
        run_main(out, agents_dir, entries=(REFERENCE, OLD_REFERENCE))


def test_policy_board_copies_the_reference_of_an_old_board_under_its_new_name(
        user_module, board_dir, agents_dir, tmp_path):
    old = board_with_old_names(board_dir, tmp_path / "old")
    out = tmp_path / "user"
    assert leaderboard.main(["--policy", f"{user_module[0]}:make", "--out", str(out),
                             "--agents", str(agents_dir), "--tracks", "paper", "--episodes",
                             "1", "--no-progress", "--board",
                             str(old / "leaderboard.json")]) == 0
    board = json.loads((out / "leaderboard.json").read_text())
    row = json.loads((old / "leaderboard.json").read_text())["tracks"]["paper"][OLD_REFERENCE]
    assert board["reference"]["paper"][REFERENCE] == row  # beside the nearest entries
    assert board["score_anchors"]["paper"]["rmse_tracking_scaled"] == row["rmse_tracking_scaled"]
    assert board["reference"]["paper"][REFERENCE]["score"] == 100.0


# ----------------------------------------------------------------------------- user policy
def test_user_policy_is_ranked(tmp_path, agents_dir, board, monkeypatch):
    monkeypatch.syspath_prepend(str(REPO))  # make ``tests.test_leaderboard`` importable
    assert run_main(tmp_path, agents_dir, "--policy", USER_SPEC, entries=("zero",)) == 0
    result = json.loads((tmp_path / "leaderboard.json").read_text())
    paper = result["tracks"]["paper"]
    user = f"user:{USER_SPEC}"
    assert set(paper) == {"zero", user}
    assert paper[user]["episodes"] == paper[user]["n"] == EPISODES
    assert paper[user]["family"] == "user" and paper[user]["unit"] == "episode"
    assert paper[user]["variants"] == [leaderboard.user_digest(USER_SPEC)]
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


USER_MODULE = """
import numpy as np


class Constant:
    def __init__(self, level):
        self.level = level

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.full(4, self.level, dtype=np.float32), state


def make(env, level=0.0):
    return Constant(level)
"""


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """A user's policy module on the import path, in a file the test can edit."""
    name = f"userpolicy_{tmp_path.name.replace('-', '_')}"
    path = tmp_path / f"{name}.py"
    path.write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    return name, path


def _episodes_run(err: str) -> int:
    """The count of episodes a board ran, from the line every board prints on stderr."""
    match = re.search(r"(\d+) episode\(s\) run, (\d+) read back", err)
    assert match, err
    return int(match.group(1))


def test_policy_board_holds_the_user_and_the_committed_reference(
        user_module, board_dir, agents_dir, tmp_path, monkeypatch, capsys):
    """Issue 10 §5: only the user's entry runs, beside the committed reference row; the
    default output is results/user/<name>/ of the repository (issue 18: not of the working
    directory); the committed board is not touched."""
    from experiments import cli
    from experiments.leaderboard import user_board

    name, _ = user_module
    committed = {p.name: p.read_bytes() for p in board_dir.iterdir() if p.is_file()}
    root, work = tmp_path / "repo", tmp_path / "cwd"
    (root / "results").mkdir(parents=True)
    shutil.copy(board_dir / "leaderboard.json", root / "results" / "leaderboard.json")
    work.mkdir()
    monkeypatch.setattr(cli, "REPO_ROOT", root)  # the defaults' root, not the working dir
    monkeypatch.chdir(work)
    spec = f"{name}:make"
    assert leaderboard.main(["--policy", spec, "--agents", str(agents_dir), "--tracks", "paper",
                             "--episodes", "1", "--no-progress"]) == 0
    out = root / "results" / "user" / user_board.output_name([spec])  # never collides
    printed = capsys.readouterr()
    assert f"wrote {out / 'leaderboard.json'}" in printed.out
    assert _episodes_run(printed.err) == 1 and not list(work.iterdir())
    board = json.loads((out / "leaderboard.json").read_text())
    assert list(board["tracks"]["paper"]) == [f"user:{spec}"]
    assert {k.split("/")[0] for k in board["episodes"]["paper"]} == {f"user:{spec}"}
    reference = json.loads((board_dir / "leaderboard.json").read_text())["tracks"]["paper"][
        REFERENCE]
    # The committed reference, and the committed entries ranked next to the user's row.
    assert board["reference"]["paper"][REFERENCE] == reference
    assert set(board["reference"]) == {"paper"} and len(board["reference"]["paper"]) > 1
    md = (out / "leaderboard.md").read_text()
    assert f"{REFERENCE} (committed)" in md and f"user:{spec}" in md
    assert {p.name: p.read_bytes() for p in board_dir.iterdir() if p.is_file()} == committed
    # The user board checks like any other (the reference row is shown, not recomputed).
    assert leaderboard.main(["--out", str(out), "--agents", str(agents_dir), "--check",
                             "--no-progress"]) == 0


def test_policy_board_never_goes_onto_the_committed_board(user_module, board_dir, agents_dir):
    before = (board_dir / "leaderboard.json").read_bytes()
    with pytest.raises(SystemExit):
        leaderboard.main(["--policy", f"{user_module[0]}:make", "--out", str(board_dir),
                          "--board", str(board_dir / "leaderboard.json"),
                          "--agents", str(agents_dir), "--no-progress"])
    assert (board_dir / "leaderboard.json").read_bytes() == before


@pytest.mark.slow
def test_policy_cache_follows_the_source_and_the_kwargs(user_module, agents_dir, tmp_path,
                                                        capsys):
    name, path = user_module
    out = tmp_path / "user"

    def run(*extra):
        capsys.readouterr()
        assert leaderboard.main(["--policy", f"{name}:make", "--out", str(out), "--agents",
                                 str(agents_dir), "--tracks", "paper", "--episodes", "2",
                                 "--no-progress", *extra]) == 0
        err = capsys.readouterr().err
        ran = _episodes_run(err)
        assert ("reusing 2 cached record(s)" in err) == (ran == 0)  # said loudly
        return ran

    assert run() == 2
    assert run() == 0  # cached
    assert run("--overwrite") == 2  # cache ignored
    assert run("--policy-kwargs", '{"level": 0.1}') == 2  # other kwargs, other records
    assert run("--policy-kwargs", '{"level": 0.1}') == 0
    path.write_text(USER_MODULE + "\n# edited\n")
    assert run() == 2  # the source changed: its old records are not reused


@pytest.mark.parametrize("kwargs", ["[1]", "{oops", "3"])
def test_policy_kwargs_must_be_a_json_object(kwargs, user_module, agents_dir, tmp_path):
    with pytest.raises(SystemExit):
        leaderboard.main(["--policy", f"{user_module[0]}:make", "--policy-kwargs", kwargs,
                          "--out", str(tmp_path / "o"), "--agents", str(agents_dir)])
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- resume
def test_resume_from_records(board_dir, board, agents_dir, tmp_path, counting):
    out = tmp_path / "board"
    shutil.copytree(board_dir, out)
    runs = out / "leaderboard_runs"
    records = sorted(runs.rglob("*.json"))
    removed, kept = records[::2], records[1::2]
    kept_contents = {p: p.read_text() for p in kept}
    for p in removed:
        p.unlink()
    (out / "leaderboard.json").unlink()
    assert run_main(out, agents_dir) == 0
    again = json.loads((out / "leaderboard.json").read_text())
    assert deterministic_view(again) == deterministic_view(board)
    # Exactly the removed episodes ran again; the kept records were read back as they are.
    assert sorted(counting.ran) == sorted(str(p.relative_to(runs).with_suffix(""))
                                          for p in removed)
    assert all(p.is_file() for p in removed)
    assert {p: p.read_text() for p in kept} == kept_contents


def test_resume_reads_the_records_on_disk(board_dir, agents_dir, tmp_path):
    """A kept record is used as stored: edit one, and the summary follows the edit."""
    out = tmp_path / "board"
    shutil.copytree(board_dir, out)
    seed0 = TRACKS["paper"][2]
    path = out / "leaderboard_runs" / "zero" / "paper" / f"run-{seed0}.json"
    record = json.loads(path.read_text())
    record["return"] = 1.5  # a valid value (0 <= return <= length), not the true one
    path.write_text(json.dumps(record))
    assert run_main(out, agents_dir) == 0
    again = json.loads((out / "leaderboard.json").read_text())
    assert again["episodes"]["paper"]["zero"][0]["return"] == 1.5


@pytest.mark.slow
def test_two_workers_give_the_same_numbers(board, agents_dir, tmp_path):
    tic = time.perf_counter()
    code = leaderboard.main(["--out", str(tmp_path), "--agents", str(agents_dir), "--tracks",
                             "paper", "--episodes", str(EPISODES), "--workers", "2",
                             "--entries", ",".join(ENTRIES), "--no-progress"])
    print(f"\nleaderboard --workers 2: {time.perf_counter() - tic:.1f} s")
    assert code == 0
    parallel = json.loads((tmp_path / "leaderboard.json").read_text())
    assert deterministic_view(parallel) == deterministic_view(board)


def test_run_episode_callback_sees_every_step_before_it_is_applied():
    """The hook the figures use: one call per predict, with that step's MPC diagnostics."""
    from controllers.policies import MPCPolicy
    from experiments.evaluation import run_episode

    env = gym.make("PKMTrack-v1")
    policy = MPCPolicy.from_env(env, algorithm="positional")  # never saturates: u = torque
    seen = []
    rec = run_episode(env, policy, seed=1, callback=lambda step, diag: seen.append(
        (step, diag.cost, diag.torque.copy())))
    assert [k for k, _, _ in seen] == list(range(len(rec.reward)))
    np.testing.assert_array_equal([c for _, c, _ in seen], rec.cost)
    # The torque the MPC chose at step k is the torque the env applied at step k (up to the
    # float32 action the env takes).
    np.testing.assert_allclose(np.array([u for _, _, u in seen]), rec.torque, rtol=1e-6,
                               atol=0)


def test_error_scale_is_the_envs_default():
    """The scaled RMSE divides by the env's default error_scale: an env given ERROR_SCALE
    explicitly pays exactly the default env's rewards, and one given another scale does not."""
    def rewards(**kwargs):
        env = gym.make("PKMTrack-v1", **kwargs)
        env.reset(seed=4)
        out = []
        for _ in range(30):
            _, reward, terminated, truncated, _ = env.step(np.full(4, 0.2, dtype=np.float32))
            out.append(reward)
            if terminated or truncated:
                break
        return out

    assert rewards(error_scale=leaderboard.ERROR_SCALE) == rewards()
    assert rewards(error_scale=(5e-3, 5e-3, 2e-2)) != rewards()
