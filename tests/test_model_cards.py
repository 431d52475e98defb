"""experiments.zoo: the model card of every agent run (from its metadata and the board), and
the mark that makes plain ``rl_zoo3.enjoy`` on an sbx run name ``experiments.zoo`` (issue 29,
item 7).  Everything runs on temporary copies of committed runs: results/ is only read."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from experiments import video, zoo
from experiments.leaderboard.summary import HEADLINE

pytest.importorskip("yaml")
REPO = Path(__file__).resolve().parents[1]
AGENTS = REPO / "results" / "agents"
#: One run of an sbx (JAX) agent and one of a torch agent whose folder is not its algo.
RUNS = {"sac": "PKMTrackRandomError-v0_1", "ppo-lstm": "PKMTrackRandomError-v0_1"}


@pytest.fixture
def agents(tmp_path) -> Path:
    """A temporary copy of one run of each of :data:`RUNS`."""
    if not all((AGENTS / entry / run / "metadata.json").is_file() for entry, run in RUNS.items()):
        pytest.skip("the committed agents are not in this checkout")
    for entry, run in RUNS.items():
        shutil.copytree(AGENTS / entry / run, tmp_path / "agents" / entry / run)
    return tmp_path / "agents"


def board() -> dict:
    """A board with a row of each entry (the card quotes its score, headline and this run's)."""
    def row(score, value, own):
        return {HEADLINE: value, "score": score, "episodes": 40,
                f"{HEADLINE}_per_variant": {"PKMTrackRandomError-v0_1": own}}

    return {"tracks": {"paper": {"sac": row(12.5, 0.0821, 0.0799),
                                 "ppo-lstm": row(9.75, 0.1052, 0.1108)},
                       "heldout": {"sac": row(11.0, 0.09, 0.0913)}}}


def test_every_run_gets_a_card_from_its_metadata_and_the_board(agents, tmp_path):
    (tmp_path / "board.json").write_text(json.dumps(board()))
    written = zoo.write_model_cards(agents, tmp_path / "board.json")
    assert sorted(p.relative_to(agents).as_posix() for p in written) == [
        f"{entry}/{run}/README.md" for entry, run in sorted(RUNS.items())]
    sac = (agents / "sac" / RUNS["sac"] / "README.md").read_text()
    meta = json.loads((agents / "sac" / RUNS["sac"] / "metadata.json").read_text())
    for text in ("| algorithm | `sac` |", "`jax`: sbx (JAX)", "`tracking_error`, 4 frame(s)",
                 "| env_kwargs | `{}` |", f"{meta['timesteps']} steps",
                 f"| seed | {meta['seed']} ", meta["git_commit"][:7],
                 f"scaled true RMSE {meta['final_eval']['rmse_true_scaled']:.4f}",
                 "| `paper` | 12.5 | 0.0821 | 0.0799 | 40 |",
                 "| `heldout` | 11.0 | 0.0900 | 0.0913 | 40 |",
                 "python -m experiments.zoo enjoy --algo sac --env PKMTrackRandomError-v0 "
                 "--gym-packages pkm_env -f results/agents --exp-id 1 --no-render -n 700"):
        assert text in sac, text
    lstm = (agents / "ppo-lstm" / RUNS["ppo-lstm"] / "README.md").read_text()
    for text in ('| env_kwargs | `{"frame_stack": 1}` |', "`tracking_error`, 1 frame(s)",
                 "RL with memory", 'ln -sfn "$PWD/results/agents/ppo-lstm" zoo/ppo_lstm',
                 "python -m rl_zoo3.enjoy --algo ppo_lstm --env PKMTrackRandomError-v0 "
                 "--gym-packages pkm_env -f zoo --exp-id 1"):
        assert text in lstm, text
    # The card's commands name arguments the commands take.
    settings = video.parse(["--entry", "ppo-lstm", "--run", RUNS["ppo-lstm"], "--track",
                            "paper", "--agents", str(agents), "--out", str(tmp_path)])
    assert settings.variant == RUNS["ppo-lstm"]
    # Without a board the card says what it knows and nothing about the board.
    assert "On the leaderboard" not in zoo.model_card(agents / "sac" / RUNS["sac"])


def test_a_run_without_metadata_has_no_card(tmp_path):
    (tmp_path / "x" / "run_1").mkdir(parents=True)
    with pytest.raises(ValueError, match="metadata"):
        zoo.model_card(tmp_path / "x" / "run_1")


def test_sbx_runs_are_marked_once_and_still_load(agents):
    from controllers.agents import load_agent

    sac, lstm = agents / "sac" / RUNS["sac"], agents / "ppo-lstm" / RUNS["ppo-lstm"]
    config = lstm / "PKMTrackRandomError-v0" / "config.yml"
    before = config.read_bytes()
    # The committed sbx runs are marked already: marking again changes nothing.  A copy with
    # the mark taken out is marked once.
    sac_config = sac / "PKMTrackRandomError-v0" / "config.yml"
    marked = sac_config.read_text()
    assert not zoo.mark_sbx_run(sac) and sac_config.read_text() == marked
    unmarked = marked[:marked.index("  - - env_wrapper")]
    sac_config.write_text(unmarked)
    assert zoo.mark_sbx_run(sac) and not zoo.mark_sbx_run(sac)  # idempotent
    assert not zoo.mark_sbx_run(lstm) and config.read_bytes() == before  # torch: untouched
    assert "experiments.zoo.RequiresSbx" in (sac / "PKMTrackRandomError-v0" / "config.yml"
                                             ).read_text()
    load_agent(sac, gym.make("PKMTrack-v1"))  # the project's own reader ignores the mark


def test_requires_sbx_stops_plain_rl_zoo_and_passes_experiments_zoo(monkeypatch):
    rl_zoo3 = pytest.importorskip("rl_zoo3")
    pytest.importorskip("sbx")
    import stable_baselines3

    monkeypatch.setitem(rl_zoo3.ALGOS, "sac", stable_baselines3.SAC)
    monkeypatch.setattr(sys, "argv", ["enjoy.py", "--algo", "sac", "--exp-id", "1"])
    with pytest.raises(SystemExit, match="python -m experiments.zoo enjoy --algo sac "
                                         "--exp-id 1"):
        zoo.RequiresSbx(gym.make("PKMTrack-v1"), algo="sac")
    monkeypatch.setitem(rl_zoo3.ALGOS, "sac", zoo.algorithm_class("sac", "jax"))
    env = gym.make("PKMTrack-v1")
    assert zoo.RequiresSbx(env, algo="sac").env is env


@pytest.mark.slow
def test_plain_rl_zoo_enjoy_on_an_sbx_run_names_experiments_zoo(agents):
    pytest.importorskip("rl_zoo3")
    zoo.mark_sbx_run(agents / "sac" / RUNS["sac"])
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    args = ["--algo", "sac", "--env", "PKMTrackRandomError-v0", "--gym-packages", "pkm_env",
            "-f", str(agents), "--exp-id", "1", "--no-render", "-n", "5"]
    plain = subprocess.run([sys.executable, "-m", "rl_zoo3.enjoy", *args], cwd=REPO,
                           capture_output=True, text=True, env=env, timeout=600)
    assert plain.returncode == 1
    assert "python -m experiments.zoo enjoy --algo sac" in plain.stderr
    assert "has no attribute 'actor'" not in plain.stderr
    ours = subprocess.run([sys.executable, "-m", "experiments.zoo", "enjoy", *args], cwd=REPO,
                          capture_output=True, text=True, env=env, timeout=600)
    assert ours.returncode == 0, ours.stderr[-2000:]
