"""The PKMTrack leaderboard: ``python -m experiments.leaderboard``.

Ranks every policy — the MPC variants of Table 1, MPC with ``optimal`` selection, MPC with a
Kalman filter, computed-torque control, the zero and random floors, every committed agent
under ``results/agents`` (aggregated over its training seeds) — on three tracks with fixed
evaluation seeds that no training run uses:

* ``paper``    — the paper reference, 20 noise seeds;
* ``heldout``  — 20 random references (``PKMTrackRandom-v0`` seeds);
* ``mismatch`` — the paper reference with every mass of the simulated machine +20 % while
  the model-based policies keep the nominal model.

Every episode is one record, written atomically under ``<out>/leaderboard_runs/`` after
:func:`validate_record` accepted it; a run that is interrupted resumes from the valid records
on disk (an invalid one is reported, moved aside and re-run; an agent's records are
forgotten and re-run when its run folder's files changed, :func:`forget_retrained_agents`).
The summary goes to ``<out>/leaderboard.json``, ``<out>/leaderboard.md`` (one table per
track, sorted by the mean true RMSE) and ``<out>/leaderboard.png``, renamed into place
together once all three are complete.  ``<out>`` is ``results/user/leaderboard`` unless
given: a default run never replaces the committed board; ``--out results`` regenerates it.
``--check`` recomputes a subset of the episodes, every summary and the Markdown of the
committed board (``results`` unless ``--out``), and exits 1 with a readable diff when
anything disagrees.

``--policy package.module:factory`` evaluates only the user's policy (``factory(env,
**kwargs)`` with ``--policy-kwargs``), beside the reference row copied from the committed
board, into ``results/user/<name>/`` (never onto the committed board); its records are
cached under a digest of the factory's source file and the kwargs (``--fresh`` re-runs).

    python -m experiments.leaderboard --workers 2                # -> results/user/leaderboard
    python -m experiments.leaderboard --workers 2 --out results  # the committed board
    python -m experiments.leaderboard --backend ray --address auto   # on a Ray cluster
    python -m experiments.leaderboard --policy mypkg.mymodule:make_policy --tracks paper
    python -m experiments.leaderboard --check
"""

from __future__ import annotations

import argparse
import functools
import glob
import hashlib
import importlib
import inspect
import json
import math
import os
import re
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import pkm_env  # noqa: F401  (registers the environments)
from experiments import campaign
from experiments.evaluation import episode_metrics, run_episode
from experiments.io import atomic_outputs, save_figure_atomic, write_json_atomic, write_text_atomic
from experiments.provenance import metadata
from experiments.stats import iqm, stratified_bootstrap

#: Tracks: environment id, keyword arguments, first evaluation seed.  Training uses seeds
#: 0-2 (plus their sub-environment offsets) and evaluates at 900 000+: disjoint from these.
TRACKS = {
    "paper": ("PKMTrack-v0", {}, 20_000),
    "heldout": ("PKMTrackRandom-v0", {}, 10_000),
    "mismatch": ("PKMTrack-v0", {"mass_mismatch": 1.2}, 30_000),
}
EPISODES = 20
#: Per-axis scale of the headline metric: the env's default ``error_scale`` (x, y [m], φ [rad]),
#: the same scale its reward uses.  The mean over axes of RMSE_i / ERROR_SCALE_i is
#: dimensionless: no metric here averages metres with radians.
ERROR_SCALE = pkm_env.DEFAULT_ERROR_SCALE
#: Metrics that do not depend on timing; ``--check`` compares these.
DETERMINISTIC = ("rmse_true", "rmse_measured", "return", "max_abs_u", "tv_u", "saturation",
                 "length", "failed", "containment")
#: Per-episode fields kept in the JSON's ``episodes`` section: enough to recompute every
#: summary number from the JSON alone (``--check`` does).
EPISODE_FIELDS = ("job", "variant", "seed", *DETERMINISTIC, "median_compute")


def _mpc(**kwargs) -> Callable:
    def factory(env, seed):
        from controllers.policies import MPCPolicy

        return MPCPolicy.from_env(env, seed=seed, **kwargs)

    return factory


def _baseline(name: str, **kwargs) -> Callable:
    def factory(env, seed):
        from controllers import baselines

        cls = getattr(baselines, name)
        return cls.from_env(env, **({"seed": seed} if name == "RandomPolicy" else kwargs))

    return factory


#: Built-in entries: name -> (description, factory(env, episode_seed)).
BUILTIN = {
    "mpc-positional-point": ("Exp. 1: positional MPC, point estimate",
                             _mpc(algorithm="positional")),
    "mpc-positional-set": ("Exp. 2: positional MPC, set estimate (vertices)",
                           _mpc(algorithm="positional", estimate="set", selection="vertices")),
    "mpc-incremental-point": ("Exp. 3: incremental MPC, point estimate — the reference policy "
                              "(MPCPolicy's defaults)", _mpc(algorithm="incremental")),
    "mpc-incremental-set": ("Exp. 4: incremental MPC, set estimate (vertices)",
                            _mpc(algorithm="incremental", estimate="set", selection="vertices")),
    "mpc-positional-optimal": ("positional MPC, set estimate, optimal (BVLS) selection",
                               _mpc(algorithm="positional", estimate="set",
                                    selection="optimal")),
    "mpc-incremental-optimal": ("incremental MPC, set estimate, optimal (BVLS) selection",
                                _mpc(algorithm="incremental", estimate="set",
                                     selection="optimal")),
    "mpc-incremental-printed-point": (
        "Exp. 3 as printed: incremental MPC, point estimate, y_t and the estimate difference in "
        "eq. (25)", _mpc(algorithm="incremental", incremental_form="printed")),
    "mpc-positional-sound": ("positional MPC, sound set filter (rho + model-error bound)",
                             _mpc(algorithm="positional", filter="sound")),
    "mpc-incremental-sound": ("incremental MPC, sound set filter (rho + model-error bound)",
                              _mpc(algorithm="incremental", filter="sound")),
    "mpc-kalman": ("positional MPC with a Kalman filter, Q = diag(rho²/3)",
                   _mpc(algorithm="positional", filter="kalman")),
    "mpc-kalman-tuned": ("positional MPC with a Kalman filter, Q tuned (docs/tuning.md)",
                         _mpc(algorithm="positional", filter="kalman-tuned")),
    "mpc-incremental-kalman": ("incremental MPC with a Kalman filter, Q = diag(rho²/3)",
                               _mpc(algorithm="incremental", filter="kalman")),
    "mpc-incremental-kalman-tuned": (
        "incremental MPC with a Kalman filter, Q tuned (docs/tuning.md)",
        _mpc(algorithm="incremental", filter="kalman-tuned")),
    "computed-torque": ("computed-torque control + Kalman filter, Q = diag(rho²/3)",
                        _baseline("ComputedTorquePolicy")),
    "computed-torque-tuned": ("computed-torque control + Kalman filter, Q tuned",
                              _baseline("ComputedTorquePolicy", process_scale="tuned")),
    "task-space-pd": ("task-space PD on filtered measurements, minimum-norm torques",
                      _baseline("TaskSpacePDPolicy")),
    "zero": ("zero torque (floor)", _baseline("ZeroPolicy")),
    "random": ("uniform random actions (floor)", _baseline("RandomPolicy")),
}
AGENT_NAMES = {"ppo": "PPO", "sac": "SAC", "td3": "TD3", "residual": "residual SAC on MPC"}


