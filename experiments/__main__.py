"""``python -m experiments``: the list of commands (each is ``python -m experiments.<name>``)."""

import sys

COMMANDS = ("leaderboard", "table1", "figures", "containment", "kalman_tuning",
            "machine_study", "train", "sweep", "learning_curves", "robustness", "zoo")

if __name__ == "__main__":
    print("experiments is a package of commands; run one of: "
          + ", ".join(f"python -m experiments.{c}" for c in COMMANDS)
          + " (docs/cli.md)", file=sys.stderr)
    raise SystemExit(2)
