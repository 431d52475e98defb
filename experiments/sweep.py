"""Training sweeps over seeds and hyperparameters: ``python -m experiments.sweep``.

    python -m experiments.sweep --algo sac --seeds 0-9 --out sweeps/sac
    python -m experiments.sweep --algo td3 --seeds 0-4 --grid grid.yml --timesteps 60000 \\
        --backend ray --address auto --out sweeps/td3

Each run is :func:`experiments.train.train` in a worker, inside a scratch directory of the
worker's node.  The finished run directory (RL Zoo's: ``<env>.zip``, ``<env>/vecnormalize.pkl``,
``<env>/config.yml``, ``<env>/args.yml``, ``learning_curve.csv``/``.png``, ``metadata.json``;
about 1 MB) travels back to the driver as bytes, is validated there (files present, a
readable model archive, metadata naming this algorithm, seed, timesteps and hyperparameters,
a finite final evaluation) and written atomically:

* without ``--grid``: ``<out>/<algo>/<env>_<seed + 1>/`` — RL Zoo's layout, which
  ``python -m experiments.leaderboard --agents <out>`` ranks and ``rl_zoo3.enjoy --folder
  <out>`` replays;
* with ``--grid``: ``<out>/<point>/<algo>/<env>_<seed + 1>/`` for every grid point,
  ``<point>`` naming its values (``batch_size=64,learning_rate=0.0003``).

Each run is stored as soon as it is done (one run per task unless ``--chunk-size`` says
otherwise): a sweep killed after hours loses at most the runs in progress.

``<out>/sweep.json`` lists every run's hyperparameter overrides and final evaluation.  A rerun
of the same command skips complete runs; an existing run made with other settings is an
error unless ``--overwrite`` is given, which moves it aside to ``<run>.invalid`` (an
incomplete run is moved aside and re-run without it; nothing is deleted).

The grid file (YAML) maps hyperparameter names of ``experiments/hyperparams/<algo>.yml`` (RL
Zoo names and formats) to lists of values; the sweep runs their Cartesian product::

    learning_rate: [1.0e-3, 3.0e-4]
    batch_size: [64, 256]
"""

from __future__ import annotations

import argparse
import inspect
import io
import itertools
import json
import math
import os
import re
import shutil
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from experiments import campaign

__all__ = ["TrainJob", "RunDirStore", "build_jobs", "run_training", "check_run", "load_grid",
           "parse_seeds", "summary", "main"]

#: Files every run directory must contain besides the model ``<env>.zip`` (and
#: ``<env>/vecnormalize.pkl`` when normalising).
REQUIRED_FILES = ("metadata.json", "learning_curve.csv")
#: Keys of the hyperparameter files that experiments.train consumes itself rather than
#: passing to the stable-baselines3 constructor.
TRAIN_KEYS = {"n_timesteps", "n_envs", "normalize", "residual_scale",
              "noise_type", "noise_std", "policy_kwargs", "policy"}


@dataclass(frozen=True)
class TrainJob:
    """One training run: algorithm, environment, seed, budget and hyperparameter overrides."""

    algo: str
    env_id: str
    seed: int
    timesteps: int | None
    eval_freq: int
    eval_episodes: int
    point: str = ""  # grid point name, "" without a grid
    overrides: tuple[tuple[str, Any], ...] = ()
    env_kwargs: tuple[tuple[str, Any], ...] = ()  # the learner's observation options
    framework: str = "torch"

    @property
    def key(self) -> str:
        run = f"{self.env_id}_{self.seed + 1}"  # experiments.train.run_name
        return f"{self.point + '/' if self.point else ''}{self.algo}/{run}"

    @property
    def model_file(self) -> str:
        return f"{self.env_id}.zip"


def run_training(job: TrainJob) -> dict:
    """Train in a scratch directory of this worker and return the run directory as bytes."""
    from experiments.train import train

    with tempfile.TemporaryDirectory(prefix="pkm-sweep-") as scratch:
        run_dir = train(job.algo, job.env_id, job.seed, job.timesteps, Path(scratch),
                        job.eval_freq, job.eval_episodes, progress=False,
                        hyperparams=dict(job.overrides),
                        env_kwargs=dict(job.env_kwargs) or None, framework=job.framework)
        files = {p.relative_to(run_dir).as_posix(): p.read_bytes()
                 for p in sorted(run_dir.rglob("*")) if p.is_file()}
    return {"key": job.key, "files": files}


