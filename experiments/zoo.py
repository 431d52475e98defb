"""RL Zoo for the sbx (JAX) runs, ``python -m experiments.zoo {train,enjoy} <RL Zoo's
arguments>``, and the model cards of the committed agents, ``python -m experiments.zoo cards``.

    python -m experiments.zoo enjoy --algo sac --env PKMTrackRandomError-v0 \\
        --gym-packages pkm_env -f results/agents --exp-id 1 --no-render -n 700
    python -m experiments.zoo train --algo crossq --env PKMTrackRandomFiltered-v1 \\
        --gym-packages pkm_env --conf-file experiments/hyperparams/crossq.yml
    python -m experiments.zoo cards [--agents results/agents] [--board results/leaderboard.json]
    python -m experiments.zoo mark-sbx [--agents results/agents]

RL Zoo builds and loads the classes of stable-baselines3 and sb3-contrib only; a run trained
with ``--framework jax`` (its ``metadata.json`` says ``"framework": "jax"``) holds an sbx
model, which ``rl_zoo3.enjoy`` cannot load.  This command puts sbx's off-policy classes
(:data:`SBX_ALGOS`) under RL Zoo's names for this process (the patch sbx's own README gives)
and runs RL Zoo's ``train`` or ``enjoy`` unchanged with the rest of the command line, so
every RL Zoo argument means what it means there.  PPO and RecurrentPPO stay
stable-baselines3's and sb3-contrib's: the project trains them with torch.

Plain ``python -m rl_zoo3.enjoy`` on an sbx run fails deep in stable-baselines3 (``'SACPolicy'
object has no attribute 'actor'``).  ``mark-sbx`` (:func:`mark_sbx_run`) names
:class:`RequiresSbx` as RL Zoo's ``env_wrapper`` in every sbx run's ``config.yml``: under plain
RL Zoo it stops with the ``experiments.zoo`` command that replays the run, here it is the
identity.  ``cards`` (:func:`write_model_cards`) writes a model card ``README.md`` into every
run folder from the run's metadata and the board.
"""

from __future__ import annotations

import argparse
import importlib
import json
import shlex
import sys
from pathlib import Path

import gymnasium as gym

from controllers.agents import algorithm_class

__all__ = ["SBX_ALGOS", "RequiresSbx", "main", "mark_sbx_run", "model_card", "sbx_in_use",
           "use_sbx", "write_model_cards"]

#: RL Zoo's names that this command maps to sbx's classes.
SBX_ALGOS = ("sac", "td3", "tqc", "crossq")
#: The RL Zoo commands it runs.
SUBCOMMANDS = ("train", "enjoy")
#: This module's own commands.
OWN_COMMANDS = ("cards", "mark-sbx")
USAGE = ("usage: python -m experiments.zoo {train,enjoy} <RL Zoo's arguments>\n"
         "  RL Zoo's train or enjoy with sbx's " + ", ".join(SBX_ALGOS) + " (the runs of "
         "--framework jax);\n  `python -m experiments.zoo enjoy --help` lists RL Zoo's "
         "arguments\n"
         "       python -m experiments.zoo cards [--agents DIR] [--board FILE]\n"
         "  a model card README.md in every run folder of the agents\n"
         "       python -m experiments.zoo mark-sbx [--agents DIR]\n"
         "  plain rl_zoo3.enjoy on an sbx run then names experiments.zoo")
#: The wrapper :func:`mark_sbx_run` names in an sbx run's ``config.yml``.
WRAPPER = "experiments.zoo.RequiresSbx"
#: The repository-relative folder of the committed agents (the cards' commands use it).
AGENTS = "results/agents"


def use_sbx() -> dict:
    """Map :data:`SBX_ALGOS` to sbx's classes in RL Zoo's algorithm table (in place, for this
    process); returns the table.  ``ValueError`` if sbx is not installed."""
    import rl_zoo3

    for algo in SBX_ALGOS:
        rl_zoo3.ALGOS[algo] = algorithm_class(algo, "jax")
    return rl_zoo3.ALGOS


