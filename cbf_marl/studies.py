"""Studies beyond the paper: PCCA under sensing noise, and the tables at larger N.

* :func:`noise_sweep`: PCCA's h_min and liveness as the others' positions and velocities are
  measured with Gaussian noise (``pos_noise = vel_noise = level``, :class:`~cbf_marl.policies.
  base.Sensing`), for accelerations that are measured exactly (the paper's assumption) or
  estimated by differencing the noisy velocities, raw or low-pass filtered
  (:data:`ACCEL_VARIANTS`). Every (variant, level) runs the same ``sample_trials`` trials; trial
  k's noise is seeded with ``noise_seed = k``, so the noise differs between trials but is the
  same for every variant and level (common random numbers).
* :func:`scale_study`: Table I for N = 5, 10, 20 agents in density-preserving arenas
  (:func:`cbf_marl.params.scaled_params`), through :func:`cbf_marl.montecarlo.run_tables` (so
  cached and resumable), one policy at a time to measure its wall time.

``scripts/noise_sweep.py`` and ``scripts/scale_tables.py`` are the thin entry points (they
also write the docs' tables, with ``scripts/_docs.py``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl.montecarlo.cache import TrialCache
from cbf_marl.montecarlo.config import TableConfig
from cbf_marl.montecarlo.outcomes import SERIOUS_H_MIN, classify
from cbf_marl.montecarlo.runner import TrialSpec, iter_trials
from cbf_marl.montecarlo.tables import run_tables
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.policies import POLICIES
from cbf_marl.scenarios import sample_trials

#: noise standard deviations of the sweep (pos_noise = vel_noise)
NOISE_LEVELS: tuple[float, ...] = (0.0, 0.001, 0.003, 0.01, 0.03, 0.1)

#: how PCCA obtains the others' accelerations: label -> policy options
ACCEL_VARIANTS: dict[str, dict[str, Any]] = {
    "measured": {"accel_source": "measured"},
    "velocity_diff": {"accel_source": "velocity_diff"},
    "velocity_diff + 0.1 s low-pass": {"accel_source": "velocity_diff", "accel_tau": 0.1},
}

#: columns of a noise-sweep row
NOISE_COLUMNS: tuple[str, ...] = (
    "variant",
    "level",
    "trials",
    "h_min",
    "h_min_median",
    "n_collided",
    "n_serious",
    "t_mean",
    "n_no_converge",
    "n_gridlock",
    "n_infeasible",
)


def noise_sweep(
    trials: int = 100,
    seed: int = 0,
    levels: Sequence[float] = NOISE_LEVELS,
    variants: dict[str, dict[str, Any]] | None = None,
    policy: str = "pcca",
    params: ArenaParams | None = None,
    n_jobs: int = -1,
    max_steps: int | None = None,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Run the sweep; returns (rows (``NOISE_COLUMNS``), per-trial records).

    Every trial of every (variant, level) is independent; they are batched over joblib workers
    (longest expected first), so the numbers do not depend on ``n_jobs``.
    """
    variants = ACCEL_VARIANTS if variants is None else variants
    params = params or ArenaParams()
    scenarios = sample_trials(trials, seed, params, params.n_agents)
    specs, costs, keys = [], [], []
    for name, opts in variants.items():
        for level in levels:
            for k, sc in enumerate(scenarios):
                o = dict(opts)
                if level > 0:
                    o.update(pos_noise=float(level), vel_noise=float(level), noise_seed=k)
                keys.append((name, float(level), k))
                specs.append(TrialSpec.make(policy, sc, params, options=o, max_steps=max_steps))
                costs.append(1.0 + level)  # noisier trials tend to run longer
    records: list[dict[str, Any] | None] = [None] * len(specs)
    for idx, res, _ in iter_trials(specs, n_jobs, costs, max_cost=40.0):
        name, level, k = keys[idx]
        records[idx] = {"variant": name, "level": level, "trial": k, **noise_record(res)}
    done = [r for r in records if r is not None]
    rows = []
    for name in variants:
        for level in levels:
            rs = [r for r in done if r["variant"] == name and r["level"] == float(level)]
            rows.append(noise_row(name, float(level), rs))
    return rows, done


def noise_record(result: dict[str, Any]) -> dict[str, Any]:
    """The sweep's per-trial record from a trial's result dict."""
    return {
        "h_min": result["h_min"],
        "converge_time": result["converge_time"],
        "outcome": classify(result["converge_time"] is not None, result["final_speed"]),
        "infeasible": result["infeasible"],
        "steps": result["steps"],
    }


