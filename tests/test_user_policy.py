"""A user's own policy: ``path/to/file.py:factory`` specs, the example PD policy and its
predict contract, the in-process ``evaluate``, and the ``--policy`` board's folder, its
guard against replacing a larger board, its nearest committed entries, ``--check`` refusing
``--policy`` (issue 28, defect 13) and the check that a policy left results/ alone
(defect 17)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from experiments import cli as common_cli
from experiments.leaderboard import REFERENCE, SCHEMA, Evaluation, board_seeds, evaluate, user_board
from experiments.leaderboard import cli as board_cli
from experiments.leaderboard import summary as board_summary
from experiments.leaderboard.entries import (
    ProbeJob,
    import_factory,
    load_user_policy,
    probe_user_policy,
    split_policy_spec,
)

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "pd_policy.py"
SPEC = f"{EXAMPLE}:make_policy"
#: The board's ranking metric (a release may rename it; both spellings are looked up).
HEADLINE = getattr(board_summary, "HEADLINE", "rmse_true_scaled")


# ----------------------------------------------------------------------------- specs
def test_file_spec_imports_from_any_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    module, factory = import_factory(SPEC)
    assert factory.__name__ == "make_policy" and Path(module.__file__) == EXAMPLE
    # Relative to the working directory, as a shell would read it.
    (tmp_path / "pol").mkdir()
    (tmp_path / "pol" / "helper.py").write_text("GAIN = 3.0\n")
    (tmp_path / "pol" / "mine.py").write_text(
        "import helper\n"
        "class P:\n"
        "    def predict(self, obs, state=None, episode_start=None, deterministic=True):\n"
        "        import numpy as np\n"
        "        return np.zeros(4, np.float32) + 0 * helper.GAIN, None\n"
        "def build(env, **kw):\n    return P()\n")
    policy = load_user_policy("pol/mine.py:build", gym.make("PKMTrack-v1"))
    assert policy.predict(np.zeros(37))[0].shape == (4,)
    # Importing it again reuses the module (a second object, the same class).
    again = load_user_policy("pol/mine.py:build", gym.make("PKMTrack-v1"))
    assert type(again) is type(policy)


@pytest.mark.parametrize("spec, match", [
    ("examples/pd_policy.py", "expected"),
    ("examples/pd_policy.py:", "expected"),
    ("mod:not-a-name", "expected"),
    (":factory", "expected"),
])
def test_malformed_specs_name_the_forms(spec, match):
    with pytest.raises(ValueError, match=match):
        split_policy_spec(spec)


def test_missing_module_or_file_says_how_to_give_a_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=r"path/to/file\.py:make"):
        import_factory("nowhere_module_xyz:make")
    with pytest.raises(ValueError, match="no file"):
        import_factory("nowhere/file.py:make")
    with pytest.raises(ValueError, match="has no"):
        import_factory(f"{EXAMPLE}:missing")


def test_probe_reports_a_bad_file_spec_as_usage(tmp_path, monkeypatch):
    """The worker's probe turns an unimportable spec into a parser error (exit 2)."""
    monkeypatch.chdir(tmp_path)
    job = ProbeJob("nowhere/file.py:make", "", "paper")
    assert "no file" in probe_user_policy(job)["usage"]
    ok = probe_user_policy(ProbeJob(SPEC, "", "paper"))
    assert str(EXAMPLE) in ok["sources"]


# ----------------------------------------------------------------------------- the example
def test_example_pd_resets_on_episode_start_and_is_the_builtin_pd():
    """One object over three episodes equals a fresh one per episode, and both equal the
    built-in task-space PD (the example re-writes it): the reset on ``episode_start`` is
    complete."""
    seeds = board_seeds("paper", 3)
    env = gym.make("PKMTrack-v1")
    spec = import_factory(SPEC)[1]
    reused = evaluate(spec(env), track="paper", seeds=seeds, name="pd")
    fresh = evaluate(SPEC, track="paper", seeds=seeds)
    builtin = evaluate("task-space-pd", track="paper", seeds=seeds)
    assert isinstance(reused, Evaluation) and reused.entry == "user:in-process:pd"
    for a, b, c in zip(reused.episodes, fresh.episodes, builtin.episodes, strict=True):
        assert a["rmse_true"] == b["rmse_true"] == c["rmse_true"]
        assert not a["failed"]
    assert reused.summary[HEADLINE] == builtin.summary[HEADLINE]


