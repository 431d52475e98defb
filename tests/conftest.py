"""Test configuration: one BLAS thread (see ``experiments/threads.py`` for why)."""

from experiments.threads import one_thread_default

one_thread_default()

import pytest  # noqa: E402


class CountingRunJob:
    """Stands in for ``experiments.leaderboard.records.run_job`` (``--workers 1`` runs it
    in-process) and keeps the keys of the jobs that actually ran."""

    def __init__(self, real):
        self.ran: list[str] = []
        self._real = real

    def __call__(self, job, *args, **kwargs):
        self.ran.append(job.key)
        return self._real(job, *args, **kwargs)


class CountingRunBatch:
    """Stands in for ``experiments.leaderboard.records.run_batch`` and adds the keys of the
    episodes each batch ran to the same list."""

    def __init__(self, real, ran: list[str]):
        self.ran = ran
        self._real = real

    def __call__(self, batch, *args, **kwargs):
        self.ran.extend(job.key for job in batch.keep)
        return self._real(batch, *args, **kwargs)


@pytest.fixture
def counting(monkeypatch):
    """The leaderboard's job runners, counting the episodes they run (``counting.ran``):
    one at a time (a user's policy, an oracle) or in batches (every other entry)."""
    from experiments.leaderboard import records

    counter = CountingRunJob(records.run_job)
    monkeypatch.setattr(records, "run_job", counter)  # where run_jobs looks it up
    monkeypatch.setattr(records, "run_batch", CountingRunBatch(records.run_batch, counter.ran))
    return counter


@pytest.fixture(scope="module")
def agents_dir(tmp_path_factory):
    """An empty agent folder: the test boards rank built-in entries only."""
    return tmp_path_factory.mktemp("no_agents")


@pytest.fixture(scope="module")
def board_dir(request, tmp_path_factory, agents_dir):
    """A small board made once per test module, by ``experiments.leaderboard.main`` with the
    arguments of the module's ``board_args(out, agents)`` (its entries, tracks, episodes)."""
    from experiments import leaderboard

    out = tmp_path_factory.mktemp("board")
    assert leaderboard.main(request.module.board_args(out, agents_dir)) == 0
    return out
