"""One episode study: the job of one episode, its record (one schema for every study), the
record's validation and the runner that turns a job into a record.

The leaderboard, the robustness study, Table 1, the containment study and the machine study
are all grids of :class:`EpisodeJob` s run through :func:`run_job` (as jobs of
:mod:`experiments.campaign`) and read back through :func:`validate_record`; they differ in
their grid, in how a job's ``entry`` becomes a policy (``make_policy(job, env)``) and in their
report.  A record is one JSON object with exactly :data:`RECORD_FIELDS`; the metrics are
:func:`experiments.evaluation.episode_metrics` and :func:`~experiments.evaluation.
phase_metrics` of the episode, and for a policy with a filter box its containment
(privileged: the box against the true state, :mod:`experiments.containment`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym

import pkm_env  # noqa: F401  (registers the environments)
from experiments.evaluation import (
    PHASE_FIELDS,
    containment_episode,
    containment_fractions,
    episode_metrics,
    phase_metrics,
    run_episode,
)

__all__ = ["EpisodeJob", "RECORD_FIELDS", "CONTAINMENT_LENGTH", "DETERMINISTIC", "PHASE_ERA",
           "make_record", "validate_record", "read_record", "run_job", "episode_steps",
           "is_int"]

#: Fields of a record (one episode), exactly these: the job (``job`` its key, ``entry``,
#: ``variant``, ``cell``, ``seed``), the metrics, and ``containment``.
RECORD_FIELDS = frozenset({"job", "entry", "variant", "cell", "seed", "rmse_measured",
                           "rmse_true", "max_abs_u", "tv_u", "saturation", "return", "length",
                           "failed", "termination", "mean_cost", "median_compute",
                           "inconsistencies", "containment", *PHASE_FIELDS})
#: The fields a record written before the tracking-phase metric (pkm-track 0.3) lacks.
PHASE_ERA = "the tracking-phase metric (rmse_tracking, rmse_transient, settling_step)"
#: ``containment`` of a record: the share of steps with each state component (x, y, φ, ẋ, ẏ,
#: φ̇) inside the box the policy's filter reports, with the whole pose inside, then with the
#: whole state inside (exact membership in the filter's set where it has a test); empty for
#: a policy without a box.
CONTAINMENT_LENGTH = 8
#: Metrics that do not depend on timing (what ``--check`` compares).
DETERMINISTIC = ("rmse_true", "rmse_measured", *PHASE_FIELDS, "return", "max_abs_u", "tv_u",
                 "saturation", "length", "failed", "containment")


def _frozen(value):
    """An environment argument made hashable: lists and tuples become tuples."""
    if isinstance(value, dict):
        raise ValueError(f"EpisodeJob.env_kwargs values must not be dicts, got {value!r}")
    if isinstance(value, list | tuple):
        return tuple(_frozen(v) for v in value)
    return value


@dataclass(frozen=True)
class EpisodeJob:
    """One episode: ``entry`` on ``gymnasium.make(env_id, **env_kwargs)`` with noise seed
    ``seed`` (a job of :mod:`experiments.campaign`; its record is ``<runs>/<key>.json``).

    ``entry``: what the study's ``make_policy`` builds (a registry name, an agent, a user's
    ``user:<spec>``, Table 1's ``Exp.3``); ``variant``: an agent's run folder, a user policy's
    digest, ``""`` otherwise; ``env_kwargs``: a dict (stored as sorted pairs, so that a job is
    hashable); ``cell``: the study's name for the environment in the key (a track, a
    robustness cell ``mass-1.2``), by default the env id and a digest of its arguments;
    ``options``: a user policy's keyword arguments as canonical JSON.
    """

    entry: str
    variant: str
    env_id: str
    env_kwargs: tuple = ()
    seed: int = 0
    cell: str = ""
    options: str = ""

    def __post_init__(self) -> None:
        if isinstance(self.env_kwargs, dict):
            object.__setattr__(self, "env_kwargs", tuple(sorted(
                (str(k), _frozen(v)) for k, v in self.env_kwargs.items())))
        for name in ("entry", "variant", "env_id", "cell", "options"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"EpisodeJob.{name} must be a string, got "
                                 f"{getattr(self, name)!r}")
        if not is_int(self.seed) or self.seed < 0:
            raise ValueError(f"EpisodeJob.seed must be an integer >= 0, got {self.seed!r}")
        if not self.cell:
            digest = hashlib.sha256(repr(self.env_kwargs).encode()).hexdigest()[:8]
            object.__setattr__(self, "cell", f"{self.env_id}-{digest}" if self.env_kwargs
                               else self.env_id)

    @property
    def key(self) -> str:
        return f"{self.entry}/{self.cell}/{self.variant or 'run'}-{self.seed}"

    @property
    def kwargs(self) -> dict:
        """The environment's keyword arguments as a dict (sequences as tuples)."""
        return dict(self.env_kwargs)

    def make_env(self):
        return gym.make(self.env_id, **self.kwargs)


