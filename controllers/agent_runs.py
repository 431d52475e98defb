"""What a trained agent's run directory holds: one reader per run format, each returning the
same frozen :class:`AgentRun`, which :meth:`controllers.agents.AgentPolicy.from_run` loads.

Two formats, both RL Zoo's layout (``<env_id>.zip``, ``<env_id>/vecnormalize.pkl``,
``<env_id>/config.yml``, ``<env_id>/args.yml``):

* a run of ``experiments.train`` (or ``experiments.zoo``): ``metadata.json`` says
  ``"format": "rl-zoo"`` and records the training (algorithm, framework, environment, frame
  stack, normalisation, a residual agent's MPC) — :func:`read_project_run`;
* a run of ``rl_zoo3.train`` itself (no ``metadata.json``): read from its ``args.yml`` and
  ``config.yml`` — :func:`read_zoo_run`.

The format of pkm-track 0.1 (``model.zip`` + ``normalization.json``) is read no more: such a
run is refused with a message saying how to convert it (the one 0.1 agent kept as a test
fixture was converted, ``tests/data/agents-0.1``).  The algorithm tables live here, so that
the reader needs nothing of the policy module.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["AgentRun", "read_run", "evaluated_id", "read_project_run", "read_zoo_run", "ALGORITHMS",
           "JAX_ALGORITHMS", "FRAMEWORKS", "RESIDUAL_MPC", "REFERENCE_RESIDUAL_MPC",
           "RESIDUAL_BASES", "PADDINGS"]

#: Algorithms by their RL Zoo names -> (module, class).  ``residual`` is SAC learning a
#: correction of the MPC; ``ppo_lstm``, ``tqc`` and ``crossq`` come from sb3-contrib.
ALGORITHMS = {
    "ppo": ("stable_baselines3", "PPO"),
    "sac": ("stable_baselines3", "SAC"),
    "td3": ("stable_baselines3", "TD3"),
    "residual": ("stable_baselines3", "SAC"),
    "residual_ref": ("stable_baselines3", "SAC"),
    "ppo_lstm": ("sb3_contrib", "RecurrentPPO"),
    "tqc": ("sb3_contrib", "TQC"),
    "crossq": ("sb3_contrib", "CrossQ"),
}
#: The same algorithms in sbx (JAX; the optional ``jax`` extra): several times faster for
#: the off-policy learners on a CPU (measured here, 64x64 networks, one thread: SAC ~400
#: against ~70 steps/s, TQC ~200 against ~27).  Runs record their framework.
JAX_ALGORITHMS = {"ppo": "PPO", "sac": "SAC", "td3": "TD3", "tqc": "TQC", "crossq": "CrossQ",
                  "residual": "SAC", "residual_ref": "SAC"}
#: Frameworks of a run (``metadata.json``'s ``framework``).
FRAMEWORKS = ("torch", "jax")
#: The MPC under the residual agent: the paper's positional algorithm with the point
#: estimate (Exp. 1), the cheapest variant that tracks the default machine well.
RESIDUAL_MPC = {"algorithm": "positional", "estimate": "point"}
#: The MPC under ``residual_ref``: the reference policy (incremental, point estimate) with its
#: increment taken from its own last output, so that the correction added after it is not
#: integrated away as a disturbance (``MPCPolicy(increment_from="planned")``).
REFERENCE_RESIDUAL_MPC = {"algorithm": "incremental", "estimate": "point",
                          "increment_from": "planned"}
#: Residual algorithms and the MPC each corrects.
RESIDUAL_BASES = {"residual": RESIDUAL_MPC, "residual_ref": REFERENCE_RESIDUAL_MPC}
#: How a new episode's frame stack starts (``metadata.json``'s ``frame_padding``):
#: ``"reset"``, the first observation repeated (Gymnasium's ``FrameStackObservation``, every
#: run since 0.2), or ``"zero"`` (SB3's ``VecFrameStack``, pkm-track 0.1's runs).
PADDINGS = ("reset", "zero")


@dataclass(frozen=True)
class AgentRun:
    """A run directory, read: everything :meth:`~controllers.agents.AgentPolicy.from_run`
    needs, checked field by field (``ValueError`` naming the file and the field).

    ``metadata_path`` is the file the description came from (``metadata.json``, or RL Zoo's
    ``args.yml``); ``normalization`` the ``vecnormalize.pkl`` to normalise observations with
    (None: raw observations); ``mpc`` a residual agent's ``MPCPolicy`` arguments and
    ``residual_scale`` its scale (None otherwise).
    """

    path: Path
    metadata_path: Path
    algo: str
    framework: str
    env_id: str
    model_path: Path
    frame_stack: int = 1
    frame_padding: str = "reset"
    normalization: Path | None = None
    residual_scale: float | None = None
    seed: object = None
    env_kwargs: dict = field(default_factory=dict, hash=False)
    mpc: dict | None = field(default=None, hash=False)

    @property
    def residual(self) -> bool:
        return self.algo in RESIDUAL_BASES

    @property
    def name(self) -> str:
        return f"{self.algo}-seed{self.seed if self.seed is not None else '?'}"


def read_run(run_dir: str | Path) -> AgentRun:
    """The run at ``run_dir``, by its format: :func:`read_project_run` where there is a
    ``metadata.json``, else :func:`read_zoo_run`; a pkm-track 0.1 run is refused saying so."""
    run_dir = Path(run_dir)
    if (run_dir / "metadata.json").is_file():
        return read_project_run(run_dir)
    if (run_dir / "model.zip").is_file() and (run_dir / "normalization.json").is_file():
        raise ValueError(
            f"{run_dir} is a run of pkm-track 0.1 (model.zip + normalization.json), a format "
            "load_agent reads no more: rename model.zip to <env_id>.zip, save the statistics "
            "as SB3's <env_id>/vecnormalize.pkl and write metadata.json with \"format\": "
            "\"rl-zoo\" and \"frame_padding\": \"zero\" (tests/data/agents-0.1 is such a "
            "conversion)")
    zoo = read_zoo_run(run_dir)
    if zoo is None:
        raise ValueError(f"agent checkpoint incomplete: {run_dir / 'metadata.json'} is missing")
    return zoo


def evaluated_id(env_id):
    """The id an agent trained on ``env_id`` is evaluated on: a deprecated pkm-track ``-v0``
    id becomes its ``-v1`` (the same environment, :func:`pkm_env.current_id`); others stay."""
    from pkm_env import current_id

    try:
        return current_id(env_id)
    except ValueError:
        return env_id


def _bad(meta_path: Path, meta: dict):
    def bad(name: str, why: str) -> ValueError:
        return ValueError(f"agent metadata {meta_path}: field {name!r} {why}, "
                          f"got {meta.get(name, '<missing>')!r}")
    return bad


def read_project_run(run_dir: Path) -> AgentRun:
    """A run of ``experiments.train``: its ``metadata.json`` (``"format": "rl-zoo"``)."""
    meta_path = run_dir / "metadata.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"agent metadata {meta_path} is corrupt: {exc!r}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"agent metadata {meta_path} is corrupt: not a JSON object")
    bad = _bad(meta_path, meta)
    if meta.get("format") != "rl-zoo":
        raise bad("format", "must be 'rl-zoo' (RL Zoo's layout; pkm-track 0.1's own format "
                  "is read no more)")
    return _describe(run_dir, meta_path, meta)


def _describe(run_dir: Path, meta_path: Path, meta: dict) -> AgentRun:
    """The :class:`AgentRun` of a metadata mapping in RL Zoo's layout, every field checked."""
    bad = _bad(meta_path, meta)
    env_id = meta.get("env_id")
    if not isinstance(env_id, str) or meta.get("model") != f"{env_id}.zip":
        raise bad("model", "must be '<env_id>.zip' in the rl-zoo format")
    model_path = run_dir / meta["model"]
    if not model_path.is_file():
        raise ValueError(f"agent checkpoint incomplete: {model_path} is missing")
    algo = meta.get("algo")
    if not isinstance(algo, str) or algo not in ALGORITHMS:
        raise bad("algo", f"must be one of {sorted(ALGORITHMS)}")
    stats = run_dir / env_id / "vecnormalize.pkl"
    frame_stack, padding, normalize = _observation_fields(meta, stats, bad)
    env_kwargs = meta.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise bad("env_kwargs", "must be an object of environment arguments")
    residual_scale, mpc = _residual_fields(meta, algo, bad)
    return AgentRun(path=run_dir, metadata_path=meta_path, algo=algo,
                    framework=_framework(meta, algo, model_path, bad), env_id=env_id,
                    model_path=model_path, frame_stack=frame_stack, frame_padding=padding,
                    normalization=stats if normalize else None, residual_scale=residual_scale,
                    seed=meta.get("seed"), env_kwargs=dict(env_kwargs), mpc=mpc)


