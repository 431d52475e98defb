"""Hyperparameters of a training run, in RL Zoo's format: read, checked, converted.

``experiments/hyperparams/<algo>.yml`` holds one entry per environment id (or ``default``),
as RL Zoo writes them; :func:`load_hyperparams` reads one, :func:`check_hyperparameters`
validates it (after overrides) before anything is built, :func:`sb3_kwargs` and
:func:`normalize_kwargs` convert it as RL Zoo does (``policy_kwargs`` and ``normalize``
expressions, ``lin_<value>`` schedules, action noise).  :mod:`experiments.train` uses them
(and re-exports them), :mod:`experiments.sweep` checks its grid with them.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

__all__ = ["HYPERPARAMS", "RUN_KEYS", "SCHEDULE_KEYS", "INTEGERS", "NUMBERS",
           "load_hyperparams", "check_hyperparameters", "sb3_kwargs", "normalize_kwargs"]

#: The folder of the RL-Zoo-format hyperparameter files, one per algorithm.
HYPERPARAMS = Path(__file__).parent / "hyperparams"
#: Keys of a hyperparameter entry that configure the run, not the SB3 constructor.
RUN_KEYS = ("n_timesteps", "n_envs", "normalize", "residual_scale")
#: Keys RL Zoo reads as ``lin_<value>`` schedules (``ExperimentManager._preprocess_schedules``).
SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf")


def load_hyperparams(algo: str, env_id: str, directory: Path = HYPERPARAMS) -> dict:
    """The RL-Zoo-format entry for ``env_id`` (or ``default``) of ``<directory>/<algo>.yml``."""
    path = directory / f"{algo}.yml"
    if not path.is_file():
        raise ValueError(f"no hyperparameter file {path}")
    table = yaml.safe_load(path.read_text())
    entry = table.get(env_id, table.get("default"))
    if entry is None:
        raise ValueError(f"{path} has neither {env_id!r} nor 'default'")
    return dict(entry)


def _zoo_value(text):
    """RL Zoo writes ``policy_kwargs`` and ``normalize`` as Python expressions."""
    if not isinstance(text, str):
        return text
    import torch.nn as nn

    return eval(text, {"__builtins__": {}}, {"dict": dict, "nn": nn})  # noqa: S307


def normalize_kwargs(hp: dict) -> dict | None:
    """``VecNormalize`` arguments of an entry's ``normalize`` (None: no normalisation)."""
    value = _zoo_value(hp.get("normalize", False))
    if value is True:
        return {}
    if value is False or value is None:
        return None
    if not isinstance(value, dict):
        raise ValueError(f"normalize must be a boolean or a dict expression, got {value!r}")
    return dict(value)


def _linear_schedule(key: str, text: str):
    """RL Zoo's ``lin_<value>``: ``value`` at the start, decaying linearly to 0 at the end."""
    from stable_baselines3.common.utils import LinearSchedule

    kind, _, value = text.partition("_")
    try:
        start = float(value)
    except ValueError:
        start = float("nan")
    if kind != "lin" or not np.isfinite(start) or start <= 0:
        raise ValueError(f"{key} must be a number or 'lin_<positive number>', got {text!r}")
    return LinearSchedule(start, 0.0, 1.0)


#: Hyperparameters that are whole numbers, and their least value (``gradient_steps=-1``:
#: as many as environment steps; ``sde_sample_freq=-1``: only at the start of a rollout).
INTEGERS = {"batch_size": 1, "n_steps": 1, "n_epochs": 1, "buffer_size": 1, "n_envs": 1,
            "learning_starts": 0, "gradient_steps": -1, "sde_sample_freq": -1,
            "policy_delay": 1, "target_update_interval": 1, "top_quantiles_to_drop_per_net": 0}
#: Hyperparameters that are finite numbers in ``(low, high)`` (``low`` excluded when
#: ``open``); the schedule keys may also be ``lin_<value>``, ``ent_coef`` ``auto[_<value>]``.
NUMBERS = {"learning_rate": (0.0, math.inf, True), "clip_range": (0.0, math.inf, True),
           "clip_range_vf": (0.0, math.inf, True), "max_grad_norm": (0.0, math.inf, True),
           "residual_scale": (0.0, math.inf, True), "n_timesteps": (1.0, math.inf, False),
           "gamma": (0.0, 1.0, False), "gae_lambda": (0.0, 1.0, False),
           "tau": (0.0, 1.0, False), "ent_coef": (0.0, math.inf, False),
           "vf_coef": (0.0, math.inf, False), "noise_std": (0.0, math.inf, False),
           "target_policy_noise": (0.0, math.inf, False),
           "target_noise_clip": (0.0, math.inf, False)}


