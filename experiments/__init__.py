"""Studies on PKMTrack-v0: Table 1 and the figures of the paper, agents, the leaderboard.

Every control step here multiplies matrices of size 10 or so.  Multi-threaded BLAS gains
nothing on them and, on a loaded machine or beside a second worker process, its spinning
threads make each step 10-50 times slower (measured: 0.6 ms -> 7.6 ms per MPC step).  The
studies therefore ask for one BLAS thread per process unless the user chose otherwise; this
takes effect because ``python -m experiments.<name>`` imports this package before numpy.
"""

import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
