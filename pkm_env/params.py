"""Physical parameters of the 4-RRR machine (SI units), validated at construction."""

from __future__ import annotations

from dataclasses import dataclass, fields
from dataclasses import replace as _replace

import numpy as np

from pkm_env.validation import positive

__all__ = ["RobotParams", "N_DRIVES", "POSE_DIM", "STATE_DIM"]

N_DRIVES = 4
POSE_DIM = 3
STATE_DIM = 6


@dataclass(frozen=True)
class RobotParams:
    """Geometry, inertia, friction and limits of the 4-RRR machine (SI units).

    The defaults describe a laboratory machine with a 1 m square frame; ``docs/model.md``
    gives the reason for every number.  Links are modelled as bars with their centre of mass
    at mid-length; each drive is a motor behind a gearbox, so the rotor inertia reaches the
    drive shaft multiplied by ``gear_ratio**2``.
    """

    frame_half_size: float = 0.5
    """Half the side of the square frame; drives at ``(±a, ±a)`` [m]."""
    platform_half_size: float = 0.1
    """Half the side of the square platform; joints at ``(±b, ±b)`` in the platform frame [m]."""
    proximal_length: float = 0.35
    """Drive-to-elbow length ``l1`` [m]."""
    distal_length: float = 0.35
    """Elbow-to-platform length ``l2`` [m]."""
    proximal_mass: float = 0.36
    """Mass of one proximal link [kg]."""
    proximal_inertia: float = 0.00368
    """Inertia of one proximal link about its centre of mass [kg·m²]."""
    distal_mass: float = 0.24
    """Mass of one distal link [kg]."""
    distal_inertia: float = 0.00245
    """Inertia of one distal link about its centre of mass [kg·m²]."""
    platform_mass: float = 0.9
    """Mass of the platform with its tool [kg]."""
    platform_inertia: float = 0.01
    """Inertia of the platform about its centre (the TCP) [kg·m²]."""
    rotor_inertia: float = 3.0e-5
    """Inertia of one motor rotor on the motor side of the gearbox [kg·m²]."""
    gear_ratio: float = 10.0
    """Motor-to-drive speed ratio (rotor inertia is reflected by its square) [-]."""
    drive_friction: float = 0.05
    """Viscous friction at each drive shaft [N·m·s/rad]."""
    torque_limit: float = 1.0
    """Largest torque each drive can apply at its shaft [N·m]."""
    elbow_branch: tuple[int, int, int, int] = (1, 1, 1, 1)
    """Assembly mode: +1 puts the elbow counter-clockwise of the drive-to-platform line."""
    workspace_half_width: float = 0.15
    """Usable workspace: ``|x|, |y|`` of the TCP at most this [m]."""
    workspace_max_rotation: float = 0.5
    """Usable workspace: ``|phi|`` at most this [rad]."""
    singularity_threshold: float = 0.2
    """Usable workspace: sine of every elbow angle at least this [-]."""

    def __post_init__(self) -> None:
        positive = (
            "frame_half_size", "platform_half_size", "proximal_length", "distal_length",
            "proximal_mass", "distal_mass", "platform_mass", "platform_inertia", "gear_ratio",
            "torque_limit", "workspace_half_width", "workspace_max_rotation",
        )
        non_negative = (
            "proximal_inertia", "distal_inertia", "rotor_inertia", "drive_friction",
            "singularity_threshold",
        )
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "elbow_branch":
                if not isinstance(value, (tuple, list)) or len(value) != N_DRIVES or any(
                    v not in (-1, 1) for v in value
                ):
                    raise ValueError(f"elbow_branch must be four values of +1 or -1, got {value}")
                continue
            if isinstance(value, (bool, np.bool_)) or not isinstance(
                value, (int, float, np.floating, np.integer)
            ) or not np.isfinite(
                value
            ):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
            if f.name in positive and value <= 0:
                raise ValueError(f"{f.name} must be positive, got {value}")
            if f.name in non_negative and value < 0:
                raise ValueError(f"{f.name} must be non-negative, got {value}")
        if self.platform_half_size >= self.frame_half_size:
            raise ValueError(
                f"platform_half_size ({self.platform_half_size}) must be smaller than "
                f"frame_half_size ({self.frame_half_size})"
            )
        if self.singularity_threshold >= 1:
            raise ValueError(
                f"singularity_threshold must be below 1, got {self.singularity_threshold}"
            )
        # The home pose (centre, no rotation) must be assemblable and away from singularity.
        reach = np.sqrt(2.0) * (self.frame_half_size - self.platform_half_size)
        l1, l2 = self.proximal_length, self.distal_length
        cos_elbow = (l1**2 + l2**2 - reach**2) / (2 * l1 * l2)
        if not abs(l1 - l2) < reach < l1 + l2 or np.sqrt(1 - cos_elbow**2) < max(
            self.singularity_threshold, 1e-3
        ):
            raise ValueError(
                "proximal_length and distal_length cannot assemble the home pose: the "
                f"drive-to-platform distance {reach:.4g} m must lie strictly between "
                f"|l1 - l2| = {abs(l1 - l2):.4g} m and l1 + l2 = {l1 + l2:.4g} m with the elbow "
                f"away from singularity"
            )

    @property
    def drive_inertia(self) -> float:
        """Inertia about a drive axis: reflected rotor plus proximal link [kg·m²]."""
        return (
            self.rotor_inertia * self.gear_ratio**2
            + self.proximal_inertia
            + self.proximal_mass * (self.proximal_length / 2) ** 2
        )

    def scaled_masses(self, factor: float) -> RobotParams:
        """The same machine with every mass and inertia multiplied by ``factor``."""
        factor = positive(factor, "mass factor")
        names = (
            "proximal_mass", "proximal_inertia", "distal_mass", "distal_inertia",
            "platform_mass", "platform_inertia", "rotor_inertia",
        )
        return self.replace(**{n: getattr(self, n) * factor for n in names})

    def replace(self, **changes) -> RobotParams:
        """A copy with some fields changed (validated like the constructor)."""
        return _replace(self, **changes)
