"""One episode study (issue 28): every study's job is an ``experiments.episodes.EpisodeJob``
and every record has the one schema, validated by one function."""

from __future__ import annotations

import functools
import pickle

import pytest

from experiments import containment, episodes, machine_study, table1
from experiments.episodes import RECORD_FIELDS, EpisodeJob, run_job, validate_record
from experiments.leaderboard import board_job, make_policy
from experiments.robustness import study


def test_a_job_is_hashable_picklable_and_keeps_its_env_arguments():
    job = EpisodeJob("zero", "", "PKMTrack-v1", {"wrench": [0.5, 0.5, 0.01], "speed": 2.0}, 3)
    assert hash(job) == hash(EpisodeJob("zero", "", "PKMTrack-v1",
                                        {"speed": 2.0, "wrench": (0.5, 0.5, 0.01)}, 3))
    assert pickle.loads(pickle.dumps(job)) == job
    assert job.kwargs == {"speed": 2.0, "wrench": (0.5, 0.5, 0.01)}
    with job.make_env() as env:
        assert env.unwrapped.episode_steps == 350  # speed 2 halves the reference
    # Without a cell, environments that differ in an argument get different keys.
    other = EpisodeJob("zero", "", "PKMTrack-v1", {"speed": 1.5}, 3)
    assert job.key != other.key and job.key.startswith("zero/PKMTrack-v1-")
    assert EpisodeJob("zero", "", "PKMTrack-v1", {}, 3).key == "zero/PKMTrack-v1/run-3"


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"entry": 3}, "entry"), ({"seed": -1}, "seed"), ({"seed": True}, "seed"),
    ({"seed": 1.5}, "seed"), ({"cell": None}, "cell"),
    ({"env_kwargs": {"reference": {"a": 1}}}, "env_kwargs"),
])
def test_bad_job_fields_are_refused_by_name(kwargs, name):
    args = {"entry": "zero", "variant": "", "env_id": "PKMTrack-v1", "env_kwargs": {},
            "seed": 0, "cell": "c"} | kwargs
    with pytest.raises(ValueError, match=name):
        EpisodeJob(**args)


def _builders():
    """One job of each study, and how that study makes its policy."""
    board = functools.partial(make_policy, agent_dir=None)
    return {
        "leaderboard": (board_job("zero", "", "mismatch", 30_000), board),
        "robustness": (study.study_job("zero", "", "mass_mismatch", 1.2, 40_000), board),
        "table1": (table1.table1_job("Exp.3", 0), table1._policy),
        "machine study": (machine_study.study_job(1.0, None, 0.005, "Exp.3", 0),
                          machine_study._policy),
        "containment": (containment.study_job("heldout", "positional", "sound", None, 40_000),
                        containment._policy),
    }


@pytest.mark.parametrize("name", list(_builders()))
def test_every_study_runs_its_jobs_into_the_one_record_schema(name):
    job, make = _builders()[name]
    record = run_job(job, make)
    assert set(record) == RECORD_FIELDS and validate_record(job, record) is record
    assert record["job"] == job.key and record["cell"] == job.cell
    with job.make_env() as env:
        assert record["length"] <= env.unwrapped.episode_steps
    box = name in ("table1", "machine study", "containment")  # MPC policies hold a box
    assert len(record["containment"]) == (episodes.CONTAINMENT_LENGTH if box else 0)


def test_the_machine_studys_short_period_runs_the_whole_reference():
    job = machine_study.study_job(1.0, None, 0.005, "Exp.3", 0)
    assert episodes.episode_steps(job) == 1400  # 7 s at 5 ms


def test_a_record_of_another_job_is_refused_naming_the_field():
    job = board_job("zero", "", "paper", 20_000)
    record = run_job(job, functools.partial(make_policy, agent_dir=None))
    other = study.study_job("zero", "", "nominal", 0.0, 20_000)
    with pytest.raises(ValueError, match="job is"):
        validate_record(other, record)
    with pytest.raises(ValueError, match="length must be an integer in \\[1, 700\\]"):
        validate_record(job, record | {"length": 701})
