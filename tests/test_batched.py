"""Batched evaluation (experiments.batched, experiments.leaderboard.records): an entry's seeds
through the native vector env and one batched predict give the records of single episodes."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import pkm_env  # noqa: F401  (registers the environments)
from controllers import registry
from experiments.batched import run_episodes
from experiments.evaluation import containment_episode, run_episode
from experiments.leaderboard import records

REPO = Path(__file__).resolve().parents[1]
SEEDS = [20_000, 20_001, 20_002]
SERIES = ("true_error", "measured_error", "torque", "action", "reward", "cost")


@pytest.mark.parametrize("name", ["mpc-incremental-set-point",
                                  "mpc-positional-set-vertices-constrained"
                                  if "mpc-positional-set-vertices-constrained"
                                  in registry.names() else "mpc-positional-set-vertices",
                                  "computed-torque", "zero"])
def test_a_batch_gives_the_single_episodes_bit_for_bit(name):
    env = gym.make("PKMTrack-v1", mass_mismatch=1.2)
    recs, inside = run_episodes("PKMTrack-v1", {"mass_mismatch": 1.2},
                                registry.make(name, env, 0), SEEDS,
                                containment=name.startswith("mpc"))
    for seed, rec, box in zip(SEEDS, recs, inside, strict=True):
        policy = registry.make(name, env, 0)
        if name.startswith("mpc"):
            single = containment_episode(env, policy, seed=seed)
            np.testing.assert_array_equal(box["inside"], single["inside"])
            single = single["record"]
        else:
            single = run_episode(env, policy, seed=seed)
        for field in SERIES:
            np.testing.assert_array_equal(getattr(rec, field), getattr(single, field), field)
        assert (rec.termination, rec.inconsistencies, rec.steps) == (
            single.termination, single.inconsistencies, single.steps)
        np.testing.assert_array_equal(rec.failure_error, single.failure_error)
    assert recs[0].termination == ("tracking_error" if name == "zero" else "")


def test_batched_board_records_equal_the_unbatched_ones(tmp_path):
    """What the board stores: every field of a batched record but the timing equals the
    one-episode runner's (containment and the tracking-phase metrics included)."""
    jobs = [records.board_job("mpc-incremental-set-point", "", "heldout", s)
            for s in (10_000, 10_001)]
    batch = records.plan_batches(jobs, tmp_path / "runs", records.validate_record).batches
    assert len(batch) == 1 and batch[0].keep == tuple(jobs)
    batched = records.run_batch(batch[0], str(tmp_path))
    for job in jobs:
        single = records.run_job(job, str(tmp_path))
        records.validate_record(job, batched[job.key])
        assert {k: v for k, v in batched[job.key].items() if k != "median_compute"} == \
            {k: v for k, v in single.items() if k != "median_compute"}


AGENT = REPO / "results" / "agents" / "ppo"


@pytest.mark.skipif(not AGENT.is_dir(), reason="no committed ppo agent")
def test_an_agents_batch_is_its_block_and_close_to_single_episodes(tmp_path):
    """An agent's network takes the block's rows in one pass: the record asked for alone is
    the one of the whole block (so --check reproduces the board), and within float32
    rounding of the single-episode run."""
    run = sorted(p for p in AGENT.iterdir() if p.is_dir())[0]
    job = records.board_job("ppo", run.name, "paper", 20_003)
    alone = records.plan_batches([job], tmp_path / "runs", records.validate_record).batches
    assert len(alone) == 1 and alone[0].seeds == tuple(range(20_000, 20_020))
    assert alone[0].keep == (job,)
    block = [records.board_job("ppo", run.name, "paper", s) for s in alone[0].seeds]
    whole = records.plan_batches(block, tmp_path / "runs", records.validate_record).batches
    assert [b.seeds for b in whole] == [alone[0].seeds]
    agents = str(REPO / "results" / "agents")
    one = records.run_batch(alone[0], agents)[job.key]
    assert one == records.run_batch(whole[0], agents)[job.key] | {
        "median_compute": one["median_compute"]}
    single = records.run_job(job, agents)
    for field in ("rmse_true", "rmse_tracking", "rmse_transient"):
        np.testing.assert_allclose(one[field], single[field], rtol=1e-4)
    assert one["length"] == single["length"] and one["failed"] == single["failed"]


def test_stored_records_are_not_run_again(tmp_path):
    runs = tmp_path / "runs"
    jobs = [records.board_job("zero", "", "paper", s) for s in (20_000, 20_001, 20_002)]
    done = records.run_job(jobs[1], str(tmp_path))
    from experiments import campaign

    campaign.JsonStore(runs).save(jobs[1], done)
    plan = records.plan_batches(jobs, runs, records.validate_record)
    assert plan.stored == {jobs[1].key: done}
    assert [b.keep for b in plan.batches] == [(jobs[0], jobs[2])]
    assert plan.batches[0].seeds == (20_000, 20_002)
