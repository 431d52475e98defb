"""What the board ranks: its tracks, the built-in entries (:mod:`controllers.registry`), the
committed agents, and a user's ``--policy``; building any of them for an episode."""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import json
import re
import sys
from pathlib import Path

from controllers import families, registry
from experiments.tracks import TRACKS
from pkm_env.knobs import KNOBS

#: Episodes per track and seed of a full board.
EPISODES = 20
#: Labels of the committed agents of the first campaign (folders of ``--agents``); any other
#: folder is described from its runs' metadata alone (:func:`description`).
AGENT_NAMES = {"ppo": "PPO", "sac": "SAC", "td3": "TD3", "residual": "residual SAC on MPC"}

#: The reference policy (``MPCPolicy``'s defaults): score 100 on every track, the row a
#: ``--policy`` board shows beside the user's entry.
REFERENCE = "mpc-incremental-set-point"

#: ``algo`` of the agents that learn a correction of an MPC (``experiments.train``).
RESIDUAL_ALGOS = ("residual", "residual_ref")
#: ``algo`` of the agents with a recurrent policy.
MEMORY_ALGOS = ("ppo_lstm",)

#: Built-in entries, the registry's: canonical name -> (description, factory(env, seed)).
#: Old names are aliases (:func:`canonical`); this view holds the canonical names only.
BUILTIN = {s.name: (s.description, s.factory) for s in registry.entries()}
#: The built-in entries of the default board: the registry's but its research entries
#: (``PolicySpec.board``), which run when ``--entries`` names them.
DEFAULT_BUILTIN = tuple(s.name for s in registry.entries() if s.board)

#: The prefix of a user's ``--policy`` entry (``user:<spec>``).
USER = "user:"


def canonical(entry: str) -> str:
    """The canonical name of a built-in entry or of one of its aliases (old names); any other
    name (an agent, ``user:...``, an unknown name) unchanged."""
    try:
        return registry.canonical_name(entry)
    except ValueError:
        return entry


def is_builtin(entry: str) -> bool:
    """Whether ``entry`` is a built-in entry under its canonical name or an alias."""
    return canonical(entry) in BUILTIN


def is_oracle(entry: str) -> bool:
    """Whether ``entry`` is one of the registry's privileged ``oracle`` entries — the only
    entries whose episodes the board runs with the true state
    (:func:`experiments.evaluation.run_episode`'s ``true_state``).  An agent or a user's
    ``--policy`` never is, whatever its name or methods."""
    return is_builtin(entry) and registry.is_oracle(canonical(entry))


def same_entry(a: str, b: str) -> bool:
    """Whether two names denote the same entry (one may be an alias of the other)."""
    return canonical(a) == canonical(b)


def find_entry(rows, entry: str) -> str | None:
    """The key of ``rows`` that names ``entry`` (itself or an alias), or None: boards written
    before the naming grammar hold the old names."""
    if entry in rows:
        return entry
    return next((name for name in rows if same_entry(name, entry)), None)


def _run_folders(folder: Path) -> list[Path]:
    """The run directories of one agent folder: ``<env>_<n>`` (RL Zoo's layout,
    ``experiments.train``) or ``seed<k>`` (earlier runs); hidden folders (a training run's
    staging folder) and files are not runs."""
    return sorted(p for p in folder.glob("[!.]*") if p.is_dir() and (
        re.fullmatch(r"seed\d+", p.name) or re.fullmatch(r".+_\d+", p.name)))


def discover_agents(agent_dir: Path) -> dict[str, list[Path]]:
    """Committed agents by entry name: every sub-folder ``<agent_dir>/<name>/`` that holds run
    directories (:func:`_run_folders`), whatever its name (``ppo``, ``ppo-filtered``,
    ``tqc-filtered``, ``residual-ref``, ...); the entry is named after the folder.

    Raises ``ValueError`` if a folder is itself a run (copied one level too high), which would
    otherwise be silently left out, or if its name is that of a built-in entry (or an old
    name of one), which the agent would shadow."""
    found: dict[str, list[Path]] = {}
    folders = sorted(p for p in Path(agent_dir).glob("[!.]*") if p.is_dir())
    for folder in folders:
        if (folder / "metadata.json").is_file() or any(folder.glob("*.zip")):
            raise ValueError(f"{folder} holds a run's files itself: a run goes in a "
                             f"folder of its own, {folder}/<env>_<seed + 1>/")
        runs = _run_folders(folder)
        if not runs:
            continue
        if is_builtin(folder.name) or folder.name.startswith(USER):
            raise ValueError(f"agent folder {folder}: {folder.name!r} is the name of a "
                             "built-in entry; rename the folder")
        found[folder.name] = runs
    return found