def _json_value(value):
    return json.loads(json.dumps(value))


def check_run(job: TrainJob, record) -> None:
    """Validate a returned (or stored) run at the driver; ``ValueError`` says what is wrong."""
    if not isinstance(record, dict) or record.get("key") != job.key:
        raise ValueError(f"run {job.key}: the record is not this job's")
    files = record.get("files")
    if not isinstance(files, dict) or not all(
            isinstance(k, str) and isinstance(v, bytes) for k, v in files.items()):
        raise ValueError(f"run {job.key}: files must map names to bytes")
    for name in files:
        path = PurePosixPath(name)
        if path.is_absolute() or ".." in path.parts:
            raise ValueError(f"run {job.key}: file name {name!r} leaves the run directory")
    missing = [name for name in (job.model_file, *REQUIRED_FILES) if name not in files]
    if missing:
        raise ValueError(f"run {job.key}: missing {', '.join(missing)}")
    if not zipfile.is_zipfile(io.BytesIO(files[job.model_file])):
        raise ValueError(f"run {job.key}: {job.model_file} is not a zip archive")
    try:
        meta = json.loads(files["metadata.json"])
    except ValueError as exc:
        raise ValueError(f"run {job.key}: metadata.json is not JSON: {exc}") from exc
    _check_metadata(job, meta)


def _check_metadata(job: TrainJob, meta: dict) -> None:
    """``ValueError`` unless a run's ``metadata.json`` says it is this job's, complete."""
    expected = {"algo": job.algo, "env_id": job.env_id, "seed": job.seed,
                "env_kwargs": dict(job.env_kwargs),
                "framework": job.framework}
    recorded = {"env_kwargs": {}, "framework": "torch", **meta}  # runs before these fields
    for name, value in expected.items():
        if recorded.get(name) != value:
            raise ValueError(f"run {job.key}: metadata {name} is {recorded.get(name)!r}, "
                             f"expected {value!r}")
    steps = meta.get("timesteps")
    if not isinstance(steps, int) or (job.timesteps is not None and steps < job.timesteps):
        raise ValueError(f"run {job.key}: metadata timesteps {steps!r}, expected at least "
                         f"{job.timesteps}")
    hp = meta.get("hyperparameters") or {}
    for name, value in job.overrides:
        if name in hp and hp[name] != _json_value(value):
            raise ValueError(f"run {job.key}: hyperparameter {name} is {hp[name]!r}, "
                             f"expected {value!r}")
    final = meta.get("final_eval") or {}
    value = final.get("mean_return")
    if not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"run {job.key}: final_eval mean_return {value!r} is not finite")


class RunDirStore(campaign.PathStore):
    """Run directories under ``root``: ``<root>/<key>/``, written atomically (staged, then
    renamed into place)."""

    def path(self, job) -> Path:
        return self.root / campaign.key_path(job.key)

    def load(self, job):
        path = self.path(job)
        if not path.exists():
            return None
        if not path.is_dir():
            raise ValueError(f"{path} is not a directory")
        return {"key": job.key, "files": {p.relative_to(path).as_posix(): p.read_bytes()
                                          for p in sorted(path.rglob("*")) if p.is_file()}}

    def discard_partial(self, job) -> None:
        """Delete staging directories a killed driver left for this run (never a run)."""
        target = self.path(job)
        if target.parent.is_dir():
            for staging in target.parent.glob(f".{target.name}-*"):
                shutil.rmtree(staging, ignore_errors=True)

    def save(self, job, record) -> None:
        target = self.path(job)
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}-"))
        try:
            staging.chmod(0o755)
            for name, data in record["files"].items():
                (staging / name).parent.mkdir(parents=True, exist_ok=True)
                (staging / name).write_bytes(data)
            os.replace(staging, target)  # an invalid run was set aside before
        finally:
            if staging.exists():
                shutil.rmtree(staging)