def sbx_in_use(algo: str) -> bool:
    """Whether RL Zoo's class for ``algo`` is sbx's in this process (:func:`use_sbx` ran)."""
    zoo = sys.modules.get("rl_zoo3")
    cls = getattr(zoo, "ALGOS", {}).get(algo) if zoo is not None else None
    return cls is not None and cls.__module__.split(".")[0] == "sbx"


class RequiresSbx(gym.Wrapper):
    """RL Zoo's ``env_wrapper`` of a run trained with sbx (:func:`mark_sbx_run`): the identity
    under ``python -m experiments.zoo``; under plain RL Zoo, whose ``algo`` is
    stable-baselines3's torch class and cannot load an sbx model, an exit (``SystemExit``,
    before the model is loaded) with the command that replays the run."""

    def __init__(self, env: gym.Env, algo: str = "sac"):
        if not sbx_in_use(algo):
            raise SystemExit(
                f"this {algo} run was trained with sbx (JAX; its metadata.json says framework: "
                f"jax), and RL Zoo's {algo} is stable-baselines3's (torch), which cannot load "
                "it.  Replay it with RL Zoo's own enjoy through experiments.zoo, which puts "
                "sbx's classes under RL Zoo's names:\n"
                f"  python -m experiments.zoo enjoy {shlex.join(sys.argv[1:])}")
        super().__init__(env)