def run_metadata(run: Path) -> dict:
    """``metadata.json`` of an agent run, or ``{}`` if it has none or it is unreadable (a run
    of an earlier layout, or a folder being trained into: described by its name alone)."""
    try:
        meta = json.loads((Path(run) / "metadata.json").read_text())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def agent_family(meta: dict) -> str:
    """The family of an agent run from its metadata (``experiments.train``): a learned
    correction of an MPC is *residual RL*, a recurrent policy *RL with memory*, a policy on
    the filter's estimate *RL with estimator*, any other *model-free RL*."""
    if meta.get("algo") in RESIDUAL_ALGOS:
        return "residual RL"
    if meta.get("algo") in MEMORY_ALGOS:
        return "RL with memory"
    if meta.get("observation") == "filtered":
        return "RL with estimator"
    return "model-free RL"


def agent_summary(name: str, runs: list[Path]) -> dict:
    """What the runs of one agent folder are: ``{"algo", "observation", "timesteps", "seeds",
    "family", "env_id", "env_kwargs", "framework"}`` from their metadata (``env_id`` and
    ``env_kwargs``: what it was trained on).  A folder without metadata is read by its name
    (``AGENT_NAMES``' folders: ``residual`` is residual RL).

    Raises ``ValueError`` if the runs disagree on ``algo``, ``observation``, the training
    environment or the framework: one row of the board aggregates the training seeds of one
    configuration."""
    metas = [run_metadata(run) for run in runs]
    fallback = name if name in AGENT_NAMES else None
    fields = {
        "algo": {m.get("algo", fallback) for m in metas},
        "observation": {m.get("observation") for m in metas},
        "env_id": {m.get("env_id") for m in metas},
        # Runs written before these fields were recorded trained with neither.
        "env_kwargs": {json.dumps(m.get("env_kwargs") or {}, sort_keys=True) for m in metas},
        "framework": {m.get("framework", "torch") if m else None for m in metas},
    }
    for field, values in fields.items():
        if len(values) > 1:
            raise ValueError(f"agent folder {name!r}: its runs differ in {field} "
                             f"{sorted(map(str, values))}; one folder holds the training "
                             "seeds of one configuration")
    (algo,), (observation,), (env_id,), (env_kwargs,), (framework,) = fields.values()
    return {"algo": algo, "observation": observation,
            "timesteps": sorted({m["timesteps"] for m in metas if "timesteps" in m}),
            "seeds": len(runs), "family": agent_family({"algo": algo,
                                                        "observation": observation}),
            "env_id": env_id, "env_kwargs": json.loads(env_kwargs), "framework": framework}


#: Training-environment arguments that change the simulated machine or its measurement
#: (``PKMTrackEnv``'s model-mismatch and robustness knobs): an agent trained with none of
#: them met only the nominal machine.
MACHINE_ARGUMENTS = ("robot_params", "mass_mismatch", *KNOBS)


def training_conditions(info: dict) -> str:
    """What an agent of :func:`agent_summary` was trained on, e.g. ``PKMTrackRandomFiltered-v1
    (filter=sound): random references, the nominal machine``."""
    env_id, kwargs = info.get("env_id"), info.get("env_kwargs") or {}
    if not env_id:
        return "training environment not recorded"
    args = ", ".join(f"{k}={v}" for k, v in sorted(kwargs.items()))
    text = f"{env_id}" + (f" ({args})" if args else "")
    references = "random references" if "Random" in env_id else "the paper's reference"
    changed = sorted(set(kwargs) & set(MACHINE_ARGUMENTS))
    machine = (f"a machine changed by {', '.join(changed)}" if changed
               else "the nominal machine (no randomised masses)")
    return f"{text}: {references}, {machine}"


