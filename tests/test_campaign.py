"""Tests of experiments.campaign and the CLIs that run on it (leaderboard, sweep).

The guarantees of issue 11: the same records on any backend and worker count (local at 1 and
2 workers, Ray on a local instance with 2 CPUs that these tests start and stop); a worker that
dies is replaced and its job re-run; a job that fails deterministically is reported by key
while the others complete; a driver killed mid-campaign leaves no worker running or writing
and a rerun resumes from the records; every record is validated at the driver.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import pickle
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from experiments import campaign, leaderboard, sweep
from tests import campaign_jobs
from tests.campaign_jobs import FaultyEpisode

ray = pytest.importorskip("ray")

#: the campaign tests: processes, Ray, training sweeps: `pytest -m slow`.
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SEED0 = leaderboard.TRACKS["paper"][2]
#: The small leaderboard of the guarantees: 2 entries x 1 track x 4 seeds.
BOARD_ARGS = ["--tracks", "paper", "--entries", "zero,mpc-positional-set-point", "--episodes", "4",
              "--no-progress"]
#: A tiny SAC sweep, 2 runs; learning_starts below the budget so that the networks train.
SWEEP_ARGS = ["--algo", "sac", "--seeds", "0-1", "--timesteps", "200", "--eval-freq",
              "1000000000", "--eval-episodes", "1", "--no-progress"]
GRID = "learning_starts: [100]\nbatch_size: [32]\n"
TIMING = ("median_compute", "median_compute_us", "wall_time_s")


@pytest.fixture(scope="module")
def ray_instance():
    """A local Ray instance with 2 CPUs for this module; the campaign layer reuses it."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    return tmp_path_factory.mktemp("no-agents")


def board_main(out: Path, agents: Path, *extra) -> int:
    return leaderboard.main(["--out", str(out), "--agents", str(agents), *BOARD_ARGS, *extra])


@pytest.fixture(scope="module")
def reference(tmp_path_factory, agents):
    """The small leaderboard on the local backend in one process: the reference run."""
    out = tmp_path_factory.mktemp("board-local1")
    assert board_main(out, agents, "--workers", "1") == 0
    return out


def without_timing(value):
    if isinstance(value, dict):
        return {k: without_timing(v) for k, v in value.items() if k not in TIMING}
    if isinstance(value, list):
        return [without_timing(v) for v in value]
    return value


def board_view(out: Path) -> dict:
    """The leaderboard's JSON without timings and metadata, and every record file."""
    board = json.loads((out / "leaderboard.json").read_text())
    runs = out / "leaderboard_runs"
    records = {p.relative_to(runs).as_posix(): without_timing(json.loads(p.read_text()))
               for p in sorted(runs.rglob("*.json"))}
    return {"tracks": without_timing(board["tracks"]),
            "episodes": without_timing(board["episodes"]), "records": records}


def episodes(n: int, entry: str = "zero") -> list[leaderboard.EpisodeJob]:
    return [leaderboard.board_job(entry, "", "paper", SEED0 + k) for k in range(n)]


def undisturbed(jobs) -> dict[str, dict]:
    return {j.key: without_timing(leaderboard.run_job(j, "")) for j in jobs}


# ----------------------------------------------------------------------------- same numbers
def test_small_leaderboard_is_the_same_on_every_backend(reference, agents, tmp_path,
                                                        ray_instance):
    view = board_view(reference)
    assert len(view["records"]) == 8
    for name, extra in (("local2", ["--workers", "2"]),
                        ("ray", ["--backend", "ray", "--workers", "2", "--chunk-size", "3"])):
        assert board_main(tmp_path / name, agents, *extra) == 0, name
        assert board_view(tmp_path / name) == view, name


