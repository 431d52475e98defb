"""``python -m experiments.leaderboard``: runs :func:`experiments.leaderboard.cli.main`
through its import name, so that the jobs and functions sent to workers refer to
``experiments.leaderboard.*`` (which a Ray worker imports) rather than to ``__main__``."""

from experiments.leaderboard.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