# ----------------------------------------------------------------------------- arguments
def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,3,5"``, ``"0-2,7"`` or one seed ``"3"`` -> the seeds in order
    (``ValueError`` if bad).  The command line takes lists only
    (:func:`experiments.cli.parse_seeds`: one seed is ``3-3``)."""
    from experiments.cli import parse_seeds as parse_list

    if re.fullmatch(r"\s*\d+\s*", text):
        return [int(text)]
    return parse_list(text)


def _point_name(overrides: tuple[tuple[str, Any], ...]) -> str:
    text = ",".join(f"{k}={v}" for k, v in overrides)
    return re.sub(r"[^A-Za-z0-9._=,+-]", "_", text)


def load_grid(path: Path, algo: str, env_id: str = "PKMTrackRandomError-v1"
              ) -> list[tuple[str, tuple[tuple[str, Any], ...]]]:
    """The grid points of a YAML grid file: ``[(name, ((key, value), ...)), ...]``.  Every
    point, over the hyperparameter file's entry of ``env_id``, is checked here
    (:func:`experiments.hyperparameters.check_hyperparameters`), not by its job minutes later."""
    import yaml

    from experiments.hyperparameters import check_hyperparameters, load_hyperparams

    try:
        table = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"--grid {path}: cannot read it: {exc}") from exc
    if not isinstance(table, dict) or not table:
        raise ValueError(f"--grid {path}: expected a mapping of hyperparameter names to lists")
    allowed = _hyperparameter_names(algo)
    for name, values in table.items():
        if not isinstance(name, str) or name not in allowed:
            raise ValueError(f"--grid {path}: {name!r} is not a hyperparameter of {algo} "
                             f"(known: {', '.join(sorted(allowed))})")
        if not isinstance(values, list) or not values:
            raise ValueError(f"--grid {path}: {name} must be a non-empty list of values")
    names = sorted(table)
    points = [tuple(zip(names, combo, strict=True))
              for combo in itertools.product(*(table[n] for n in names))]
    named = [(_point_name(p), p) for p in points]
    if len({n for n, _ in named}) != len(named):
        raise ValueError(f"--grid {path}: two grid points have the same name (repeated value?)")
    base = load_hyperparams(algo, env_id)
    for name, point in named:
        try:
            check_hyperparameters({**base, **dict(point)})
        except ValueError as exc:
            raise ValueError(f"--grid {path}: point {name}: {exc}") from None
    return named


def _hyperparameter_names(algo: str) -> set[str]:
    from controllers.agents import algorithm_class

    cls = algorithm_class(algo)
    return (set(inspect.signature(cls.__init__).parameters) - {"self", "env"}) | TRAIN_KEYS


def build_jobs(algo: str, env_id: str, seeds: list[int], timesteps: int | None,
               eval_freq: int, eval_episodes: int, grid=None, env_kwargs: dict | None = None,
               framework: str = "torch") -> list[TrainJob]:
    points = grid or [("", ())]
    kwargs = tuple(sorted((env_kwargs or {}).items()))
    return [TrainJob(algo, env_id, seed, timesteps, eval_freq, eval_episodes, name, overrides,
                     kwargs, framework)
            for name, overrides in points for seed in seeds]


def run_metadata(job: TrainJob, record: dict) -> dict:
    """What the driver keeps of a written run: its metadata (not the model's bytes)."""
    return json.loads(record["files"]["metadata.json"])


def summary(jobs: list[TrainJob], metadata: dict[str, dict]) -> dict:
    runs = []
    for job in jobs:
        meta = metadata[job.key]
        runs.append({"key": job.key, "point": job.point, "seed": job.seed,
                     "overrides": {k: _json_value(v) for k, v in job.overrides},
                     "timesteps": meta["timesteps"], "wall_time_s": meta["wall_time_s"],
                     "final_eval": meta["final_eval"]})
    return {"runs": runs}


def _scaled(final: dict) -> str:
    """The board's metric of a final evaluation, with the per-axis values in their units."""
    if "rmse_true_scaled" not in final:  # a run trained before the scaled metric
        return f"n/a (legacy run: mean of mm, mm, mrad {final['mean_rmse_true_mm']:.3f})"
    return (f"{final['rmse_true_scaled']:.4f} (x {final['rmse_true_x_mm']:.3f} mm, "
            f"y {final['rmse_true_y_mm']:.3f} mm, phi {final['rmse_true_phi_mrad']:.3f} mrad)")


def main(argv=None) -> int:
    from experiments import cli
    from experiments.io import write_json_atomic
    from experiments.train import ALGOS, add_observation_arguments, observation_kwargs

    parser = argparse.ArgumentParser(prog="python -m experiments.sweep",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=ALGOS, required=True)
    parser.add_argument("--env", default="PKMTrackRandomError-v1")
    cli.add_seeds(parser, "0-2", count_flag=None, help="training seeds, e.g. 0-9 or 0,3,5 "
                                                        "(default 0-2)")
    parser.add_argument("--timesteps", type=cli.int_at_least("--timesteps"), default=None,
                        help="default: n_timesteps of the hyperparameter file")
    parser.add_argument("--grid-file", type=Path, default=None,
                        help="YAML file: hyperparameter name -> list of values (Cartesian "
                             "product)")
    cli.add_removed(parser, "--grid", "use --grid-file (a YAML file; --grid is a level "
                                      "string in every other command)")
    parser.add_argument("--eval-freq", type=cli.int_at_least("--eval-freq"), default=10_000)
    parser.add_argument("--eval-episodes", type=cli.int_at_least("--eval-episodes"), default=2)
    cli.add_out(parser, "sweeps", help="root of <algo>/<env>_<seed + 1>/ and sweep.json")
    parser.add_argument("--overwrite", action="store_true",
                        help="re-run existing runs made with other settings (moved aside to "
                             "<run>.invalid)")
    cli.add_progress(parser)
    add_observation_arguments(parser)
    cli.add_execution(parser, workers=1)
    args = parser.parse_args(argv)
    env_kwargs = observation_kwargs(parser, args)
    execution = cli.execution_options(parser, args)
    # A run is minutes to hours of work, and a chunk's results are stored when all of its
    # runs are done: one run per task, not the episode campaigns' automatic chunks.
    if execution["chunk_size"] is None:
        execution["chunk_size"] = 1
    cli.check_out_folder(parser, args.out, ["sweep.json"])
    seeds = args.seeds
    try:
        grid = None if args.grid_file is None else load_grid(args.grid_file, args.algo,
                                                             args.env)
    except ValueError as exc:
        parser.error(str(exc))
    import gymnasium as gym

    import pkm_env  # noqa: F401  (registers the environments)

    if args.env not in gym.registry:
        parser.error(f"--env {args.env!r} is not a registered environment")

    jobs = build_jobs(args.algo, args.env, seeds, args.timesteps, args.eval_freq,
                      args.eval_episodes, grid, env_kwargs, args.framework)
    store = RunDirStore(args.out)
    conflicts = []
    for job in jobs:
        path = store.path(job)
        if (path / "metadata.json").is_file():
            try:
                check_run(job, store.load(job))
            except ValueError as exc:
                conflicts.append(f"  {path}: {exc}")
    if conflicts and not args.overwrite:
        parser.error("existing runs were made with other settings (use another --out or "
                     "--overwrite):\n" + "\n".join(conflicts))
    cli.announce_compilation()
    result = campaign.run_campaign(jobs, run_training, store, check_run,
                                   progress=args.progress, progress_label="runs",
                                   keep=run_metadata, **execution)
    done = [job for job in jobs if job.key in result.records]
    write_json_atomic(args.out / "sweep.json", summary(done, result.records))
    for row in summary(done, result.records)["runs"]:
        final = row["final_eval"]
        print(f"{row['key']}: {row['timesteps']} steps, final return "
              f"{final['mean_return']:.1f}, scaled true RMSE {_scaled(final)}")
    cli.report_outputs([*(store.path(job) for job in done), args.out / "sweep.json"])
    if result.failures:
        print(campaign.CampaignFailed(result.failures), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    # The importable module's main: workers then unpickle ``experiments.sweep`` references.
    from experiments.sweep import main as _main

    raise SystemExit(_main())
