"""Native batched vector environment: many machines stepped in one compiled call."""

from __future__ import annotations

import numba
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numba import typed

from pkm_env import kernels_task as kt
from pkm_env import validation
from pkm_env.params import N_DRIVES
from pkm_env.task import TaskAttributes, TaskConfig, TrackingTask
from pkm_env.task import copy_generator as _copy_generator

__all__ = ["PKMTrackVectorEnv"]

#: Info fields of a step (see ``PKMTrackEnv``) besides ``termination``, in order.
_INFO_KEYS = tuple(key for key, _ in kt.R_BLOCKS) + ("clipped", "clip_count", "step")


class PKMTrackVectorEnv(TaskAttributes, VectorEnv):
    """``num_envs`` copies of :class:`~pkm_env.env.PKMTrackEnv` in one batched simulation.

    Bit-identical to ``num_envs`` single environments where sub-environment ``i`` is seeded
    with ``seed + i`` (as Gymnasium's vector environments do): every copy runs the same
    compiled step kernel as the single environment and draws its noise from its own
    generator in the same order.  Sub-environments that end are reset on the *next* call to
    :meth:`step` (``AutoresetMode.NEXT_STEP``), which returns their reset observation with
    reward 0.  Infos follow Gymnasium's vector convention: arrays with a boolean ``_key``
    mask; with ``outlier_probability > 0`` they carry ``outlier`` for every copy (``_outlier``
    all true), also for a copy autoreset in this step (then that of its reset observation),
    as the single environment's reset info does.  Constructor arguments are those of
    ``PKMTrackEnv`` plus ``max_episode_steps``, a time limit (the single environment gets a
    ``TimeLimit`` wrapper instead); the registered ids set none, and the attribute then
    reports the steps of the configured reference, at whose end every copy truncates.
    ``reset`` validates every argument before it resets any copy.
    ``reset(options={"reset_mask": mask})`` (a boolean array, Gymnasium's convention) resets
    only the copies where ``mask`` is true; the others keep their state (and a pending
    autoreset).  ``render()`` returns one frame per copy, each the frame of the
    single environment (reference path included).  ``num_threads`` (default 1) splits each
    step of more than :data:`~pkm_env.kernels_machine.LANES` copies between that many
    threads (at most ``numba.config.NUMBA_NUM_THREADS``, the number of CPUs); the results
    do not depend on it, and it only pays on otherwise idle cores.

    ## Example
    >>> import gymnasium as gym
    >>> import numpy as np
    >>> import pkm_env  # registers the environments
    >>> vec = gym.make_vec("PKMTrack-v1", num_envs=3)
    >>> type(vec).__name__
    'PKMTrackVectorEnv'
    >>> obs, info = vec.reset(seed=0)
    >>> obs.shape
    (3, 37)
    >>> obs, rewards, terminated, truncated, infos = vec.step(np.zeros((3, 4), np.float32))
    >>> rewards.shape, infos["step"].tolist(), bool(terminated.any() or truncated.any())
    ((3,), [1, 1, 1], False)

    ## Version History
    v1 with the single environment (see :class:`~pkm_env.env.PKMTrackEnv`):

    * v1 (pkm-track 0.4): the changes below, filed as ``-v0`` in 0.2 and 0.3, under a new id;
      ``episode_steps`` as the single environment's (``max_episode_steps`` stays: the time
      limit this class applies itself).  ``-v0`` resolves with a ``DeprecationWarning``.
    * v1: bit-identical to single environments seeded ``seed + i`` (the step kernel of the
      single environment, each copy drawing from its own generator).
    * v1: ``render()`` draws the reference path in every frame, as the single environment.
    * v1: the copies are integrated in SIMD lanes (the same numbers, ~3x the steps per
      second) and the step's infos filled in one compiled call; ``num_threads``.
    * v1: the robustness knobs of ``PKMTrackEnv`` (bit-identical to single environments for
      every knob), ``outlier`` in the infos with outliers on; without an explicit
      ``max_episode_steps`` (the registrations set none) ``max_episode_steps`` reports the
      configured reference's steps, where every copy truncates as before.
    * v0 (pkm-track 0.1): initial release.
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        num_threads: int = 1,
        **kwargs,
    ) -> None:
        num_envs = validation.positive_int(num_envs, "num_envs")
        self.num_threads = validation.positive_int(num_threads, "num_threads",
                                                   numba.config.NUMBA_NUM_THREADS)
        render_mode = validation.render_mode(render_mode, self.metadata["render_modes"])
        if max_episode_steps is not None:
            max_episode_steps = validation.positive_int(max_episode_steps, "max_episode_steps")
        self._limit = max_episode_steps
        self.num_envs = num_envs
        self.render_mode = render_mode
        self._task = TrackingTask(TaskConfig(**kwargs), self.num_envs, self.num_threads)
        self.single_observation_space = self._task.observation_space
        self.single_action_space = self._task.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**self.metadata, "render_fps": round(1 / self._task.config.Ts)}
        self.spec = None
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._typed_rngs = typed.List(self._rngs)  # what the step kernel draws from
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._all = np.arange(self.num_envs, dtype=np.int64)
        self._started = False

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_typed_rngs"]  # a numba typed list cannot be pickled; rebuilt below
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._typed_rngs = typed.List(self._rngs)

    @property
    def max_episode_steps(self) -> int:
        """The time limit [steps], or without one the steps of the configured reference."""
        return self._limit if self._limit is not None else self._task.config.episode_steps

    @property
    def np_random_generators(self) -> list[np.random.Generator]:
        return list(self._rngs)

    def _seeds(self, seed) -> list:
        n = self.num_envs
        if seed is None:
            return [None] * n
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            first = validation.seed(seed)
            return [first + i for i in range(n)]
        if not isinstance(seed, (list, tuple)):
            raise ValueError(
                f"seed must be None, an integer or a list of {n} integers or None, got {seed!r}"
            )
        if len(seed) != n:
            raise ValueError(f"seed list must have {n} entries, got {len(seed)}")
        return [validation.seed(s, "seed entry") for s in seed]

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        seeds = self._seeds(seed)
        options = dict(options) if isinstance(options, dict) else options
        mask = self._reset_mask(options.pop("reset_mask") if isinstance(options, dict)
                                and "reset_mask" in options else None)
        # All-or-nothing: draw and validate (options included) every copy's episode on trial
        # generators first.
        trials, plans = [], []
        chosen = np.flatnonzero(mask).tolist()
        for i in chosen:
            s = seeds[i]
            if s is not None or not self._started:
                rng = seeding.np_random(s)[0]
            else:
                rng = _copy_generator(self._rngs[i])
            plans.append(self._task.check_reset(rng, options))
            trials.append(rng)
        for i, rng, (ref, pose) in zip(chosen, trials, plans, strict=True):
            self._rngs[i] = rng
            self._typed_rngs[i] = rng
            self._task.apply_reset(i, rng, ref, pose)
        self._autoreset[mask] = False
        self._started = True
        state = self._task.state
        info = {"step": np.where(mask, 0, self._task.t), "_step": mask.copy(),
                "true_pose": state[:, :3].copy(), "_true_pose": mask.copy(),
                "true_velocity": state[:, 3:].copy(), "_true_velocity": mask.copy()}
        if self._task.knobs.reports_outliers:
            info["outlier"] = self._task.shown_outlier()
            info["_outlier"] = mask.copy()
        return self._task.observe(), info

    def _reset_mask(self, mask) -> np.ndarray:
        """``options["reset_mask"]`` (Gymnasium's convention: reset only these copies), or
        all copies."""
        n = self.num_envs
        if mask is None:
            return np.ones(n, dtype=bool)
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (n,):
            raise ValueError(f"options['reset_mask'] must be a boolean array of shape ({n},), "
                             f"got {mask!r}")
        if not mask.any():
            raise ValueError("options['reset_mask'] must select at least one copy")
        if not self._started and not mask.all():
            raise ValueError("options['reset_mask']: the first reset must reset every copy")
        return mask.copy()

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        task = self._task
        n = self.num_envs
        act = task.check_action(actions, (n, N_DRIVES))
        if self._autoreset.any():
            task.autoreset(self._all[self._autoreset], self._rngs, self._typed_rngs)
            active = self._all[~self._autoreset]
        else:
            active = self._all
        everyone = len(active) == n
        if everyone:
            obs = task.step(act, self._typed_rngs, active)
        else:
            obs = task.observe()
            if len(active):
                obs[active] = task.step(np.ascontiguousarray(act[active]), self._typed_rngs,
                                        active)
        rewards, terminated, truncated, infos = self._report(
            active, None if everyone else self._autoreset)
        self._autoreset = terminated | truncated
        return obs, rewards, terminated, truncated, infos

    def _report(self, active: np.ndarray, resetting: np.ndarray | None):
        """Rewards, terminated, truncated and infos of the step of the copies ``active``, the
        copies ``resetting`` (a mask, or None) zero and masked out.  One compiled call fills
        every array; the infos are fresh C-contiguous arrays (views of per-step buffers, each
        its own part)."""
        n = self.num_envs
        task = self._task
        rewards = np.zeros(n)
        flags = np.zeros((kt.R_FLAGS, n), dtype=bool)
        ints = np.zeros((kt.R_INTS, n), dtype=np.int64)
        floats = np.zeros(kt.R_FLOATS * n)
        out = task.last if len(active) else np.zeros((0, kt.O_COLUMNS))
        kt.task_report(active, task._fstate, task._istate, task.refs, out,
                       self._limit or 0, rewards, flags, ints, floats)
        masks = np.ones((len(_INFO_KEYS), n), dtype=bool)
        if resetting is not None:
            masks[:, resetting] = False
        values = {}
        start = 0
        for key, width in kt.R_BLOCKS:
            values[key] = floats[start * n : (start + width) * n].reshape(n, width)
            start += width
        values["clipped"] = flags[kt.R_CLIPPED]
        values["clip_count"] = ints[kt.R_CLIPS]
        values["step"] = ints[kt.R_STEP]
        infos = {}
        for key, mask in zip(_INFO_KEYS, masks, strict=True):
            infos[key] = values[key]
            infos["_" + key] = mask
        terminated = flags[kt.R_TERMINATED]
        infos["termination"] = np.full(n, None, dtype=object)
        infos["_termination"] = terminated.copy()
        if terminated.any():
            infos["termination"][terminated] = task.reasons(ints[kt.R_CODE][terminated])
        if task.knobs.reports_outliers:
            infos["outlier"] = task.shown_outlier()
            infos["_outlier"] = np.ones(n, dtype=bool)
        return rewards, terminated, flags[kt.R_TRUNCATED], infos

    def close_extras(self, **kwargs) -> None:
        self._task.close()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if not self._started:
            raise RuntimeError("call reset() before render()")
        # One frame per copy, each drawn as the single environment draws it (path included).
        return tuple(self._task.render(i) for i in range(self.num_envs))