@dataclass(frozen=True)
class Job:
    """One episode: entry, variant, track, evaluation seed.

    ``variant`` is an agent's run folder (``seed<k>``), ``""`` for a built-in entry, and for
    a user's ``--policy`` the digest of its source and keyword arguments (:func:`user_digest`),
    so that editing the policy invalidates its cached records.  ``options`` holds a user
    policy's keyword arguments as canonical JSON.
    """

    entry: str
    variant: str
    track: str
    seed: int
    options: str = ""

    @property
    def key(self) -> str:
        return f"{self.entry}/{self.track}/{self.variant or 'run'}-{self.seed}"


def discover_agents(agent_dir: Path) -> dict[str, list[Path]]:
    """Committed agents by algorithm: run directories ``<agent_dir>/<algo>/<env>_<n>/`` (RL
    Zoo's layout, ``experiments.train``) or ``<agent_dir>/<algo>/seed<k>/`` (earlier runs).

    Raises ``ValueError`` if ``<agent_dir>/<algo>`` is itself a run (copied one level too
    high), which would otherwise be silently left out."""
    found: dict[str, list[Path]] = {}
    for algo in AGENT_NAMES:
        if (agent_dir / algo / "metadata.json").is_file() or any((agent_dir / algo).glob("*.zip")):
            raise ValueError(f"{agent_dir / algo} holds a run's files itself: a run goes in a "
                             f"folder of its own, {agent_dir / algo}/<env>_<seed + 1>/")
        runs = sorted(p for p in (agent_dir / algo).glob("[!.]*") if p.is_dir() and (
            re.fullmatch(r"seed\d+", p.name) or re.fullmatch(r".+_\d+", p.name)))
        if runs:
            found[algo] = runs
    return found


def _user_source_files(spec: str) -> list[Path]:
    """The files a user policy's cache depends on: the factory's source file, or the model
    file / the files of a run directory."""
    path = Path(spec)
    if path.is_dir():
        return sorted(p for p in path.iterdir() if p.is_file())
    if path.exists():
        return [path]
    module_name, _, attr = spec.partition(":")
    factory = getattr(importlib.import_module(module_name), attr)
    try:
        source = inspect.getsourcefile(inspect.unwrap(factory))
    except TypeError:  # not a function or class (e.g. a functools.partial)
        source = None
    source = source or getattr(sys.modules[module_name], "__file__", None)
    if source is None:
        raise ValueError(f"--policy {spec!r}: cannot find the source file of {attr}")
    return [Path(source)]


def user_digest(spec: str, options: str = "") -> str:
    """12 hex digits of SHA-256 over the user policy's source file(s), the spec and its
    keyword arguments: the cache key of its records."""
    h = hashlib.sha256()
    h.update(spec.encode())
    h.update(b"\0" + options.encode())
    for path in _user_source_files(spec):
        h.update(b"\0" + path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:12]


def _load_user_policy(spec: str, env, kwargs: dict | None = None):
    """``package.module:factory`` (called as ``factory(env, **kwargs)``) or a path to an SB3
    model or run."""
    path = Path(spec)
    if path.exists():
        from controllers.agents import AgentPolicy, load_agent

        if path.is_dir():
            return load_agent(path, env)
        import stable_baselines3 as sb3

        for cls in (sb3.PPO, sb3.SAC, sb3.TD3, sb3.A2C, sb3.DDPG):
            try:
                return AgentPolicy(cls.load(path, device="cpu"), name=path.stem)
            except Exception:  # noqa: BLE001 - try the next algorithm class
                continue
        raise ValueError(f"{path} is not a stable-baselines3 model this leaderboard can load")
    module_name, sep, attr = spec.partition(":")
    if not sep:
        raise ValueError(f"--policy {spec!r}: expected package.module:factory or a model path")
    factory = getattr(importlib.import_module(module_name), attr)
    policy = factory(env, **(kwargs or {}))
    if not callable(getattr(policy, "predict", None)):
        raise ValueError(f"--policy {spec!r}: the factory returned an object without predict")
    return policy


def _make_policy(job: Job, env, agent_dir: Path):
    if job.entry in BUILTIN:
        return BUILTIN[job.entry][1](env, job.seed)
    if job.entry.startswith("user:"):
        return _load_user_policy(job.entry.removeprefix("user:"), env,
                                 json.loads(job.options) if job.options else None)
    from controllers.agents import load_agent

    return load_agent(agent_dir / job.entry / job.variant, env)


def agent_digest(run_dir: Path) -> str:
    """12 hex digits of SHA-256 over every file of an agent's run directory (names and bytes):
    what its cached records were computed from."""
    h = hashlib.sha256()
    for path in sorted(p for p in Path(run_dir).rglob("*") if p.is_file()):
        h.update(path.relative_to(run_dir).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:12]


def forget_retrained_agents(jobs: list[Job], runs_dir: Path, agent_dir: Path) -> list[str]:
    """Delete the cached records of every agent run whose files changed since its records
    were made (retrained into the same folder), so that they are run again; returns the runs
    (``entry/variant``) that were forgotten.

    ``<runs_dir>/<entry>/<variant>.digest`` holds :func:`agent_digest` of the run the records
    belong to; records without one (older boards) count as stale too.
    """
    forgotten = []
    for entry, variant in sorted({(j.entry, j.variant) for j in jobs if j.entry in AGENT_NAMES}):
        digest = agent_digest(agent_dir / entry / variant)
        stamp = runs_dir / entry / f"{variant}.digest"
        if stamp.is_file() and stamp.read_text().strip() == digest:
            continue
        stale = sorted((runs_dir / entry).glob(f"*/{glob.escape(variant)}-*.json"))
        for path in stale:
            path.unlink()
        if stale:
            forgotten.append(f"{entry}/{variant}")
        write_text_atomic(stamp, digest + "\n")
    return forgotten


# ----------------------------------------------------------------------------- records
#: Fields of a record file ``<runs>/<job.key>.json`` (one episode), exactly these.
RECORD_FIELDS = frozenset({"job", "entry", "track", "variant", "seed", "rmse_measured",
                           "rmse_true", "max_abs_u", "tv_u", "saturation", "return", "length",
                           "failed", "termination", "mean_cost", "median_compute",
                           "inconsistencies", "containment"})

