"""The robustness study: ``python -m experiments.robustness``.

Every entry (the reference MPC, Exp. 1, the sound-filter and Kalman MPCs, the tuned
classical controllers and the best committed agent of each learned family) runs on a grid of
levels of each *knob* — an assumption of the paper broken on the simulated machine only:
mass and friction mismatch, a payload picked up mid-episode, an external wrench, larger
noise, measurement outliers beyond the noise bound, a faster reference, a measurement
delay.  The study reports how each entry degrades (scaled true RMSE against the level, one
figure per knob), the range of levels each tolerates, and answers three questions: at which
mass mismatch a learned policy first beats the reference, how much outlier rate the set
filter tolerates before its RMSE doubles, and what a one-step delay costs each family.

* :mod:`~experiments.robustness.grid` — the knobs and their default levels;
* :mod:`~experiments.robustness.study` — jobs, records, summaries, tolerated ranges, answers;
* :mod:`~experiments.robustness.report` — Markdown and figures;
* :mod:`~experiments.robustness.cli` — the command line.
"""

from experiments.robustness.grid import CONTROLLERS, GRID, THRESHOLD, Knob, parse_grid
from experiments.robustness.study import build_jobs, study_job, summarize_study, tolerated

__all__ = ["GRID", "CONTROLLERS", "THRESHOLD", "Knob", "parse_grid", "study_job",
           "build_jobs", "summarize_study", "tolerated"]
