"""The tunables of the particle filter, derived from the ``[estimation.mcl]`` section."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

from quadd.estimation.mcl.motion import MotionNoise

if TYPE_CHECKING:
    from quadd.config.estimation import MclConfig


@dataclass(frozen=True)
class FilterParams:
    """Tunables of :class:`ParticleFilter` (units in the names): the filter's part of the
    ``[estimation.mcl]`` section, which declares them and their defaults
    (:meth:`from_config`)."""

    min_particles: int
    max_particles: int
    beams: int
    likelihood_exponent: float
    resample_ess_ratio: float
    min_ess_fraction: float
    kld_err: float
    kld_z: float
    kld_bin_xy_m: float
    kld_bin_yaw_rad: float
    recovery_alpha_slow: float
    recovery_alpha_fast: float
    recovery_max_fraction: float
    recovery_inlier_fraction: float
    recovery_ratio: float
    inlier_distance_m: float
    short_max_fraction: float
    short_max_extent_m: float
    cluster_cell_m: float
    converged_weight: float
    converged_std_xy_m: float
    converged_std_yaw_rad: float
    recovery_pool: int
    rival_pool_every: int
    rivals: bool
    converged_min_updates: int
    track_jump_m: float
    noise: MotionNoise

    @classmethod
    def from_config(cls, cfg: MclConfig) -> FilterParams:
        """The same-named keys of the config section, and its ``noise_*`` keys as the
        :class:`~quadd.estimation.mcl.motion.MotionNoise`."""
        own = {f.name: getattr(cfg, f.name) for f in fields(cls) if f.name != "noise"}
        return cls(**own, noise=MotionNoise.from_config(cfg))

    def __post_init__(self) -> None:
        if not 1 <= self.min_particles <= self.max_particles:
            raise ValueError("need 1 ≤ min_particles ≤ max_particles")
        if self.beams < 1 or not self.likelihood_exponent > 0:
            raise ValueError("beams must be ≥ 1 and likelihood_exponent > 0")
        if not 0 <= self.recovery_max_fraction < 1:
            raise ValueError("recovery_max_fraction must be in [0, 1)")
        if self.recovery_pool < 1 or self.converged_min_updates < 0 or self.track_jump_m <= 0:
            raise ValueError("need recovery_pool ≥ 1, converged_min_updates ≥ 0, "
                             "track_jump_m > 0")
        if self.rival_pool_every < 1:
            raise ValueError("rival_pool_every must be ≥ 1")