def _steps(n: int) -> str:
    """A step budget in the README's notation: 2e6, 3e5, 1.5e5 (exact below 1000)."""
    if n < 1000:
        return str(n)
    mantissa, exponent = f"{n:.2e}".split("e")
    return f"{float(mantissa):g}e{int(exponent)}"


def describe_agent(name: str, info: dict) -> str:
    """One line on an agent from :func:`agent_summary`, e.g. ``PPO (ppo, tracking_error
    observation, 2e6 steps × 5 seeds, torch; trained on PKMTrackRandomError-v1: random
    references, the nominal machine (no randomised masses))``."""
    parts = [info["algo"] or "unknown algo"]
    if info["observation"]:
        parts.append(f"{info['observation']} observation")
    steps = "/".join(_steps(n) for n in info["timesteps"]) or "?"
    seeds = info["seeds"]
    parts.append(f"{steps} steps × {seeds} seed{'s' if seeds != 1 else ''}")
    if info.get("framework"):
        parts.append(info["framework"])
    trained = f"; trained on {training_conditions(info)}" if info.get("env_id") else ""
    return f"{AGENT_NAMES.get(name, name)} ({', '.join(parts)}{trained})"


def description(entry: str, agents: dict[str, list[Path]] | None = None) -> str:
    """One line on an entry: the registry's description, an agent's from its runs' metadata
    (``agents``: :func:`discover_agents`), or the name."""
    if is_builtin(entry):
        return BUILTIN[canonical(entry)][0]
    if agents and entry in agents:
        return describe_agent(entry, agent_summary(entry, agents[entry]))
    return AGENT_NAMES.get(entry, entry)


def family_of(entry: str, agents: dict[str, list[Path]] | None = None) -> str:
    """The family label of an entry (one of :data:`controllers.families.LABELS`): a built-in
    entry's from the registry, a user's ``--policy`` is ``user``, an agent's from its
    runs' metadata (``agents``: :func:`discover_agents`); an agent not in ``agents`` (a board
    read without its run folders) is taken for a model-free one unless its name says
    residual."""
    if is_builtin(entry):
        family = registry.spec(entry).family
        return families.label(family)
    if entry.startswith(USER):
        return families.USER
    if agents and entry in agents:
        return agent_summary(entry, agents[entry])["family"]
    return agent_family({"algo": entry if entry in AGENT_NAMES else None})


#: The files of a run folder that are about the run, not part of it (its model card,
#: ``python -m experiments.zoo cards``): writing one never makes the board re-run the agent.
RUN_DOCUMENTS = ("README.md",)


def agent_digest(run_dir: Path) -> str:
    """12 hex digits of SHA-256 over every file of an agent's run directory (names and bytes)
    but its :data:`RUN_DOCUMENTS`: what its cached records were computed from."""
    h = hashlib.sha256()
    files = (p for p in Path(run_dir).rglob("*")
             if p.is_file() and p.relative_to(run_dir).as_posix() not in RUN_DOCUMENTS)
    for path in sorted(files):
        h.update(path.relative_to(run_dir).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:12]


# ----------------------------------------------------------------------------- user policy
#: Packages whose modules are never a user policy's sources: this project's own.
PROJECT_PACKAGES = ("pkm_env", "controllers", "experiments")


def _library_roots() -> list[Path]:
    """Folders of installed and standard-library code (site-packages, the stdlib)."""
    import site
    import sysconfig

    roots = {sysconfig.get_paths()[k] for k in ("stdlib", "platstdlib", "purelib", "platlib")}
    roots.update(site.getsitepackages() if hasattr(site, "getsitepackages") else [])
    roots.add(site.getusersitepackages() if hasattr(site, "getusersitepackages") else "")
    return [Path(r).resolve() for r in roots if r]