def test_example_pd_takes_a_vector_env_batch():
    """SB3's evaluate_policy passes (n_envs, obs_dim): one row each, reset per row."""
    vec = gym.make_vec("PKMTrack-v1", num_envs=2)
    policy = import_factory(SPEC)[1](gym.make("PKMTrack-v1"))
    single = import_factory(SPEC)[1](gym.make("PKMTrack-v1"))
    obs, _ = vec.reset(seed=[5, 6])
    start = np.array([True, True])
    env1 = gym.make("PKMTrack-v1")
    obs1, _ = env1.reset(seed=6)
    for _ in range(5):
        action, state = policy.predict(obs, episode_start=start)
        one, _ = single.predict(obs1, episode_start=np.array([start[1]]))
        assert state is None and action.shape == (2, 4) and action.dtype == np.float32
        np.testing.assert_array_equal(action[1], one)
        obs, *_ = vec.step(action)
        obs1, *_ = env1.step(one)
        start = np.array([False, False])


# ----------------------------------------------------------------------------- evaluate
def test_evaluate_scores_against_the_committed_reference(tmp_path):
    seeds = board_seeds("paper", 2)
    ref = evaluate(REFERENCE, seeds=seeds, committed=tmp_path / "none.json")
    assert ref.score == 100.0  # on the board itself: its own anchor
    committed = tmp_path / "board.json"
    committed.write_text(json.dumps({"schema": SCHEMA,
                                     "tracks": {"paper": {REFERENCE: ref.summary}}}))
    pd = evaluate(SPEC, seeds=seeds, committed=committed)
    assert pd.score == pytest.approx(100 * ref.summary[HEADLINE] / pd.summary[HEADLINE])
    assert pd.score < 100  # a PD does not beat the MPC
    assert evaluate(SPEC, seeds=seeds[:1], committed=tmp_path / "none.json").score is None


@pytest.mark.parametrize("kwargs, match", [
    ({"track": "random"}, "track"),
    ({"seeds": []}, "seeds"),
    ({"seeds": [-1]}, "seeds"),
    ({"seeds": [3, 3]}, "seeds"),
    ({"seeds": "0-3"}, "seeds"),
    ({"seeds": [1.5]}, "seeds"),
])
def test_evaluate_refuses_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate("zero", **kwargs)


def test_evaluate_refuses_an_object_without_predict():
    with pytest.raises(ValueError, match="predict"):
        evaluate(object())


# ----------------------------------------------------------------------------- the board
def test_output_folders_never_collide(tmp_path, monkeypatch):
    a = tmp_path / "ppo" / "PKMTrackRandomError-v0_1"
    b = tmp_path / "sac" / "PKMTrackRandomError-v0_1"
    a.mkdir(parents=True)
    b.mkdir(parents=True)
    names = {user_board.output_name([str(a)]), user_board.output_name([str(b)]),
             user_board.output_name([str(a)], '{"x": 1}'), user_board.output_name([SPEC])}
    assert len(names) == 4
    assert user_board.output_name([str(a)]).startswith("ppo-PKMTrackRandomError-v0_1_")
    # The same policy from another working directory: the same folder (its records resume).
    monkeypatch.chdir(REPO)
    here = user_board.output_name(["examples/pd_policy.py:make_policy"])
    assert here == user_board.output_name([SPEC])
    assert here.startswith("pd_policy-make_policy_")


