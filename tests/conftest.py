"""Test configuration: one BLAS thread (see ``experiments/threads.py`` for why)."""

from experiments.threads import one_thread_default

one_thread_default()

import pytest  # noqa: E402


class CountingRunJob:
    """Stands in for ``experiments.leaderboard.run_job`` (``--workers 1`` runs it in-process)
    and keeps the keys of the jobs that actually ran."""

    def __init__(self, real):
        self.ran: list[str] = []
        self._real = real

    def __call__(self, job, *args, **kwargs):
        self.ran.append(job.key)
        return self._real(job, *args, **kwargs)


@pytest.fixture
def counting(monkeypatch):
    """The leaderboard's job runner, counting the jobs it runs (``counting.ran``)."""
    from experiments import leaderboard

    counter = CountingRunJob(leaderboard.run_job)
    monkeypatch.setattr(leaderboard, "run_job", counter)
    return counter