def user_modules(modules=None) -> list[Path]:
    """The source files of the imported modules that are the user's: outside the standard
    library, site-packages and this project's packages (``modules``: default
    ``sys.modules``).  In a fresh worker that imported a ``--policy`` factory and built the
    policy, these are the files it depends on (its helper modules too)."""
    roots = _library_roots()
    project = [Path(__file__).resolve().parents[2] / name for name in PROJECT_PACKAGES]
    found = set()
    for module in list((sys.modules if modules is None else modules).values()):
        file = getattr(module, "__file__", None)
        if not file or not str(file).endswith(".py"):
            continue
        path = Path(file).resolve()
        if "site-packages" in path.parts or "dist-packages" in path.parts:
            continue
        if any(path.is_relative_to(r) for r in roots + project):
            continue
        if path.is_file():
            found.add(path)
    return sorted(found)


#: What a ``--policy`` may be, for the messages that refuse one.
POLICY_FORMS = ("package.module:factory, path/to/file.py:factory, or a path to an SB3 model "
                "file or training run")


def split_policy_spec(spec: str) -> tuple[str, str]:
    """``(module or file, factory name)`` of a factory spec: ``package.module:factory`` or
    ``path/to/file.py:factory`` (a file's path may hold ``:``, so the last one splits it);
    ``ValueError`` naming the forms otherwise."""
    where, sep, attr = spec.rpartition(":") if ".py:" in spec else spec.partition(":")
    if not sep or not where or not attr or not attr.isidentifier():
        raise ValueError(f"--policy {spec!r}: expected {POLICY_FORMS}")
    return where, attr


def _module_from_file(path: Path):
    """Import a policy file as a module of its own name (``pkm_user_<stem>_<hash>``: two
    files of one name never collide), its folder on ``sys.path`` first for its sibling
    modules, as ``python path/to/file.py`` would have it.  Importing it again returns the
    module already imported."""
    path = path.resolve()
    stem = re.sub(r"\W", "_", path.stem)
    name = f"pkm_user_{stem}_{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"
    if name in sys.modules:
        return sys.modules[name]
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # before running it: dataclasses and pickle look it up
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def import_factory(spec: str):
    """``(module, factory)`` of a factory spec (:func:`split_policy_spec`), imported in this
    process; ``ValueError`` with the form, the folder and the cause for a spec that cannot
    be imported or whose factory is missing or not callable.  Anything the user's module
    raises while it is imported propagates (it is their error, with their traceback)."""
    where, attr = split_policy_spec(spec)
    if where.endswith(".py"):
        path = Path(where)
        if not path.is_file():
            raise ValueError(f"--policy {spec!r}: no file {path.resolve()}")
        module = _module_from_file(path)
    else:
        try:
            module = importlib.import_module(where)
        except ModuleNotFoundError as exc:
            raise ValueError(
                f"--policy {spec!r}: cannot import it ({exc}): a module must be importable "
                f"from the working directory {Path.cwd()} or PYTHONPATH; a file elsewhere is "
                f"given by its path, path/to/file.py:{attr}") from None
    factory = getattr(module, attr, None)
    if factory is None:
        raise ValueError(f"--policy {spec!r}: {where} has no {attr}")
    if not callable(factory):
        raise ValueError(f"--policy {spec!r}: {attr} is not callable")
    return module, factory


def _user_source_files(spec: str) -> list[Path]:
    """The files a user policy's cache depends on: every file of a run directory, the model
    file, or the factory's source file and the user modules its module imports (for the
    complete set, imported in a worker: :func:`probe_user_policy`)."""
    path = Path(spec)
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file())
    if path.exists():
        return [path]
    module, factory = import_factory(spec)
    attr = split_policy_spec(spec)[1]
    try:
        source = inspect.getsourcefile(inspect.unwrap(factory))
    except TypeError:  # not a function or class (e.g. a functools.partial)
        source = None
    source = source or getattr(module, "__file__", None)
    if source is None:
        raise ValueError(f"--policy {spec!r}: cannot find the source file of {attr}")
    # The user modules the factory's module refers to (its helpers), one level deep.
    referenced = {}
    for value in vars(module).values():
        name = value.__name__ if inspect.ismodule(value) else getattr(value, "__module__", None)
        if isinstance(name, str) and name in sys.modules:
            referenced[name] = sys.modules[name]
    return sorted({Path(source).resolve(), *user_modules(referenced)})