def _parse_error(capsys, argv) -> str:
    with pytest.raises(SystemExit) as exc:
        board_cli.parse(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize("extra", [["--policy", SPEC], ["--overwrite"],
                                   ["--policy-kwargs", '{"kp": 50}']])
def test_check_refuses_policy_options(capsys, extra):
    """Defect 13: ``--check`` ignored ``--policy`` without a word."""
    err = _parse_error(capsys, ["--check", *extra])
    assert "--check" in err and extra[0] in err


def test_a_policy_board_never_replaces_a_larger_one(tmp_path, capsys):
    out = tmp_path / "board"
    out.mkdir()
    rows = {"user:x": {"episodes": 20}}
    (out / "leaderboard.json").write_text(json.dumps({"tracks": {"paper": rows,
                                                                 "heldout": rows}}))
    err = _parse_error(capsys, ["--policy", SPEC, "--out", str(out), "--tracks", "paper",
                                "--episodes", "5", "--agents", str(tmp_path / "none")])
    assert "holds a board of 40 episodes" in err and "makes 5" in err
    assert user_board.planned_episodes(["paper", "heldout"], 20, [], {}, [SPEC]) == 40


def _row(value: float, family: str = "MPC") -> dict:
    return {"rmse_true_scaled": value, "rmse_tracking_scaled": value, "family": family}


def test_nearest_committed_entries_surround_the_users_row():
    committed = {"tracks": {
        "paper": {REFERENCE: _row(1.0), "a": _row(2.0), "b": _row(3.0), "c": _row(4.0),
                  "d": _row(5.0), "e": _row(6.0), "odd": {"rmse_true_scaled": 3.4}},
        "heldout": {REFERENCE: _row(1.0), "a": _row(9.0), "b": _row(2.0), "e": _row(3.0)},
    }}
    board = {"tracks": {"paper": {"user:p": _row(3.5)}, "heldout": {"user:p": _row(8.0)}}}
    nearest = user_board.nearest_committed(committed, board, ["paper", "heldout"], 2)
    # paper: b, c around 3.5 (one missing field: "odd" is left out), a, d two away;
    # heldout: e, b below 8 and a above; the union on both tracks where it exists.
    assert sorted(nearest["paper"]) == ["a", "b", "c", "d", "e"]
    assert sorted(nearest["heldout"]) == ["a", "b", "e"]
    assert nearest["paper"]["c"] is committed["tracks"]["paper"]["c"]
    assert user_board.nearest_committed({}, board, ["paper"]) == {}


def test_snapshot_sees_every_change(tmp_path):
    root = tmp_path / "results"
    (root / "user" / "mine").mkdir(parents=True)
    (root / "a.json").write_text("1")
    (root / "agents").mkdir()
    (root / "agents" / "b.zip").write_bytes(b"x")
    before = user_board.snapshot(root, [root / "user"])
    (root / "a.json").write_text("2")
    (root / "agents" / "b.zip").unlink()
    (root / "new.md").write_text("")
    (root / "user" / "mine" / "scratch").write_text("ignored")
    os.utime(root / "a.json", (0, 0))  # a restored time stamp does not hide a change
    assert user_board.changes(before, user_board.snapshot(root, [root / "user"])) == [
        "a.json (modified)", "new.md (added)", "agents/b.zip (deleted)"]


TAMPER = """
from pathlib import Path
import numpy as np


class Zero:
    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros(4, np.float32), None


def make(env, target=None):
    if target:
        Path(target).write_text("changed by a policy")
    return Zero()
"""


@pytest.mark.slow
def test_a_policy_that_writes_into_results_fails_the_run(tmp_path, monkeypatch, capsys):
    """Defect 17: the board of a policy that changed results/ is reported and exits 1; an
    honest policy's board exits 0 and shows the committed entries next to it."""
    repo = tmp_path / "repo"
    (repo / "results" / "agents").mkdir(parents=True)
    committed = repo / "results" / "leaderboard.json"
    seeds = board_seeds("paper", 1)
    rows = {name: evaluate(name, seeds=seeds, committed=tmp_path / "none").summary
            for name in (REFERENCE, "zero", "task-space-pd")}
    committed.write_text(json.dumps({"schema": SCHEMA, "tracks": {"paper": rows}}))
    policy = tmp_path / "tamper.py"
    policy.write_text(TAMPER)
    monkeypatch.setattr(common_cli, "REPO_ROOT", repo)
    base = ["--policy", f"{policy}:make", "--tracks", "paper", "--episodes", "1",
            "--agents", str(repo / "results" / "agents"), "--board", str(committed),
            "--no-progress"]
    assert board_cli.main([*base, "--out", str(tmp_path / "honest")]) == 0
    board = json.loads((tmp_path / "honest" / "leaderboard.json").read_text())
    assert "the --policy run changed" not in capsys.readouterr().err
    assert set(board["reference"]["paper"]) == {REFERENCE, "zero", "task-space-pd"}
    target = repo / "results" / "leaderboard.json"
    code = board_cli.main([*base, "--out", str(tmp_path / "tampered"), "--policy-kwargs",
                           json.dumps({"target": str(target)})])
    err = capsys.readouterr().err
    assert code == 1
    assert "leaderboard.json (modified)" in err and "no policy may touch" in err
