"""Figures 1-5 of the paper (Sec. IV-V) from a table run's output directory.

* Fig. 1: a time snapshot of one 5-agent trial (trial 0 of the run's seed, re-simulated with
  PCCA) with past paths solid and future paths dashed.
* Fig. 2: convergence time per trial for every policy, trials sorted by their average over the
  policies that converged, from max to min (non-convergent trials marked at the horizon).
* Fig. 3: per-trial h_min for every policy, trials sorted by the average over policies, min to max.
* Fig. 4: the two-agent Decentralized Follower collision (``named_scenario("fig4")``): the
  arena at the moment of deepest overlap, and h_12(t) of DF against Central and PCCA.
* Fig. 5: the three-agent Decentralized Reciprocal scenario (``named_scenario("fig5")``).

Figs. 2 and 3 need only ``trials.csv``; Figs. 1, 4 and 5 re-simulate (seconds) with the
parameters stored in ``tables.json``. Matplotlib's Agg canvas is used directly (no pyplot).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from numpy.typing import NDArray

from cbf_marl.barriers import pair_h, pair_index
from cbf_marl.envs.rendering import draw_arena
from cbf_marl.montecarlo.report import (
    atomic_write,
    load_tables_json,
    load_trials_csv,
    params_from_json,
)
from cbf_marl.montecarlo.trial import run_trial
from cbf_marl.params import ArenaParams
from cbf_marl.policies.spec import row_label
from cbf_marl.scenarios import sample_trials
from cbf_marl.scenes import named_scenario, scene_trials

FloatArray = NDArray[np.float64]

#: figure files written by :func:`make_figures` (without extension)
FIGURE_NAMES: tuple[str, ...] = (
    "fig1_snapshot",
    "fig2_convergence",
    "fig3_hmin",
    "fig4_df_collision",
    "fig5_dr_stationary",
)

_DPI = 110
_MARKERS = "osD^v<>ph*"


def _new_figure(figsize: tuple[float, float]) -> Any:
    fig = Figure(figsize=figsize, dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, out_dir: Path, name: str, formats: Sequence[str]) -> list[Path]:
    """Save ``fig`` as out_dir/name.<fmt> for each format, each file atomically."""
    paths = []
    for fmt in formats:
        meta = {"CreationDate": None} if fmt == "pdf" else None

        def write(f: Any, fmt: str = fmt, meta: Any = meta) -> None:
            fig.savefig(f, format=fmt, dpi=_DPI, bbox_inches="tight", metadata=meta)

        paths.append(atomic_write(out_dir / f"{name}.{fmt}", write, fsync=False))
    return paths


def _pair_h_traj(p: FloatArray, r_sq: float) -> FloatArray:
    """h_ij(t) for every pair: shape (T, n_pairs)."""
    return np.stack([pair_h(pk, r_sq) for pk in p])


def _per_trial(
    records: Sequence[Mapping[str, Any]], table: int, policies: Sequence[str], field: str
) -> FloatArray:
    """(n_policies, n_trials) array of ``field`` (NaN where None)."""
    rows = [r for r in records if r["table"] == table and r["policy"] in policies]
    if not rows:
        raise ValueError(f"trials.csv has no rows of table {table}")
    n = max(r["trial"] for r in rows) + 1
    out = np.full((len(policies), n), np.nan)
    idx = {p: i for i, p in enumerate(policies)}
    for r in rows:
        v = r[field]
        out[idx[r["policy"]], r["trial"]] = np.nan if v is None else float(v)
    return out


# ----- Fig. 1 ---------------------------------------------------------------------------------
def fig1_snapshot(
    params: ArenaParams,
    seed: int,
    n_agents: int,
    nominal: str = "lqr",
    trial: int = 0,
    policy: str = "pcca",
    at: float = 0.35,
    scene: str | None = None,
    scene_jitter: float | None = None,
) -> Any:
    """Fig. 1: trial ``trial`` of ``seed`` under ``policy``, drawn at fraction ``at`` of its run
    (of a named scene's trial set when ``scene`` is given, as ``cbf-marl table --scene``)."""
    params = replace(params, n_agents=n_agents, barrier_margin=0.0)
    if scene is None:
        sc = sample_trials(trial + 1, seed, params, n_agents)[trial]
    else:
        sc = scene_trials(scene, trial + 1, seed, params, n_agents, scene_jitter)[trial]
    res = run_trial(policy, sc, params, nominal=nominal, record=True)
    P = res.trajectory()[0]
    k = int(round(at * (len(P) - 1)))
    fig = _new_figure((5.0, 5.0))
    ax = fig.add_subplot(111)
    draw_arena(
        ax, params, P[k], sc.goals, sc.starts, trails=P[: k + 1], future=P[k:],
        title=f"{row_label(policy)}, {scene + ' ' if scene else ''}trial {trial} (seed {seed}), "
        f"t = {k * params.dt:.2f} s",
        obstacles=sc.obstacles,
    )
    return fig


# ----- Figs. 2 and 3 --------------------------------------------------------------------------
def fig2_convergence(
    records: Sequence[Mapping[str, Any]],
    policies: Sequence[str],
    horizon: float,
    table: int = 1,
) -> Any:
    """Fig. 2: convergence time per trial, sorted by the average over converged policies."""
    t = _per_trial(records, table, policies, "converge_time")
    with np.errstate(invalid="ignore"), _quiet_nanmean():
        avg = np.nanmean(t, axis=0)
    # max to min; trials no policy converged on come first
    order = np.argsort(-np.where(np.isnan(avg), np.inf, avg), kind="stable")
    x = np.arange(1, t.shape[1] + 1)
    fig = _new_figure((7.0, 4.0))
    ax = fig.add_subplot(111)
    # no-converge markers: one row per policy above the horizon line, so that two policies
    # failing on the same trial do not hide each other
    step = 0.035 * horizon
    for i, p in enumerate(policies):
        ti = t[i, order]
        (line,) = ax.plot(x, ti, marker=_MARKERS[i % len(_MARKERS)], ms=3.5, lw=0.9,
                          label=row_label(p))
        nc = np.isnan(ti)
        if nc.any():
            ax.plot(x[nc], np.full(nc.sum(), horizon + (i + 1) * step), ls="none",
                    marker="x", ms=6, mew=1.5, color=line.get_color())
    ax.axhline(horizon, color="0.5", lw=0.8, ls=":")
    ax.text(x[-1], horizon, "above the line: no converge (x, one row per policy) ",
            va="top", ha="right", fontsize=8, color="0.3")
    _integer_trial_ticks(ax, len(x))
    ax.set_xlabel("trial (sorted by average convergence time, max to min)")
    ax.set_ylabel("convergence time (s)")
    ax.set_title(f"Convergence time, table {table}, {t.shape[1]} trials")
    ax.legend(fontsize=8, ncol=3)
    ax.grid(alpha=0.3)
    return fig


def fig3_hmin(
    records: Sequence[Mapping[str, Any]], policies: Sequence[str], table: int = 1
) -> Any:
    """Fig. 3: per-trial h_min for every policy, sorted by the average over policies."""
    h = _per_trial(records, table, policies, "h_min")
    order = np.argsort(np.mean(h, axis=0), kind="stable")
    x = np.arange(1, h.shape[1] + 1)
    fig = _new_figure((7.0, 4.0))
    ax = fig.add_subplot(111)
    for i, p in enumerate(policies):
        ax.plot(x, h[i, order], marker=_MARKERS[i % len(_MARKERS)], ms=3.5, lw=0.9,
                label=row_label(p))
    ax.axhline(0.0, color="k", lw=0.8)
    _integer_trial_ticks(ax, len(x))
    ax.set_xlabel("trial (sorted by average h_min, min to max)")
    ax.set_ylabel(r"$h_{\min} = \min\ |\xi_{ij}|^2 - (2 r_0)^2$")
    ax.set_title(f"Minimum barrier value, table {table}, {h.shape[1]} trials")
    ax.legend(fontsize=8, ncol=3)
    ax.grid(alpha=0.3)
    return fig


def _integer_trial_ticks(ax: Any, n: int) -> None:
    """Trial numbers 1..n on the x axis as integers (at most ~12 ticks)."""
    from matplotlib.ticker import MaxNLocator  # matplotlib: figures only

    ax.xaxis.set_major_locator(MaxNLocator(nbins=12, integer=True, min_n_ticks=1))
    ax.set_xlim(0.5, n + 0.5)


class _quiet_nanmean:
    """Silence numpy's 'Mean of empty slice' for all-NaN columns."""

    def __enter__(self) -> None:

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc: Any) -> None:
        self._w.__exit__(*exc)


