"""Monte Carlo trials and the paper's tables (Sec. V).

* :mod:`~cbf_marl.montecarlo.trial`: one closed-loop trial (:func:`run_trial`,
  :class:`TrialResult`, the ``on_step`` hook);
* :mod:`~cbf_marl.montecarlo.runner`: many trials (:class:`TrialSpec`, :func:`run_trials`), in
  parallel and in lock step;
* :mod:`~cbf_marl.montecarlo.tables`: a table row (:func:`summarize`) and Tables I/II against
  the cache (:func:`run_tables`);
* :mod:`~cbf_marl.montecarlo.config`: :class:`TableConfig`, what a table run computes;
* :mod:`~cbf_marl.montecarlo.parallel`: the one door to joblib / loky / Ray / Dask;
* :mod:`~cbf_marl.montecarlo.cache`: the per-trial result cache and its code version;
* :mod:`~cbf_marl.montecarlo.outcomes`: gridlock, liveness and safety beyond the paper;
* :mod:`~cbf_marl.montecarlo.report`: CSV / Markdown / JSON files, written atomically.
"""

from cbf_marl.montecarlo.config import TableConfig, TablesRun
from cbf_marl.montecarlo.runner import TrialSpec, run_trials
from cbf_marl.montecarlo.tables import run_tables, summarize
from cbf_marl.montecarlo.trial import StepInfo, TrialResult, clip_accel, run_trial

__all__ = [
    "StepInfo",
    "TableConfig",
    "TablesRun",
    "TrialResult",
    "TrialSpec",
    "clip_accel",
    "run_tables",
    "run_trial",
    "run_trials",
    "summarize",
]