def _observation_fields(meta: dict, stats: Path, bad) -> tuple[int, str, bool]:
    """``frame_stack``, ``frame_padding`` and ``normalize``, checked (a ``normalize: false``
    beside a ``vecnormalize.pkl`` is a contradiction, not a choice)."""
    frame_stack = meta.get("frame_stack", 1)
    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
        raise bad("frame_stack", "must be a positive integer")
    padding = meta.get("frame_padding", "reset")
    if padding not in PADDINGS:
        raise bad("frame_padding", f"must be one of {PADDINGS}")
    normalize = meta.get("normalize", False)
    if not isinstance(normalize, bool):
        raise bad("normalize", "must be true or false")
    if not normalize and stats.exists():
        raise bad("normalize", f"is false but {stats} exists (an agent trained with "
                  "normalisation would be fed raw observations)")
    return frame_stack, padding, normalize


def _residual_fields(meta: dict, algo: str, bad) -> tuple[float | None, dict | None]:
    """A residual agent's ``residual_scale`` and ``mpc`` (None, None for other agents)."""
    if algo not in RESIDUAL_BASES:
        return None, None
    scale = meta.get("residual_scale")
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not 0 < scale <= 1:
        raise bad("residual_scale", "must be a number in (0, 1] for a residual agent")
    mpc = meta.get("mpc", RESIDUAL_BASES[algo])
    if not isinstance(mpc, dict):
        raise bad("mpc", "must be an object of MPCPolicy arguments")
    return float(scale), mpc


