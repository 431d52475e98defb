"""What a model-based policy may know about the task: the nominal model, never the state."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from pkm_env import kernels_lsu
from pkm_env.kernels_machine import OK
from pkm_env.knobs import delay_periods
from pkm_env.params import N_DRIVES, POSE_DIM, STATE_DIM, RobotParams
from pkm_env.robot import PKMRobot, UnassemblableError
from pkm_env.validation import fixed_array

__all__ = ["NominalModel"]


@dataclass(frozen=True, eq=False)
class NominalModel:
    """What a model-based policy may know about the task — never the state.

    Attributes
    ----------
    robot_params : the *nominal* machine (the simulated one may differ by ``mass_mismatch``).
    Ts : sample period [s].
    rho : (6,) process-noise bound [m, m, rad, m/s, m/s, rad/s] (paper eq. 7).
    r : (3,) measurement-noise bound [m, m, rad] (paper eq. 8).
    preview : number of future reference samples ``H`` in the observation.
    delay : the declared sensor latency [periods], an int in ``[0, MAX_DELAY]``
        (:data:`pkm_env.knobs.MAX_DELAY`): the measured pose of an observation at step ``t``
        is the measurement of step ``t - delay`` (of step 0 before that), while its preview
        and previous action are current.  Default 0 (no latency).  ``PKMTrack-v1`` declares
        its ``delay`` here with ``declare_delay=True``; an undeclared one is a robustness
        knob and leaves this 0.  The model-based policies compensate a declared delay
        (:class:`controllers.delay.DelayCompensated`, ``docs/model.md`` section 17).

    Besides the observation layout it offers the nominal dynamics and the constraints a
    model-based policy needs: :meth:`discretize` (the LSU model's ``A_t``, ``B_t`` at a state
    estimate, eq. 4-7), :meth:`in_workspace` and :attr:`torque_limit`.
    """

    robot_params: RobotParams
    Ts: float
    rho: np.ndarray
    r: np.ndarray
    preview: int
    delay: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "delay", delay_periods(self.delay))
        for name in ("rho", "r"):
            value = np.array(getattr(self, name), dtype=float)
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def torque_limit(self) -> float:
        """Drive torque of a unit action [N·m]; actions are clipped to [-1, 1]."""
        return self.robot_params.torque_limit

    @property
    def workspace_box(self) -> np.ndarray:
        """``(|x|, |y|, |phi|)`` limits of the usable workspace [m, m, rad], shape (3,); the
        elbow sines must also stay above ``robot_params.singularity_threshold``
        (:meth:`in_workspace` checks both)."""
        p = self.robot_params
        return np.array([p.workspace_half_width, p.workspace_half_width,
                         p.workspace_max_rotation])

    @property
    def obs_dim(self) -> int:
        return POSE_DIM * (1 + self.preview) + N_DRIVES

    @property
    def slices(self) -> dict[str, slice]:
        """Named slices of the observation vector."""
        h = self.preview
        return {
            "measured_pose": slice(0, POSE_DIM),
            "reference_preview": slice(POSE_DIM, POSE_DIM * (1 + h)),
            "previous_action": slice(POSE_DIM * (1 + h), POSE_DIM * (1 + h) + N_DRIVES),
        }

    def split(self, observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(measured pose (..., 3), preview (..., H, 3), previous action (..., 4)) as float64."""
        obs = np.asarray(observation, dtype=float)
        if obs.ndim == 0 or obs.shape[-1] != self.obs_dim:
            raise ValueError(f"observation must have length {self.obs_dim}, got {obs.shape}")
        s = self.slices
        preview = obs[..., s["reference_preview"]].reshape(obs.shape[:-1] + (self.preview, 3))
        return obs[..., s["measured_pose"]], preview, obs[..., s["previous_action"]]

    @cached_property
    def _robot(self) -> PKMRobot:
        return PKMRobot(self.robot_params)

    def robot(self) -> PKMRobot:
        """The nominal machine (one shared instance)."""
        return self._robot

    @property
    def kernel_constants(self) -> np.ndarray:
        """The nominal machine's parameter vector for the compiled kernels
        (:mod:`pkm_env.kernels_machine`, :mod:`pkm_env.kernels_lsu`)."""
        return self._robot.kernel_constants

    def discretize(self, state) -> tuple[np.ndarray, np.ndarray]:
        """``(A_t (6, 6), B_t (6, 4))`` of the LSU model at one state estimate (6,) (eq. 4-7).

        The same numbers as ``pkm_env.lsu.discretize(self.robot(), state, self.Ts)``, without
        its batch handling.  Raises ``UnassemblableError`` if the pose cannot be assembled.
        """
        if not (type(state) is np.ndarray and state.dtype == np.float64 and state.shape == (6,)
                and state.flags.c_contiguous):
            state = fixed_array(state, "state", (STATE_DIM,))
        elif not np.isfinite(state).all():
            raise ValueError(f"state must be finite, got {state}")
        A, B = np.empty((STATE_DIM, STATE_DIM)), np.empty((STATE_DIM, N_DRIVES))
        if kernels_lsu.discretize_into(self.kernel_constants, state, self.Ts, A, B) != OK:
            raise UnassemblableError(f"state {state}: the pose cannot be assembled")
        return A, B

    def in_workspace(self, pose) -> bool | np.ndarray:
        """True where ``pose`` (..., 3) lies in the usable workspace (see ``PKMRobot``)."""
        return self._robot.in_workspace(pose)
