"""Policies for PKMTrack-v0: the set filters, the MPC, the baselines and the learned agents."""

from pkm_env import __version__ as __version__  # the one version source