def read_zoo_run(run_dir: Path) -> AgentRun | None:
    """A run of ``rl_zoo3.train`` itself (``<env>.zip``, ``<env>/args.yml``,
    ``<env>/config.yml``, no ``metadata.json``), or None if ``run_dir`` is not one.  A
    ``frame_stack`` in its ``config.yml`` (Zoo's ``VecFrameStack``, outside ``VecNormalize``)
    is refused: train on a ``*Error-v1`` id, which stacks inside the env."""
    import yaml

    from pkm_env.wrappers import DEFAULT_FRAME_STACK, ERROR_IDS

    candidates = [p for p in run_dir.glob("*/args.yml")
                  if (run_dir / f"{p.parent.name}.zip").is_file()]
    if len(candidates) != 1:
        return None
    args_path = candidates[0]
    env_id = args_path.parent.name
    loader = _zoo_loader()
    try:
        args = yaml.load(args_path.read_text(), Loader=loader)  # noqa: S506 - safe subclass
        config = yaml.load((args_path.parent / "config.yml").read_text(), Loader=loader)  # noqa: S506
    except (OSError, ValueError, TypeError, yaml.YAMLError) as exc:
        raise ValueError(f"RL Zoo run {args_path.parent}: cannot read args.yml/config.yml: "
                         f"{exc}") from exc
    if not isinstance(args, dict) or not isinstance(config, dict):
        raise ValueError(f"RL Zoo run {args_path.parent}: args.yml/config.yml are not mappings")
    if "frame_stack" in config:
        raise ValueError(f"RL Zoo run {args_path.parent}: config.yml has frame_stack "
                         "(VecFrameStack outside VecNormalize), which load_agent does not "
                         "rebuild; train on a *Error-v1 id, which stacks inside the env")
    env_kwargs = args.get("env_kwargs") or {}
    stacked = evaluated_id(env_id) in ERROR_IDS
    stack = int(env_kwargs.get("frame_stack", DEFAULT_FRAME_STACK)) if stacked else 1
    return _describe(run_dir, args_path, {
        "format": "rl-zoo", "model": f"{env_id}.zip", "algo": args.get("algo"),
        "env_id": env_id, "env_kwargs": env_kwargs, "seed": args.get("seed"),
        "normalize": bool(config.get("normalize", False)), "frame_stack": stack})


