"""RL Zoo for the sbx (JAX) runs: ``python -m experiments.zoo {train,enjoy} <RL Zoo's arguments>``.

    python -m experiments.zoo enjoy --algo sac --env PKMTrackRandomError-v0 \\
        --gym-packages pkm_env -f results/agents --exp-id 1 --no-render -n 700
    python -m experiments.zoo train --algo crossq --env PKMTrackRandomFiltered-v0 \\
        --gym-packages pkm_env --conf-file experiments/hyperparams/crossq.yml

RL Zoo builds and loads the classes of stable-baselines3 and sb3-contrib only; a run trained
with ``--framework jax`` (its ``metadata.json`` says ``"framework": "jax"``) holds an sbx
model, which ``rl_zoo3.enjoy`` cannot load.  This command puts sbx's off-policy classes
(:data:`SBX_ALGOS`) under RL Zoo's names for this process (the patch sbx's own README gives)
and runs RL Zoo's ``train`` or ``enjoy`` unchanged with the rest of the command line, so
every RL Zoo argument means what it means there.  PPO and RecurrentPPO stay
stable-baselines3's and sb3-contrib's: the project trains them with torch.
"""

from __future__ import annotations

import importlib
import sys

from controllers.agents import algorithm_class

__all__ = ["SBX_ALGOS", "use_sbx", "main"]

#: RL Zoo's names that this command maps to sbx's classes.
SBX_ALGOS = ("sac", "td3", "tqc", "crossq")
#: The RL Zoo commands it runs.
SUBCOMMANDS = ("train", "enjoy")
USAGE = ("usage: python -m experiments.zoo {train,enjoy} <RL Zoo's arguments>\n"
         "  RL Zoo's train or enjoy with sbx's " + ", ".join(SBX_ALGOS) + " (the runs of "
         "--framework jax);\n  `python -m experiments.zoo enjoy --help` lists RL Zoo's "
         "arguments")


def use_sbx() -> dict:
    """Map :data:`SBX_ALGOS` to sbx's classes in RL Zoo's algorithm table (in place, for this
    process); returns the table.  ``ValueError`` if sbx is not installed."""
    import rl_zoo3

    for algo in SBX_ALGOS:
        rl_zoo3.ALGOS[algo] = algorithm_class(algo, "jax")
    return rl_zoo3.ALGOS


def main(argv=None) -> int:
    """Run RL Zoo's ``train`` or ``enjoy`` (``argv[0]``) with sbx's classes; the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(USAGE)
        return 0
    if not argv or argv[0] not in SUBCOMMANDS:
        given = f"got {argv[0]!r}" if argv else "got nothing"
        print(f"{USAGE}\nexperiments.zoo: the first argument must be train or enjoy, {given}",
              file=sys.stderr)
        return 2
    try:
        use_sbx()
    except ValueError as exc:  # sbx missing
        print(f"experiments.zoo: {exc}", file=sys.stderr)
        return 2
    command, rest = argv[0], argv[1:]
    module = importlib.import_module(f"rl_zoo3.{command}")
    sys.argv = [f"python -m experiments.zoo {command}", *rest]
    getattr(module, command)()  # rl_zoo3.train.train() / rl_zoo3.enjoy.enjoy() read sys.argv
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