def run_files(root: Path) -> dict:
    """What a training run must reproduce: network and optimiser states, normalisation,
    learning curve and final evaluation (not timings or the pickled class objects)."""
    out = {}
    for meta_path in sorted(root.rglob("metadata.json")):
        run = meta_path.parent
        env_id = json.loads(meta_path.read_text())["env_id"]
        model = zipfile.ZipFile(run / f"{env_id}.zip")
        with (run / env_id / "vecnormalize.pkl").open("rb") as fh:
            norm = pickle.load(fh)
        states = {n: model.read(n) for n in model.namelist() if n.endswith(".pth")}
        curve = [without_timing(row) for row in
                 csv.DictReader(io.StringIO((run / "learning_curve.csv").read_text()))]
        meta = json.loads(meta_path.read_text())
        out[run.relative_to(root).as_posix()] = {
            "states": states,
            "normalization": (norm.obs_rms.mean.tolist(), norm.obs_rms.var.tolist()),
            "curve": curve, "final_eval": without_timing(meta["final_eval"]),
            "hyperparameters": meta["hyperparameters"], "timesteps": meta["timesteps"]}
    return out


def test_training_sweep_is_the_same_on_every_backend(tmp_path, ray_instance):
    grid = tmp_path / "grid.yml"
    grid.write_text(GRID)
    views = {}
    for name, extra in (("local1", ["--workers", "1"]), ("local2", ["--workers", "2"]),
                        ("ray", ["--backend", "ray", "--workers", "2"])):
        out = tmp_path / name
        assert sweep.main([*SWEEP_ARGS, "--grid-file", str(grid), "--out", str(out), *extra]) == 0
        views[name] = run_files(out)
        summary = json.loads((out / "sweep.json").read_text())
        assert [r["seed"] for r in summary["runs"]] == [0, 1]
    point = "batch_size=32,learning_starts=100"
    runs = [f"{point}/sac/PKMTrackRandomError-v1_1", f"{point}/sac/PKMTrackRandomError-v1_2"]
    assert sorted(views["local1"]) == runs
    run = views["local1"][runs[0]]
    assert run["hyperparameters"]["learning_starts"] == 100 and run["timesteps"] == 200
    assert views["local2"] == views["local1"]
    assert views["ray"] == views["local1"]
    # Different seeds train different networks: the comparison can fail.
    assert run["states"] != views["local1"][runs[1]]["states"]


# ----------------------------------------------------------------------------- worker failure
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_dead_worker_is_retried_and_a_failing_job_is_reported(backend, tmp_path, request):
    if backend == "ray":
        request.getfixturevalue("ray_instance")
    marker = tmp_path / "crashed"
    plain = episodes(4)
    jobs = [FaultyEpisode(plain[0], "crash-once", str(marker)), FaultyEpisode(plain[1], "raise"),
            FaultyEpisode(plain[2]), FaultyEpisode(plain[3])]
    store = campaign.JsonStore(tmp_path / "runs")
    result = campaign.run_campaign(jobs, campaign_jobs.faulty_episode, store,
                                   campaign_jobs.check, backend=backend, workers=2,
                                   chunk_size=1, max_retries=2)
    assert marker.is_file(), "the job did not kill its worker"
    assert list(result.failures) == [plain[1].key]
    assert "RuntimeError: deterministic failure" in result.failures[plain[1].key]
    # The first attempt died before returning, so the record of plain[0] is a second run's.
    assert sorted(result.records) == sorted(j.key for j in plain if j != plain[1])
    expected = undisturbed([plain[0], plain[2], plain[3]])
    assert {k: without_timing(r) for k, r in result.records.items()} == expected
    on_disk = {j.key: store.load(j) for j in jobs}
    assert on_disk[plain[1].key] is None
    assert all(on_disk[k] == r for k, r in result.records.items())


