"""The command-line convention of every ``python -m experiments.<command>`` (docs/cli.md,
issue 18): one spelling of seeds, counts, lists, tracks and outputs; old spellings refused
with the new one; fast ``--help``; library modules that say they have no command line; the
paths of the outputs printed; a cold numba cache announced."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments import cli

REPO = cli.REPO_ROOT
COMMANDS = ("leaderboard", "table1", "figures", "containment", "kalman_tuning",
            "machine_study", "train", "sweep", "learning_curves", "robustness", "video")
#: What a ``--help`` must not import (seconds each): the learners, Ray, plotting, scipy.stats.
HEAVY = ("torch", "stable_baselines3", "ray", "matplotlib", "scipy.stats", "rl_zoo3", "jax",
         "sbx")
LIBRARIES = ("experiments.campaign", "experiments.evaluation", "experiments.io",
             "experiments.provenance", "experiments.stats", "experiments.threads",
             "experiments.cli", "experiments.leaderboard.records",
             "experiments.leaderboard.entries", "experiments.stores", "experiments.ray_local",
             "experiments.robustness.study", "experiments.batched", "experiments.tracks")

HELP_PROBE = """
import runpy, sys, time
tic = time.perf_counter()
sys.argv = [{module!r}, "--help"]
try:
    runpy.run_module({module!r}, run_name="__main__", alter_sys=True)
except SystemExit as exc:
    code = exc.code
print("HEAVY", [m for m in {heavy!r} if m in sys.modules], code, time.perf_counter() - tic)
"""


def _python(*args, timeout=120, **kwargs):
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, *args], cwd=kwargs.pop("cwd", REPO), env=env,
                          capture_output=True, text=True, timeout=timeout, check=False,
                          **kwargs)


@pytest.mark.parametrize("command", [
    c if c in ("leaderboard", "table1", "sweep") else pytest.param(c, marks=pytest.mark.slow)
    for c in COMMANDS])
def test_help_is_quick_and_imports_nothing_heavy(command):
    module = f"experiments.{command}"
    tic = time.perf_counter()
    done = _python("-c", HELP_PROBE.format(module=module, heavy=HEAVY))
    wall = time.perf_counter() - tic
    line = next(x for x in done.stdout.splitlines() if x.startswith("HEAVY"))
    assert line.startswith("HEAVY [] 0 "), (line, done.stderr[-2000:])
    assert "--no-progress" in done.stdout or command == "train" and "--progress" in done.stdout
    # ≤ 2 s on a quiet machine (measured 0.3-1.1 s); the bound leaves room for a loaded one.
    assert wall < 6.0, wall


@pytest.mark.parametrize("module", LIBRARIES)
def test_a_library_module_says_it_has_no_command_line(module):
    done = _python("-W", "ignore::RuntimeWarning", "-m", module, "--help")  # runpy's warning
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and "has no command line" in done.stderr, done.stderr
    package = module.rsplit(".", 1)[0]
    if package != "experiments":  # a subpackage's module points at the subpackage's command
        assert f"run python -m {package}" in done.stderr, done.stderr


def test_no_library_module_carries_a_guard_of_its_own():
    """The package says what a library module is (experiments.nocli.refuse_library_main): a
    module's ``__main__`` block is what makes it a command, and only commands have one."""
    root = Path(__file__).resolve().parents[1] / "experiments"
    guarded = [str(p.relative_to(root)) for p in root.rglob("*.py")
               if "no_command_line(" in p.read_text() and p.name != "nocli.py"]
    assert not guarded, guarded


def _parser_error(capsys, main, *argv) -> str:
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
    assert exc.value.code == 2
    return capsys.readouterr().err


OLD_SPELLINGS = [
    ("table1", ["--seeds", "20"], "for a count use --episodes 20"),
    ("table1", ["--experiments", "Exp.1", "Exp.2"], "--experiments Exp.1,Exp.2"),
    ("containment", ["--seeds", "5"], "for a count use --episodes 5"),
    ("containment", ["--first-seed", "40000"], "--seeds 40000-40004"),
    ("containment", ["--tracks", "random"], "'random' is called 'heldout' now"),
    ("containment", ["--tracks", "paper", "mismatch"], "--tracks paper,mismatch"),
    ("containment", ["--out", "containment.json"], "--out is a folder"),
    ("kalman_tuning", ["--seeds", "100", "101"], "--seeds 100,101"),
    ("kalman_tuning", ["--entries", "computed-torque", "mpc-positional-kalman-point"],
     "--entries computed-torque,mpc-positional-kalman-point"),
    ("sweep", ["--algo", "sac", "--seeds", "3"], "one seed: 3-3"),
    ("leaderboard", ["--seeds", "0-19"], "--episodes N"),
    ("leaderboard", ["--tracks", "paper", "heldout"], "--tracks paper,heldout"),
    ("leaderboard", ["--entries", "zero", "random"], "--entries zero,random"),
]