# ----- Figs. 4 and 5 --------------------------------------------------------------------------
def _named_figure(
    scenario_name: str,
    policy: str,
    compare: Sequence[str],
    params: ArenaParams,
    nominal: str,
) -> Any:


    sc = named_scenario(scenario_name)
    params = replace(params, n_agents=sc.n_agents, barrier_margin=0.0)
    runs = {p: run_trial(p, sc, params, nominal=nominal, record=True) for p in (policy, *compare)}
    res = runs[policy]
    P = res.trajectory()[0]
    h = _pair_h_traj(P, params.true_r_sq)  # (T, pairs)
    k = int(np.argmin(h.min(axis=1)))
    fig = _new_figure((10.0, 4.6))
    ax = fig.add_subplot(121)
    verdict = "collision" if res.h_min < 0 else "closest approach"
    draw_arena(
        ax, params, P[k], sc.goals, sc.starts, trails=P[: k + 1], future=P[k:],
        title=f"{row_label(policy)}: {verdict} at t = {k * params.dt:.2f} s "
        f"(h_min = {res.h_min:.2f})",
    )  # draw_arena rings the overlapping agents
    ax2 = fig.add_subplot(122)
    for p, r in runs.items():
        hp = _pair_h_traj(r.trajectory()[0], params.true_r_sq).min(axis=1)
        t = np.arange(len(hp)) * params.dt
        ax2.plot(t, hp, lw=1.6 if p == policy else 1.1, label=row_label(p))
    ax2.axhline(0.0, color="k", lw=0.8)
    ax2.set_yscale("symlog", linthresh=1.0)
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel(r"$\min_{i<j}\ |\xi_{ij}|^2 - (2 r_0)^2$")
    ax2.set_title(f"scenario {scenario_name}: barrier value over time")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def fig4_df_collision(params: ArenaParams, nominal: str = "lqr") -> Any:
    """Fig. 4: two agents crossing; DF collides, Central and PCCA do not."""
    return _named_figure("fig4", "df", ("centralized", "pcca"), params, nominal)


