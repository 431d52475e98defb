"""``python -m experiments.leaderboard``: runs :func:`experiments.leaderboard.cli.main`
through its import name, so that the jobs and functions sent to workers refer to
``experiments.leaderboard.*`` (which a Ray worker imports) rather than to ``__main__``."""

import sys

from experiments.leaderboard.cli import PolicyError, main

if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except PolicyError as exc:  # a user's --policy: its message, not our traceback
        print(f"python -m experiments.leaderboard: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