@pytest.mark.parametrize("command, argv, pointer", OLD_SPELLINGS)
def test_an_old_spelling_points_at_the_new_one(command, argv, pointer, capsys, tmp_path,
                                               monkeypatch):
    import importlib

    monkeypatch.chdir(tmp_path)
    main = importlib.import_module(f"experiments.{command}").main
    assert pointer in _parser_error(capsys, main, *argv)
    assert list(tmp_path.iterdir()) == []


def test_seed_lists_have_one_syntax():
    assert cli.parse_seeds("0-3") == [0, 1, 2, 3]
    assert cli.parse_seeds("0,3,5") == [0, 3, 5]
    assert cli.parse_seeds("0-2,7") == [0, 1, 2, 7]
    assert cli.parse_seeds("7-7") == [7]
    for bad in ("20", "3-1", "1,1", "a", "", "-2"):
        with pytest.raises(ValueError, match="--seeds"):
            cli.parse_seeds(bad)


def test_progress_is_a_boolean_option_of_every_long_command(capsys):
    import argparse

    parser = argparse.ArgumentParser()
    cli.add_progress(parser)
    assert parser.parse_args([]).progress is True
    assert parser.parse_args(["--no-progress"]).progress is False
    assert parser.parse_args(["--progress"]).progress is True


def test_defaults_resolve_against_the_repository_not_the_working_directory(tmp_path,
                                                                           monkeypatch):
    import argparse

    monkeypatch.chdir(tmp_path)
    parser = argparse.ArgumentParser()
    cli.add_out(parser, "results/user/x")
    assert parser.parse_args([]).out == REPO / "results/user/x"
    assert parser.parse_args(["--out", "mine"]).out.resolve() == tmp_path / "mine"


def test_containment_writes_into_its_folder_and_prints_the_absolute_path(tmp_path,
                                                                         monkeypatch, capsys):
    from experiments import containment

    monkeypatch.chdir(tmp_path)
    assert containment.main(["--episodes", "1", "--tracks", "heldout", "--algorithms",
                             "positional", "--filters", "set", "--out", "study",
                             "--no-progress"]) == 0
    target = tmp_path / "study" / "containment.json"
    assert json.loads(target.read_text())["rows"][0]["track"] == "heldout"
    out = capsys.readouterr().out
    assert out.splitlines()[-1] == f"wrote {target}"