def _number_text(value) -> bool:
    try:
        float(value)
    except ValueError:
        return False
    return True


def _value_problem(key: str, value) -> str | None:
    """What is wrong with one hyperparameter's value (:data:`INTEGERS`, :data:`NUMBERS`, a
    number written as text), None if nothing."""
    if isinstance(value, str):
        if _number_text(value):
            return (f"is the string {value!r}, not a number (YAML reads 1e-3 without a dot, "
                    "and anything quoted, as text: write 1.0e-3 or !!float 1e-3)")
        allowed = (key in SCHEDULE_KEYS and value.startswith("lin_")) or (
            key == "ent_coef" and (value == "auto" or value.startswith("auto_")))
        if key in INTEGERS or (key in NUMBERS and not allowed):
            return f"must be a number, got {value!r}"
        return None
    if key in INTEGERS and (isinstance(value, bool) or not isinstance(value, int)
                            or value < INTEGERS[key]):
        return f"must be an integer >= {INTEGERS[key]}, got {value!r}"
    if key in NUMBERS and not (key == "clip_range_vf" and value is None):
        low, high, open_low = NUMBERS[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or not (
                math.isfinite(value) and (low < value if open_low else low <= value)
                and value <= high):
            bound = (f"{'>' if open_low else '>='} {low:g}" if high == math.inf
                     else f"in [{low:g}, {high:g}]")
            return f"must be a finite number {bound}, got {value!r}"
    return None


def check_hyperparameters(hp: dict) -> None:
    """Validate a hyperparameter entry (after overrides) before anything is built:
    ``ValueError`` naming the key for a value out of range, a number written as text, a bad
    ``lin_`` schedule, ``policy_kwargs``/``normalize`` expressions that do not evaluate, an
    unknown ``noise_type`` or a ``frame_stack`` (:func:`sb3_kwargs`)."""
    for key, value in hp.items():
        problem = _value_problem(key, value)
        if problem:
            raise ValueError(f"hyperparameter {key} {problem}")
    train_freq = hp.get("train_freq", 1)
    if isinstance(train_freq, list | tuple) and len(train_freq) == 2 \
            and train_freq[1] in ("step", "episode"):
        train_freq = train_freq[0]
    if isinstance(train_freq, bool) or not isinstance(train_freq, int) or train_freq < 1:
        raise ValueError(f"hyperparameter train_freq must be an integer >= 1 or [n, 'step' | "
                         f"'episode'], got {hp['train_freq']!r}")
    try:
        kwargs = sb3_kwargs(hp)
        normalize_kwargs(hp)
    except (NameError, SyntaxError, TypeError, AttributeError) as exc:
        raise ValueError(f"hyperparameters policy_kwargs / normalize do not evaluate: "
                         f"{type(exc).__name__}: {exc}") from None
    if not isinstance(kwargs.get("policy_kwargs", {}), dict):
        raise ValueError(f"hyperparameter policy_kwargs must be a dict expression, got "
                         f"{hp['policy_kwargs']!r}")


def sb3_kwargs(hp: dict) -> dict:
    """The SB3 constructor arguments of a hyperparameter entry (RL Zoo's conversions:
    ``policy_kwargs`` evaluated, ``lin_<value>`` schedules for ``SCHEDULE_KEYS``,
    ``noise_type``/``noise_std`` as action noise).  A
    ``frame_stack`` entry is refused: RL Zoo applies it as ``VecFrameStack`` *outside*
    ``VecNormalize``, which breaks the off-policy replay buffer; stack inside the env
    (``PKMTrackError-v1``'s ``frame_stack`` argument) instead."""
    if "frame_stack" in hp:
        raise ValueError("hyperparameter frame_stack is not supported: the *Error-v1 ids stack "
                         "frames inside the environment (env_kwargs frame_stack)")
    kwargs = {k: v for k, v in hp.items() if k not in RUN_KEYS}
    for key in SCHEDULE_KEYS:
        if isinstance(kwargs.get(key), str):
            kwargs[key] = _linear_schedule(key, kwargs[key])
    if "policy_kwargs" in kwargs:
        kwargs["policy_kwargs"] = _zoo_value(kwargs["policy_kwargs"])
    noise_type, noise_std = kwargs.pop("noise_type", None), kwargs.pop("noise_std", None)
    if noise_type is not None:
        from stable_baselines3.common.noise import NormalActionNoise

        if noise_type != "normal":
            raise ValueError(f"noise_type {noise_type!r} not supported (use 'normal')")
        kwargs["action_noise"] = NormalActionNoise(np.zeros(4), float(noise_std) * np.ones(4))
    return kwargs