def test_a_job_that_always_kills_its_worker_is_given_up_after_max_retries(tmp_path):
    plain = episodes(3)
    jobs = [FaultyEpisode(plain[0]), FaultyEpisode(plain[1], "crash-always"),
            FaultyEpisode(plain[2])]
    results = dict(campaign.run(jobs, campaign_jobs.faulty_episode, workers=2, chunk_size=1,
                                max_retries=1))
    lost = results[jobs[1]]
    assert isinstance(lost, campaign.JobError) and lost.key == plain[1].key
    assert "worker died 2 times" in lost.error
    assert without_timing(results[jobs[0]]) == undisturbed([plain[0]])[plain[0].key]
    assert not isinstance(results[jobs[2]], campaign.JobError)


# ----------------------------------------------------------------------------- driver failure
def _process_table() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state) of every process, from /proc."""
    table = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2:].split()
            table[int(entry.name)] = (int(fields[1]), fields[0])
    return table


def _descendants(pid: int) -> set[int]:
    table = _process_table()
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, (ppid, _) in table.items() if ppid in frontier} - found
        found |= frontier
    return found


def _alive(pids: set[int]) -> set[int]:
    table = _process_table()
    return {p for p in pids if p in table and table[p][1] not in ("Z", "X")}


#: Deadlines of the kill test: generous, since the test waits for a condition, not a time (a
#: loaded machine makes the workers slow to start, and slow to be reaped).
START_DEADLINE_S = 600.0
EXIT_DEADLINE_S = 120.0


def _wait_until(condition, deadline_s: float, what: str, poll_s: float = 0.01):
    """Poll ``condition()`` until it returns something truthy (returned), failing with
    ``what`` after ``deadline_s``."""
    deadline = time.monotonic() + deadline_s
    while not (value := condition()):
        assert time.monotonic() < deadline, f"{what} within {deadline_s:g} s"
        time.sleep(poll_s)
    return value


def _start_board(argv: list[str]) -> subprocess.Popen:
    """``python -m experiments.leaderboard argv`` as a subprocess, output discarded."""
    return subprocess.Popen([sys.executable, "-m", "experiments.leaderboard", *argv],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _gather(driver: subprocess.Popen, children: set[int]) -> None:
    """Add the running driver's descendants to ``children``."""
    assert driver.poll() is None, "the driver ended before writing a record"
    children.update(_descendants(driver.pid))


#: The killed board: five batches (one per entry; the MPCs first, each ~1 s), so that a kill
#: at the first record leaves work undone however fast the machine (with the two entries of
#: BOARD_ARGS both batches could finish between two polls).
KILLED_BOARD = ["--tracks", "paper", "--entries", "mpc-positional-set-point,"
                "mpc-incremental-set-point,computed-torque,zero,random", "--episodes", "4",
                "--no-progress"]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_killed_driver_leaves_no_workers_and_a_rerun_resumes(agents, tmp_path):
    out = tmp_path / "board"
    argv = ["--out", str(out), "--agents", str(agents), *KILLED_BOARD, "--workers", "2",
            "--chunk-size", "1"]
    driver = _start_board(argv)
    runs = out / "leaderboard_runs"
    children: set[int] = set()

    def first_record() -> bool:
        _gather(driver, children)
        return bool(list(runs.rglob("*.json")))

    # The workers are started before any job is sent: once a record exists, both are up.
    _wait_until(first_record, START_DEADLINE_S, "no record")
    children |= _descendants(driver.pid)
    driver.kill()
    driver.wait()
    # Only the driver writes records: what is there now is what the kill left.
    written = {p: p.read_bytes() for p in runs.rglob("*.json")}
    assert len(children) >= 3, children  # two workers and multiprocessing's resource tracker
    _wait_until(lambda: not _alive(children), EXIT_DEADLINE_S, "workers outlived the driver",
                poll_s=0.05)
    assert 1 <= len(written) < 20, "the driver was not killed mid-campaign"
    assert {p: p.read_bytes() for p in runs.rglob("*.json")} == written  # nobody wrote since

    assert leaderboard.main(argv) == 0  # the same command again
    assert not list(runs.rglob("*.tmp")), "a record half-written at the kill was left behind"
    reference = tmp_path / "reference"  # the same board in one process, never killed
    assert leaderboard.main(["--out", str(reference), "--agents", str(agents), *KILLED_BOARD,
                             "--workers", "1"]) == 0
    assert board_view(out) == board_view(reference)
    # The records written before the kill were read back, not recomputed (their timings
    # would differ).
    assert all(p.read_bytes() == data for p, data in written.items())


