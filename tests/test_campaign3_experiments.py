"""Regression tests of the experiments-side defects of the third hostile campaign (issue 28):
robustness grid levels and keys (3, 6), Ray addresses (4), the robustness output folder and
its earlier study (5, 8), odd boards (7), --error-scale (11), sweep grids (12) and Ctrl-C of
a campaign (20).  Only loopback addresses are used."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from experiments import campaign, ray_local
from experiments.robustness import cli
from experiments.robustness.grid import parse_grid

ROOT = Path(__file__).resolve().parents[1]


def _parse_error(capsys, *argv) -> str:
    """The parser error of ``python -m experiments.robustness argv`` (exit status 2)."""
    with pytest.raises(SystemExit) as exc:
        cli.parse(list(argv))
    assert exc.value.code == 2
    return capsys.readouterr().err


# ----------------------------------------------------------------------------- 3, 6: levels
@pytest.mark.parametrize("levels", ["0:inf", "0:nan", "0:-inf"])
def test_a_level_that_is_not_finite_is_a_grid_error_naming_the_knob(levels, capsys, tmp_path):
    with pytest.raises(ValueError, match=r"--grid: the levels of delay must be finite"):
        parse_grid(f"delay={levels}")
    err = _parse_error(capsys, "--out", str(tmp_path / "out"), "--entries", "zero",
                       "--grid", f"delay={levels}")
    assert "--grid: the levels of delay must be finite" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("grid", ["mass_mismatch=1:1.0000001", "mass_mismatch=1:1.2:1.2000001"])
def test_levels_the_keys_would_merge_are_refused(grid, capsys, tmp_path):
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero", "--knobs",
                       "mass_mismatch",
                       "--grid", grid)
    assert "--grid: level 1." in err and "of mass_mismatch has more significant digits" in err, err


def test_levels_with_their_own_keys_pass_and_minus_zero_is_zero(tmp_path):
    s = cli.parse(["--out", str(tmp_path), "--entries", "zero", "--knobs", "mass_mismatch,delay",
                   "--grid", "mass_mismatch=1:1.23456;delay=-0:1"])
    assert s["grid"] == {"mass_mismatch": (1.0, 1.23456), "delay": (0.0, 1.0)}
    assert str(s["grid"]["delay"][0]) == "0.0"  # not -0.0: one key, the nominal cell
    assert len({job.key for job in s["jobs"]}) == len(s["jobs"])


# ----------------------------------------------------------------------------- 7: the board
@pytest.mark.parametrize(("board", "match"), [
    ('{"overall": {"ppo": 1}}', "overall['ppo'] is not an object with a 'family' string"),
    ('{"overall": {"ppo": {"family": "model-free RL"}}}', "overall['ppo'] has no finite 'iqm'"),
    ('{"overall": {"ppo": {"family": "model-free RL", "iqm": NaN}}}', "no finite 'iqm'"),
    ('{"overall": []}', "is not a leaderboard"),
    ("[1]", "is not a leaderboard"),
    ("{not json", "cannot read it as JSON"),
])
def test_an_odd_board_is_a_parser_error_naming_what_is_wrong(board, match, capsys, tmp_path):
    path = tmp_path / "board.json"
    path.write_text(board)
    err = _parse_error(capsys, "--out", str(tmp_path / "out"), "--board", str(path))
    assert f"--board {path}: " in err and match in err, err


def test_a_missing_board_and_a_board_beside_entries_are_errors(capsys, tmp_path):
    err = _parse_error(capsys, "--out", str(tmp_path), "--board", str(tmp_path / "no.json"))
    assert "--board" in err and "cannot read it" in err
    board = tmp_path / "board.json"
    board.write_text('{"overall": {}}')
    err = _parse_error(capsys, "--out", str(tmp_path), "--board", str(board), "--entries", "zero")
    assert "--board picks the agents of a default study" in err


# ----------------------------------------------------------------------------- 8: outputs
def test_runs_that_is_a_file_is_refused_before_any_work(capsys, tmp_path):
    (tmp_path / "runs").write_text("")
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero")
    assert f"{tmp_path / 'runs'} (the episode records) exists and is not a directory" in err


def test_a_record_folder_that_is_a_file_is_refused_before_any_work(capsys, tmp_path):
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "zero").write_text("")
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero", "--knobs",
                       "mass_mismatch")
    assert f"{tmp_path / 'runs' / 'zero'} (a folder of episode records) is a file" in err


def test_a_figure_that_is_a_directory_is_refused_before_any_work(capsys, tmp_path):
    (tmp_path / "robustness_delay.png").mkdir()
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero", "--knobs", "delay")
    assert f"--out: {tmp_path / 'robustness_delay.png'} is a directory" in err
    # A figure of a knob this study does not draw is no obstacle (once it may be replaced).
    cli.parse(["--out", str(tmp_path), "--entries", "zero", "--knobs", "mass_mismatch",
               "--overwrite"])


def test_an_out_folder_that_is_not_writable_is_refused(capsys, tmp_path, monkeypatch):
    # The check asks os.access (root may write anywhere: a chmod would not show it).
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: real(p, mode) and Path(p) != tmp_path)
    err = _parse_error(capsys, "--out", str(tmp_path / "new" / "out"), "--entries", "zero")
    assert f"--out: {tmp_path / 'new' / 'out'} is not writable" in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_out_folder_is_refused(capsys, tmp_path):
    tmp_path.chmod(0o555)
    try:
        err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero")
    finally:
        tmp_path.chmod(0o755)
    assert "is not writable" in err


# ----------------------------------------------------------------------------- 5: earlier study
def _study(out: Path, grid: dict, entries: list[str], figures=()) -> None:
    out.mkdir(parents=True, exist_ok=True)
    study = {"knobs": {k: {"levels": list(v)} for k, v in grid.items()},
             "families": {e: "floor" for e in entries}}
    (out / "robustness.json").write_text(json.dumps(study))
    (out / "robustness.md").write_text("# an earlier study\n")
    for name in figures:
        (out / f"robustness_{name}.png").write_bytes(b"png")


def test_a_study_with_another_grid_is_not_replaced_without_overwrite(capsys, tmp_path):
    _study(tmp_path, {"mass_mismatch": (1.0, 1.2), "delay": (0.0, 1.0)}, ["zero"],
           ["mass_mismatch", "delay"])
    args = ["--out", str(tmp_path), "--entries", "zero", "--knobs", "mass_mismatch", "--grid",
            "mass_mismatch=1:1.2"]
    err = _parse_error(capsys, *args)
    assert f"--out {tmp_path} was made with another grid or other entries" in err
    assert "--overwrite" in err
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero,task-space-pd",
                       "--knobs", "mass_mismatch,delay", "--grid", "mass_mismatch=1:1.2;delay=0:1")
    assert "another grid or other entries" in err
    assert cli.parse([*args, "--overwrite"])["grid"] == {"mass_mismatch": (1.0, 1.2)}
    # The same study again resumes (no --overwrite needed).
    cli.parse(["--out", str(tmp_path), "--entries", "zero", "--knobs", "mass_mismatch,delay",
               "--grid",
               "mass_mismatch=1:1.2;delay=0:1"])


def test_study_files_without_a_readable_study_are_not_replaced(capsys, tmp_path):
    (tmp_path / "robustness_noise_scale.png").write_bytes(b"png")
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero")
    assert "holds study files but no readable robustness.json (robustness_noise_scale.png)" in err


def test_the_committed_study_is_not_replaced_by_a_subset():
    """The documented --out results/robustness with a subset: refused, nothing written."""
    committed = ROOT / "results" / "robustness"
    if not (committed / "robustness.json").is_file():
        pytest.skip("no committed study in this checkout")
    before = {p.name: p.stat().st_mtime_ns for p in committed.iterdir()}
    with pytest.raises(SystemExit) as exc:
        cli.parse(["--out", str(committed), "--knobs", "mass_mismatch", "--entries", "zero"])
    assert exc.value.code == 2
    assert {p.name: p.stat().st_mtime_ns for p in committed.iterdir()} == before


def test_remove_stale_figures_keeps_only_what_the_study_wrote(tmp_path):
    for name in ("mass_mismatch", "delay", "noise_scale", "mass"):  # mass: 0.3's name
        (tmp_path / f"robustness_{name}.png").write_bytes(b"png")
    (tmp_path / "robustness_mine.png").write_bytes(b"not a knob's")
    removed = cli.remove_stale_figures(tmp_path, [tmp_path / "robustness_mass_mismatch.png"])
    assert sorted(p.name for p in removed) == ["robustness_delay.png", "robustness_mass.png",
                                               "robustness_noise_scale.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robustness_mass_mismatch.png",
                                                          "robustness_mine.png"]


@pytest.mark.slow
def test_a_replaced_study_leaves_no_stale_figure(tmp_path):
    out = tmp_path / "study"
    _study(out, {"delay": (0.0, 1.0), "noise_scale": (1.0, 2.0)}, ["zero"],
           ["delay", "noise_scale"])
    argv = ["--out", str(out), "--entries", "zero", "--knobs", "mass_mismatch", "--grid",
            "mass_mismatch=1:1.2",
            "--episodes", "1", "--no-progress", "--overwrite"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, "-m", "experiments.robustness", *argv], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    study = json.loads((out / "robustness.json").read_text())
    assert list(study["knobs"]) == ["mass_mismatch"]
    assert not (out / "robustness_delay.png").exists()
    assert not (out / "robustness_noise_scale.png").exists()
    assert "removed" in run.stderr and "robustness_delay.png" in run.stderr


# ----------------------------------------------------------------------------- 4: Ray addresses
@pytest.fixture
def silent_listener():
    """A TCP listener on 127.0.0.1 that accepts (the kernel's backlog) and never answers."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    yield f"127.0.0.1:{sock.getsockname()[1]}"
    sock.close()


@pytest.fixture
def http_listener():
    """A TCP listener on 127.0.0.1 that answers every connection as an HTTP/1 server."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()

    def serve():
        while True:
            try:
                conn, _ = sock.accept()
            except OSError:
                return
            with conn:
                conn.recv(64)
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")

    threading.Thread(target=serve, daemon=True).start()
    yield f"127.0.0.1:{sock.getsockname()[1]}"
    sock.close()


@pytest.fixture
def short_timeout(monkeypatch):
    monkeypatch.setattr(ray_local, "CONNECT_TIMEOUT_S", 0.3)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)


def test_a_listener_that_is_not_ray_is_told_apart_in_the_timeout(silent_listener, http_listener):
    for address in (silent_listener, http_listener, f"ray://{http_listener}"):
        tic = time.monotonic()
        with pytest.raises(ConnectionError, match="listens at .* but is not a Ray cluster"):
            campaign.check_address(address, timeout=0.5)
        assert time.monotonic() - tic < 2.0


@pytest.mark.parametrize("address", ["127.0.0.1:99999", "127.0.0.1:0", ":6379", "127.0.0.1"])
def test_an_address_that_cannot_be_one_is_a_clear_error(address):
    with pytest.raises(ConnectionError, match="expected host:port"):
        campaign.check_address(address)


def test_the_commands_refuse_a_listener_that_is_not_ray(silent_listener, short_timeout, capsys,
                                                        tmp_path):
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero", "--backend", "ray",
                       "--address", silent_listener)
    assert f"--address {silent_listener}: something listens at" in err
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero", "--backend", "ray",
                       "--address", "127.0.0.1:70000")
    assert "--address 127.0.0.1:70000: Ray address" in err and "port 1-65535" in err


def test_ray_address_from_the_environment_is_checked_like_address(silent_listener,
                                                                  short_timeout, monkeypatch,
                                                                  capsys, tmp_path):
    monkeypatch.setenv("RAY_ADDRESS", silent_listener)
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero", "--backend", "ray")
    assert f"RAY_ADDRESS={silent_listener}: something listens at" in err
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero", "--backend", "ray")
    assert "RAY_ADDRESS=127.0.0.1:1: no Ray cluster answers" in err


@pytest.mark.slow
def test_auto_without_a_cluster_is_a_parser_error(monkeypatch, capsys, tmp_path):
    pytest.importorskip("ray")
    from ray._private import services

    # As on a machine where no Ray runs (others may run one on this one).
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(services, "find_gcs_addresses", lambda: frozenset())
    monkeypatch.setattr(services, "find_bootstrap_address", lambda temp_dir: None)
    err = _parse_error(capsys, "--out", str(tmp_path), "--entries", "zero", "--backend", "ray",
                       "--address", "auto")
    assert "--address auto: no running Ray cluster found" in err and "ray start --head" in err


@pytest.mark.slow
def test_a_ray_gcs_passes_the_handshake():
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        gcs = ray.get_runtime_context().gcs_address
        campaign.check_address(gcs)
    finally:
        ray.shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("command", [
    ["experiments.leaderboard", "--entries", "zero", "--episodes", "1"],
    ["experiments.robustness", "--entries", "zero", "--knobs", "mass_mismatch"],
    ["experiments.sweep", "--algo", "ppo", "--seeds", "0-0", "--timesteps", "64"],
])
def test_every_command_ends_on_a_listener_that_is_not_ray(command, silent_listener, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    tic = time.monotonic()
    run = subprocess.run([sys.executable, "-m", *command, "--out", str(tmp_path / "out"),
                          "--backend", "ray", "--address", silent_listener], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    assert f"--address {silent_listener}: something listens" in run.stderr
    assert "Traceback" not in run.stderr
    assert time.monotonic() - tic < 60


# ----------------------------------------------------------------------------- 11: error scale
def test_a_subnormal_error_scale_is_refused_by_the_parser_and_by_train(capsys, tmp_path):
    from experiments import train

    with pytest.raises(SystemExit) as exc:
        train.main(["--algo", "ppo", "--error-scale", "1e-320", "1", "1", "--out",
                    str(tmp_path)])
    assert exc.value.code == 2
    assert "--error-scale 1e-320 is below 1e-09" in capsys.readouterr().err
    with pytest.raises(ValueError, match="error_scale must be finite numbers >= 1e-09"):
        train.check_arguments("ppo", "PKMTrackRandomError-v1", 0, 64, tmp_path, 10, 1, False,
                              {"error_scale": [1e-320, 1.0, 1.0]})
    train.check_arguments("ppo", "PKMTrackRandomError-v1", 0, 64, tmp_path, 10, 1, False,
                          {"error_scale": [1e-9, 1.0, 1.0]})
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- 12: sweep grids
@pytest.mark.parametrize(("values", "match"), [
    ("learning_rate: [lin_abc]", "learning_rate must be a number or 'lin_<positive number>'"),
    ("learning_rate: [-1.0e-3]", "learning_rate must be a finite number > 0"),
    ("learning_rate: [.nan]", "learning_rate must be a finite number > 0"),
    ("learning_rate: [1e-3]", "learning_rate is the string '1e-3', not a number (YAML"),
    ("batch_size: [0]", "batch_size must be an integer >= 1, got 0"),
    ("batch_size: ['64']", "batch_size is the string '64'"),
    ("gamma: [1.5]", "gamma must be a finite number in [0, 1]"),
    ("policy_kwargs: ['dict(net_arch=[64']", "policy_kwargs / normalize do not evaluate"),
])
def test_every_grid_point_is_checked_before_the_first_job(values, match, tmp_path, capsys,
                                                          monkeypatch):
    from experiments import sweep

    grid = tmp_path / "grid.yml"
    grid.write_text(f"batch_size: [64, 128]\n{values}\n" if "batch_size" not in values
                    else values + "\n")
    with pytest.raises(ValueError, match=r"--grid .*: point .*: ") as exc:
        sweep.load_grid(grid, "ppo")
    assert match in str(exc.value)

    def never(*args, **kwargs):
        raise AssertionError("a job ran")

    monkeypatch.setattr(campaign, "run_campaign", never)
    with pytest.raises(SystemExit) as exit_:
        sweep.main(["--algo", "ppo", "--grid-file", str(grid), "--out", str(tmp_path / "out"),
                    "--no-progress"])
    assert exit_.value.code == 2 and match in capsys.readouterr().err


def test_the_committed_hyperparameters_pass_the_check():
    import yaml

    from experiments.train import check_hyperparameters

    files = sorted((ROOT / "experiments" / "hyperparams").glob("*.yml"))
    assert files
    for path in files:
        for entry in yaml.safe_load(path.read_text()).values():
            check_hyperparameters(dict(entry))  # raises naming the key if one is refused


# ----------------------------------------------------------------------------- 20: Ctrl-C
class _Job:
    def __init__(self, key):
        self.key = key


def _interrupt_at_three(job):
    if job.key == "j3":
        raise KeyboardInterrupt
    return {"key": job.key}


def test_ctrl_c_keeps_the_records_and_says_that_a_rerun_resumes(tmp_path):
    jobs = [_Job(f"j{i}") for i in range(6)]
    lines = []
    try:
        with pytest.raises(campaign.CampaignInterrupted) as exc:
            campaign.run_campaign(jobs, _interrupt_at_three, campaign.JsonStore(tmp_path),
                                  log=lines.append, chunk_size=1)
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C escaped the campaign driver as a raw KeyboardInterrupt")
    assert exc.value.code == 130 and (exc.value.kept, exc.value.total) == (3, 6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["j0.json", "j1.json", "j2.json"]
    assert lines == [f"interrupted: 3 of 6 records kept in {tmp_path}; rerun the same command "
                     "to resume from them"]


_CTRL_C = """
import sys
from experiments import campaign
from tests.campaign_jobs import Sleepy, sleepy

if __name__ == "__main__":
    jobs = [Sleepy(f"j{i}", 0.3) for i in range(40)]
    print("started", flush=True)
    campaign.run_campaign(jobs, sleepy, campaign.JsonStore(sys.argv[1]), workers=2,
                          chunk_size=1)
"""


@pytest.mark.slow
@pytest.mark.parametrize("when", ["while the workers start", "after three records"])
def test_ctrl_c_of_a_local_pool_exits_130_without_a_traceback(when, tmp_path):
    script = tmp_path / "ctrl_c.py"
    script.write_text(_CTRL_C)
    out = tmp_path / "runs"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(script), str(out)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # its own group: Ctrl-C reaches it all
    assert proc.stdout.readline().strip() == "started"
    if when == "after three records":
        deadline = time.monotonic() + 120
        while len(list(out.glob("*.json"))) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
    else:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    kept = len(list(out.glob("*.json")))
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert f"interrupted: {kept} of 40 records kept in {out}; rerun the same command" in err


# ----------------------------------------------------------------------------- the house
def test_the_benchmark_lists_are_comma_lists(capsys):
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_env", ROOT / "benchmarks/bench_env.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    for argv, message in ((["--sizes", "1", "16"], "--sizes takes one comma-separated list, "
                                                   "e.g. --sizes 1,16"),
                          (["--threads", "0,2"], "--threads: '0' is not a positive integer"),
                          (["--steps", "0"], "--steps must be >= 1, got 0")):
        with pytest.raises(SystemExit) as exc:
            bench.main(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err