def user_digest(spec: str, options: str = "", sources: list | None = None) -> str:
    """12 hex digits of SHA-256 over the user policy's source file(s) (``sources``, default
    :func:`_user_source_files`), the spec and its keyword arguments: the cache key of its
    records.  For a run directory the files' paths inside it count too."""
    h = hashlib.sha256()
    h.update(spec.encode())
    h.update(b"\0" + options.encode())
    paths = [Path(p) for p in (_user_source_files(spec) if sources is None else sources)]
    base = Path(spec) if Path(spec).is_dir() else None
    for path in paths:
        name = path.relative_to(base).as_posix() if base is not None and path.is_relative_to(
            base) else path.name
        h.update(b"\0" + name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:12]


class ProbeJob:
    """Load a ``--policy`` once, in a worker (:func:`probe_user_policy`)."""

    def __init__(self, spec: str, options: str, track: str):
        self.spec, self.options, self.track = spec, options, track

    @property
    def key(self) -> str:
        return f"probe/{self.spec}"


def probe_user_policy(job: ProbeJob) -> dict:
    """Import and build a ``--policy`` (in a worker: user code never runs in the driver) and
    step it once; returns ``{"usage": message}`` for a spec that cannot be imported,
    ``{"error": message}`` for a policy that cannot be built or stepped, else ``{"sources":
    [the files its records depend on]}``."""
    import gymnasium as gym

    import pkm_env  # noqa: F401  (registers the environments)

    spec = job.spec
    if not Path(spec).exists():
        try:
            import_factory(spec)
        except ValueError as exc:
            return {"usage": str(exc)}
        except ImportError as exc:  # the user's module imports something missing
            return {"usage": f"--policy {spec!r}: cannot import it ({exc})"}
    env_id, env_kwargs, seed = TRACKS[job.track]
    with gym.make(env_id, **env_kwargs) as env:
        try:
            policy = load_user_policy(spec, env, json.loads(job.options) if job.options
                                      else None)
            obs, _ = env.reset(seed=seed)
            import numpy as np

            out = policy.predict(obs, state=None, episode_start=np.array([True]),
                                 deterministic=True)
        except ValueError as exc:
            return {"error": str(exc)}
        if not (isinstance(out, tuple) and len(out) == 2):
            return {"error": f"--policy {spec!r}: predict must return (action, state) like "
                             f"stable-baselines3, got {type(out).__name__}"}
    if Path(spec).exists():
        sources = _user_source_files(spec)
    else:
        sources = sorted({*_user_source_files(spec), *user_modules()})
    return {"sources": [str(p) for p in sources]}


#: Policy objects handed over in this process (:func:`experiments.leaderboard.api.evaluate`),
#: by their spec ``in-process:<name>``: loading that spec returns the object itself, so that
#: its episodes run through the board's own :func:`~experiments.leaderboard.records.run_job`.
IN_PROCESS: dict[str, object] = {}


def load_user_policy(spec: str, env, kwargs: dict | None = None):
    """``package.module:factory`` or ``path/to/file.py:factory`` (called as
    ``factory(env, **kwargs)``) or a path to an SB3 model or run; ``ValueError`` if it
    cannot be loaded or has no ``predict``.  A spec of :data:`IN_PROCESS` is its object."""
    if spec in IN_PROCESS:
        return IN_PROCESS[spec]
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
    _, factory = import_factory(spec)
    policy = factory(env, **(kwargs or {}))
    if not callable(getattr(policy, "predict", None)):
        raise ValueError(f"--policy {spec!r}: the factory returned an object without predict")
    return policy


def make_policy(job, env, agent_dir: Path):
    """The policy of one episode ``job`` (:class:`~experiments.episodes.EpisodeJob`):
    a built-in entry (or an alias) from the registry, a user's ``--policy`` (``job.options``:
    its keyword arguments as JSON), or the agent run ``<agent_dir>/<entry>/<variant>``."""
    if is_builtin(job.entry):
        return registry.make(job.entry, env, job.seed)
    if job.entry.startswith(USER):
        return load_user_policy(job.entry.removeprefix(USER), env,
                                json.loads(job.options) if job.options else None)
    from controllers.agents import load_agent

    return load_agent(agent_dir / job.entry / job.variant, env)