def test_a_half_written_record_is_discarded_and_the_job_run_again(tmp_path):
    """What a driver killed inside ``write_json_atomic`` leaves (a hidden temporary beside the
    record) is never read as a record and is deleted when the job runs again."""
    job = FaultyEpisode(episodes(1)[0])
    store = campaign.JsonStore(tmp_path / "runs")
    path = store.path(job)
    path.parent.mkdir(parents=True)
    stale = path.parent / f".{path.name}.x1y2z3.tmp"
    stale.write_text('{"half": ')
    result = campaign.run_campaign([job], campaign_jobs.faulty_episode, store, campaign_jobs.check)
    assert result.ran == 1 and result.resumed == 0 and not result.failures
    assert not stale.exists()
    assert store.load(job) == result.records[job.key]


# ----------------------------------------------------------------------------- validation
def test_records_are_validated_at_the_driver(tmp_path):
    plain = episodes(3)
    jobs = [FaultyEpisode(plain[0]), FaultyEpisode(plain[1], "nan"), FaultyEpisode(plain[2])]
    store = campaign.JsonStore(tmp_path / "runs")
    messages = []
    result = campaign.run_campaign(jobs, campaign_jobs.faulty_episode, store,
                                   campaign_jobs.check, log=messages.append)
    assert list(result.failures) == [plain[1].key]
    assert "rmse_true must be 3 finite values" in result.failures[plain[1].key]
    assert store.load(jobs[1]) is None  # never written
    assert any(plain[1].key in m for m in messages)

    # Stored records that are not valid are reported by path and run again.
    bad = {0: "null", 2: json.dumps({**store.load(jobs[2]), "job": plain[0].key})}
    for index, text in bad.items():
        store.path(jobs[index]).write_text(text)
    store.path(jobs[1]).mkdir(parents=True)  # a directory where a record belongs
    messages.clear()
    fixed = [FaultyEpisode(j) for j in plain]
    again = campaign.run_campaign(fixed, campaign_jobs.faulty_episode, store,
                                  campaign_jobs.check, log=messages.append)
    assert not again.failures and again.resumed == 0 and again.ran == 3
    assert sorted(again.invalid_on_disk) == sorted(j.key for j in plain)
    assert all(str(store.path(j)) in "\n".join(messages) for j in fixed)
    # ... and moved aside, not deleted.
    for index, text in bad.items():
        assert store.path(jobs[index]).with_suffix(".json.invalid").read_text() == text
    assert store.path(jobs[1]).with_suffix(".json.invalid").is_dir()
    for job in fixed:
        campaign_jobs.check(job, store.load(job))
    third = campaign.run_campaign(fixed, campaign_jobs.faulty_episode, store,
                                  campaign_jobs.check)
    assert third.ran == 0 and third.resumed == 3


