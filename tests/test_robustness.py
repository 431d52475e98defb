"""Tests of experiments.robustness: the grid, the summary (tolerated ranges and the three
answers, checked against values worked out by hand), the command line's validation, and a
study killed mid-run that resumes to the same numbers."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments.episodes import RECORD_FIELDS
from experiments.leaderboard.entries import REFERENCE
from experiments.robustness import cli
from experiments.robustness.grid import GRID, parse_grid
from experiments.robustness.study import (
    NOMINAL,
    build_jobs,
    cell_name,
    cells,
    summarize_study,
    validate_record,
)
from pkm_env import DEFAULT_ERROR_SCALE
from pkm_env.task import TaskConfig

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- grid
def test_every_knob_level_is_a_valid_task_and_the_nominal_one_is_the_default():
    for knob in GRID.values():
        assert knob.nominal in knob.levels
        assert knob.env_kwargs(knob.nominal) == {}
        assert list(knob.levels) == sorted(knob.levels)
        for level in knob.levels:
            TaskConfig(**knob.env_kwargs(level))  # raises on a level the env refuses


def test_parse_grid():
    assert parse_grid("") == {}
    assert parse_grid("mass_mismatch=1.5:1:1.2; delay=0:2") == {"mass_mismatch": (1.0, 1.2, 1.5),
                                                       "delay": (0.0, 2.0)}


@pytest.mark.parametrize(("text", "match"), [
    ("weight=1:2", "knob=level"),
    ("mass_mismatch", "knob=level"),
    ("mass_mismatch=1.2:1.5", "nominal level 1"),
    ("mass_mismatch=1:x", "must be numbers"),
    ("delay=0:1.5", "whole periods"),
    ("mass_mismatch=1:2;mass_mismatch=1:3", "twice"),
])
def test_parse_grid_rejects(text, match):
    with pytest.raises(ValueError, match=match):
        parse_grid(text)


def _knob_level(job) -> tuple[str, float]:
    """The (knob, level) of a study job, read back from its cell (``mass-1.2``)."""
    if job.cell == NOMINAL:
        return NOMINAL, 0.0
    knob, level = job.cell.rsplit("-", 1)
    assert cell_name(knob, float(level)) == job.cell
    return knob, float(level)


def test_jobs_share_the_nominal_episodes():
    grid = {"mass_mismatch": (1.0, 1.2), "delay": (0.0, 1.0, 2.0)}
    assert cells(grid) == [(NOMINAL, 0.0), ("mass_mismatch", 1.2), ("delay", 1.0), ("delay", 2.0)]
    agents = {"agent": [Path("a_1"), Path("a_2")]}
    jobs = build_jobs([REFERENCE, "agent"], grid, episodes=3, agents=agents,
                      episodes_per_run=2)
    # 4 cells x (3 controller seeds + 2 runs x 2 seeds)
    assert len(jobs) == 4 * (3 + 4) == len({j.key for j in jobs})
    assert sum(j.cell == NOMINAL for j in jobs) == 7
    assert {j.seed for j in jobs if j.entry == "agent"} < {j.seed for j in jobs
                                                           if j.entry == REFERENCE}
    delayed = next(j for j in jobs if _knob_level(j) == ("delay", 2.0))
    assert delayed.kwargs == {"delay": 2} and delayed.env_id == "PKMTrack-v1"
    assert next(j for j in jobs if j.cell == NOMINAL).kwargs == {}


# ----------------------------------------------------------------------------- summary
def _record(job, scaled: float, failed: bool = False, recoveries: int = 0) -> dict:
    rec = {k: 0.0 for k in RECORD_FIELDS}
    rec |= {"job": job.key, "entry": job.entry, "variant": job.variant, "cell": job.cell,
            "seed": job.seed,
            # The curves read the headline, the tracking phase; the whole episode (with its
            # transient) is worse and must not be what they show.
            "rmse_tracking": (scaled * np.asarray(DEFAULT_ERROR_SCALE)).tolist(),
            "rmse_true": (1.7 * scaled * np.asarray(DEFAULT_ERROR_SCALE)).tolist(),
            "rmse_transient": (5 * scaled * np.asarray(DEFAULT_ERROR_SCALE)).tolist(),
            "settling_step": None if failed else 3,
            "rmse_measured": [1e-3, 1e-3, 1e-3], "return": 600.0, "length": 700,
            "failed": failed, "termination": "tracking_error" if failed else "",
            "inconsistencies": recoveries, "containment": [], "mean_cost": None}
    return rec


#: Scaled RMSE by (knob, level, entry): the reference degrades fast with mass, the agent
#: slowly; the agent fails at delay 1.
TRUTH = {
    ("mass_mismatch", 1.2, REFERENCE): 0.05, ("mass_mismatch", 1.5, REFERENCE): 0.2,
    ("mass_mismatch", 1.2, "agent"): 0.04, ("mass_mismatch", 1.5, "agent"): 0.06,
    ("outlier_probability", 0.01, REFERENCE): 0.03, ("outlier_probability", 0.1, REFERENCE): 0.06,
    ("outlier_probability", 0.01, "agent"): 0.05, ("outlier_probability", 0.1, "agent"): 0.05,
    ("delay", 1.0, REFERENCE): 0.03, ("delay", 1.0, "agent"): 0.09,
}
NOMINAL_VALUE = {REFERENCE: 0.02, "agent": 0.03}


def _synthetic_study():
    grid = {"mass_mismatch": (1.0, 1.2, 1.5), "outlier_probability": (0.0, 0.01, 0.1),
            "delay": (0.0, 1.0)}
    agents = {"agent": [Path("a_1"), Path("a_2")]}
    jobs = build_jobs([REFERENCE, "agent"], grid, episodes=4, agents=agents,
                      episodes_per_run=2)
    records = {}
    for job in jobs:
        knob, level = _knob_level(job)
        value = NOMINAL_VALUE[job.entry] if knob == NOMINAL else TRUTH[(knob, level, job.entry)]
        failed = knob == "delay" and job.entry == "agent" and job.seed % 2 == 0
        records[job.key] = _record(job, value, failed, recoveries=3 if knob != NOMINAL
                                   else 0)
    fams = {REFERENCE: "MPC", "agent": "RL with estimator"}
    return summarize_study(jobs, records, grid, fams, threshold=0.1)


def test_summary_tolerated_ranges_and_answers_by_hand():
    study = _synthetic_study()
    cell = study["knobs"]["mass_mismatch"]["cells"]["1.2"]
    assert cell[REFERENCE]["rmse_tracking_scaled"] == pytest.approx(0.05)
    assert cell[REFERENCE]["rmse_true_scaled"] == pytest.approx(1.7 * 0.05)
    assert cell[REFERENCE]["n"] == 4 and cell["agent"]["n"] == 2  # runs: seeds / training runs
    assert cell[REFERENCE]["recoveries"] == 3
    assert study["knobs"]["mass_mismatch"]["cells"]["1"][REFERENCE]["recoveries"] == 0
    # Tolerated: contiguous from the nominal level, below 0.1 and without failures.
    assert study["tolerated"]["mass_mismatch"] == {REFERENCE: [1.0, 1.2], "agent": [1.0, 1.5]}
    assert study["tolerated"]["delay"] == {REFERENCE: [0.0, 1.0], "agent": [0.0, 0.0]}
    assert study["knobs"]["delay"]["cells"]["1"]["agent"]["failures"] == 2
    answers = study["answers"]
    first = answers["mass_learned_beats_reference"]
    assert first["level"] == 1.2 and [e["entry"] for e in first["entries"]] == ["agent"]
    out = answers["outliers_reference_doubles"]
    assert out["nominal"] == pytest.approx(0.02)
    assert out["largest_rate_below_double"] == 0.01
    # 0.03 at 0.01, 0.06 at 0.1: 0.04 is reached a third of the way, at 0.04.
    assert out["interpolated_rate"] == pytest.approx(0.04)
    delay = answers["delay_1_cost"]
    assert delay["entries"][REFERENCE]["ratio"] == pytest.approx(1.5)
    assert delay["entries"]["agent"]["ratio"] == pytest.approx(3.0)
    assert delay["families"]["RL with estimator"]["failures"] == 2


def test_report_writes_markdown_and_one_figure_per_knob(tmp_path):
    from experiments.robustness.report import write_study

    study = _synthetic_study()
    md, paths = write_study(study, tmp_path)
    assert [p.name for p in paths] == ["robustness.json", "robustness.md",
                                       "robustness_mass_mismatch.png",
                                       "robustness_outlier_probability.png",
                                       "robustness_delay.png"]
    assert all(p.stat().st_size > 0 for p in paths)
    assert "×1.2: agent 0.0400" in md
    assert "doubling at ≈ 0.04" in md
    assert "| agent | RL with estimator | 1–1.5× | 0–0.1 | 0 |" in md
    assert json.loads(paths[0].read_text())["answers"] == json.loads(json.dumps(
        study["answers"]))


def test_validate_record_names_the_problem():
    job = build_jobs([REFERENCE], {"mass_mismatch": (1.0, 1.2)}, 1, {}, 1)[1]
    good = _record(job, 0.02)
    validate_record(job, good)
    with pytest.raises(ValueError, match="lacks field.s. rmse_true"):
        validate_record(job, {k: v for k, v in good.items() if k != "rmse_true"})
    with pytest.raises(ValueError, match="cell is 'mass-1.5'"):
        validate_record(job, good | {"cell": "mass-1.5"})
    with pytest.raises(ValueError, match="rmse_true must be 3 finite"):
        validate_record(job, good | {"rmse_true": [0.0, float("nan"), 0.0]})
    with pytest.raises(ValueError, match="contradicts failed=True"):
        validate_record(job, good | {"failed": True})


# ----------------------------------------------------------------------------- CLI
@pytest.mark.parametrize(("argv", "match"), [
    (["--knobs", "mass_mismatch,weight"], "--knobs: unknown name 'weight'"),
    (["--knobs", ""], "--knobs is empty"),
    (["--knobs", "mass_mismatch", "--grid", "delay=0:1"], "--grid sets delay, not in --knobs"),
    (["--grid", "mass_mismatch=1.2:2"], "nominal level"),
    (["--grid", "mass_mismatch=1:-1"], "level -1 of mass_mismatch is not a valid task"),
    (["--grid", "speed=1:0"], "level 0 of speed is not a valid task"),
    (["--entries", "mpc-nonsense"], "unknown entry 'mpc-nonsense'"),
    (["--entries", "zero,zero"], "--entries names an item twice"),
    (["--threshold", "0"], "--threshold must be finite and > 0"),
    (["--threshold", "nan"], "--threshold must be finite and > 0"),
    (["--episodes", "0"], "--episodes"),
    (["--address", "auto"], "--backend ray only"),
])
def test_cli_rejects_bad_arguments_before_any_work(argv, match, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        cli.parse(["--out", str(tmp_path / "out"), *argv])
    assert exc.value.code == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_refuses_an_out_whose_json_is_a_directory(tmp_path, capsys):
    (tmp_path / "robustness.json").mkdir()
    with pytest.raises(SystemExit):
        cli.parse(["--out", str(tmp_path)])
    assert "is a directory" in capsys.readouterr().err


def test_default_entries_take_the_best_agent_of_each_learned_family():
    settings = cli.parse(["--out", "/nonexistent/robustness"])
    board = json.loads((ROOT / "results/leaderboard.json").read_text())
    entries = settings["entries"]
    assert entries[0] == REFERENCE
    learned = [e for e in entries if e in settings["agents"]]
    families = [board["overall"][e]["family"] for e in learned]
    assert len(set(families)) == len(families) >= 3
    for name, fam in zip(learned, families, strict=True):
        best = max((row["iqm"], e) for e, row in board["overall"].items()
                   if row["family"] == fam and (ROOT / "results/agents" / e).is_dir())
        assert best[1] == name


# ----------------------------------------------------------------------------- resume
ARGS = ["--knobs", "mass_mismatch,delay", "--grid", "mass_mismatch=1:1.2;delay=0:1", "--entries",
        "task-space-pd,zero", "--episodes", "2", "--no-progress", "--workers", "1"]


def _run(out: Path, **kw):
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "experiments.robustness", "--out",
                             str(out), *ARGS], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, **kw)


def _numbers(out: Path) -> dict:
    """The study without what depends on timing (its metadata, compute times)."""
    study = json.loads((out / "robustness.json").read_text())
    del study["meta"]
    for knob in study["knobs"].values():
        for cell in knob["cells"].values():
            for summary in cell.values():
                del summary["median_compute_us"]
    return study


@pytest.mark.slow
def test_a_study_killed_mid_run_resumes_to_the_same_numbers(tmp_path):
    whole = _run(tmp_path / "whole")
    assert whole.wait(timeout=600) == 0, whole.stderr.read().decode()
    records = tmp_path / "killed" / "runs"
    killed = _run(tmp_path / "killed")
    deadline = time.monotonic() + 300
    while len(list(records.rglob("*.json"))) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    done = len(list(records.rglob("*.json")))
    assert 3 <= done < 12, "the kill came too late to test a resume"
    resumed = _run(tmp_path / "killed")
    assert resumed.wait(timeout=600) == 0, resumed.stderr.read().decode()
    assert _numbers(tmp_path / "killed") == _numbers(tmp_path / "whole")
    # The zero policy fails (terminates): counted, marked, not an exception.
    study = _numbers(tmp_path / "whole")
    assert study["knobs"]["mass_mismatch"]["cells"]["1"]["zero"]["failures"] == 2
    assert study["tolerated"]["mass_mismatch"]["zero"] is None


# ----------------------------------------------------------------------------- recovery
@pytest.mark.parametrize("entry", [
    "mpc-incremental-set-point", "mpc-incremental-set-point-gated",
    "mpc-incremental-sound-point", "mpc-incremental-zonotope-point",
    "mpc-incremental-kalman-tuned-point", "mpc-positional-set-point",
])
def test_filters_survive_outliers_and_count_their_recoveries(entry):
    import gymnasium as gym

    from controllers import registry

    env = gym.make("PKMTrack-v1", outlier_probability=0.2, outlier_size=10.0)
    policy = registry.make(entry, env, 0)
    obs, _ = env.reset(seed=3)
    outliers = 0
    for t in range(150):
        action, _ = policy.predict(obs, episode_start=np.array([t == 0]), deterministic=True)
        assert np.isfinite(action).all()
        obs, _, terminated, truncated, info = env.step(action)
        outliers += info["outlier"]
        if terminated or truncated:
            break
    assert outliers >= 10
    diag = policy.diagnostics()
    assert np.isfinite(diag.point).all()
    if "kalman" not in entry:  # a set that the outliers contradicted, and said so
        assert diag.inconsistencies >= 5


@pytest.mark.parametrize(("old", "new"), sorted(__import__(
    "experiments.robustness.grid", fromlist=["RENAMED"]).RENAMED.items()))
def test_knobs_are_keyed_by_the_env_argument_and_old_names_say_so(old, new, capsys, tmp_path):
    from experiments.robustness.grid import GRID

    assert new in GRID and GRID[new].argument == new
    assert GRID[new].env_kwargs(max(GRID[new].levels))[new] == max(GRID[new].levels)
    with pytest.raises(ValueError, match=f"'{old}' is now '{new}'"):
        parse_grid(f"{old}=1:2")
    with pytest.raises(SystemExit):
        cli.parse(["--out", str(tmp_path / "o"), "--knobs", old])
    assert f"'{old}' is called '{new}' now" in capsys.readouterr().err
