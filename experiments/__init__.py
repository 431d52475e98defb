"""Studies on PKMTrack-v1: Table 1 and the figures of the paper, agents, the leaderboard.

Importing the package asks for one BLAS thread per process (:mod:`experiments.threads`).  The
layout of the packages and the job of each module: ``docs/architecture.md``.
"""

from experiments.nocli import refuse_library_main as _refuse_library_main
from experiments.threads import one_thread_default as _one_thread_default

_one_thread_default()
_refuse_library_main()  # `python -m experiments.<library module>` says what it is

# After the thread default: pkm_env imports numpy.
from pkm_env import __version__ as __version__  # noqa: E402  (the one version source)