def test_sweep_rejects_a_run_made_with_other_settings(tmp_path):
    job = sweep.TrainJob("sac", "PKMTrack-v1", 0, 200, 10**9, 1)
    meta = {"algo": "sac", "env_id": "PKMTrack-v1", "seed": 0, "timesteps": 200,
            "hyperparameters": {}, "final_eval": {"mean_return": 1.0}}
    zipped = io.BytesIO()
    with zipfile.ZipFile(zipped, "w") as z:
        z.writestr("policy.pth", b"weights")
    files = {"PKMTrack-v1.zip": zipped.getvalue(), "metadata.json": json.dumps(meta).encode(),
             "learning_curve.csv": b"timesteps\n200\n"}
    sweep.check_run(job, {"key": job.key, "files": files})
    for change, message in (({"seed": 1}, "seed"), ({"timesteps": 100}, "timesteps"),
                            ({"final_eval": {"mean_return": math.nan}}, "finite")):
        bad = {**files, "metadata.json": json.dumps({**meta, **change}).encode()}
        with pytest.raises(ValueError, match=message):
            sweep.check_run(job, {"key": job.key, "files": bad})
    with pytest.raises(ValueError, match="zip"):
        sweep.check_run(job, {"key": job.key, "files": {**files, "PKMTrack-v1.zip": b"PK?"}})
    with pytest.raises(ValueError, match="leaves the run directory"):
        sweep.check_run(job, {"key": job.key, "files": {**files, "../x": b""}})
    # On disk: a run with other settings stops the sweep before any work.
    store = sweep.RunDirStore(tmp_path)
    store.save(job, {"key": job.key, "files": files})
    with pytest.raises(SystemExit):
        sweep.main([*SWEEP_ARGS, "--seeds", "0-0", "--timesteps", "300", "--out", str(tmp_path),
                    "--env", "PKMTrack-v1"])
    assert json.loads((tmp_path / "sac/PKMTrack-v1_1/metadata.json").read_text()) == meta


# ----------------------------------------------------------------------------- arguments
def test_bad_arguments_are_rejected(tmp_path, agents, capsys):
    for extra, message in ((["--address", "auto"], "--backend ray only"),
                           (["--num-cpus-per-job", "2"], "--backend ray only"),
                           (["--workers", "0"], "--workers must be >= 1"),
                           (["--backend", "ray", "--num-cpus-per-job", "0"],
                            "--num-cpus-per-job must be a finite number >= 0.0001"),
                           (["--chunk-size", "0"], "--chunk-size must be >= 1"),
                           (["--backend", "dask"], "invalid choice")):
        with pytest.raises(SystemExit):
            board_main(tmp_path, agents, *extra)
        assert message in capsys.readouterr().err, extra
    assert not tmp_path.joinpath("leaderboard.json").exists()
    for text in ("0-", "3-1", "a", "1,1", "-2"):
        with pytest.raises(ValueError, match="--seeds"):
            sweep.parse_seeds(text)
    assert sweep.parse_seeds("0-2,7") == [0, 1, 2, 7]
    grid = tmp_path / "grid.yml"
    for text, message in (("learning_rat: [1]\n", "not a hyperparameter"),
                          ("learning_rate: 0.1\n", "non-empty list"), ("[1, 2]\n", "mapping")):
        grid.write_text(text)
        with pytest.raises(ValueError, match=message):
            sweep.load_grid(grid, "sac")
    grid.write_text("gamma: [0.9, 0.99]\nbatch_size: [64]\n")
    assert sweep.load_grid(grid, "sac") == [
        ("batch_size=64,gamma=0.9", (("batch_size", 64), ("gamma", 0.9))),
        ("batch_size=64,gamma=0.99", (("batch_size", 64), ("gamma", 0.99)))]
    with pytest.raises(ValueError, match="backend"):
        list(campaign.run(episodes(1), leaderboard.run_job, backend="dask"))
    with pytest.raises(ValueError, match="unique"):
        campaign.run_campaign(episodes(1) * 2, leaderboard.run_job, campaign.MemoryStore())
    store = campaign.JsonStore(tmp_path / "runs")
    keys = ["a/b", "a//b", "/a/b", "../a", "a/./b", "a/%/b", "a/%25/b", "a/%2E/b"]
    paths = [store.path(FaultyEpisode(leaderboard.board_job(k, "", "paper", 1))) for k in keys]
    assert len(set(paths)) == len(keys)  # one record per key
    assert all(p.resolve().is_relative_to((tmp_path / "runs").resolve()) for p in paths)
    assert paths[0] == tmp_path / "runs" / "a" / "b" / "paper" / "run-1.json"


