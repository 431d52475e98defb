"""The board's headline (issue 26): the tracking-phase metric on hand-made error series, the
privileged oracle and its isolation, ``--check`` of the new numbers, records of the old
metric refused."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from controllers import registry
from controllers.oracle import OracleMPCPolicy
from experiments import leaderboard
from experiments.evaluation import (
    SETTLING_BAND,
    SETTLING_STEPS,
    EpisodeRecord,
    phase_metrics,
    run_episode,
)
from experiments.leaderboard import records, summary
from experiments.leaderboard.entries import is_oracle

SCALE = np.array([5e-3, 5e-3, 1e-2])  # the env's documented default error_scale
BOUND = np.array([0.03, 0.03, 0.15])  # its default max_tracking_error
ORACLE = "oracle-mpc-incremental-constrained"
REFERENCE = "mpc-incremental-set-point"
T = 700


def record(error, termination: str = "", steps: int = T) -> EpisodeRecord:
    """An episode record holding only what the phase metrics read."""
    error = np.asarray(error, dtype=float)
    n = len(error)
    zeros = np.zeros((n, 4))
    return EpisodeRecord(measured_error=error, true_error=error, torque=zeros, action=zeros,
                         reward=np.ones(n), compute=np.zeros(n), cost=np.full(n, np.nan),
                         termination=termination, inconsistencies=0, steps=steps,
                         failure_error=BOUND, error_scale=SCALE)


# ----------------------------------------------------------------------------- the metric
def test_phase_rmse_of_a_known_series():
    """Constant errors per phase: the RMSE of each phase is that constant, per axis."""
    err = np.empty((T, 3))
    err[:SETTLING_STEPS] = [2e-3, -1e-3, 4e-3]
    err[SETTLING_STEPS:] = [1e-4, 2e-4, -3e-4]
    m = phase_metrics(record(err))
    assert m["rmse_transient"] == pytest.approx([2e-3, 1e-3, 4e-3], rel=1e-12)
    assert m["rmse_tracking"] == pytest.approx([1e-4, 2e-4, 3e-4], rel=1e-12)
    # An alternating series: the RMSE is the root of the mean square, not the mean.
    err[SETTLING_STEPS:] = 0.0
    err[SETTLING_STEPS::2] = [3e-4, 0.0, 0.0]
    assert phase_metrics(record(err))["rmse_tracking"][0] == pytest.approx(3e-4 / np.sqrt(2))


def test_settling_step_is_the_first_step_after_which_the_error_stays_in_the_band():
    err = np.full((T, 3), 1e-5)
    band_x = SETTLING_BAND * SCALE[0] * np.sqrt(3)  # the norm of an error in x alone
    err[:10, 0] = 2 * band_x  # outside until step 10
    assert phase_metrics(record(err))["settling_step"] == 10
    err[400, 0] = 1.01 * band_x  # a late excursion: settled only after it
    assert phase_metrics(record(err))["settling_step"] == 401
    err[400, 0] = 0.99 * band_x
    assert phase_metrics(record(err))["settling_step"] == 10
    assert phase_metrics(record(np.full((T, 3), 1e-6)))["settling_step"] == 0
    err[-1, 0] = 2 * band_x  # outside at the last step: never settled
    assert phase_metrics(record(err))["settling_step"] is None


def test_a_failed_episode_counts_the_missing_steps_at_the_termination_bound():
    k = 300  # it fails after k steps, of which k - SETTLING_STEPS are tracking
    err = np.full((k, 3), 1e-4)
    m = phase_metrics(record(err, termination="tracking_error"))
    tracked, missing = k - SETTLING_STEPS, T - k
    want = np.sqrt((tracked * 1e-4**2 + missing * BOUND**2) / (T - SETTLING_STEPS))
    assert m["rmse_tracking"] == pytest.approx(want.tolist(), rel=1e-12)
    assert m["settling_step"] is None
    # Failing within the transient: the whole tracking phase is at the bound.
    early = phase_metrics(record(np.full((20, 3), 1e-4), termination="workspace"))
    assert early["rmse_tracking"] == pytest.approx(BOUND.tolist(), rel=1e-12)


@pytest.mark.parametrize("k", [10, 60, 350, 699])
def test_failing_never_scores_better_than_finishing(k):
    """From the same first k steps, finishing with any error an episode that goes on can have
    (at most the bound) never scores worse than failing at step k."""
    rng = np.random.default_rng(k)
    prefix = rng.uniform(-1, 1, (k, 3)) * BOUND
    failed = phase_metrics(record(prefix, termination="tracking_error"))["rmse_tracking"]
    for rest in (np.zeros((T - k, 3)), BOUND * np.ones((T - k, 3)),
                 rng.uniform(-1, 1, (T - k, 3)) * BOUND):
        finished = phase_metrics(record(np.vstack([prefix, rest])))["rmse_tracking"]
        assert np.all(np.array(finished) <= np.array(failed) * (1 + 1e-12))


def test_phase_metrics_need_the_episode_constants():
    rec = record(np.zeros((T, 3)))
    rec.failure_error = None
    with pytest.raises(ValueError, match="failure_error"):
        phase_metrics(rec)


# ----------------------------------------------------------------------------- the oracle
def test_the_oracle_sits_at_the_process_noise_floor():
    """With the true state the tracking-phase error is the process noise's: each step adds
    U(-rho, rho) to the pose, std rho/sqrt(3) (1e-6 m, 1e-6 m, 1e-6 rad by default).  A
    state handed one step late or a wrong model would leave a far larger error."""
    env = gym.make("PKMTrack-v1")
    rec = run_episode(env, registry.make(ORACLE, env, 0), seed=20_000, true_state=True)
    rho = env.unwrapped.nominal_model.rho[:3]
    tracking = np.array(phase_metrics(rec)["rmse_tracking"])
    assert rec.termination == ""
    assert np.all(tracking > 0.7 * rho / np.sqrt(3)) and np.all(tracking < 2 * rho / np.sqrt(3))


def test_the_true_model_oracle_uses_the_simulated_masses():
    env = gym.make("PKMTrack-v1", mass_mismatch=1.2)
    nominal = registry.make(ORACLE, env, 0).model.robot_params
    true = registry.make(ORACLE + "-true-model", env, 0).model.robot_params
    assert true.platform_mass == pytest.approx(1.2 * nominal.platform_mass)
    assert true.proximal_inertia == pytest.approx(1.2 * nominal.proximal_inertia)


def test_the_oracle_refuses_to_act_without_the_true_state():
    env = gym.make("PKMTrack-v1")
    oracle = registry.make(ORACLE, env, 0)
    obs, info = env.reset(seed=0)
    with pytest.raises(RuntimeError, match="true state"):
        oracle.predict(obs, episode_start=np.array([True]))
    with pytest.raises(RuntimeError, match="true state"):  # plain run_episode hands none
        run_episode(env, oracle, seed=0)
    oracle.set_true_state(np.concatenate([info["true_pose"], info["true_velocity"]]))
    with pytest.raises(ValueError, match="observation"):  # refused: the state stays handed
        oracle.predict(np.full_like(obs, np.nan), episode_start=np.array([True]))
    action, _ = oracle.predict(obs, episode_start=np.array([True]))
    with pytest.raises(RuntimeError, match="true state"):  # one state serves one step
        oracle.predict(obs)
    assert action.shape == (4,)
    with pytest.raises(ValueError, match="state"):
        oracle.set_true_state([np.nan] * 6)
    with pytest.raises(ValueError, match="filter"):
        OracleMPCPolicy(env.unwrapped.nominal_model, filter="kalman")


class Spy:
    """A user policy that would take the true state if anyone handed it over."""

    handed: list = []

    def set_true_state(self, state):
        Spy.handed.append(state)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.zeros(4, dtype=np.float32), state


def make_spy(env):
    return Spy()


def test_no_entry_but_the_registrys_oracles_gets_the_true_state(tmp_path):
    """The true state goes only to the registry's oracle family: a user's ``--policy`` or an
    agent with a ``set_true_state`` method, or named like an oracle, never gets it."""
    assert is_oracle(ORACLE) and is_oracle(ORACLE + "-true-model")
    assert [s.name for s in registry.entries("oracle")] == [ORACLE, ORACLE + "-true-model"]
    for name in (REFERENCE, "zero", "ppo", f"user:{ORACLE}", "user:tests.x:make",
                 ORACLE + "x"):
        assert not is_oracle(name), name
    Spy.handed.clear()
    job = records.board_job("user:tests.test_tracking_metric:make_spy", "d", "paper", 20_000)
    rec = records.run_job(job, str(tmp_path))
    assert rec["job"] == job.key and Spy.handed == []
    # The same policy run as if it were an oracle would be handed every state: the test can
    # see a handover when there is one.
    env = gym.make("PKMTrack-v1")
    steps = run_episode(env, Spy(), seed=0, true_state=True).reward.size
    assert len(Spy.handed) == steps > 0
    # An agent folder named like an oracle is refused (the registry's names are its own).
    (tmp_path / ORACLE / "seed0").mkdir(parents=True)
    with pytest.raises(ValueError, match="name of a built-in entry"):
        leaderboard.discover_agents(tmp_path)


# ----------------------------------------------------------------------------- the board
def board_args(out: Path, agents: Path) -> list[str]:
    return ["--out", str(out), "--agents", str(agents), "--tracks", "paper", "--episodes",
            "3", "--workers", "1", "--no-progress", "--entries",
            f"{ORACLE},{REFERENCE},mpc-incremental-set-point-constrained,"
            "mpc-positional-set-point"]


def test_the_board_ranks_by_the_tracking_phase_and_shows_the_floor(board_dir):
    board = json.loads((board_dir / "leaderboard.json").read_text())
    rows = board["tracks"]["paper"]
    assert board["schema"] == summary.SCHEMA == 3
    order = summary.rank_order(rows)
    assert ORACLE not in order and ORACLE not in board["overall"]
    assert order == sorted(order, key=lambda e: rows[e]["rmse_tracking_scaled"])
    for name in order:  # the headline: the mean of the episodes' scaled tracking RMSE
        eps = board["episodes"]["paper"][name]
        assert rows[name]["rmse_tracking_scaled"] == pytest.approx(
            np.mean([np.mean(np.array(r["rmse_tracking"]) / SCALE) for r in eps]), rel=1e-12)
    floor, ref = rows[ORACLE]["rmse_tracking_scaled"], rows[REFERENCE]["rmse_tracking_scaled"]
    assert board["score_anchors"]["paper"]["floor"] == {"entry": ORACLE,
                                                       "rmse_tracking_scaled": floor}
    assert floor < 1e-3 < ref  # the oracle is ~100x below the reference
    assert rows[ORACLE]["score"] is None and rows[ORACLE]["gap_closed"] is None
    assert rows[REFERENCE]["gap_closed"] == 0.0 and rows[REFERENCE]["score"] == 100.0
    for name in order:
        want = (ref - rows[name]["rmse_tracking_scaled"]) / (ref - floor)
        assert rows[name]["gap_closed"] == pytest.approx(want, rel=1e-12)
    pairs = board["pairs"]["paper"]
    assert [(p["better"], p["worse"]) for p in pairs] == list(zip(order, order[1:],
                                                                  strict=False))
    for p in pairs:
        a = {r["seed"]: np.mean(np.array(r["rmse_tracking"]) / SCALE)
             for r in board["episodes"]["paper"][p["better"]]}
        b = {r["seed"]: np.mean(np.array(r["rmse_tracking"]) / SCALE)
             for r in board["episodes"]["paper"][p["worse"]]}
        assert p["difference"] == pytest.approx(np.mean([a[k] - b[k] for k in a]), rel=1e-12)
        assert p["ci"][0] <= p["difference"] <= p["ci"][1]
    md = (board_dir / "leaderboard.md").read_text()
    assert f"| floor | {ORACLE} | oracle |" in md and "Neighbours in rank" in md


def test_check_catches_an_edited_tracking_phase_number(board_dir, tmp_path, capsys):
    agents = tmp_path / "no_agents"
    agents.mkdir()
    board = json.loads((board_dir / "leaderboard.json").read_text())
    first = board["episodes"]["paper"][REFERENCE][0]
    first["rmse_tracking"][1] *= 1.001
    out = tmp_path / "board"
    out.mkdir()
    (out / "leaderboard.json").write_text(json.dumps(board))
    (out / "leaderboard.md").write_text((board_dir / "leaderboard.md").read_text())
    assert leaderboard.main(["--out", str(out), "--agents", str(agents), "--tracks", "paper",
                             "--check", "--check-episodes", "1", "--no-progress"]) == 1
    text = capsys.readouterr().out
    assert f"{first['job']}: rmse_tracking committed" in text
    # A summary number edited alone (the episodes intact) is caught too.
    board = json.loads((board_dir / "leaderboard.json").read_text())
    board["tracks"]["paper"][REFERENCE]["settling_time_s"] = 0.5
    board["tracks"]["paper"]["mpc-positional-set-point"]["gap_closed"] = 0.0
    (out / "leaderboard.json").write_text(json.dumps(board))
    assert leaderboard.main(["--out", str(out), "--agents", str(agents), "--tracks", "paper",
                             "--check", "--check-episodes", "1", "--no-progress"]) == 1
    text = capsys.readouterr().out
    assert f"tracks.paper.{REFERENCE}.settling_time_s: committed 0.5" in text
    assert "tracks.paper.mpc-positional-set-point.gap_closed: committed 0.0" in text


def test_records_of_the_old_metric_are_refused_with_a_rerun_message(board_dir):
    """A record written before the tracking-phase metric is not mixed with new ones."""
    job = records.board_job(REFERENCE, "", "paper", 20_000)
    path = board_dir / "leaderboard_runs" / f"{job.key}.json"
    rec = json.loads(path.read_text())
    assert records.validate_record(job, rec) is rec
    for field in ("rmse_tracking", "rmse_transient", "settling_step"):
        del rec[field]
    with pytest.raises(ValueError, match="before the tracking-phase metric.*re-run"):
        records.validate_record(job, rec)
    from experiments import episodes, table1
    from experiments.robustness import study

    # One record schema for every study: the robustness study and Table 1 refuse it alike.
    assert study.validate_record is episodes.validate_record is records.validate_record
    for job in (study.study_job(REFERENCE, "", "nominal", 0.0, 1), table1.table1_job("Exp.3", 0)):
        rec |= {"job": job.key, "cell": job.cell, "entry": job.entry, "seed": job.seed}
        with pytest.raises(ValueError, match="before the tracking-phase metric"):
            study.validate_record(job, rec)


def test_a_committed_board_of_the_old_schema_is_refused(tmp_path, capsys):
    from experiments.leaderboard import cli

    path = tmp_path / "leaderboard.json"
    path.write_text(json.dumps({"schema": 2, "tracks": {}}))
    assert cli._read_committed(path) == {}
    assert "schema 2" in capsys.readouterr().err
    assert summary.score_anchors_of({"schema": 2, "tracks": {"paper": {}}}, ["paper"]) == {}