def test_table1_prints_where_it_wrote(tmp_path, monkeypatch, capsys):
    from experiments import table1

    monkeypatch.chdir(tmp_path)
    assert table1.main(["--episodes", "2", "--experiments", "Exp.1", "--out", "t",
                        "--no-progress"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2:] == [f"wrote {tmp_path / 't' / 'table1.json'}",
                          f"wrote {tmp_path / 't' / 'table1.md'}"]


def test_a_cold_kernel_cache_is_announced(tmp_path, monkeypatch, capsys):
    """The first run sat at 0/160 for a minute or two while numba compiled, silently."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert cli.cold_kernel_cache()
    assert cli.cold_modules() == list(cli.KERNEL_MODULES)

    def warmup(progress):  # the warm-up's steps, reported as they finish
        for k, name in enumerate(("a", "b"), 1):
            progress(k, 2, name)

    cli.announce_compilation(warmup)
    err = capsys.readouterr().err.splitlines()
    n = len(cli.KERNEL_MODULES)
    assert err[0] == f"compiling the kernels of {n} of {n} modules (once per machine; numba " \
                     "caches them on disk)"
    assert [line.split(" (")[0] for line in err[1:]] == ["  compiled 1/2: a", "  compiled 2/2: b"]
    # An index newer than each source: warm (what numba leaves after compiling).
    for rel in cli.KERNEL_MODULES:
        stem = rel.rsplit("/", 1)[1].removesuffix(".py")
        (tmp_path / "sub").mkdir(exist_ok=True)
        (tmp_path / "sub" / f"{stem}.f-1.py311.nbi").write_bytes(b"")
    assert not cli.cold_kernel_cache()
    cli.announce_compilation()
    assert capsys.readouterr().err == ""
    monkeypatch.setenv("NUMBA_DISABLE_JIT", "1")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "empty"))
    assert not cli.cold_kernel_cache()  # nothing compiles without the JIT


class _Stop(Exception):
    pass


@pytest.mark.parametrize("extra, chunk", [([], 1), (["--chunk-size", "3"], 3)])
def test_a_sweep_stores_every_run_as_soon_as_it_is_done(extra, chunk, monkeypatch, tmp_path):
    """A training run is minutes to hours: one run per task by default (a chunk's results
    are stored only when all of its runs are done), unless --chunk-size says otherwise."""
    from experiments import campaign, sweep

    seen = {}

    def stop(jobs, *args, **kwargs):
        seen.update(kwargs, jobs=len(jobs))
        raise _Stop

    monkeypatch.setattr(campaign, "run_campaign", stop)
    with pytest.raises(_Stop):
        sweep.main(["--algo", "sac", "--seeds", "0-4", "--out", str(tmp_path), "--no-progress",
                    *extra])
    assert seen["jobs"] == 5 and seen["chunk_size"] == chunk


def test_the_training_reward_weight_reaches_the_runs_env_and_bad_ones_are_refused(
        monkeypatch, tmp_path, capsys):
    """--action-cost is the env argument action_cost of every run (recorded in its
    env_kwargs, so the board names it); a negative or non-finite weight is a usage error."""
    from experiments import campaign, sweep

    seen = {}

    def stop(jobs, *args, **kwargs):
        seen["kwargs"] = {dict(job.env_kwargs)["action_cost"] for job in jobs}
        raise _Stop

    monkeypatch.setattr(campaign, "run_campaign", stop)
    with pytest.raises(_Stop):
        sweep.main(["--algo", "ppo", "--env", "PKMTrackRandomFiltered-v1", "--action-cost",
                    "0.01", "--seeds", "0-1", "--out", str(tmp_path), "--no-progress"])
    assert seen["kwargs"] == {0.01}
    for bad in ("-1", "nan", "inf", "abc"):
        with pytest.raises(SystemExit):
            sweep.main(["--algo", "ppo", "--action-cost", bad, "--out", str(tmp_path)])
        assert f"--action-cost must be a finite number >= 0, got {bad!r}" in \
            capsys.readouterr().err


def test_the_training_reward_scale_reaches_the_runs_env_and_bad_ones_are_refused(
        monkeypatch, tmp_path, capsys):
    """--error-scale X Y PHI is the env argument error_scale of every run (recorded in its
    env_kwargs); a value that is not a finite positive number is a usage error."""
    from experiments import campaign, sweep

    seen = {}

    def stop(jobs, *args, **kwargs):
        seen["kwargs"] = {tuple(dict(job.env_kwargs)["error_scale"]) for job in jobs}
        raise _Stop

    monkeypatch.setattr(campaign, "run_campaign", stop)
    with pytest.raises(_Stop):
        sweep.main(["--algo", "ppo", "--env", "PKMTrackRandomFiltered-v1", "--error-scale",
                    "1e-3", "1e-3", "2e-3", "--seeds", "0-1", "--out", str(tmp_path),
                    "--no-progress"])
    assert seen["kwargs"] == {(1e-3, 1e-3, 2e-3)}
    for bad in ("0", "-0.001", "nan", "inf", "abc"):
        with pytest.raises(SystemExit):
            sweep.main(["--algo", "ppo", "--error-scale", "1e-3", bad, "2e-3",
                        "--out", str(tmp_path)])
        assert f"--error-scale takes three finite numbers > 0 (x, y [m], phi [rad]), got " \
               f"{bad!r}" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(["--algo", "ppo", "--error-scale", "1e-3", "--out", str(tmp_path)])
    assert "--error-scale: expected 3 arguments" in capsys.readouterr().err


def test_the_zoo_command_names_what_is_wrong(capsys):
    from experiments import zoo

    assert zoo.main(["--help"]) == 0
    assert capsys.readouterr().out.startswith("usage: python -m experiments.zoo {train,enjoy}")
    for argv, said in (([], "got nothing"), (["fly"], "got 'fly'")):
        assert zoo.main(argv) == 2
        err = capsys.readouterr().err
        assert "must be train, enjoy" in err and said in err


@pytest.mark.slow  # imports jax
def test_the_zoo_command_gives_rl_zoo_sbx_classes():
    pytest.importorskip("sbx")
    import rl_zoo3
    import sbx

    from experiments import zoo

    saved = dict(rl_zoo3.ALGOS)
    try:
        table = zoo.use_sbx()
        assert table is rl_zoo3.ALGOS
        assert table["sac"] is sbx.SAC and table["crossq"] is sbx.CrossQ
        assert table["ppo"] is saved["ppo"]  # PPO stays stable-baselines3's
    finally:
        rl_zoo3.ALGOS.clear()
        rl_zoo3.ALGOS.update(saved)