def test_chunk_size():
    assert campaign.chunk_size_for(1380, 2) == campaign.MAX_AUTO_CHUNK
    assert campaign.chunk_size_for(8, 2) == 1
    assert campaign.chunk_size_for(40, 2) == 5  # 4 chunks per worker
    assert campaign.chunk_size_for(40, 2, chunk_size=3) == 3


def test_local_backend_does_not_import_ray():
    code = ("import functools, sys; "
            "from experiments import campaign, leaderboard, machine_study, sweep; "
            "jobs = [leaderboard.board_job('random', '', 'paper', s) for s in (20000, 20001)]; "
            "fn = functools.partial(leaderboard.run_job, agent_dir=''); "
            "out = list(campaign.run(jobs, fn, workers=2)); "
            "assert len(out) == 2 and not any(isinstance(r, campaign.JobError) "
            "for _, r in out), out; "
            "assert 'ray' not in sys.modules, 'ray was imported'")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_machine_study_resumes_from_its_records(tmp_path, monkeypatch, capsys):
    from experiments import machine_study

    monkeypatch.setattr(machine_study, "VARIANTS", ((1.0, None, 0.01),))
    argv = ["--out", str(tmp_path), "--no-progress"]
    assert machine_study.main(argv) == 0
    table = capsys.readouterr().out
    records = sorted((tmp_path / "machine_study_runs").rglob("*.json"))
    assert [p.relative_to(tmp_path / "machine_study_runs").as_posix() for p in records] == [
        "Exp.1/scale1-inertiadefault-Ts10ms/run-0.json",
        "Exp.3/scale1-inertiadefault-Ts10ms/run-0.json"]
    stored = {p: p.read_bytes() for p in records}
    record = json.loads(records[0].read_text())
    ratio = [v / p for v, p in zip(record["rmse_measured"], machine_study.PAPER_RMSE["Exp.1"],
                                   strict=True)]
    assert "| 1.00 | 0.90 | 0.01 | 10 | " + ", ".join(f"{v:.2f}" for v in ratio) in table
    assert machine_study.main([*argv, "--workers", "2"]) == 0  # read back, nothing re-run
    assert capsys.readouterr().out == table
    assert {p: p.read_bytes() for p in records} == stored


#: The reaper notices a dead driver within a second or two.
RAY_EXIT_DEADLINE_S = 30.0


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_killed_ray_driver_takes_its_local_ray_instance_along(agents, tmp_path):
    """Issue 18, defect 11: after `kill -9` of a driver on the Ray backend, the dashboard and
    runtime-env agents of the local instance it started (``ray::DashboardAgent``,
    ``ray::RuntimeEnvAgent``, children of its raylet) stayed alive."""
    pytest.importorskip("ray")
    out = tmp_path / "board"
    argv = ["--out", str(out), "--agents", str(agents), "--tracks", "paper", "--entries",
            "zero,mpc-positional-set-point", "--episodes", "20", "--no-progress",
            "--backend", "ray", "--workers", "1", "--chunk-size", "1"]
    driver = _start_board(argv)
    runs = out / "leaderboard_runs"
    children: set[int] = set()

    def agents_up() -> bool:
        _gather(driver, children)
        names = set()
        for pid in children:
            try:
                names.add(Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0])
            except OSError:
                pass
        return bool(list(runs.rglob("*.json"))) and {b"ray::DashboardAgent",
                                                      b"ray::RuntimeEnvAgent"} <= names

    try:
        _wait_until(agents_up, START_DEADLINE_S, "no record and no Ray agents", poll_s=0.2)
        children |= _descendants(driver.pid)
        driver.kill()
        driver.wait()
        # Ray's agents, left alone, linger for a minute or more (minutes seen here).
        _wait_until(lambda: not _alive(children), RAY_EXIT_DEADLINE_S,
                    "processes of the driver's Ray instance outlived it", poll_s=0.5)
    finally:
        if driver.poll() is None:
            driver.kill()