def _zoo_yaml(path: Path) -> dict:
    """An RL Zoo YAML file (an ``OrderedDict``, ``!!python/object/apply``) as a dict, read with
    a safe loader that builds that and nothing else (RL Zoo's ``UnsafeLoader`` runs code)."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    def ordered_dict(loader, node):
        (pairs,) = loader.construct_sequence(node, deep=True)
        return dict(pairs)

    Loader.add_constructor("tag:yaml.org,2002:python/object/apply:collections.OrderedDict",
                           ordered_dict)
    return yaml.load(path.read_text(), Loader=Loader)  # noqa: S506 - a safe subclass


def mark_sbx_run(run_dir: str | Path) -> bool:
    """Name :class:`RequiresSbx` as RL Zoo's ``env_wrapper`` in the ``config.yml`` of an sbx
    run (``metadata.json``: ``framework: jax``), written as RL Zoo writes it; returns whether
    the file changed (False: not an sbx run, or marked already).  ``ValueError`` for a run
    whose ``config.yml`` has another ``env_wrapper`` (this project's runs have none)."""
    from collections import OrderedDict

    import yaml

    from experiments.io import write_text_atomic

    run_dir = Path(run_dir)
    meta = json.loads((run_dir / "metadata.json").read_text())
    if meta.get("framework") != "jax":
        return False
    config_path = run_dir / meta["env_id"] / "config.yml"
    config = _zoo_yaml(config_path)
    wrapper = {WRAPPER: {"algo": meta["algo"]}}
    if config.get("env_wrapper") == wrapper:
        return False
    if config.get("env_wrapper") is not None:
        raise ValueError(f"{config_path}: has an env_wrapper already, "
                         f"{config['env_wrapper']!r}")
    config["env_wrapper"] = wrapper
    write_text_atomic(config_path, yaml.dump(OrderedDict(config.items())))
    return True


# ----------------------------------------------------------------------------- model cards
def _board_rows(board: dict, entry: str, run: str) -> list[str]:
    """The card's table of the board: per track the entry's score and headline, and this
    run's own headline (the mean over its evaluation episodes)."""
    from experiments.leaderboard.summary import HEADLINE

    lines = []
    for track, rows in (board.get("tracks") or {}).items():
        row = rows.get(entry) if isinstance(rows, dict) else None
        if not isinstance(row, dict) or HEADLINE not in row:
            continue
        own = (row.get(f"{HEADLINE}_per_variant") or {}).get(run)
        score = row.get("score")
        lines.append(f"| `{track}` | {'–' if score is None else f'{score:.1f}'} | "
                     f"{row[HEADLINE]:.4f} | {'–' if own is None else f'{own:.4f}'} | "
                     f"{row.get('episodes', '–')} |")
    return lines


def _zoo_replay(entry: str, run: Path, meta: dict) -> list[str]:
    """RL Zoo's replay of a run: ``rl_zoo3.enjoy`` (torch) or ``experiments.zoo enjoy``
    (sbx), from a folder named after the algorithm when the entry's folder is not."""
    algo = meta["algo"]
    if algo.startswith("residual"):
        return ["# RL Zoo cannot replay it: a residual agent acts through its MPC",
                "# (controllers.agents.load_agent and the two commands above rebuild both)"]
    lines, folder = [], AGENTS
    if entry != algo:  # RL Zoo looks for <folder>/<algo>/<env>_<exp-id>
        lines += [f"# RL Zoo looks for <folder>/{algo}/: give it a folder of that name",
                  f'mkdir -p zoo && ln -sfn "$PWD/{AGENTS}/{entry}" zoo/{algo}']
        folder = "zoo"
    jax = meta.get("framework") == "jax"
    command = "python -m experiments.zoo enjoy" if jax else "python -m rl_zoo3.enjoy"
    why = "sbx: RL Zoo's own enjoy through experiments.zoo" if jax else "RL Zoo's own enjoy"
    kwargs = meta.get("env_kwargs") or {}
    if kwargs:  # args.yml holds them: RL Zoo applies them itself
        why += f"; it reads env_kwargs {json.dumps(kwargs, sort_keys=True)} from args.yml"
    exp_id = run.name.rsplit("_", 1)[-1]
    return [*lines, f"# {why}",
            f"OMP_NUM_THREADS=1 {command} --algo {algo} --env {meta['env_id']} "
            f"--gym-packages pkm_env -f {folder} --exp-id {exp_id} --no-render -n 700"]


def _replay(entry: str, run: Path, meta: dict) -> list[str]:
    """The commands that replay a run (from the repository root): its board episodes, a
    video, RL Zoo's enjoy."""
    return ["```bash",
            "# this run on the board's episodes (every track)",
            f"python -m experiments.leaderboard --policy {AGENTS}/{entry}/{run.name}",
            "# a GIF of its first board episode on the paper track",
            f"python -m experiments.video --entry {entry} --run {run.name} --track paper",
            *_zoo_replay(entry, run, meta), "```"]


def _card_table(entry: str, run: Path, meta: dict, info: dict) -> list[str]:
    """The card's table of what the run is."""
    from experiments.leaderboard.entries import training_conditions

    framework = meta.get("framework") or "torch"
    library = {"jax": "sbx (JAX)"}.get(framework, "stable-baselines3 / sb3-contrib (torch)")
    seeds = [p.name for p in info["runs"]]
    commit = str(meta.get("git_commit", "?"))[:7] + (" (dirty)" if meta.get("git_dirty")
                                                     else ", clean")
    minutes = float(meta.get("wall_time_s") or 0) / 60
    return [
        "| | |", "|---|---|",
        f"| algorithm | `{meta['algo']}` |",
        f"| framework | `{framework}`: {library} |",
        f"| family on the board | {info['family']} |",
        f"| observation | `{meta.get('observation')}`, {meta.get('frame_stack', 1)} frame(s) |",
        f"| training environment | {training_conditions(info)} |",
        f"| env_kwargs | `{json.dumps(meta.get('env_kwargs') or {}, sort_keys=True)}` |",
        f"| budget | {meta.get('timesteps', '?')} steps, {minutes:.1f} min on "
        f"{meta.get('machine', {}).get('cpus', '?')} CPUs |",
        f"| seed | {meta.get('seed')} (the entry's runs: {', '.join(seeds)}) |",
        f"| trained from | commit {commit}, pkm-track "
        f"{meta.get('versions', {}).get('pkm_track', '?')} |",
        f"| hyperparameters | `{json.dumps(meta.get('hyperparameters') or {}, sort_keys=True)}` |",
    ]


def model_card(run_dir: str | Path, board: dict | None = None) -> str:
    """The model card (Markdown) of one agent run ``<agents>/<entry>/<run>``: what it is
    (algorithm, framework, family, observation, training environment and its arguments,
    budget, seed, commit, hyperparameters), its scores (its own final evaluation; on
    ``board``, a leaderboard JSON, the entry's score and headline per track and this run's)
    and the exact commands that replay it.  Everything comes from the run's ``metadata.json``
    and the board; ``ValueError`` for a run without metadata."""
    from experiments.leaderboard.entries import (
        agent_summary,
        describe_agent,
        discover_agents,
        run_metadata,
    )

    run = Path(run_dir)
    entry = run.parent.name
    meta = run_metadata(run)
    if not meta.get("algo") or not meta.get("env_id"):
        raise ValueError(f"{run}: no metadata.json with algo and env_id, so no card")
    runs = discover_agents(run.parent.parent).get(entry, [run])
    info = {**agent_summary(entry, runs), "runs": runs}  # the entry's: every training seed
    lines = [f"# `{entry}` / `{run.name}`", "", f"{describe_agent(entry, info)}.", "",
             *_card_table(entry, run, meta, info), "", "## Scores", ""]
    final = meta.get("final_eval") or {}
    if final:
        nan = float("nan")
        lines += ["Its own final evaluation (the training run's, on the `paper` reference): "
                  f"return {final.get('mean_return', nan):.1f}, scaled true RMSE "
                  f"{final.get('rmse_true_scaled', nan):.4f} (x "
                  f"{final.get('rmse_true_x_mm', nan):.3f} mm, y "
                  f"{final.get('rmse_true_y_mm', nan):.3f} mm, φ "
                  f"{final.get('rmse_true_phi_mrad', nan):.3f} mrad).", ""]
    rows = _board_rows(board or {}, entry, run.name)
    if rows:
        lines += ["On the leaderboard (`results/leaderboard.json`; score 100 = the reference "
                  "MPC; the headline is the board's ranking metric, lower is better):", "",
                  "| track | the entry's score | the entry's headline | this run's headline "
                  "| episodes |", "|---|---|---|---|---|", *rows, ""]
    lines += ["## Replay", "", *_replay(entry, run, meta), "",
              "In Python, `controllers.agents.load_agent(run_dir, env)` returns the policy, "
              "its observation pipeline and normalisation included.", ""]
    return "\n".join(lines)


def write_model_cards(agent_dir: str | Path, board_path: str | Path | None = None) -> list[Path]:
    """Write :func:`model_card` as ``README.md`` into every run folder of every agent of
    ``agent_dir`` (each atomically); returns the files written.  ``board_path``: the
    leaderboard JSON the cards quote (missing: no board section)."""
    from experiments.io import write_text_atomic
    from experiments.leaderboard.entries import discover_agents

    board = {}
    if board_path is not None and Path(board_path).is_file():
        board = json.loads(Path(board_path).read_text())
    written = []
    for runs in discover_agents(Path(agent_dir)).values():
        for run in runs:
            write_text_atomic(run / "README.md", model_card(run, board))
            written.append(run / "README.md")
    return written


def _own_command(command: str, argv: list[str]) -> int:
    """``cards`` or ``mark-sbx`` (:data:`OWN_COMMANDS`)."""
    from experiments import cli
    from experiments.leaderboard.entries import discover_agents

    parser = argparse.ArgumentParser(prog=f"python -m experiments.zoo {command}")
    parser.add_argument("--agents", type=Path, default=cli.repo_path(AGENTS),
                        help=f"agent folder (default <repository>/{AGENTS})")
    if command == "cards":
        parser.add_argument("--board", type=Path,
                            default=cli.repo_path("results/leaderboard.json"),
                            help="the board the cards quote (default <repository>/results/"
                                 "leaderboard.json)")
    args = parser.parse_args(argv)
    if not args.agents.is_dir():
        parser.error(f"--agents {args.agents} is not a folder")
    if command == "cards":
        cli.report_outputs(write_model_cards(args.agents, args.board))
        return 0
    marked = [run for runs in discover_agents(args.agents).values() for run in runs
              if mark_sbx_run(run)]
    cli.report_outputs(marked)
    return 0


def main(argv=None) -> int:
    """Run RL Zoo's ``train`` or ``enjoy`` (``argv[0]``) with sbx's classes, or this module's
    ``cards`` / ``mark-sbx``; the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(USAGE)
        return 0
    if argv[:1] and argv[0] in OWN_COMMANDS:
        return _own_command(argv[0], argv[1:])
    if not argv or argv[0] not in SUBCOMMANDS:
        given = f"got {argv[0]!r}" if argv else "got nothing"
        print(f"{USAGE}\nexperiments.zoo: the first argument must be train, enjoy, cards or "
              f"mark-sbx, {given}", file=sys.stderr)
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
