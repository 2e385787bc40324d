"""Paper-scale runs (``python -m pytest -m slow``): Table I on 100 trials, two seeds.

* seed 0 reproduces the README's Table I to 3 decimals (expected values below, from
  ``cbf-marl table --out results`` at the defaults);
* seed 1 keeps the README's qualitative findings (README, after Table II).

Both run every policy of the paper on 100 trials (600 trials each), with all cores.
"""

from __future__ import annotations

import pytest

from cbf_marl.montecarlo import TableConfig, run_tables
from cbf_marl.paper import PAPER_TABLE_I, TABLE_COLUMNS

pytestmark = pytest.mark.slow

#: README Table I (ours), seed 0: t_min, t_max, t_mean, h_min, # no converge, # infeasible
README_TABLE_I: dict[str, tuple[float, float, float, float, int, int]] = {
    "centralized": (8.65, 18.65, 12.444, -0.031, 0, 0),
    "df": (8.65, 93.0, 17.554, -1.051, 5, 19),
    "dr": (8.6, 86.45, 16.773, -1.005, 6, 18),
    "ccs2": (8.65, 31.85, 14.523, -2.384, 1, 0),
    "pcca": (8.65, 23.85, 12.759, -0.066, 0, 0),
    "pcca_lpf": (8.65, 24.15, 12.845, -0.164, 0, 0),
}


def _table_one(seed: int, out):
    config = TableConfig(trials=100, seed=seed, policies=tuple(README_TABLE_I), tables=(1,))
    return run_tables(config, out, n_jobs=-1, progress=False, write=False)


def test_table_one_seed_0_reproduces_the_readme(tmp_path):
    run = _table_one(0, tmp_path)
    for policy, expected in README_TABLE_I.items():
        row = run.rows[1][policy]
        for col, want in zip(TABLE_COLUMNS, expected, strict=True):
            if col.startswith("n_"):
                assert row[col] == want, (policy, col)
            else:  # equal to 3 decimals (the README's rounding of the full value)
                assert abs(row[col] - want) <= 5e-4 + 1e-9, (policy, col, row[col])


def test_table_one_seed_1_keeps_the_qualitative_findings(tmp_path):
    run = _table_one(1, tmp_path)
    rows, live = run.rows[1], run.liveness[1]
    for p in ("centralized", "pcca", "pcca_lpf"):  # never infeasible, never gridlock
        assert rows[p]["n_infeasible"] == 0 and rows[p]["n_no_converge"] == 0, p
        assert live[p]["n_gridlock"] == 0, p
    assert abs(rows["pcca"]["t_mean"] - rows["centralized"]["t_mean"]) <= 0.3  # as lively
    for p in ("df", "dr"):  # infeasible in 12-21 % of the trials, some never converge
        assert 12 <= rows[p]["n_infeasible"] <= 21, p
        assert 3 <= rows[p]["n_no_converge"] <= 8, p
    assert rows["ccs2"]["n_infeasible"] == 0 and rows["ccs2"]["n_no_converge"] >= 1
    for p, row in rows.items():  # every mean within about 1 s of the paper's
        assert abs(row["t_mean"] - PAPER_TABLE_I[p]["t_mean"]) <= 1.0, p
    # the ordering the paper reports: Central and PCCA fastest, DF/DR slowest, CCS2 between
    t = {p: row["t_mean"] for p, row in rows.items()}
    assert max(t["centralized"], t["pcca"]) < t["ccs2"] < min(t["df"], t["dr"])
