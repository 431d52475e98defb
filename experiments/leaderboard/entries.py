"""What the board ranks: its tracks, the built-in entries (:mod:`controllers.registry`), the
committed agents, and a user's ``--policy``; building any of them for an episode."""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json
import re
import sys
from pathlib import Path

from controllers import registry

#: Tracks: environment id, keyword arguments, first evaluation seed.  Training uses seeds
#: 0-2 (plus their sub-environment offsets) and evaluates at 900 000+: disjoint from these.
TRACKS = {
    "paper": ("PKMTrack-v0", {}, 20_000),
    "heldout": ("PKMTrackRandom-v0", {}, 10_000),
    "mismatch": ("PKMTrack-v0", {"mass_mismatch": 1.2}, 30_000),
}
#: Episodes per track and seed of a full board.
EPISODES = 20
#: Algorithms of the committed agents (folders of ``--agents``) and their labels.
AGENT_NAMES = {"ppo": "PPO", "sac": "SAC", "td3": "TD3", "residual": "residual SAC on MPC"}

#: The anchors of the normalised score (D4RL's convention): 0 = this entry's mean return ...
SCORE_ZERO = "zero"
#: ... and 100 = the reference policy's (``MPCPolicy``'s defaults), which a ``--policy`` board
#: shows beside the user's entry.
REFERENCE = "mpc-incremental-set-point"

#: Built-in entries, the registry's: canonical name -> (description, factory(env, seed)).
#: Old names are aliases (:func:`canonical`); this view holds the canonical names only.
BUILTIN = {s.name: (s.description, s.factory) for s in registry.entries()}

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


def same_entry(a: str, b: str) -> bool:
    """Whether two names denote the same entry (one may be an alias of the other)."""
    return canonical(a) == canonical(b)


def find_entry(rows, entry: str) -> str | None:
    """The key of ``rows`` that names ``entry`` (itself or an alias), or None: boards written
    before the naming grammar hold the old names."""
    if entry in rows:
        return entry
    return next((name for name in rows if same_entry(name, entry)), None)


def description(entry: str) -> str:
    """One line on an entry: the registry's description, an agent's label, or the name."""
    if is_builtin(entry):
        return BUILTIN[canonical(entry)][0]
    return AGENT_NAMES.get(entry, entry)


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


def agent_digest(run_dir: Path) -> str:
    """12 hex digits of SHA-256 over every file of an agent's run directory (names and bytes):
    what its cached records were computed from."""
    h = hashlib.sha256()
    for path in sorted(p for p in Path(run_dir).rglob("*") if p.is_file()):
        h.update(path.relative_to(run_dir).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:12]


# ----------------------------------------------------------------------------- user policy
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


def load_user_policy(spec: str, env, kwargs: dict | None = None):
    """``package.module:factory`` (called as ``factory(env, **kwargs)``) or a path to an SB3
    model or run; ``ValueError`` if it cannot be loaded or has no ``predict``."""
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


def make_policy(job, env, agent_dir: Path):
    """The policy of one episode ``job`` (:class:`~experiments.leaderboard.records.EpisodeJob`):
    a built-in entry (or an alias) from the registry, a user's ``--policy`` (``job.options``:
    its keyword arguments as JSON), or the agent run ``<agent_dir>/<entry>/<variant>``."""
    if is_builtin(job.entry):
        return registry.make(job.entry, env, job.seed)
    if job.entry.startswith(USER):
        return load_user_policy(job.entry.removeprefix(USER), env,
                                json.loads(job.options) if job.options else None)
    from controllers.agents import load_agent

    return load_agent(agent_dir / job.entry / job.variant, env)