#: The policy modules' algorithm part (``stable_baselines3.<part>.policies``) of the classes
#: whose policy module does not carry their name (the others: the class name lower-cased).
_POLICY_MODULE_PARTS = {"PPO": "common", "RecurrentPPO": "common.recurrent"}


def _saved_policy(model_path: Path) -> tuple[str, str] | None:
    """``(package, algorithm part)`` of the policy module a saved model's ``data`` names
    (``sbx.sac.policies`` -> ``("sbx", "sac")``); None if it does not say (the loader itself
    reports a corrupt zip)."""
    try:
        with zipfile.ZipFile(model_path) as archive:
            module = json.loads(archive.read("data"))["policy_class"]["__module__"]
        package, part = module.removesuffix(".policies").split(".", 1)
    except Exception:  # noqa: BLE001 - any unreadable entry: no evidence either way
        return None
    return package, part


def _framework(meta: dict, algo: str, model_path: Path, bad) -> str:
    """The run's framework: the metadata's (``torch`` if absent and the model does not say),
    checked against the policy class the saved model holds, as its ``algo``."""
    saved = _saved_policy(model_path)
    default = "jax" if saved is not None and saved[0] == "sbx" else "torch"
    framework = meta.get("framework", default)
    if framework not in FRAMEWORKS:
        raise bad("framework", f"must be one of {FRAMEWORKS}")
    if saved is None:
        return framework
    if framework == "jax":
        expected = ("sbx", JAX_ALGORITHMS.get(algo, algo).lower())
    else:
        package, name = ALGORITHMS[algo]
        expected = (package, _POLICY_MODULE_PARTS.get(name, name.lower()))
    if (saved[0] == "sbx") != (expected[0] == "sbx"):
        raise bad("framework", f"does not match the model {model_path.name}, an "
                  f"{'sbx (jax)' if saved[0] == 'sbx' else 'SB3 (torch)'} model")
    if saved != expected:
        raise bad("algo", f"does not match the model {model_path.name}, whose policy is "
                  f"{saved[0]}.{saved[1]}'s")
    return framework


def _zoo_loader():
    """A YAML loader for RL Zoo's files, which hold ``OrderedDict``s
    (``!!python/object/apply``): it builds those and nothing else (``yaml.UnsafeLoader``, what
    RL Zoo uses, would run arbitrary code).  pyyaml is imported lazily (the ``rl`` extra)."""
    import yaml

    class ZooLoader(yaml.SafeLoader):
        pass

    def ordered_dict(loader, node):
        (pairs,) = loader.construct_sequence(node, deep=True)
        return {k: v for k, v in pairs}

    ZooLoader.add_constructor(
        "tag:yaml.org,2002:python/object/apply:collections.OrderedDict", ordered_dict)
    return ZooLoader