def is_int(v) -> bool:
    """Whether a value read from JSON is an integer (``True`` and ``False`` are not)."""
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@functools.cache
def _steps(env_id: str, env_kwargs: tuple) -> int:
    with gym.make(env_id, **EpisodeJob("", "", env_id, env_kwargs).kwargs) as env:
        return int(env.unwrapped.episode_steps)


def episode_steps(job: EpisodeJob) -> int:
    """Steps of a complete episode of ``job``'s environment (its ``episode_steps``)."""
    return _steps(job.env_id, job.env_kwargs)


# ----------------------------------------------------------------------------- records
def make_record(job: EpisodeJob, rec, inside=None) -> dict:
    """The record of ``job`` from its :class:`~experiments.evaluation.EpisodeRecord` and, for
    a policy with a filter box, ``inside = {"inside": (T-1, 6) bool, "in_set": (T-1,) bool
    or None}`` (the box against the true state; :func:`experiments.containment.
    containment_episode`)."""
    share: list[float] = []
    if inside is not None and len(inside["inside"]):
        fractions = containment_fractions(inside["inside"])
        # The whole state: exact membership in the filter's set where it has a test (a
        # constrained zonotope by LP; for a box the same as its bounds), else the box.
        whole = fractions["state"] if inside["in_set"] is None \
            else float(inside["in_set"].mean())
        share = [*fractions["state_per_axis"], fractions["pose"], whole]
    return {"job": job.key, "entry": job.entry, "variant": job.variant, "cell": job.cell,
            "seed": job.seed, **episode_metrics(rec), **phase_metrics(rec),
            "containment": share}


def _schema_problem(job: EpisodeJob, record) -> str | None:
    """Exactly :data:`RECORD_FIELDS`, and the job's own key, entry, cell, variant, seed."""
    if not isinstance(record, dict):
        return f"must be a JSON object, got {type(record).__name__}"
    missing = sorted(RECORD_FIELDS - set(record))
    if set(PHASE_FIELDS) <= set(missing):
        return (f"was written before {PHASE_ERA}: old records are not mixed with new ones; "
                "re-run it")
    if missing:
        return f"lacks field(s) {', '.join(missing)}"
    extra = sorted(set(record) - RECORD_FIELDS)
    if extra:
        return f"has unknown field(s) {', '.join(extra)}"
    for name, want in (("job", job.key), ("entry", job.entry), ("cell", job.cell),
                       ("variant", job.variant)):
        if record[name] != want:
            return f"{name} is {record[name]!r}, expected {want!r}"
    if not is_int(record["seed"]) or record["seed"] != job.seed:
        return f"seed is {record['seed']!r}, expected {job.seed}"
    return None


def _metrics_problem(record: dict) -> str | None:
    """RMSEs, torques, TV, compute time and saturation."""
    for name in ("rmse_true", "rmse_measured", "rmse_tracking", "rmse_transient"):
        v = record[name]
        if (not isinstance(v, list) or len(v) != 3
                or not all(_is_real(x) and x >= 0 for x in v)):
            return f"{name} must be 3 finite values >= 0, got {v!r}"
    for name in ("max_abs_u", "tv_u", "median_compute"):
        if not _is_real(record[name]) or record[name] < 0:
            return f"{name} must be finite and >= 0, got {record[name]!r}"
    if not _is_real(record["saturation"]) or not 0 <= record["saturation"] <= 1:
        return f"saturation must be in [0, 1], got {record['saturation']!r}"
    return None