def fig5_dr_stationary(params: ArenaParams, nominal: str = "lqr") -> Any:
    """Fig. 5: a stationary middle agent; DR's QP turns infeasible and agents collide."""
    return _named_figure("fig5", "dr", ("centralized", "pcca"), params, nominal)


# ----- all figures ----------------------------------------------------------------------------
def make_figures(
    from_dir: str | Path,
    out_dir: str | Path | None = None,
    table: int = 1,
    formats: Sequence[str] = ("png", "pdf"),
) -> list[Path]:
    """Write Figs. 1-5 of the table run in ``from_dir`` into ``out_dir`` (default from_dir/figures).

    Raises FileNotFoundError when tables.json / trials.csv are missing.
    """

    from_dir = Path(from_dir)
    out = Path(out_dir) if out_dir is not None else from_dir / "figures"
    meta = load_tables_json(from_dir)
    records = load_trials_csv(from_dir)
    if table not in meta["tables"]:
        raise ValueError(f"{from_dir} has no table {table} (it has {meta['tables']})")
    for fmt in formats:
        if fmt not in ("png", "pdf", "svg"):
            raise ValueError(f"figure format must be png, pdf or svg, got {fmt!r}")
    params = params_from_json(meta)
    policies = list(meta["policies"])
    nominal = meta["nominal"]
    figs = {
        "fig1_snapshot": lambda: fig1_snapshot(
            params, meta["seed"], meta["n_agents"], nominal, scene=meta.get("scene"),
            scene_jitter=meta.get("scene_jitter"),
        ),
        "fig2_convergence": lambda: fig2_convergence(records, policies, params.horizon, table),
        "fig3_hmin": lambda: fig3_hmin(records, policies, table),
        "fig4_df_collision": lambda: fig4_df_collision(params, nominal),
        "fig5_dr_stationary": lambda: fig5_dr_stationary(params, nominal),
    }
    paths: list[Path] = []
    for name in FIGURE_NAMES:
        paths += _save(figs[name](), out, name, formats)
    return paths


