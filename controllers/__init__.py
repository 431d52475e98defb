"""Policies for PKMTrack-v1: the set filters, the MPC, the baselines and the learned agents."""

from pkm_env import COMPILED_MODULES as _ENV_COMPILED
from pkm_env import __version__ as __version__  # the one version source

#: Every module with compiled kernels (numba, ``cache=True``), the environment's first: what
#: :func:`controllers.kernels_warmup.warmup` compiles and ``experiments.cli`` checks the
#: on-disk cache of.
COMPILED_MODULES = _ENV_COMPILED + (
    "controllers.kernels", "controllers.kernels_bvls", "controllers.constrained",
    "controllers.zonotope", "controllers.zonotope_reduction", "controllers.zonotope_hull",
    "controllers.observer", "controllers.mhe")