#: ``containment`` of a record: the share of steps with each state component (x, y, φ, ẋ, ẏ,
#: φ̇) inside the box the policy's filter reports, then the share with the whole state inside
#: (privileged evaluation, ``experiments.containment``); empty for a policy without a box.
CONTAINMENT_LENGTH = 7


def episode_steps(track: str) -> int:
    """Steps of a complete episode on ``track`` (the env's ``max_episode_steps``)."""
    return int(gym.spec(TRACKS[track][0]).max_episode_steps)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def validate_record(job: Job, record) -> dict:
    """Check that ``record`` is a complete, plausible episode record of ``job``.

    Returns the record; raises ``ValueError`` naming the first offending field otherwise.
    Checked: a dict with exactly :data:`RECORD_FIELDS`; its own job key, entry, track,
    variant and seed; per-axis RMSEs of length 3, finite, ≥ 0; finite non-negative torques,
    TV and compute time; saturation in [0, 1]; ``1 ≤ length ≤`` the track's episode steps,
    and a full episode unless ``failed`` (which must agree with ``termination``);
    ``0 ≤ return ≤ length`` (every reward is in [0, 1]).  The job runner calls this on every
    record before writing it, and on every record file before counting it; the argument
    order is that of ``experiments.campaign``'s ``validate(job, record)``.
    """
    def bad(why: str) -> ValueError:
        return ValueError(f"record of {job.key}: {why}")

    if not isinstance(record, dict):
        raise bad(f"must be a JSON object, got {type(record).__name__}")
    missing = sorted(RECORD_FIELDS - set(record))
    if missing:
        raise bad(f"lacks field(s) {', '.join(missing)}")
    extra = sorted(set(record) - RECORD_FIELDS)
    if extra:
        raise bad(f"has unknown field(s) {', '.join(extra)}")
    for field, want in (("job", job.key), ("entry", job.entry), ("track", job.track),
                        ("variant", job.variant)):
        if record[field] != want:
            raise bad(f"{field} is {record[field]!r}, expected {want!r}")
    if not _is_int(record["seed"]) or record["seed"] != job.seed:
        raise bad(f"seed is {record['seed']!r}, expected {job.seed}")
    for field in ("rmse_true", "rmse_measured"):
        v = record[field]
        if (not isinstance(v, list) or len(v) != 3
                or not all(_is_real(x) and x >= 0 for x in v)):
            raise bad(f"{field} must be 3 finite values >= 0, got {v!r}")
    for field in ("max_abs_u", "tv_u", "median_compute"):
        if not _is_real(record[field]) or record[field] < 0:
            raise bad(f"{field} must be finite and >= 0, got {record[field]!r}")
    if not _is_real(record["saturation"]) or not 0 <= record["saturation"] <= 1:
        raise bad(f"saturation must be in [0, 1], got {record['saturation']!r}")
    steps = episode_steps(job.track)
    length = record["length"]
    if not _is_int(length) or not 1 <= length <= steps:
        raise bad(f"length must be an integer in [1, {steps}], got {length!r}")
    if not isinstance(record["failed"], bool):
        raise bad(f"failed must be true or false, got {record['failed']!r}")
    if not isinstance(record["termination"], str) or record["failed"] != bool(
            record["termination"]):
        raise bad(f"termination {record['termination']!r} contradicts "
                  f"failed={record['failed']}")
    if not record["failed"] and length != steps:
        raise bad(f"length {length} < {steps} steps, yet the episode did not fail")
    ret = record["return"]
    if not _is_real(ret) or not 0 <= ret <= length:
        raise bad(f"return must be in [0, length={length}], got {ret!r}")
    cost = record["mean_cost"]
    if cost is not None and (not _is_real(cost) or cost < 0):
        raise bad(f"mean_cost must be null or finite and >= 0, got {cost!r}")
    if not _is_int(record["inconsistencies"]) or record["inconsistencies"] < 0:
        raise bad(f"inconsistencies must be an integer >= 0, got {record['inconsistencies']!r}")
    share = record["containment"]
    if (not isinstance(share, list) or len(share) not in (0, CONTAINMENT_LENGTH)
            or not all(_is_real(v) and 0 <= v <= 1 for v in share)):
        raise bad(f"containment must be [] or {CONTAINMENT_LENGTH} shares in [0, 1], got "
                  f"{share!r:.80}")
    return record


def read_record(path: Path, job: Job) -> dict | None:
    """The valid record of ``job`` at ``path``, or None (the job must run).

    An invalid record — unreadable, not JSON, failing :func:`validate_record`, or a directory
    in its place — is reported on stderr by path and moved aside to ``<path>.invalid[-k]``
    (nothing is deleted), so that the re-run can write its record there.
    """
    if not path.exists():
        return None
    try:
        if path.is_dir():
            raise ValueError("a directory is in its place")
        return validate_record(job, json.loads(path.read_text()))
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        aside = path.with_name(path.name + ".invalid")
        k = 1
        while aside.exists():
            aside, k = path.with_name(f"{path.name}.invalid-{k}"), k + 1
        os.replace(path, aside)
        print(f"invalid record {path}: {exc}; moved to {aside.name}, re-running",
              file=sys.stderr)
        return None


def run_job(job: Job, agent_dir: str) -> dict:
    """Run one episode (in a worker) and return its record; the driver validates and writes
    it (no filesystem is shared with the workers)."""
    env_id, kwargs, _ = TRACKS[job.track]
    from controllers.policies import MPCPolicy
    from experiments.containment import containment_episode, containment_fractions

    env = gym.make(env_id, **kwargs)
    policy = _make_policy(job, env, Path(agent_dir))
    share: list[float] = []
    if isinstance(policy, MPCPolicy):  # a filter box to hold against the true state
        episode = containment_episode(env, policy, seed=job.seed)
        metrics = episode_metrics(episode["record"])
        if len(episode["inside"]):
            fractions = containment_fractions(episode["inside"])
            share = [*fractions["state_per_axis"], fractions["state"]]
    else:
        metrics = episode_metrics(run_episode(env, policy, seed=job.seed))
    record = {"job": job.key, "entry": job.entry, "track": job.track, "seed": job.seed,
              "variant": job.variant, **metrics, "containment": share}
    env.close()
    return record


