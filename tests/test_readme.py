"""The README's commands, executed (issue 18): every shell command of README.md and of the
documentation pages ``docs/*.md`` (where the README's long sections moved, issue 29) — their
fenced ``bash`` blocks and the ``python -m ...`` commands quoted in their text — is either run
here with a tiny budget (the cheap ones in the quick suite, the expensive ones under ``-m
slow``) or listed with the reason it is not (an install, a cluster, a benchmark).  A new
command fails :func:`test_every_readme_command_is_planned` until it is added to :data:`PLAN`.
Their Python blocks are run by ``tests/test_snippets.py``."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.cli import REPO_ROOT

README = REPO_ROOT / "README.md"
#: The pages whose commands are run too: the README's, then the site's.
PAGES = [README, *sorted((REPO_ROOT / "docs").glob("*.md"))]


def readme_commands() -> list[str]:
    """Every shell command of the README and the docs pages, once, in order: the lines of
    their ``bash`` blocks (continuations joined, comments dropped) and the inline code spans
    that are commands."""
    text = "\n".join(page.read_text() for page in PAGES)
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in re.sub(r"\\\n\s*", " ", block).splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if line and not line.startswith("#"):
                commands.append(line)
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    for span in re.findall(r"`([^`]+)`", prose):
        span = " ".join(span.split())
        if re.match(r"(OMP_NUM_THREADS=1 )?python -m \S+", span):
            commands.append(span)
    return list(dict.fromkeys(commands))


def _argv(command: str) -> list[str]:
    """A command as argv: the last step of a ``&&`` chain, without the environment prefix
    and the ``.venv/bin/`` of the Quickstart."""
    step = command.split("&&")[-1].strip()
    argv = shlex.split(step.removeprefix("OMP_NUM_THREADS=1 "))
    if argv and argv[0].endswith("/python"):
        argv[0] = "python"
    return argv


def _out(argv: list[str], tmp: Path, default: str = "out") -> list[str]:
    """``argv`` with its ``--out`` (or a new one) inside ``tmp``."""
    if "--out" in argv:
        i = argv.index("--out")
        return [*argv[:i], "--out", str(tmp / argv[i + 1]), *argv[i + 2:]]
    return [*argv, "--out", str(tmp / default)]


def _set(argv: list[str], flag: str, value: str) -> list[str]:
    if flag in argv:
        i = argv.index(flag)
        return [*argv[:i], flag, value, *argv[i + 2:]]
    return [*argv, flag, value]


TINY_TABLE = ["--episodes", "2", "--experiments", "Exp.1", "--no-progress"]

#: (pattern of the command, what to do, slow): what to do is a function of (argv, tmp) giving
#: the argv to run, or a string saying why the command is not run.
PLAN = [
    (r"python3 -m venv .* -m experiments\.table1$", lambda a, t: [*a, *TINY_TABLE], False),
    (r"python3 -m venv .* -m pytest( -n auto)?$", "the test suite itself", False),
    (r"^\.venv/bin/python -m pytest -m slow$", "the slow half of the test suite itself", False),
    (r"pip install", "an install (network)", False),
    (r"^ray (start|stop)", "starts or stops a Ray cluster", False),
    (r"--address auto", "needs a Ray cluster started with `ray start` (the same flags run "
                        "on a local instance in the Ray demo)", False),
    (r"^python benchmarks/", "a benchmark: timings, never a test", False),
    (r"\[--", "a synopsis ([optional] flags), not a command", False),
    (r"^python -m experiments\.table1$", lambda a, t: [*a, *TINY_TABLE], False),
    (r"^python -m experiments\.table1 --workers 2$", lambda a, t: [*a, *TINY_TABLE], True),
    (r"^python -m experiments\.leaderboard --backend ray --tracks paper",
     lambda a, t: _set(_out(a, t), "--episodes", "1") + ["--no-progress"], True),
    (r"^python -m experiments\.leaderboard$",
     lambda a, t: _out(a, t) + ["--entries", "zero", "--tracks", "paper", "--episodes", "1",
                                "--no-progress"], False),
    (r"^python -m experiments\.figures$", lambda a, t: _out(a, t) + ["--no-progress"], True),
    (r"^python -m experiments\.containment$",
     lambda a, t: _out(a, t) + ["--episodes", "1", "--tracks", "paper", "--algorithms",
                                "positional", "--filters", "set", "--no-progress"], False),
    (r"^python -m experiments\.kalman_tuning$",
     lambda a, t: _out(a, t) + ["--entries", "computed-torque", "--pose-exponents", "0",
                                "--velocity-exponents", "0", "--seeds", "100-100",
                                "--no-refine", "--no-progress"], False),
    (r"^python -m experiments\.machine_study$", lambda a, t: [*a, "--no-progress"], True),
    (r"^OMP_NUM_THREADS=1 python -m experiments\.train ",
     lambda a, t: _set(_out(a, t), "--timesteps", "200") + ["--eval-freq", "1000000",
                                                             "--eval-episodes", "1",
                                                             "--no-progress"], True),
    (r"^python -m experiments\.learning_curves$", lambda a, t: _out(a, t) + ["--no-progress"],
     False),
    (r"^python -m experiments\.robustness",
     lambda a, t: _out(a, t) + ["--knobs", "mass_mismatch", "--grid", "mass_mismatch=1:1.2",
                                "--entries", "zero",
                                "--episodes", "1", "--no-progress"], False),
    (r"^python -m experiments\.zoo enjoy ", lambda a, t: _set(a, "-n", "50"), True),
    # rl_zoo3.train then rl_zoo3.enjoy on its run: test_rl_zoo_train_then_enjoy below.
    (r"^OMP_NUM_THREADS=1 python -m rl_zoo3\.(train|enjoy) ", "run by "
     "test_the_readme_rl_zoo_train_then_enjoy", False),
    # The docs pages' own commands.
    (r"^OPENBLAS_NUM_THREADS=1 python benchmarks/", "a benchmark: timings, never a test",
     False),
    (r"<[a-z ]+>|\bSPEC\b| \.\.\.$", "a synopsis (a placeholder), not a command", False),
    (r"--address \d", "needs a Ray cluster at that address", False),
    (r"^python -m experiments\.train$", "the command's name in prose (its full form is run)",
     False),
    (r"^python -m experiments\.(zoo train|zoo cards|train --framework jax)$",
     "a command's name in prose (the training commands are run in their full form)", False),
    (r"^python -m experiments\.table1 --backend ray --workers 2$",
     lambda a, t: [*a, *TINY_TABLE], True),
    (r"^python -m experiments\.leaderboard\.web$", lambda a, t: _out(a, t), False),
    (r"^python -m experiments\.containment --episodes 10$",
     lambda a, t: _set(_out(a, t), "--episodes", "1") + ["--tracks", "paper", "--algorithms",
                                                       "positional", "--filters", "set",
                                                       "--no-progress"], False),
    (r"^python -m experiments\.kalman_tuning --workers 2$",
     lambda a, t: _out(a, t) + ["--entries", "computed-torque", "--pose-exponents", "0",
                                "--velocity-exponents", "0", "--seeds", "100-100",
                                "--no-refine", "--no-progress"], True),
    (r"^python -m experiments\.video ", lambda a, t: _set(_out(a, t), "--steps", "8"), True),
    (r"^python -m experiments\.leaderboard --workers 2$",
     lambda a, t: _out(a, t) + ["--entries", "zero", "--tracks", "paper", "--episodes", "1",
                                "--no-progress"], False),
    (r"^python -m experiments\.error_time( --workers 2)?$",
     lambda a, t: _out(a, t) + ["--entries", "oracle-mpc-incremental-constrained,zero",
                                "--tracks", "paper", "--episodes", "1", "--no-progress"],
     False),
    (r"^python -m experiments\.leaderboard --policy examples/pd_policy\.py:make_policy ",
     lambda a, t: _out(a, t) + ["--no-progress"], True),
    (r"^python -m experiments\.leaderboard --policy my_pd\.py:make_policy ",
     "run by test_the_own_policy_page_puts_its_policy_on_the_board", False),
]


def plan_of(command: str):
    matches = [(action, slow) for pattern, action, slow in PLAN if re.search(pattern, command)]
    return matches[0] if matches else (None, False)


def _run(argv: list[str], cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(REPO_ROOT)}
    assert argv[0] == "python", argv
    return subprocess.run([sys.executable, *argv[1:]], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout, check=False)


COMMANDS = readme_commands()


def test_every_readme_command_is_planned():
    assert len(COMMANDS) >= 15, COMMANDS  # the extraction finds the README's commands
    unplanned = [c for c in COMMANDS if plan_of(c)[0] is None]
    assert not unplanned, f"add these README commands to PLAN: {unplanned}"
    assert any("rl_zoo3.enjoy" in c and "--no-render" in c for c in COMMANDS)


# Every run is a subprocess (2-6 s each, ~1 min in all): the slow suite's, by the marker's
# definition; the quick suite checks that every command has its plan.
RUNNABLE = [pytest.param(c, marks=[pytest.mark.slow], id=c[:70])
            for c in COMMANDS if callable(plan_of(c)[0])]


@pytest.mark.parametrize("command", RUNNABLE)
def test_a_readme_command_runs_as_written(command, tmp_path):
    argv = plan_of(command)[0](_argv(command), tmp_path)
    done = _run(argv, REPO_ROOT)
    assert done.returncode == 0, (argv, done.stderr[-3000:])
    if "--out" in argv:  # it wrote where it was told, and said so
        out = Path(argv[argv.index("--out") + 1])
        assert out.exists() and f"wrote {out}" in done.stdout, done.stdout[-2000:]


@pytest.mark.slow
def test_the_readme_rl_zoo_train_then_enjoy(tmp_path):
    """The README's RL Zoo pair: train (tiny budget), then replay the run with enjoy, as
    written (``--no-render``)."""
    train = next(c for c in COMMANDS if "rl_zoo3.train" in c)
    enjoy = next(c for c in COMMANDS if "rl_zoo3.enjoy" in c)
    logs = tmp_path / "logs"
    done = _run([*_argv(train), "-n", "300", "--hyperparams", "learning_starts:100", "-f",
                 str(logs), "--seed", "0", "--eval-freq", "-1"], REPO_ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    argv = [str(logs) if a == "<out>" else a for a in _argv(enjoy)]
    done = _run([*argv, "-n", "50"], REPO_ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "render_mode" not in done.stderr


@pytest.mark.slow
def test_the_own_policy_page_puts_its_policy_on_the_board(tmp_path):
    """docs/own-policy.md: its example policy, saved as the page says, goes on the board
    with the page's command (one episode)."""
    page = (REPO_ROOT / "docs" / "own-policy.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", page, re.S) if "make_policy" in b)
    (tmp_path / "my_pd.py").write_text(block.split("\nenv = gym.make")[0])
    command = next(c for c in COMMANDS if "my_pd.py:make_policy" in c)
    argv = _set(_out(_argv(command), tmp_path), "--episodes", "1") + ["--no-progress"]
    done = _run(argv, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"wrote {tmp_path / 'out'}" in done.stdout, done.stdout[-2000:]