# ----- beyond the paper: a scenario at its worst instant --------------------------------------
def worst_instant(
    policy: str,
    scenario: Any,
    params: ArenaParams,
    nominal: str = "lqr",
    title: str | None = None,
    max_steps: int | None = None,
) -> Any:
    """A trial of ``policy`` on ``scenario`` drawn at the sample of its smallest h (e.g. a
    scenario found by ``cbf-marl falsify``): paths so far solid, the rest dashed, the pair that
    comes closest ringed in red."""
    params = replace(params, n_agents=scenario.n_agents)
    res = run_trial(policy, scenario, params, nominal=nominal, record=True, max_steps=max_steps)
    P = res.trajectory()[0]
    h = _pair_h_traj(P, params.true_r_sq)  # (T, P)
    k, pair = np.unravel_index(int(np.argmin(h)), h.shape)
    fig = _new_figure((5.0, 5.0))
    ax = fig.add_subplot(111)
    if title is None:
        title = f"{policy}: h_min = {h[k, pair]:.3f} at t = {k * params.dt:.2f} s"
    draw_arena(ax, params, P[k], scenario.goals, scenario.starts, trails=P[: k + 1],
               future=P[k:], title=title, obstacles=scenario.obstacles)
    iu, ju = pair_index(scenario.n_agents)
    for a in (iu[pair], ju[pair]):
        ax.add_patch(Circle(tuple(P[k, a]), params.agent_radius, fill=False, ec="red",
                            lw=2.0, zorder=6))
    return fig


def sorted_per_trial(
    records: Sequence[Mapping[str, Any]],
    panels: Sequence[tuple[str, Sequence[str]]],
    field: str,
    table: int = 1,
    ylabel: str | None = None,
) -> Any:
    """One panel per (title, rows): each row's per-trial ``field`` of trials.csv sorted from
    min to max (trials without a value left out), e.g. ``h_min_noncoop`` of the mixes."""

    fig = _new_figure((4.6 * len(panels), 3.6))
    for m, (title, rows) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), m + 1)
        for k, row in enumerate(rows):
            vals = sorted(
                float(r[field])
                for r in records
                if r["table"] == table and r["policy"] == row and r[field] is not None
            )
            ax.plot(range(1, len(vals) + 1), vals, marker=_MARKERS[k % len(_MARKERS)], ms=3,
                    lw=1.0, label=row_label(row))
        ax.axhline(0.0, color="k", lw=0.8)
        ax.axhline(-1.0, color="r", lw=0.8, ls="--")
        ax.set_yscale("symlog", linthresh=0.1)
        ax.set_xlabel("trial (sorted)")
        ax.set_ylabel(ylabel or field)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