def _init_worker(paths: list[str]) -> None:
    """Set up a worker (called before each chunk of jobs, so idempotent): one BLAS and one
    torch thread (see experiments/__init__.py; a torch reduction split over other thread
    counts could change an agent's last digits) and the user's import path for --policy
    modules."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    sys.path[:0] = [p for p in paths if p not in sys.path]
    # torch reads OMP_NUM_THREADS when it is imported; one already imported is set here.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def run_jobs(jobs: list[Job], runs_dir: Path, agent_dir: Path, workers: int | None = 1,
             progress: bool = True, *, validate: Callable | None = None,
             **options) -> dict[str, dict]:
    """Run the jobs without a valid record under ``runs_dir``; return every record by key.

    Records are validated at the driver (``validate(job, record)``, default
    :func:`validate_record`) and written atomically there; an invalid stored record is re-run.
    ``options`` go to :func:`experiments.campaign.run` (``backend``, ``address``,
    ``chunk_size``, ``num_cpus_per_job``, ...).  Raises
    :class:`experiments.campaign.CampaignFailed` naming the jobs that failed, after every
    other job was written.
    """
    result = campaign.run_campaign(
        jobs, functools.partial(run_job, agent_dir=str(agent_dir)),
        campaign.JsonStore(runs_dir), validate or validate_record, workers=workers,
        setup=functools.partial(_init_worker, list(sys.path)), progress=progress,
        progress_label="episodes", **options)
    result.raise_on_failure()
    return result.records


# ----------------------------------------------------------------------------- statistics
def score_matrix(episodes: list[dict], values) -> np.ndarray:
    """Scores in rliable's (runs, tasks) layout for :func:`experiments.stats.
    stratified_bootstrap`.

    ``values[i]`` belongs to ``episodes[i]``.  An entry with one variant (a controller: its
    randomness is the measurement noise) gives ``(episodes, 1)`` — runs are the noise seeds.
    An entry with several variants (an agent's training seeds) gives ``(variants, seeds)`` —
    runs are training seeds, the evaluation episodes (shared seeds) are the tasks; every
    variant must have been evaluated on the same seeds.
    """
    by_variant: dict[str, dict[int, float]] = {}
    for ep, v in zip(episodes, values, strict=True):
        by_variant.setdefault(ep["variant"], {})[ep["seed"]] = v
    if len(by_variant) == 1:
        (cells,) = by_variant.values()
        return np.array([cells[k] for k in sorted(cells)])[:, None]
    seeds = sorted(next(iter(by_variant.values())))
    for variant, cells in by_variant.items():
        if sorted(cells) != seeds:
            raise ValueError(f"variant {variant!r} was evaluated on seeds {sorted(cells)}, "
                             f"the others on {seeds}: no (runs, tasks) matrix")
    return np.array([[by_variant[v][k] for k in seeds] for v in sorted(by_variant)])


def summarize(episodes: list[dict]) -> dict:
    """Aggregate one entry on one track from its episodes (``EPISODE_FIELDS`` suffice).

    Intervals are 95 % stratified-bootstrap intervals over the right unit (see
    :func:`score_matrix`): training seeds for agents, noise seeds for controllers.
    """
    if not episodes:
        raise ValueError("summarize: no episodes")
    true = np.array([r["rmse_true"] for r in episodes])  # (episodes, 3) [m, m, rad]
    scaled = (true / np.asarray(ERROR_SCALE)).mean(axis=1)  # dimensionless, per episode
    returns = np.array([r["return"] for r in episodes], dtype=float)
    per_variant: dict[str, list[float]] = {}
    for r, m in zip(episodes, scaled, strict=True):
        per_variant.setdefault(r["variant"], []).append(float(m))
    return {
        "runs": len(episodes),
        "variants": sorted(per_variant),
        "rmse_true_mm": (1e3 * true.mean(axis=0)).tolist(),
        "rmse_true_scaled": float(scaled.mean()),
        "rmse_true_scaled_ci": list(stratified_bootstrap(score_matrix(episodes, scaled),
                                                         np.mean)),
        "rmse_true_scaled_per_variant": {v: float(np.mean(ms))
                                         for v, ms in sorted(per_variant.items())},
        "rmse_measured_mm": (1e3 * np.array([r["rmse_measured"] for r in episodes])
                             .mean(axis=0)).tolist(),
        "return_iqm": iqm(returns),
        "return_iqm_ci": list(stratified_bootstrap(score_matrix(episodes, returns), iqm)),
        "return_mean": float(returns.mean()),
        "max_abs_u": float(max(r["max_abs_u"] for r in episodes)),
        "tv_u": float(np.mean([r["tv_u"] for r in episodes])),
        "saturation": float(np.mean([r["saturation"] for r in episodes])),
        # Mean over episodes of the per-episode shares (None: the policy reports no box).
        "containment": (np.mean([r["containment"] for r in episodes], axis=0).tolist()
                        if all(r["containment"] for r in episodes) else None),
        "failure_rate": float(np.mean([r["failed"] for r in episodes])),
        "median_compute_us": 1e6 * float(np.median([r["median_compute"] for r in episodes])),
    }


#: The anchors of the normalised score (D4RL's convention): 0 = this entry's mean return ...
SCORE_ZERO = "zero"
# ... and 100 = the reference MPC's (REFERENCE, below).


def add_scores(board: dict, anchors: dict | None = None) -> None:
    """Give every summary a ``score`` = 100 (R - R_zero) / (R_ref - R_zero), R the mean
    return on that track, R_zero of the zero-torque policy, R_ref of the reference MPC.

    The anchors come from the board's own rows when both are on it, else from ``anchors``
    (``{track: {"zero": R_zero, "reference": R_ref}}``, e.g. of the committed board); they
    are stored in ``board["score_anchors"]``.  Without anchors the score is None.
    """
    board["score_anchors"] = {}
    for track, entries in board["tracks"].items():
        rows = _rows(board, track)
        if SCORE_ZERO in rows and REFERENCE in rows:
            anchor = {"zero": rows[SCORE_ZERO]["return_mean"],
                      "reference": rows[REFERENCE]["return_mean"]}
        else:
            anchor = (anchors or {}).get(track)
        if anchor is not None:
            board["score_anchors"][track] = anchor
        span = None if anchor is None else anchor["reference"] - anchor["zero"]
        for summary in entries.values():
            summary["score"] = None if not span else float(
                100.0 * (summary["return_mean"] - anchor["zero"]) / span)


# ----------------------------------------------------------------------------- output
def format_markdown(board: dict) -> str:
    lines = ["# PKMTrack leaderboard", "",
             "Produced by `python -m experiments.leaderboard`.  True-output RMSE per axis "
             "(mm, mm, mrad); *scaled* = the mean over the axes of RMSE / error_scale "
             f"(error_scale = {', '.join(f'{1e3 * s:g}' for s in ERROR_SCALE)} mm, mm, mrad, "
             "the env's reward scale), with a 95 % stratified-bootstrap interval (rliable's "
             "convention: resampling training seeds for agents, noise seeds for "
             "controllers); per seed = the scaled RMSE of each training seed of an agent; "
             f"score = 100 (R - R_zero) / (R_ref - R_zero) of the mean return R (D4RL's "
             f"normalisation: 0 = `{SCORE_ZERO}`, 100 = `{REFERENCE}`); "
             "measured RMSE is paper eq. (40); return IQM with its 95 % interval; max |u| and "
             "TV(u) in N·m; saturation = share of steps with a drive at its limit; in box = share "
             "of steps with the whole true state inside the filter's box (MPC entries; "
             "privileged evaluation, `experiments.containment`; for a Kalman filter the box of "
             "the uniform density with its variances).", ""]
    if board.get("reference"):
        lines += [f"Rows marked *{COMMITTED}* are copied from the committed board, not "
                  "recomputed.", ""]
    for track in _tracks_of(board):
        entries = _rows(board, track)
        env_id, kwargs, seed0 = TRACKS[track]
        settings = "".join(f", {k}={v}" for k, v in kwargs.items())
        lines += [f"## Track `{track}`", "",
                  f"`{env_id}`{settings}; evaluation seeds from {seed0}.", "",
                  "| # | entry | true RMSE x, y, φ | scaled [95 % CI] | per seed | score "
                  "| measured RMSE x, y, φ "
                  "| return IQM [95 % CI] | max abs(u) | TV(u) | saturation | in box | failures "
                  "| compute [µs] | runs |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        order = sorted(entries, key=lambda e: (entries[e]["rmse_true_scaled"], e))
        for rank, name in enumerate(order, 1):
            s = entries[name]
            lo, hi = s["rmse_true_scaled_ci"]
            rlo, rhi = s["return_iqm_ci"]
            per_seed = s.get("rmse_true_scaled_per_variant", {})
            seeds = " / ".join(f"{v:.4f}" for v in per_seed.values()) if len(per_seed) > 1 \
                else "–"
            score = "–" if s.get("score") is None else f"{s['score']:.1f}"
            box = s.get("containment")
            in_box = "–" if box is None else f"{100 * box[-1]:.1f} %"
            lines.append(
                f"| {rank} | {name} | {_fmt3(s['rmse_true_mm'])} | "
                f"{s['rmse_true_scaled']:.4f} [{lo:.4f}, {hi:.4f}] | {seeds} | {score} | "
                f"{_fmt3(s['rmse_measured_mm'])} | {s['return_iqm']:.1f} [{rlo:.1f}, {rhi:.1f}] | "
                f"{s['max_abs_u']:.3g} | {s['tv_u']:.3g} | {100 * s['saturation']:.0f} % | "
                f"{in_box} | "
                f"{100 * s['failure_rate']:.0f} % | {s['median_compute_us']:.0f} | {s['runs']} |"
            )
        lines.append("")
    return "\n".join(lines)


#: Suffix of the reference rows a ``--policy`` board copies from the committed board.
COMMITTED = "(committed)"
#: The reference policy (``MPCPolicy``'s defaults): shown beside a user's policy and the
#: 100 of the normalised score.
REFERENCE = "mpc-incremental-point"


def _tracks_of(board: dict) -> list[str]:
    """The board's tracks in :data:`TRACKS` order (a JSON file returns its keys sorted)."""
    return [t for t in TRACKS if t in board["tracks"]]


def _rows(board: dict, track: str) -> dict:
    """The summaries of one track, with the reference copied from the committed board."""
    rows = dict(board["tracks"][track])
    for name, summary in board.get("reference", {}).get(track, {}).items():
        rows[f"{name} {COMMITTED}"] = summary
    return rows


def _fmt3(v) -> str:
    return ", ".join(f"{x:.3f}" for x in v)


#: Colours of the figure, one per family of entries.
FAMILIES = {"set-filter MPC": "C0", "Kalman MPC": "C1", "classical": "C2", "learned": "C3",
            "trivial": "0.5", "user": "C4"}


def family(entry: str) -> str:
    """The family of an entry (a key of :data:`FAMILIES`)."""
    entry = entry.removesuffix(f" {COMMITTED}")
    if entry.startswith("user:"):
        return "user"
    if entry in ("zero", "random"):
        return "trivial"
    if entry in AGENT_NAMES:
        return "learned"
    if entry.startswith("mpc-"):
        return "Kalman MPC" if "kalman" in entry else "set-filter MPC"
    return "classical"


def plot(board: dict):
    """The board as a matplotlib figure (one panel per track, one colour per family, the
    95 % intervals as bars); the caller saves it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tracks = _tracks_of(board)
    rows = max(len(_rows(board, t)) for t in tracks)
    fig, axes = plt.subplots(1, len(tracks), figsize=(5 * len(tracks), 0.35 * rows + 1.5),
                             squeeze=False)
    handles: dict = {}
    for ax, track in zip(axes[0], tracks, strict=True):
        entries = _rows(board, track)
        order = sorted(entries, key=lambda e: (entries[e]["rmse_true_scaled"], e))[::-1]
        means = np.array([entries[e]["rmse_true_scaled"] for e in order])
        ci = np.array([entries[e]["rmse_true_scaled_ci"] for e in order])
        y = np.arange(len(order))
        for k, name in enumerate(order):
            fam = family(name)
            handles[fam] = ax.errorbar(
                means[k], y[k], xerr=[[means[k] - ci[k, 0]], [ci[k, 1] - means[k]]], fmt="o",
                capsize=3, color=FAMILIES[fam])
        ax.set_yticks(y, order, fontsize=8)
        ax.set_xscale("log")
        ax.set_xlabel("mean over axes of true RMSE / error_scale (log)")
        ax.set_title(f"track {track}")
        ax.grid(alpha=0.3, which="both")
    names = [f for f in FAMILIES if f in handles]
    fig.legend([handles[f] for f in names], names, loc="lower center", ncol=len(names),
               fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.3 / fig.get_figheight(), 1, 1))
    return fig


# ----------------------------------------------------------------------------- main
def build_jobs(entries: list[str], tracks: list[str], episodes: int, agents: dict,
               users: list[tuple[str, str]] = ()) -> list[Job]:
    """Every episode to run.  ``users`` are ``(spec, kwargs as canonical JSON)`` pairs."""
    jobs = []
    users = [(spec, options, user_digest(spec, options)) for spec, options in users]
    for track in tracks:
        seed0 = TRACKS[track][2]
        seeds = range(seed0, seed0 + episodes)
        for entry in entries:
            if entry in BUILTIN:
                jobs += [Job(entry, "", track, s) for s in seeds]
            elif entry in agents:
                jobs += [Job(entry, run.name, track, s) for run in agents[entry] for s in seeds]
        for spec, options, digest in users:
            jobs += [Job(f"user:{spec}", digest, track, s, options) for s in seeds]
    return jobs


def assemble(jobs: list[Job], records: dict[str, dict]) -> dict:
    """The board (``tracks`` summaries and the ``episodes`` section) of the jobs' records."""
    episodes: dict = {}
    for job in jobs:
        rec = records[job.key]
        episodes.setdefault(job.track, {}).setdefault(job.entry, []).append(
            {k: rec[k] for k in EPISODE_FIELDS})
    return {"tracks": {t: {e: summarize(rs) for e, rs in es.items()}
                       for t, es in episodes.items()},
            "episodes": episodes}


def score_anchors_of(board: dict, tracks) -> dict:
    """``{track: {"zero", "reference"}}`` mean returns of a (committed) board, where known."""
    anchors = {}
    for track in tracks:
        rows = board.get("tracks", {}).get(track, {})
        if SCORE_ZERO in rows and REFERENCE in rows:
            anchors[track] = {"zero": rows[SCORE_ZERO]["return_mean"],
                              "reference": rows[REFERENCE]["return_mean"]}
        elif track in board.get("score_anchors", {}):
            anchors[track] = board["score_anchors"][track]
    return anchors


# ----------------------------------------------------------------------------- --check
def _compare(path: str, old, new, rtol: float, diffs: list[str]) -> None:
    """Append to ``diffs`` every place where the JSON values ``old`` and ``new`` differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        for key in sorted(set(old) | set(new)):
            if key not in new:
                diffs.append(f"{path}.{key}: in the committed file, not recomputed")
            elif key not in old:
                diffs.append(f"{path}.{key}: recomputed, missing from the committed file")
            else:
                _compare(f"{path}.{key}", old[key], new[key], rtol, diffs)
    elif isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for k, (a, b) in enumerate(zip(old, new, strict=True)):
            _compare(f"{path}[{k}]", a, b, rtol, diffs)
    elif _is_number(old) and _is_number(new) and bool not in (type(old), type(new)):
        if not math.isclose(old, new, rel_tol=rtol, abs_tol=1e-12):
            diffs.append(f"{path}: committed {old} recomputed {new}")
    elif old != new or type(old) is not type(new):
        diffs.append(f"{path}: committed {old!r} recomputed {new!r}")


def _is_number(v) -> bool:
    return isinstance(v, int | float)


def compare_markdown(old: str, new: str) -> list[str]:
    """Lines of the committed Markdown ``old`` that differ from the recomputed ``new``."""
    old_lines, new_lines = old.rstrip("\n").splitlines(), new.rstrip("\n").splitlines()
    diffs = [f"leaderboard.md line {k}: committed {a!r} recomputed {b!r}"
             for k, (a, b) in enumerate(zip(old_lines, new_lines, strict=False), 1) if a != b]
    if len(old_lines) != len(new_lines):
        diffs.append(f"leaderboard.md: {len(old_lines)} lines committed, {len(new_lines)} "
                     "recomputed")
    return diffs


def committed_jobs(committed: dict) -> tuple[list[Job], list[str]]:
    """Every episode a committed board must hold (from its summaries' variants and its
    ``episodes_per_seed``), and the structural problems found on the way."""
    problems = []
    tracks, episodes = committed.get("tracks"), committed.get("episodes")
    n = committed.get("meta", {}).get("episodes_per_seed") if isinstance(
        committed.get("meta"), dict) else None
    if not isinstance(tracks, dict) or not isinstance(episodes, dict) or not tracks:
        return [], ["the committed file has no 'tracks' and 'episodes' sections"]
    if not _is_int(n) or n < 1:
        return [], [f"the committed meta.episodes_per_seed is {n!r}, not a positive integer"]
    jobs = []
    present = set(tracks) | set(episodes)  # in TRACKS order: JSON keys come back sorted
    for track in [t for t in TRACKS if t in present] + sorted(present - set(TRACKS)):
        if track not in TRACKS:
            problems.append(f"track {track!r}: not a track of this leaderboard")
            continue
        summaries, eps = tracks.get(track, {}), episodes.get(track, {})
        for entry in sorted(set(summaries) | set(eps)):
            if entry not in eps:
                problems.append(f"{entry}/{track}: summarised, but its episodes are missing")
            if entry not in summaries:
                problems.append(f"{entry}/{track}: episodes without a summary")
                continue
            variants = summaries[entry].get("variants") if isinstance(
                summaries[entry], dict) else None
            if not isinstance(variants, list) or not variants:
                problems.append(f"{entry}/{track}: summary without variants")
                continue
            seed0 = TRACKS[track][2]
            options = ""
            if entry.startswith("user:"):
                users = committed["meta"].get("user_policies") or {}
                options = (users.get(entry) or {}).get("options", "")
            jobs += [Job(entry, v, track, s, options) for v in variants
                     for s in range(seed0, seed0 + n)]
    return jobs, problems


def check(committed: dict, committed_md: str | None, jobs: list[Job],
          records: dict[str, dict], rtol: float) -> list[str]:
    """Differences between a committed board and its recomputation (empty if they agree).

    ``jobs``/``records`` are the recomputed episodes (a subset of the board).  Fails on:
    a recomputed episode that differs from (or is absent in) the committed ``episodes``;
    any episode, entry or track the committed summaries imply but the file lacks; any
    number of the summaries that differs from the summary recomputed from the episodes; any
    line of ``leaderboard.md`` that differs from the Markdown of the recomputed board; no
    episode recomputed.  (Once the recomputed episodes agree with the committed ones within
    ``rtol``, the summaries are recomputed from the committed episodes, so that the
    Markdown, which rounds, must agree character for character.)  A field of an episode
    that is not recomputed and that no summary uses (``length``) is verified only by
    recomputing it: ``--check-episodes`` up to ``episodes_per_seed`` recomputes everything.
    """
    if not jobs:
        return ["no episode was recomputed: nothing checked"]
    expected, diffs = committed_jobs(committed)
    if not expected:
        return diffs
    stored: dict[str, dict] = {}
    for es in committed["episodes"].values():
        for rs in es.values() if isinstance(es, dict) else ():
            for r in rs if isinstance(rs, list) else ():
                if isinstance(r, dict) and isinstance(r.get("job"), str):
                    stored[r["job"]] = r
    merged: dict[str, dict] = {}
    malformed = []
    for job in expected:
        old = stored.get(job.key)
        if old is None:
            diffs.append(f"{job.key}: missing from the committed episodes")
        elif set(old) != set(EPISODE_FIELDS):
            malformed.append(job.key)
        else:  # which episode it is comes from the job, never from the file
            merged[job.key] = {**old, "job": job.key, "variant": job.variant, "seed": job.seed}
    if malformed:
        fields = sorted(set(EPISODE_FIELDS) ^ set(stored[malformed[0]]))
        diffs.append(f"{len(malformed)} committed episode(s), e.g. {malformed[0]}, differ from "
                     f"the episode format in field(s) {', '.join(fields)} (a board from an "
                     "older version? regenerate it)")
    extra = set(stored) - {j.key for j in expected}
    diffs += [f"{key}: a committed episode no summary accounts for" for key in sorted(extra)]
    for job in jobs:
        old = stored.get(job.key)
        if old is None:
            diffs.append(f"{job.key}: not in the committed leaderboard")
            continue
        new = records[job.key]
        for key in DETERMINISTIC:
            try:
                a, b = np.asarray(old.get(key), dtype=float), np.asarray(new[key], dtype=float)
                same = a.shape == b.shape and np.allclose(a, b, rtol=rtol, atol=1e-12)
            except (TypeError, ValueError):
                same = False
            if not same:
                diffs.append(f"{job.key}: {key} committed {old.get(key)} recomputed {new[key]}")
    if diffs:
        return diffs
    try:
        board = assemble(expected, merged)
    except (KeyError, TypeError, ValueError) as exc:
        return [f"the committed episodes cannot be summarised: {exc!r}"]
    if "reference" in committed:  # copied rows of a --policy board: shown, not recomputed
        board["reference"] = committed["reference"]
    add_scores(board, committed.get("score_anchors"))
    _compare("tracks", committed["tracks"], board["tracks"], rtol, diffs)
    _compare("episodes", committed["episodes"], board["episodes"], rtol, diffs)
    _compare("score_anchors", committed.get("score_anchors"), board["score_anchors"], rtol,
             diffs)
    if committed_md is None:
        diffs.append("leaderboard.md: missing")
    else:
        diffs += compare_markdown(committed_md, format_markdown(board))
    return diffs


# ----------------------------------------------------------------------------- main
def _positive_int(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} must be >= 1, got {value}")
        return value

    return parse


def _tolerance(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rtol must be a number, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"--rtol must be finite and >= 0, got {text}")
    return value


def _validate_policy_spec(parser, spec: str) -> None:
    """``--policy`` must be an existing model path or an importable ``module:callable``."""
    if Path(spec).exists():
        return
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        parser.error(f"--policy {spec!r}: expected package.module:factory or a model path")
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        parser.error(f"--policy {spec!r}: cannot import it ({exc})")
    if not callable(factory):
        parser.error(f"--policy {spec!r}: {attr} is not callable")


def _write_board(board: dict, out: Path) -> str:
    """Write leaderboard.json, .md and .png into ``out`` as one atomic output."""
    import importlib.util

    md = format_markdown(board)
    names = ["leaderboard.json", "leaderboard.md"]
    with_png = importlib.util.find_spec("matplotlib") is not None
    if with_png:
        names.append("leaderboard.png")
    else:
        print("matplotlib not installed: no leaderboard.png", file=sys.stderr)
    with atomic_outputs(*(out / n for n in names)) as temps:
        write_json_atomic(temps[0], board)
        temps[1].write_text(md + "\n")
        if with_png:
            import matplotlib.pyplot as plt

            fig = plot(board)
            try:
                save_figure_atomic(fig, temps[2], format="png", dpi=100)
            finally:
                plt.close(fig)
    return md


def _user_name(specs: list[str]) -> str:
    """A folder name for a user's board: the specs with path separators replaced."""
    name = "+".join(re.sub(r"[^A-Za-z0-9_.-]+", "-", Path(s).name if Path(s).exists() else s)
                    .strip("-") for s in specs)
    return name[:120] or "policy"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default: results/user/leaderboard; with --policy: "
                             "results/user/<name>; with --check: results, the committed "
                             "board; --out results regenerates the committed board)")
    parser.add_argument("--agents", type=Path, default=Path("results/agents"))
    parser.add_argument("--tracks", default=",".join(TRACKS), help="comma-separated")
    parser.add_argument("--entries", default=None,
                        help="comma-separated built-in or agent names (default: all; with "
                             "--policy: none)")
    parser.add_argument("--episodes", type=_positive_int("--episodes"), default=EPISODES,
                        help="per track and seed")
    parser.add_argument("--policy", action="append", default=[],
                        help="package.module:factory (called as factory(env, **kwargs)) or a "
                             "path to an SB3 model file or training run; may be repeated")
    parser.add_argument("--policy-kwargs", default="{}",
                        help="JSON object of keyword arguments for the --policy factories")
    parser.add_argument("--fresh", action="store_true",
                        help="re-run the --policy episodes even if cached records exist")
    parser.add_argument("--committed", type=Path, default=Path("results/leaderboard.json"),
                        help=f"committed board whose {REFERENCE} row a --policy board shows")
    parser.add_argument("--check", action="store_true",
                        help="recompute a subset and compare with <out>/leaderboard.json")
    parser.add_argument("--check-episodes", type=_positive_int("--check-episodes"), default=1)
    parser.add_argument("--rtol", type=_tolerance, default=1e-7)
    parser.add_argument("--no-progress", action="store_true")
    campaign.add_backend_arguments(parser, workers=1)
    args = parser.parse_args(argv)
    execution = campaign.backend_options(parser, args)

    # Every argument is validated here, before any work or any file is touched.
    tracks = [t for t in args.tracks.split(",") if t]
    if not tracks:
        parser.error("--tracks is empty")
    for t in tracks:
        if t not in TRACKS:
            parser.error(f"unknown track {t!r}; choose from {', '.join(TRACKS)}")
    if len(set(tracks)) != len(tracks):
        parser.error(f"--tracks names a track twice: {args.tracks!r}")
    if args.out is None:  # a default run never replaces the committed board in results/
        if args.check:
            args.out = Path("results")
        elif args.policy:
            args.out = Path("results/user") / _user_name(args.policy)
        else:
            args.out = Path("results/user/leaderboard")
    for name in ("out", "agents"):
        path = getattr(args, name)
        if path.exists() and not path.is_dir():
            parser.error(f"--{name} {path} exists and is not a directory")
    agents = discover_agents(args.agents)
    known = list(BUILTIN) + list(agents)
    if args.entries is not None:
        entries = [e for e in args.entries.split(",") if e]
    else:
        entries = [] if args.policy else known
    if not entries and not args.policy:
        parser.error("--entries is empty")
    for e in entries:
        if e not in known:
            parser.error(f"unknown entry {e!r}; known: {', '.join(known)}")
    if len(set(entries)) != len(entries):
        parser.error(f"--entries names an entry twice: {args.entries!r}")
    for spec in args.policy:
        _validate_policy_spec(parser, spec)
    try:
        kwargs = json.loads(args.policy_kwargs)
    except ValueError as exc:
        parser.error(f"--policy-kwargs is not JSON: {exc}")
    if not isinstance(kwargs, dict):
        parser.error(f"--policy-kwargs must be a JSON object, got {args.policy_kwargs!r}")
    options = json.dumps(kwargs, sort_keys=True, separators=(",", ":")) if kwargs else ""
    if args.policy and not args.check and (
            args.out.resolve() == args.committed.resolve().parent):
        parser.error(f"--out {args.out} holds the committed board {args.committed}: a "
                     "--policy board is written elsewhere (default results/user/<name>)")
    json_path = args.out / "leaderboard.json"
    # A --policy that cannot be loaded fails here (ValueError), not once per job in workers.
    for spec in args.policy:
        env_id, env_kwargs, _ = TRACKS[tracks[0]]
        with gym.make(env_id, **env_kwargs) as env:
            _load_user_policy(spec, env, kwargs or None)

    if args.check:
        return _run_check(args, json_path, tracks, entries, agents, execution)

    jobs = build_jobs(entries, tracks, args.episodes, agents,
                      [(spec, options) for spec in args.policy])
    tic = time.perf_counter()
    runs_dir = args.out / "leaderboard_runs"
    if args.fresh:
        for job in jobs:
            if job.entry.startswith("user:"):
                path = runs_dir / f"{job.key}.json"
                if path.is_file():
                    path.unlink()
    for run in forget_retrained_agents(jobs, runs_dir, args.agents):
        print(f"{run}: the run changed since its records were made; evaluating it again",
              file=sys.stderr)
    try:
        records = run_jobs(jobs, runs_dir, args.agents, progress=not args.no_progress,
                           **execution)
    except campaign.CampaignFailed as exc:
        print(exc, file=sys.stderr)
        return 1
    board = assemble(jobs, records)
    # The committed board gives a --policy board its reference row, and any board without
    # both score anchors on it the anchors of its scores.
    committed = {} if {SCORE_ZERO, REFERENCE} <= set(entries) else _read_committed(
        args.committed)
    users = {j.entry: {"spec": j.entry.removeprefix("user:"), "options": j.options,
                       "digest": j.variant} for j in jobs if j.entry.startswith("user:")}
    board["meta"] = {**metadata(), "episodes_per_seed": args.episodes,
                     "wall_time_s": time.perf_counter() - tic,
                     "descriptions": {e: BUILTIN[e][0] if e in BUILTIN else
                                      AGENT_NAMES.get(e, e) for e in entries}}
    if users:
        board["meta"]["user_policies"] = users
        reference = _committed_reference(committed, tracks, entries)
        if reference:
            board["reference"] = reference
            board["meta"]["reference_from"] = str(args.committed)
    add_scores(board, score_anchors_of(committed, tracks))
    print(_write_board(board, args.out))
    return 0


def _read_committed(path: Path) -> dict:
    """The committed board (for the reference row and the score anchors), or {}."""
    try:
        committed = json.loads(path.read_text())
        if not isinstance(committed, dict):
            raise ValueError("not a JSON object")
        return committed
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        print(f"ignoring the committed board {path}: {exc}", file=sys.stderr)
        return {}


def _committed_reference(committed: dict, tracks: list[str], entries: list[str]) -> dict:
    """The committed board's reference row per track (unless it is being recomputed)."""
    if REFERENCE in entries:
        return {}
    required = {"rmse_true_scaled", "rmse_true_scaled_ci", "rmse_true_mm", "return_iqm",
                "return_mean"}
    rows = {}
    for t in tracks:
        row = committed.get("tracks", {}).get(t, {}).get(REFERENCE)
        if isinstance(row, dict) and required <= set(row):
            rows[t] = {REFERENCE: row}
    return rows


#: Differences ``--check`` prints (it counts all of them).
MAX_DIFFS = 40


def _run_check(args, json_path: Path, tracks: list[str], entries: list[str],
               agents: dict, execution: dict) -> int:
    if not json_path.is_file():
        print(f"--check: {json_path} does not exist", file=sys.stderr)
        return 1
    try:
        committed = json.loads(json_path.read_text())
        if not isinstance(committed, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        print(f"--check FAILED: {json_path} cannot be read: {exc}")
        return 1
    md_path = json_path.with_suffix(".md")
    committed_md = md_path.read_text() if md_path.is_file() else None
    expected, problems = committed_jobs(committed)
    # The first --check-episodes seeds of every entry, track and variant on the board (all
    # committed ones when no --tracks/--entries narrow it): every policy is exercised.
    first = {}
    for job in expected:
        first.setdefault((job.entry, job.track, job.variant), []).append(job)
    jobs = []
    for (entry, track, _), group in first.items():
        if track not in tracks or (args.entries is not None and entry not in entries):
            continue
        if entry not in BUILTIN and entry not in agents and not entry.startswith("user:"):
            problems.append(f"{entry}/{track}: cannot be recomputed (not a built-in entry, "
                            f"no agent under {args.agents})")
            continue
        if entry in agents and group[0].variant not in {p.name for p in agents[entry]}:
            problems.append(f"{entry}/{track}: cannot be recomputed (no run "
                            f"{args.agents / entry / group[0].variant})")
            continue
        jobs += group[:args.check_episodes]
    section = committed.get("tracks") if isinstance(committed.get("tracks"), dict) else {}
    for entry, runs in agents.items():  # an agent's board row covers all its training runs
        for track in tracks:
            rows = section.get(track)
            summary = rows.get(entry) if isinstance(rows, dict) else None
            if isinstance(summary, dict) and sorted(summary.get("variants") or []) != sorted(
                    p.name for p in runs):
                problems.append(f"{entry}/{track}: the board aggregates runs "
                                f"{summary.get('variants')}, {args.agents / entry} holds "
                                f"{[p.name for p in runs]}")
    records = {}
    if jobs and not problems:
        with tempfile.TemporaryDirectory(prefix="leaderboard-check-") as scratch:
            try:
                records = run_jobs(jobs, Path(scratch), args.agents,
                                   progress=not args.no_progress, **execution)
            except campaign.CampaignFailed as exc:
                print(f"--check FAILED: {exc}", file=sys.stderr)
                return 1
    diffs = problems + (check(committed, committed_md, jobs, records, args.rtol)
                        if not problems else [])
    if diffs:
        print(f"--check FAILED: {len(diffs)} difference(s) against {json_path}:")
        print("\n".join(f"  {d}" for d in diffs[:MAX_DIFFS]))
        if len(diffs) > MAX_DIFFS:
            print(f"  ... and {len(diffs) - MAX_DIFFS} more")
        return 1
    print(f"--check passed: {len(jobs)} episodes agree with {json_path}, and every summary "
          f"number of {json_path.name} and {md_path.name} agrees with its episodes")
    return 0


if __name__ == "__main__":
    # Run the importable module's main, so that jobs and functions sent to workers refer to
    # ``experiments.leaderboard`` (which a Ray worker imports) rather than to ``__main__``.
    from experiments.leaderboard import main as _main

    raise SystemExit(_main())
