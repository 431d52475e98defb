"""Bad input to the experiment CLIs and to agent files (issue 12, items 2, 3, 4, 6, 7, 13).

Every test here failed on the code before the fix: ``--check`` missed edited summaries,
``--episodes 0`` overwrote the board, damaged record files crashed or were counted, agents
accepted NaN observations and kept them in their frame stack, ``load_agent`` let bad metadata
through, and the training CLI divided by zero or replaced a run folder.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pkm_env  # noqa: F401  (registers the environments)
from controllers.agents import AgentPolicy, load_agent
from controllers.policies import MPCPolicy
from experiments import leaderboard
from experiments import train as train_mod
from experiments.leaderboard import TRACKS, board_job, validate_record

ENTRIES = ("zero", "random")  # the floors: an episode takes a fraction of a second
EPISODES = 2
SEED0 = TRACKS["paper"][2]
BOARD_FILES = ("leaderboard.json", "leaderboard.md", "leaderboard.png")
FUZZ = settings(max_examples=25, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def board_args(out: Path, agents: Path, *extra) -> list[str]:
    # Two tracks, not in alphabetical order: the JSON's keys come back sorted.
    return ["--out", str(out), "--agents", str(agents), "--tracks", "paper,heldout",
            "--episodes",
            str(EPISODES), "--workers", "1", "--no-progress", "--entries", ",".join(ENTRIES),
            "--board", str(agents / "no-committed-board.json"), *extra]


def check_args(out: Path, agents: Path, *extra) -> list[str]:
    return ["--out", str(out), "--agents", str(agents), "--check", "--no-progress", *extra]


def snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes()
            for p in sorted(directory.rglob("*")) if p.is_file()}


@pytest.fixture
def board_copy(board_dir, tmp_path):
    out = tmp_path / "board"
    shutil.copytree(board_dir, out)
    return out


def deterministic(board: dict) -> dict:
    tracks = {t: {e: {k: v for k, v in s.items() if k != "median_compute_us"}
                  for e, s in es.items()} for t, es in board["tracks"].items()}
    episodes = {t: {e: [{k: v for k, v in r.items() if k != "median_compute"} for r in rs]
                    for e, rs in es.items()} for t, es in board["episodes"].items()}
    return {"tracks": tracks, "episodes": episodes}


# ============================================================================ item 2: --check
def run_check(out, agents, capsys, *extra) -> tuple[int, str]:
    code = leaderboard.main(check_args(out, agents, *extra))
    return code, capsys.readouterr().out


def edit_json(out: Path, edit) -> None:
    path = out / "leaderboard.json"
    board = json.loads(path.read_text())
    edit(board)
    path.write_text(json.dumps(board))


def test_check_passes_on_the_untouched_board(board_copy, agents_dir, capsys):
    code, out = run_check(board_copy, agents_dir, capsys, "--check-episodes", "2")
    assert code == 0, out
    assert f"--check passed: {len(ENTRIES) * EPISODES * 2} episodes" in out


SUMMARY_EDITS = {
    "rmse_true_scaled": lambda s: s.__setitem__("rmse_true_scaled",
                                                s["rmse_true_scaled"] * 1.001),
    "rmse_true_mm": lambda s: s["rmse_true_mm"].__setitem__(2, 0.0),
    "rmse_true_scaled_ci": lambda s: s["rmse_true_scaled_ci"].__setitem__(0, -1.0),
    "score": lambda s: s.__setitem__("score", 50.0),
    "return_iqm": lambda s: s.__setitem__("return_iqm", s["return_iqm"] + 0.5),
    "failure_rate": lambda s: s.__setitem__("failure_rate", 0.0),
    "median_compute_us": lambda s: s.__setitem__("median_compute_us", 1.0),
    "runs": lambda s: s.__setitem__("runs", 3),
    "new field": lambda s: s.__setitem__("score", 1.0),
}


@pytest.mark.parametrize("field", list(SUMMARY_EDITS))
def test_check_fails_on_an_edited_summary(field, board_copy, agents_dir, capsys):
    edit_json(board_copy, lambda b: SUMMARY_EDITS[field](b["tracks"]["paper"]["zero"]))
    code, out = run_check(board_copy, agents_dir, capsys)
    assert code == 1, out
    assert "--check FAILED" in out and "tracks.paper.zero." in out


def test_check_fails_on_an_edited_unchecked_episode(board_copy, agents_dir, capsys):
    """Episode 2 is not recomputed with --check-episodes 1, but the summaries it feeds are."""
    edit_json(board_copy, lambda b: b["episodes"]["paper"]["random"][1].update(
        {"return": b["episodes"]["paper"]["random"][1]["return"] + 1.0}))
    code, out = run_check(board_copy, agents_dir, capsys, "--check-episodes", "1")
    assert code == 1 and "tracks.paper.random.return" in out, out


@pytest.mark.parametrize("edit", ["number", "row", "rank"])
def test_check_fails_on_an_edited_markdown(edit, board_copy, agents_dir, capsys):
    md_path = board_copy / "leaderboard.md"
    lines = md_path.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("| 1 |"))
    if edit == "number":  # one digit of the mean RMSE
        cells = lines[k].split(" | ")
        cells[3] = re.sub(r"\d(?=\.\d+ \[)", lambda m: str((int(m[0]) + 1) % 10), cells[3])
        lines[k] = " | ".join(cells)
    elif edit == "row":
        del lines[k]
    else:
        lines[k] = lines[k].replace("| 1 |", "| 2 |", 1)
    md_path.write_text("\n".join(lines) + "\n")
    code, out = run_check(board_copy, agents_dir, capsys)
    assert code == 1 and "leaderboard.md" in out, out


def test_check_fails_without_markdown(board_copy, agents_dir, capsys):
    (board_copy / "leaderboard.md").unlink()
    code, out = run_check(board_copy, agents_dir, capsys)
    assert code == 1 and "leaderboard.md: missing" in out


@pytest.mark.parametrize("deletion", ["entry-episodes", "one-episode", "entry-summary",
                                      "track-episodes", "episodes-section"])
def test_check_fails_when_committed_content_is_missing(deletion, board_copy, agents_dir,
                                                       capsys):
    def edit(b):
        if deletion == "entry-episodes":
            del b["episodes"]["paper"]["zero"]
        elif deletion == "one-episode":
            b["episodes"]["paper"]["zero"].pop()
        elif deletion == "entry-summary":
            del b["tracks"]["paper"]["zero"]
        elif deletion == "track-episodes":
            del b["episodes"]["paper"]
        else:
            del b["episodes"]

    edit_json(board_copy, edit)
    code, out = run_check(board_copy, agents_dir, capsys)
    assert code == 1, out
    assert "FAILED" in out


@pytest.mark.parametrize("value", ["0", "-1", "1.5", "abc"])
def test_check_episodes_must_be_positive(value, board_copy, agents_dir, capsys):
    with pytest.raises(SystemExit) as err:
        leaderboard.main(check_args(board_copy, agents_dir, "--check-episodes", value))
    assert err.value.code == 2
    assert "--check-episodes" in capsys.readouterr().err


def test_check_fails_when_no_episode_is_checked(board_copy, agents_dir, capsys):
    """A board whose entries all fall outside --entries checks nothing: that is a failure."""
    code, out = run_check(board_copy, agents_dir, capsys, "--entries", "mpc-kalman")
    assert code == 1 and "nothing checked" in out, out


def test_check_fails_on_an_entry_it_cannot_recompute(board_copy, agents_dir, capsys):
    def rename(b):
        for section in ("tracks", "episodes"):
            b[section]["paper"]["sac"] = b[section]["paper"].pop("zero")

    edit_json(board_copy, rename)
    code, out = run_check(board_copy, agents_dir, capsys)
    assert code == 1 and "sac/paper: cannot be recomputed" in out, out
    # An agent of that name, but not the training run the board holds.
    other = board_copy.parent / "agents"
    (other / "sac" / "seed9").mkdir(parents=True)
    code, out = run_check(board_copy, other, capsys)
    assert code == 1 and "sac/paper: cannot be recomputed (no run" in out, out
    assert "sac/paper: the board aggregates runs ['']" in out, out


# ============================================================================ item 3: the CLI
BAD_BOARD_ARGS = [
    ["--episodes", "0"], ["--episodes", "-3"], ["--episodes", "2.5"], ["--episodes", "x"],
    ["--workers", "0"], ["--workers", "-1"], ["--rtol", "nan"], ["--rtol", "-1"],
    ["--rtol", "inf"], ["--rtol", "x"], ["--episode-timeout", "0"],
    ["--episode-timeout", "nan"], ["--episode-timeout", "x"], ["--tracks", ","],
    ["--tracks", "paper,moon"],
    ["--tracks", "paper,paper"], ["--entries", ","], ["--entries", "zero,zero"],
    ["--entries", "zero,nope"], ["--policy", "no_such_module_xyz:make"],
    ["--policy", "json:no_such_factory"], ["--policy", "json:__doc__"],
    ["--policy", "not-a-spec"],
]


@pytest.fixture
def committed_board(tmp_path):
    """Stand-in committed files that a rejected command must leave byte for byte."""
    out = tmp_path / "committed"
    out.mkdir()
    for name in BOARD_FILES:
        (out / name).write_bytes(f"committed {name}".encode())
    return out


def _no_work(*_args, **_kwargs):
    raise AssertionError("work started before the arguments were validated")


@pytest.mark.parametrize("extra", BAD_BOARD_ARGS, ids=" ".join)
def test_bad_arguments_are_rejected_before_any_work(extra, committed_board, agents_dir,
                                                    monkeypatch, capsys):
    monkeypatch.setattr(leaderboard.records, "run_jobs", _no_work)
    before = snapshot(committed_board)
    args = ["--out", str(committed_board), "--agents", str(agents_dir), "--no-progress",
            "--tracks", "paper", "--entries", "zero"]
    with pytest.raises(SystemExit) as err:
        leaderboard.main([*args, *extra])
    assert err.value.code == 2
    flag = extra[0]
    assert flag in capsys.readouterr().err
    assert snapshot(committed_board) == before


def _positive_int_text(text: str) -> bool:
    try:
        return int(text) >= 1
    except ValueError:
        return False


@FUZZ
@given(st.integers(max_value=0) | st.text(min_size=1).filter(
    lambda s: not _positive_int_text(s)))
def test_any_non_positive_episode_count_is_rejected(committed_board, agents_dir, monkeypatch,
                                                    value):
    monkeypatch.setattr(leaderboard.records, "run_jobs", _no_work)
    before = snapshot(committed_board)
    with pytest.raises(SystemExit):
        leaderboard.main(["--out", str(committed_board), "--agents", str(agents_dir),
                          "--episodes", str(value), "--no-progress"])
    assert snapshot(committed_board) == before


def test_out_or_agents_that_is_a_file_is_rejected(tmp_path, agents_dir):
    afile = tmp_path / "file"
    afile.write_text("x")
    for flag in ("--out", "--agents"):
        args = board_args(tmp_path / "o", agents_dir)
        args[args.index(flag) + 1] = str(afile)
        with pytest.raises(SystemExit):
            leaderboard.main(args)
    assert afile.read_text() == "x" and not (tmp_path / "o").exists()


def test_a_failure_while_writing_leaves_the_old_board(board_copy, agents_dir, monkeypatch):
    """JSON, Markdown and PNG are renamed into place together, after all three are done."""
    before = snapshot(board_copy)

    def broken_plot(board):
        raise RuntimeError("plot failed")

    monkeypatch.setattr(leaderboard.report, "plot", broken_plot)
    (board_copy / "leaderboard_runs" / "zero" / "paper" / f"run-{SEED0}.json").unlink()
    with pytest.raises(RuntimeError, match="plot failed"):
        leaderboard.main(board_args(board_copy, agents_dir))
    after = snapshot(board_copy)
    for name in BOARD_FILES:
        assert after[name] == before[name], name
    assert not [p for p in board_copy.rglob("*") if p.name.endswith(".tmp")]


# ============================================================================ item 4: records
def _record(board_dir: Path, entry: str = "zero", k: int = 0) -> tuple[Path, dict]:
    path = board_dir / "leaderboard_runs" / entry / "paper" / f"run-{SEED0 + k}.json"
    return path, json.loads(path.read_text())


def _set(**fields):
    return lambda rec: {**rec, **fields}


def _drop(field):
    return lambda rec: {k: v for k, v in rec.items() if k != field}


RECORD_DAMAGE = {
    "empty object": "{}",
    "list": "[]",
    "null": "null",
    "not json": "{oops",
    "empty file": "",
    "missing key": _drop("rmse_true"),
    "unknown key": _set(extra=1),
    "short rmse": lambda r: {**r, "rmse_true": r["rmse_true"][:2]},
    "nan rmse": lambda r: {**r, "rmse_true": [math.nan, *r["rmse_true"][1:]]},
    "string rmse": lambda r: {**r, "rmse_true": ["a", "b", "c"]},
    "negative rmse": lambda r: {**r, "rmse_measured": [-1.0, 0.0, 0.0]},
    "impossible return": lambda r: {**r, "return": r["length"] + 1.0},
    "negative return": _set(**{"return": -1.0}),
    "infinite return": _set(**{"return": math.inf}),
    "length 0": _set(length=0),
    "length too long": _set(length=701),
    "float length": lambda r: {**r, "length": float(r["length"])},
    "unfailed short episode": lambda r: {**r, "failed": False, "termination": ""},
    "saturation 2": _set(saturation=2.0),
    "failed not bool": _set(failed=1),
    "wrong seed": lambda r: {**r, "seed": r["seed"] + 1},
    "wrong entry": _set(entry="random"),
    "wrong track": _set(track="heldout"),
    "wrong job": _set(job="zero/paper/run-99"),
    "bad cost": _set(mean_cost=math.nan),
    "bad inconsistencies": _set(inconsistencies=-1),
}


def _damage(path: Path, how) -> None:
    if isinstance(how, str):
        path.write_text(how)
    else:
        path.write_text(json.dumps(how(json.loads(path.read_text()))))


@pytest.mark.parametrize("case", [*RECORD_DAMAGE, "directory", "copied over"])
def test_invalid_record_is_reported_and_rerun(case, board_copy, board_dir, agents_dir,
                                              counting, capsys):
    path, _ = _record(board_copy)
    if case == "directory":
        path.unlink()
        path.mkdir()
        (path / "inside.txt").write_text("kept")
    elif case == "copied over":  # run-20001.json copied over run-20000.json
        shutil.copyfile(path.with_name(f"run-{SEED0 + 1}.json"), path)
    else:
        _damage(path, RECORD_DAMAGE[case])
    assert leaderboard.main(board_args(board_copy, agents_dir)) == 0
    err = capsys.readouterr().err
    assert f"invalid record {path}" in err
    assert counting.ran == [f"zero/paper/run-{SEED0}"]  # that one re-ran, nothing else
    again = json.loads((board_copy / "leaderboard.json").read_text())
    original = json.loads((board_dir / "leaderboard.json").read_text())
    assert deterministic(again) == deterministic(original)  # the bad record never counted
    assert validate_record(board_job("zero", "", "paper", SEED0), json.loads(path.read_text()))


@pytest.mark.parametrize("case", ["not json", "directory"])
def test_read_record_moves_an_invalid_record_aside(case, tmp_path, capsys):
    path = tmp_path / "run-1.json"
    if case == "directory":
        path.mkdir()
        (path / "inside.txt").write_text("kept")
    else:
        path.write_text("{oops")
    assert leaderboard.read_record(path, board_job("zero", "", "paper", 1)) is None
    assert f"invalid record {path}" in capsys.readouterr().err
    aside = path.with_name(path.name + ".invalid")
    assert not path.exists() and aside.exists()  # kept for inspection, out of the way
    if case == "directory":
        assert (aside / "inside.txt").read_text() == "kept"
    path.write_text("{oops")
    assert leaderboard.read_record(path, board_job("zero", "", "paper", 1)) is None
    assert path.with_name(path.name + ".invalid-1").exists()  # never overwrites evidence


@FUZZ
@given(field=st.sampled_from(sorted(leaderboard.RECORD_FIELDS)),
       value=st.none() | st.booleans() | st.floats() | st.integers(-10**6, 10**6)
       | st.text(max_size=5) | st.lists(st.floats(), max_size=4))
def test_validate_record_rejects_any_change_of_type_or_range(board_dir, field, value):
    _, good = _record(board_dir)
    job = board_job("zero", "", "paper", SEED0)
    validate_record(job, good)
    bad = {**good, field: value}
    try:
        validate_record(job, bad)
    except ValueError as exc:
        assert field in str(exc) or "termination" in str(exc) or "length" in str(exc)
        return
    # Accepted: only a value that is itself valid for this field may pass.
    if value == good[field] and type(value) is type(good[field]):
        return
    assert field in ("max_abs_u", "tv_u", "median_compute", "saturation", "return",
                     "mean_cost", "rmse_true", "rmse_measured", "rmse_tracking",
                     "rmse_transient", "settling_step", "inconsistencies", "termination",
                     "length", "containment")
    if field == "length":
        assert type(value) is int and good["return"] <= value <= 700
    elif field == "termination":
        assert isinstance(value, str) and value != ""
    elif field in ("rmse_true", "rmse_measured", "rmse_tracking", "rmse_transient"):
        assert len(value) == 3 and all(math.isfinite(v) and v >= 0 for v in value)
    elif field == "settling_step":
        assert value is None or (type(value) is int and 0 <= value < good["length"])
    elif field == "mean_cost":
        assert value is None or (math.isfinite(value) and value >= 0)
    elif field == "inconsistencies":
        assert isinstance(value, int) and not isinstance(value, bool) and value >= 0
    elif field == "containment":
        assert value == [] or (len(value) == leaderboard.CONTAINMENT_LENGTH
                               and all(0 <= v <= 1 for v in value))
    else:
        assert not isinstance(value, bool) and math.isfinite(value) and value >= 0
        assert field != "saturation" or value <= 1
        assert field != "return" or value <= good["length"]


def test_an_invalid_new_record_is_never_written(tmp_path, agents_dir, monkeypatch):
    """The records a run produces pass the same schema before they are written."""
    from experiments import episodes

    real = episodes.episode_metrics
    monkeypatch.setattr(episodes, "episode_metrics",
                        lambda rec: {**real(rec), "rmse_true": [math.nan, 0.0, 0.0]})
    out = tmp_path / "o"
    try:
        code = leaderboard.main(board_args(out, agents_dir))
    except ValueError as exc:
        assert "rmse_true" in str(exc)
        code = 1
    assert code != 0
    assert not list(out.rglob("*.json")) and not (out / "leaderboard.md").exists()


# ============================================================================ item 6: predict
class _ObsEnv(gym.Env):
    """A stand-in env that only carries spaces, for building untrained SB3 models."""

    def __init__(self, obs_dim: int):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(self.observation_space.shape, np.float32), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape, np.float32), 0.0, False, False, {}


OBS_DIM = 37
FRAMES = 8


def untrained(algo: str, obs_dim: int):
    import stable_baselines3 as sb3

    cls = {"td3": sb3.TD3, "sac": sb3.SAC, "ppo": sb3.PPO, "residual": sb3.SAC}[algo]
    kwargs = {} if algo == "ppo" else {"buffer_size": 10}
    return cls("MlpPolicy", _ObsEnv(obs_dim), seed=0, device="cpu", **kwargs)


@pytest.fixture(scope="module")
def models():
    return {algo: untrained(algo, OBS_DIM * FRAMES) for algo in ("td3", "sac", "ppo")}


@pytest.fixture(scope="module")
def td3_model(models):
    return models["td3"]


def _observations(steps: int, seed: int = 0) -> list[np.ndarray]:
    env = gym.make("PKMTrack-v1")
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps - 1):
        obs, *_ = env.step(np.zeros(4, np.float32))
        out.append(obs)
    return out


BAD_OBSERVATIONS = {
    "nan": np.full(OBS_DIM, np.nan),
    "one inf": np.r_[np.zeros(OBS_DIM - 1), np.inf],
    "length 34": np.zeros(34),
    "length 38": np.zeros(38),
    "scalar": np.float64(0.0),
    "3-d": np.zeros((1, 1, OBS_DIM)),
    "strings": np.array(["a"] * OBS_DIM),
    "ragged": [[0.0] * OBS_DIM, [0.0]],
    "none": None,
}


@pytest.mark.parametrize("algo", ["td3", "sac", "ppo"])
@pytest.mark.parametrize("case", list(BAD_OBSERVATIONS))
def test_agent_rejects_bad_observations_and_forgets_them(case, algo, models):
    obs = _observations(5)
    clean = AgentPolicy(models[algo], frame_stack=FRAMES)
    expected = [clean.predict(o, episode_start=np.array([k == 0]))[0] for k, o in enumerate(obs)]
    agent = AgentPolicy(models[algo], frame_stack=FRAMES)
    actions = []
    for k, o in enumerate(obs):
        if k == 2:
            with pytest.raises(ValueError, match="observation"):
                agent.predict(BAD_OBSERVATIONS[case], episode_start=np.array([False]))
        actions.append(agent.predict(o, episode_start=np.array([k == 0]))[0])
    np.testing.assert_array_equal(np.array(actions), np.array(expected))


def test_residual_agent_rejects_bad_observations_before_its_mpc_sees_them():
    env = gym.make("PKMTrack-v1")
    model = untrained("residual", (OBS_DIM + 4) * FRAMES)
    obs = _observations(5)

    def agent():
        return AgentPolicy(model, residual=(MPCPolicy.from_env(env), 0.05), frame_stack=FRAMES)

    clean, dirty = agent(), agent()
    expected = [clean.predict(o, episode_start=np.array([k == 0]))[0] for k, o in enumerate(obs)]
    actions = []
    for k, o in enumerate(obs):
        if k == 3:
            with pytest.raises(ValueError, match="observation"):
                dirty.predict(np.full(OBS_DIM, np.nan))
        actions.append(dirty.predict(o, episode_start=np.array([k == 0]))[0])
    np.testing.assert_array_equal(np.array(actions), np.array(expected))


@FUZZ
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32),
                min_size=OBS_DIM, max_size=OBS_DIM).filter(
                    lambda v: not all(math.isfinite(x) for x in v)))
def test_any_non_finite_observation_is_rejected(td3_model, values):
    agent = AgentPolicy(td3_model, frame_stack=FRAMES)
    with pytest.raises(ValueError, match="observation"):
        agent.predict(np.array(values))
    assert agent._stack is None  # nothing was stored


# ============================================================================ item 7: load_agent
def write_run(directory: Path, algo: str, **meta) -> Path:
    directory.mkdir(parents=True)
    frames = meta.pop("_model_frames", FRAMES)
    obs = (OBS_DIM + (4 if algo == "residual" else 0)) * frames
    untrained(algo, obs).save(directory / "PKMTrack-v1.zip")
    base = {"format": "rl-zoo", "model": "PKMTrack-v1.zip", "algo": algo,
            "env_id": "PKMTrack-v1", "seed": 0, "normalize": False, "frame_stack": FRAMES,
            "env_kwargs": {}}
    if algo == "residual":
        base.update(residual_scale=0.05, mpc={"algorithm": "positional", "estimate": "point"})
    (directory / "metadata.json").write_text(json.dumps({**base, **meta}))
    return directory


@pytest.fixture(scope="module")
def good_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return {algo: write_run(root / algo, algo) for algo in ("td3", "residual")}


def test_good_metadata_loads_and_predicts(good_runs):
    env = gym.make("PKMTrack-v1")
    obs, _ = env.reset(seed=0)
    for algo, run in good_runs.items():
        policy = load_agent(run, env)
        action, _ = policy.predict(obs)
        assert action.shape == (4,) and np.all(np.isfinite(action)), algo
    assert load_agent(good_runs["td3"]).obs_dim == OBS_DIM  # env from the metadata


MISSING = object()
BAD_METADATA = [
    ("td3", "algo", ["td3"]), ("td3", "algo", None), ("td3", "algo", MISSING),
    ("td3", "algo", "dqn"), ("td3", "frame_stack", 0), ("td3", "frame_stack", -2),
    ("td3", "frame_stack", "abc"), ("td3", "frame_stack", None), ("td3", "frame_stack", 4),
    ("td3", "frame_stack", 2.0), ("td3", "frame_stack", True), ("td3", "normalize", "yes"),
    ("residual", "residual_scale", MISSING), ("residual", "residual_scale", None),
    ("residual", "residual_scale", 5), ("residual", "residual_scale", 0),
    ("residual", "residual_scale", -0.1), ("residual", "residual_scale", "0.05"),
    ("residual", "residual_scale", math.nan), ("residual", "mpc", None),
    ("residual", "mpc", ["positional"]), ("residual", "mpc", {"no_such_argument": 1}),
    ("residual", "mpc", {"algorithm": "sideways"}),
]


@pytest.mark.parametrize("algo, field, value", BAD_METADATA,
                         ids=[f"{a}-{f}-{v if v is not MISSING else 'missing'}"
                              for a, f, v in BAD_METADATA])
def test_bad_metadata_field_gives_value_error_naming_file_and_field(algo, field, value,
                                                                    good_runs, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(good_runs[algo], run)
    meta = json.loads((run / "metadata.json").read_text())
    if value is MISSING:
        del meta[field]
    else:
        meta[field] = value
    (run / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"metadata\.json") as err:
        load_agent(run, gym.make("PKMTrack-v1"))
    message = str(err.value)
    assert str(run / "metadata.json") in message and repr(field) in message, message


# ============================================================================ item 13: train
BAD_TRAIN_ARGS = [
    ["--eval-freq", "0"], ["--eval-freq", "-1"], ["--eval-episodes", "0"],
    ["--eval-episodes", "-2"], ["--timesteps", "-5"], ["--timesteps", "0"],
    ["--timesteps", "1e3"], ["--seed", "-1"], ["--seed", "x"], ["--env", "NoSuchEnv-v9"],
]


@pytest.mark.parametrize("extra", BAD_TRAIN_ARGS, ids=" ".join)
def test_train_cli_rejects_bad_arguments_before_training(extra, tmp_path, monkeypatch,
                                                         capsys):
    monkeypatch.setattr(train_mod, "make_env", _no_work)
    out = tmp_path / "runs"
    with pytest.raises(SystemExit) as err:
        train_mod.main(["--algo", "ppo", "--out", str(out), "--no-progress", *extra])
    assert err.value.code == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]  # "...: error: <why>"
    name = extra[0].lstrip("-")
    assert name in message or name.replace("-", "_") in message or "env_id" in message, \
        message
    assert not out.exists()


@pytest.mark.parametrize("kwargs, name", [
    ({"eval_freq": 0}, "eval_freq"), ({"eval_episodes": 0}, "eval_episodes"),
    ({"timesteps": -5}, "timesteps"), ({"timesteps": 2.5}, "timesteps"),
    ({"seed": -1}, "seed"), ({"seed": 1.5}, "seed"), ({"algo": "dqn"}, "algo"),
    ({"env_id": "Nope-v0"}, "env_id"),
])
def test_train_function_names_the_bad_argument(kwargs, name, tmp_path, monkeypatch):
    monkeypatch.setattr(train_mod, "make_env", _no_work)
    args = {"algo": "sac", "env_id": "PKMTrack-v1", "seed": 0, "timesteps": 10,
            "out": tmp_path, "progress": False, **kwargs}
    with pytest.raises(ValueError, match=name):
        train_mod.train(**args)
    assert not list(tmp_path.iterdir())


def test_an_existing_run_is_never_replaced_without_overwrite(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(train_mod, "make_env", _no_work)
    existing = tmp_path / "sac" / "PKMTrackRandomError-v1_1"  # the CLI's default env, seed 0
    existing.mkdir(parents=True)
    (existing / "PKMTrackRandomError-v1.zip").write_bytes(b"committed agent")
    with pytest.raises(SystemExit):
        train_mod.main(["--algo", "sac", "--out", str(tmp_path), "--timesteps", "10",
                        "--no-progress"])
    assert "--overwrite" in capsys.readouterr().err
    with pytest.raises(ValueError, match="overwrite"):
        train_mod.train("sac", "PKMTrackRandomError-v1", 0, 10, tmp_path, progress=False)
    assert (existing / "PKMTrackRandomError-v1.zip").read_bytes() == b"committed agent"


def test_default_out_is_a_fresh_folder_outside_the_committed_agents():
    from experiments.cli import REPO_ROOT

    first, second = train_mod.default_out(), train_mod.default_out()
    assert first.relative_to(REPO_ROOT).parts[:2] == ("results", "runs") and first != second
    assert "agents" not in first.parts


def test_a_run_that_appears_during_training_is_kept_and_so_is_the_new_one(tmp_path):
    staging = tmp_path / ".staging"
    staging.mkdir()
    (staging / "model.zip").write_bytes(b"new")
    run_dir = tmp_path / "sac" / "seed0"
    run_dir.mkdir(parents=True)
    (run_dir / "model.zip").write_bytes(b"old")
    with pytest.raises(ValueError, match="appeared during training") as err:
        train_mod._replace_directory(staging, run_dir, overwrite=False)
    assert (run_dir / "model.zip").read_bytes() == b"old"
    kept = Path(re.search(r"is in (\S+) \(", str(err.value))[1])
    assert (kept / "model.zip").read_bytes() == b"new" and kept.parent == run_dir.parent
    # With overwrite: the new run replaces the old one, and nothing else is left over.
    train_mod._replace_directory(kept, run_dir, overwrite=True)
    assert (run_dir / "model.zip").read_bytes() == b"new"
    assert sorted(p.name for p in run_dir.parent.iterdir()) == ["seed0"]


def _numeric_leaves(node, path=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _numeric_leaves(v, (*path, k))
    elif isinstance(node, list):
        for k, v in enumerate(node):
            yield from _numeric_leaves(v, (*path, k))
    elif isinstance(node, int | float) and node is not None:
        yield path


@pytest.fixture(scope="module")
def board_leaves(board_dir):
    board = json.loads((board_dir / "leaderboard.json").read_text())
    return sorted((p for section in ("tracks", "episodes", "score_anchors")
                   for p in _numeric_leaves(board.get(section), (section,))), key=str)


@pytest.mark.slow
def test_check_catches_a_change_of_any_number(board_dir, board_leaves, agents_dir, tmp_path,
                                              monkeypatch):
    """Item 2, exhaustively: change any one number of the JSON's summaries or episodes (a
    bool flipped, an integer +1, a float by 1e-6 relative), and --check fails.

    The recomputed episodes are the board's own records here (their recomputation is tested
    above), and every episode is "recomputed" (--check-episodes 2): a field no summary uses
    (``length``) can only be verified by recomputing its episode."""
    runs = board_dir / "leaderboard_runs"

    def stored(jobs, *_args, **_kwargs):
        return {j.key: leaderboard.read_record(runs / f"{j.key}.json", j) for j in jobs}

    monkeypatch.setattr(leaderboard.records, "run_jobs", stored)
    args = ("--check-episodes", str(EPISODES))
    assert leaderboard.main(check_args(board_dir, agents_dir, *args)) == 0  # unedited
    shutil.copy(board_dir / "leaderboard.md", tmp_path)
    original = json.loads((board_dir / "leaderboard.json").read_text())
    missed = []
    for path in board_leaves:
        board = json.loads(json.dumps(original))
        node = board
        for key in path[:-1]:
            node = node[key]
        old = node[path[-1]]
        node[path[-1]] = (not old if isinstance(old, bool) else old + 1 if isinstance(old, int)
                          else old * (1 + 1e-6) + 1e-9)
        (tmp_path / "leaderboard.json").write_text(json.dumps(board))
        if leaderboard.main(check_args(tmp_path, agents_dir, *args)) != 1:
            missed.append(path)
    assert not missed
    assert len(board_leaves) > 100
