"""Native batched vector environment: many machines stepped in one numpy call."""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from pkm_env.env import TaskConfig, TrackingTask
from pkm_env.render import render_machine
from pkm_env.robot import N_DRIVES, POSE_DIM

__all__ = ["PKMTrackVectorEnv"]

#: Info fields of a step (see ``PKMTrackEnv``): shape per sub-environment and dtype.
_INFO_FIELDS = {
    "true_pose": ((POSE_DIM,), np.float64),
    "true_velocity": ((POSE_DIM,), np.float64),
    "tracking_error": ((POSE_DIM,), np.float64),
    "reference": ((POSE_DIM,), np.float64),
    "torque": ((N_DRIVES,), np.float64),
    "clipped": ((), np.bool_),
    "clip_count": ((), np.int64),
    "step": ((), np.int64),
    "termination": ((), object),
}


class PKMTrackVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`~pkm_env.env.PKMTrackEnv` in one batched simulation.

    Step for step equal to ``num_envs`` single environments where sub-environment ``i`` is
    seeded with ``seed + i`` (as Gymnasium's vector environments do): each copy draws its
    noise from its own generator in the same order.  Sub-environments that end are reset on
    the *next* call to :meth:`step` (``AutoresetMode.NEXT_STEP``), which returns their reset
    observation with reward 0.  Infos follow Gymnasium's vector convention: arrays with a
    boolean ``_key`` mask.  Constructor arguments are those of ``PKMTrackEnv`` plus
    ``max_episode_steps`` (what ``gymnasium.make_vec`` passes from the registration; the
    single environment gets a ``TimeLimit`` wrapper instead).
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
        **kwargs,
    ) -> None:
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs}")
        if render_mode is not None and render_mode != "rgb_array":
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if max_episode_steps is not None and (
            int(max_episode_steps) != max_episode_steps or max_episode_steps < 1
        ):
            raise ValueError(
                f"max_episode_steps must be a positive integer, got {max_episode_steps}"
            )
        self.max_episode_steps = max_episode_steps
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self._task = TrackingTask(TaskConfig(**kwargs), self.num_envs)
        self.single_observation_space = self._task.observation_space
        self.single_action_space = self._task.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**self.metadata, "render_fps": round(1 / self._task.config.Ts)}
        self.spec = None
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._all = np.arange(self.num_envs)
        self._started = False

    @property
    def nominal_model(self):
        """The nominal model shared by every copy (see ``PKMTrackEnv.nominal_model``)."""
        return self._task.nominal

    @property
    def np_random_generators(self) -> list[np.random.Generator]:
        return list(self._rngs)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed list must have {self.num_envs} entries, got {len(seeds)}")
        for i, s in enumerate(seeds):
            if s is not None or not self._started:
                self._rngs[i] = seeding.np_random(s)[0]
            self._task.reset(i, self._rngs[i], options)
        self._autoreset[:] = False
        self._started = True
        return self._task.observe(), {"step": np.zeros(self.num_envs, dtype=np.int64),
                                      "_step": np.ones(self.num_envs, dtype=bool)}

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        act = self._task.check_action(actions, (self.num_envs, N_DRIVES))
        n = self.num_envs
        rewards = np.zeros(n)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        infos: dict = {}
        for key, (shape, dtype) in _INFO_FIELDS.items():
            infos[key] = np.full((n,) + shape, None, dtype=object) if dtype is object else (
                np.zeros((n,) + shape, dtype=dtype))
            infos["_" + key] = np.zeros(n, dtype=bool)
        restart = self._all[self._autoreset]
        for i in restart:
            self._task.reset(int(i), self._rngs[i], None)
        active = self._all[~self._autoreset]
        if len(active):
            out = self._task.step(act[active], [self._rngs[i] for i in active], active)
            rewards[active] = out.pop("reward")
            terminated[active] = out.pop("terminated")
            truncated[active] = out.pop("truncated")
            if self.max_episode_steps is not None:
                truncated[active] |= ~terminated[active] & (
                    self._task.t[active] >= self.max_episode_steps
                )
            ended = active[out["termination"] != ""]
            for key, value in out.items():
                infos[key][active] = value
                infos["_" + key][ended if key == "termination" else active] = True
            infos["termination"][~infos["_termination"]] = None
        self._autoreset = terminated | truncated
        return self._task.observe(), rewards, terminated, truncated, infos

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        task = self._task
        return tuple(
            render_machine(task.plant, task.state[i, :POSE_DIM], task.refs[i, task.t[i]])
            for i in range(self.num_envs)
        )
