"""The paper's reported numbers (Jankovic & Santillo, Sec. V, Tables I and II), in one place.

Each table maps a policy registry key to its row: ``t_min``, ``t_max``, ``t_mean`` (convergence
time in seconds over the converged trials), ``h_min`` (min over trials and time of
|xi_ij|^2 - (2 r0)^2), ``n_no_converge`` and ``n_infeasible`` (trials out of 100).

Table I: no radius margin. Table II: each policy rerun with the barrier margin m = |h_min| of
its own Table I row (r^2 = (2 r0)^2 + m), h_min still measured against the agents' true size.
"""

from __future__ import annotations

#: columns of a table row, in the order of the paper (and of our CSV files after ``policy``)
TABLE_COLUMNS: tuple[str, ...] = (
    "t_min",
    "t_max",
    "t_mean",
    "h_min",
    "n_no_converge",
    "n_infeasible",
)

#: number of Monte Carlo trials behind the paper's tables
PAPER_TRIALS = 100


def _row(t_min: float, t_max: float, t_mean: float, h_min: float, n_nc: int, n_inf: int):
    return {
        "t_min": t_min,
        "t_max": t_max,
        "t_mean": t_mean,
        "h_min": h_min,
        "n_no_converge": n_nc,
        "n_infeasible": n_inf,
    }


#: Table I (tab:compare): 100 trials, no radius margin
PAPER_TABLE_I: dict[str, dict[str, float]] = {
    "centralized": _row(7.45, 22.15, 12.98, -0.002, 0, 0),
    "df": _row(7.55, 67.20, 17.44, -2.84, 3, 27),
    "dr": _row(7.55, 84.75, 17.26, -1.53, 4, 32),
    "ccs2": _row(7.60, 31.25, 14.63, -1.35, 4, 0),
    "pcca": _row(7.35, 23.75, 12.76, -0.015, 0, 0),
    "pcca_lpf": _row(7.35, 21.65, 12.68, -0.067, 0, 0),
}

#: Table II (tab:compare_marg): 100 trials, margin m = |h_min| of Table I per policy
PAPER_TABLE_II: dict[str, dict[str, float]] = {
    "centralized": _row(7.45, 22.15, 12.98, 0.000, 0, 0),
    "df": _row(7.90, 50.60, 18.03, 1.34, 11, 37),
    "dr": _row(7.95, 82.95, 19.91, 1.67, 5, 38),
    "ccs2": _row(7.80, 36.75, 15.37, -0.91, 5, 0),
    "pcca": _row(7.35, 23.75, 12.77, -0.002, 0, 0),
    "pcca_lpf": _row(7.35, 21.80, 12.70, 0.001, 0, 0),
}

#: the paper's tables by number
PAPER_TABLES: dict[int, dict[str, dict[str, float]]] = {1: PAPER_TABLE_I, 2: PAPER_TABLE_II}