def _episode_problem(record: dict, steps: int) -> str | None:
    """Length, termination and return of an episode of ``steps`` steps."""
    length = record["length"]
    if not is_int(length) or not 1 <= length <= steps:
        return f"length must be an integer in [1, {steps}], got {length!r}"
    if not isinstance(record["failed"], bool):
        return f"failed must be true or false, got {record['failed']!r}"
    if not isinstance(record["termination"], str) or record["failed"] != bool(
            record["termination"]):
        return f"termination {record['termination']!r} contradicts failed={record['failed']}"
    if not record["failed"] and length != steps:
        return f"length {length} < {steps} steps, yet the episode did not fail"
    settled = record["settling_step"]
    if settled is not None and (record["failed"] or not is_int(settled)
                                or not 0 <= settled < length):
        return (f"settling_step must be null for a failed episode, else null or an integer "
                f"in [0, length={length}), got {settled!r}")
    ret = record["return"]
    if not _is_real(ret) or not 0 <= ret <= length:
        return f"return must be in [0, length={length}], got {ret!r}"
    return None


def _diagnostics_problem(record: dict) -> str | None:
    """The MPC's mean cost, the filter's inconsistencies and the containment shares."""
    cost = record["mean_cost"]
    if cost is not None and (not _is_real(cost) or cost < 0):
        return f"mean_cost must be null or finite and >= 0, got {cost!r}"
    if not is_int(record["inconsistencies"]) or record["inconsistencies"] < 0:
        return f"inconsistencies must be an integer >= 0, got {record['inconsistencies']!r}"
    share = record["containment"]
    if (not isinstance(share, list) or len(share) not in (0, CONTAINMENT_LENGTH)
            or not all(_is_real(v) and 0 <= v <= 1 for v in share)):
        return (f"containment must be [] or {CONTAINMENT_LENGTH} shares in [0, 1], got "
                f"{share!r:.80}")
    return None


def validate_record(job: EpisodeJob, record) -> dict:
    """Check that ``record`` is a complete, plausible record of ``job``.

    Returns the record; raises ``ValueError`` naming the first offending field otherwise.
    Checked: a dict with exactly :data:`RECORD_FIELDS`; its own job key, entry, cell, variant
    and seed; per-axis RMSEs of length 3, finite, ≥ 0; finite non-negative torques, TV and
    compute time; saturation in [0, 1]; ``1 ≤ length ≤`` the environment's episode steps,
    and a full episode unless ``failed`` (which must agree with ``termination``);
    ``0 ≤ return ≤ length`` (every reward is in [0, 1]); containment shares in [0, 1].  The
    argument order is that of ``experiments.campaign``'s ``validate(job, record)``.
    """
    why = _schema_problem(job, record) or _metrics_problem(record)
    if why is None:
        why = _episode_problem(record, episode_steps(job)) or _diagnostics_problem(record)
    if why is not None:
        raise ValueError(f"record of {job.key}: {why}")
    return record


def read_record(path: Path, job: EpisodeJob, validate: Callable = validate_record) -> dict | None:
    """The valid record of ``job`` at ``path``, or None (the job must run).

    An invalid record — unreadable, not JSON, failing ``validate``, or a directory in its
    place — is reported on stderr by path and moved aside to ``<path>.invalid[-k]`` (nothing
    is deleted), so that the re-run can write its record there.
    """
    if not path.exists():
        return None
    try:
        if path.is_dir():
            raise ValueError("a directory is in its place")
        return validate(job, json.loads(path.read_text()))
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        aside = path.with_name(path.name + ".invalid")
        k = 1
        while aside.exists():
            aside, k = path.with_name(f"{path.name}.invalid-{k}"), k + 1
        os.replace(path, aside)
        print(f"invalid record {path}: {exc}; moved to {aside.name}, re-running",
              file=sys.stderr)
        return None


# ----------------------------------------------------------------------------- runner
def run_job(job: EpisodeJob, make_policy: Callable, *, true_state: bool = False) -> dict:
    """Run one episode (in a worker) and return its record.

    ``make_policy(job, env)`` builds the policy.  ``true_state=True`` hands it the
    simulator's state (``run_episode(..., true_state=True)``): the study decides, for its
    oracle entries only.  A policy with a filter box (``MPCPolicy``) has its box held
    against the true state at every step (the record's ``containment``).
    """
    from controllers.policies import MPCPolicy

    env = job.make_env()
    try:
        policy = make_policy(job, env)
        if true_state:
            return make_record(job, run_episode(env, policy, seed=job.seed, true_state=True))
        if isinstance(policy, MPCPolicy):
            episode = containment_episode(env, policy, seed=job.seed)
            return make_record(job, episode["record"], episode)
        return make_record(job, run_episode(env, policy, seed=job.seed))
    finally:
        env.close()