def noise_row(variant: str, level: float, records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One sweep point's aggregate (``NOISE_COLUMNS``)."""
    h = [r["h_min"] for r in records]
    times = [r["converge_time"] for r in records if r["converge_time"] is not None]
    return {
        "variant": variant,
        "level": level,
        "trials": len(records),
        "h_min": min(h) if h else None,
        "h_min_median": float(np.median(h)) if h else None,
        "n_collided": sum(x < 0 for x in h),
        "n_serious": sum(x < SERIOUS_H_MIN for x in h),
        "t_mean": float(np.mean(times)) if times else None,
        "n_no_converge": len(records) - len(times),
        "n_gridlock": sum(r["outcome"] == "gridlock" for r in records),
        "n_infeasible": sum(r["infeasible"] for r in records),
    }


def plot_noise_sweep(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """Two panels over the noise level: worst h_min, and mean convergence time / # no converge."""
    import matplotlib  # optional heavy dependency, only for the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the Agg backend

    levels = sorted({r["level"] for r in rows})
    x = np.arange(len(levels))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9.5, 3.6), constrained_layout=True)
    markers = "osD^v"
    for m, name in enumerate(dict.fromkeys(r["variant"] for r in rows)):
        rs = {r["level"]: r for r in rows if r["variant"] == name}
        h = [rs[lv]["h_min"] for lv in levels]
        t = [rs[lv]["t_mean"] if rs[lv]["t_mean"] is not None else np.nan for lv in levels]
        nc = [rs[lv]["n_no_converge"] for lv in levels]
        ax1.plot(x, h, marker=markers[m % 5], label=name)
        line = ax2.plot(x, t, marker=markers[m % 5], label=f"{name}: t_mean")[0]
        for xi, ti, ni in zip(x, t, nc, strict=True):
            if ni and np.isfinite(ti):
                ax2.annotate(
                    str(ni),
                    (xi, ti),
                    textcoords="offset points",
                    xytext=(4, 4),
                    color=line.get_color(),
                    fontsize=8,
                )
    ax1.axhline(0.0, color="k", lw=0.8)
    ax1.axhline(SERIOUS_H_MIN, color="r", lw=0.8, ls="--", label=f"h = {SERIOUS_H_MIN:g}")
    ax1.set_yscale("symlog", linthresh=0.01)
    for ax in (ax1, ax2):
        ax.set_xticks(x, [f"{lv:g}" for lv in levels])
        ax.set_xlabel("noise std (pos = vel)")
        ax.grid(alpha=0.3)
    ax1.set_ylabel("h_min over trials (symlog)")
    ax2.set_ylabel("mean convergence time (s)")
    ax2.margins(y=0.15)
    ax2.set_title("numbers: # trials not converged", fontsize=9)
    ax1.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ----- scale ---------------------------------------------------------------------------------
@dataclass
class ScaleRow:
    """Table I of one policy at one N, with its cost."""

    n_agents: int
    arena_radius: float
    policy: str
    trials: int
    row: dict[str, Any]
    liveness: dict[str, Any]
    safety: dict[str, Any]
    wall_seconds: float
    compute_seconds: float
    computed: int


def scale_study(
    ns: Sequence[int] = (5, 10, 20),
    trials: dict[int, int] | int = 100,
    policies: Sequence[str] | None = None,
    seed: int = 0,
    n_jobs: int = -1,
    out_root: str | Path = "results/scale",
    progress: bool = False,
) -> list[ScaleRow]:
    """Table I per N and policy (module docstring); results cached under ``out_root/n<N>``.

    Wall time is measured per policy (one ``run_tables`` call each); a fully cached policy
    reports wall 0 and ``computed`` 0, and ``compute_seconds`` is then read from the cache.
    """
    policies = tuple(policies or POLICIES)
    rows = []
    for n in ns:
        n_trials = trials if isinstance(trials, int) else trials[n]
        params = scaled_params(n)
        out = Path(out_root) / f"n{n}"
        cache = TrialCache(out / "cache")
        for p in policies:
            cfg = TableConfig(
                trials=n_trials, seed=seed, policies=(p,), n_agents=n, tables=(1,), params=params
            )
            t0 = time.perf_counter()
            run = run_tables(cfg, out, n_jobs=n_jobs, progress=progress, write=False)
            wall = time.perf_counter() - t0
            st = run.stats[1, p]
            compute = sum(cache.elapsed(1, p, k) or 0.0 for k in range(n_trials))
            rows.append(
                ScaleRow(
                    n,
                    params.arena_radius,
                    p,
                    n_trials,
                    run.rows[1][p],
                    run.liveness[1][p],
                    run.safety[1][p],
                    wall,
                    compute,
                    st.computed,
                )
            )
        # the combined files of this N (everything cached by now)
        cfg = TableConfig(
            trials=n_trials, seed=seed, policies=policies, n_agents=n, tables=(1,), params=params
        )
        run_tables(cfg, out, n_jobs=n_jobs, progress=False)
    return rows
