"""Lock-step batched trials: B trials of one (policy, params, options) simulated together.

:func:`simulate_batch` is :func:`cbf_marl.montecarlo.trial.run_trial` followed by
:func:`~cbf_marl.montecarlo.trial.result_dict` for B trials at once: states of shape (B, N, 2),
the LQR nominal, the filter (:mod:`cbf_marl.policies.batch`), the env's acceleration clip, the
ZOH step, convergence, h_min and the per-trial bookkeeping vectorised over the batch (finished
trials dropped), with the very floating-point operations of the per-trial loop, so each result
dict is **equal** to the per-trial one (``tests/test_batch.py``, every policy, hundreds of
trials) and does not depend on which trials share a batch.

:func:`batchable` says which trials have a batched form: the paper's LQR nominal (``"lqr"``),
no static obstacles, at least 2 agents, and a filter that :func:`cbf_marl.policies.batch.
batch_filter` accepts (no sensing noise or finite sensing radius, no deadlock resolution ...).
Every other trial runs through the per-trial loop (:mod:`cbf_marl.montecarlo.tables` decides).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import pair_index
from cbf_marl.dynamics import step as zoh_step
from cbf_marl.montecarlo.trial import RESULT_FIELDS, _single_threaded_blas
from cbf_marl.params import ArenaParams
from cbf_marl.policies import make_policy
from cbf_marl.policies.base import LEAST_INFEASIBLE, NOMINAL
from cbf_marl.policies.batch import BatchFilter, batch_filter
from cbf_marl.policies.nominal import LQR, make_nominal
from cbf_marl.policies.spec import is_mix
from cbf_marl.scenarios import Scenario

FloatArray = NDArray[np.float64]


def _prepare(
    policy: str, params: ArenaParams, nominal: str, options: Mapping[str, Any], n: int
) -> tuple[BatchFilter, tuple[float, float]] | None:
    if nominal != "lqr" or is_mix(policy) or n < 2:
        return None
    params = replace(params, n_agents=n) if params.n_agents != n else params
    nom = make_nominal(nominal, params)
    if not isinstance(nom, LQR) or nom._scalar is None or nom.max_error < np.inf:
        return None  # the batch's LQR is the plain one (not the saturated lqr_max_speed form)
    bf = batch_filter(make_policy(policy, params, **dict(options)), n)
    return None if bf is None else (bf, nom._scalar)


def batchable(
    policy: str,
    scenario: Scenario,
    params: ArenaParams,
    nominal: str = "lqr",
    options: Mapping[str, Any] | None = None,
) -> bool:
    """Whether :func:`simulate_batch` runs this trial (else: the per-trial loop)."""
    if scenario.n_obstacles:
        return False
    return _prepare(policy, params, nominal, options or {}, scenario.n_agents) is not None


class _Book:
    """The per-trial counters of ``run_trial`` for the active rows of a batch."""

    def __init__(self, B: int, n: int, P: int) -> None:
        self.h_min = np.full(B, np.inf)
        self.pair_min = np.full((B, P), np.inf)
        self.h_after = np.full(B, np.inf)
        self.t_goal = np.full((B, n), np.nan)
        self.path = np.zeros((B, n))
        self.n_inf_steps = np.zeros(B, dtype=np.int64)
        self.n_li = np.zeros(B, dtype=np.int64)
        self.n_clip = np.zeros(B, dtype=np.int64)
        self.inf_agent = np.zeros((B, n), dtype=np.int64)
        self.u_max = np.zeros(B)
        self.slack_max = np.zeros(B)
        self.any_inf = np.zeros(B, dtype=bool)

    def keep(self, rows: NDArray[np.intp]) -> None:
        for name, val in vars(self).items():
            setattr(self, name, val[rows])


def simulate_batch(
    policy: str,
    scenarios: Sequence[Scenario],
    params: ArenaParams,
    nominal: str = "lqr",
    options: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
) -> list[dict[str, Any]]:
    """The result dicts (``result_dict(run_trial(policy, sc, params, nominal, record=True,
    max_steps, **options), params.true_r_sq)``) of ``scenarios``, in order, computed in lock
    step. Every trial must be :func:`batchable` with the same number of agents."""
    if not scenarios:
        return []
    n = scenarios[0].n_agents
    if any(sc.n_agents != n or sc.n_obstacles for sc in scenarios):
        raise ValueError("simulate_batch needs trials with the same n_agents and no obstacles")
    params = replace(params, n_agents=n) if params.n_agents != n else params
    for sc in scenarios:
        sc.validate(params)
    prep = _prepare(policy, params, nominal, options or {}, n)
    if prep is None:
        raise ValueError(f"policy {policy!r} with these options has no batched form")
    horizon = params.max_cycles if max_steps is None else int(max_steps)
    if horizon < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps!r}")
    with _single_threaded_blas():
        return _simulate(prep[0], prep[1], scenarios, params, horizon)


def _simulate(
    bf: BatchFilter,
    gains: tuple[float, float],
    scenarios: Sequence[Scenario],
    params: ArenaParams,
    horizon: int,
) -> list[dict[str, Any]]:
    B, n = len(scenarios), scenarios[0].n_agents
    kp, kv = gains
    goals = np.stack([sc.goals for sc in scenarios]).astype(float)
    p = np.stack([sc.starts for sc in scenarios]).astype(float)
    v = np.stack([sc.velocities for sc in scenarios]).astype(float)
    a_prev = np.zeros((B, n, 2))
    dt, umax, true_r_sq = params.dt, params.max_accel, params.true_r_sq
    pos_tol_sq, vel_tol_sq = params.goal_pos_tol**2, params.goal_vel_tol**2
    iu, ju = pair_index(n)
    book = _Book(B, n, iu.size)
    trial = np.arange(B)  # the scenario index of each active row
    out: list[dict[str, Any] | None] = [None] * B
    bf.reset(B)
    k = 0
    while True:
        # (xi_ij, v_ij) of every pair, as barriers.pair_terms / pair_h gather them
        X = np.concatenate([p, v], axis=2)
        X = X[:, iu] - X[:, ju]
        xi = X[..., :2]
        xx = np.add.reduce(xi * xi, axis=2)
        h = (xx - true_r_sq).min(axis=1)  # barriers.pair_h against the true size
        book.h_min = np.minimum(book.h_min, h)
        if k > 0:  # h_min_after_start: the samples after the initial instant
            book.h_after = np.minimum(book.h_after, h)
        # outcomes.trajectory_extras' per-pair minimum over the samples
        book.pair_min = np.minimum(book.pair_min, np.einsum("tpk,tpk->tp", xi, xi) - true_r_sq)
        dp = p - goals  # metrics.agents_converged
        conv = (np.add.reduce(dp * dp, axis=2) < pos_tol_sq) & (
            np.add.reduce(v * v, axis=2) < vel_tol_sq
        )
        newly = conv & np.isnan(book.t_goal)
        if newly.any():
            book.t_goal[newly] = k * dt
        done_conv = conv.all(axis=1)
        done = done_conv | (k >= horizon)
        if done.any():
            for r in np.flatnonzero(done):
                ct = k * dt if done_conv[r] else None
                out[int(trial[r])] = _result(book, int(r), k, ct, p[r], v[r], goals[r])
            rows = np.flatnonzero(~done)
            if rows.size == 0:
                break
            trial, p, v, a_prev, goals = trial[rows], p[rows], v[rows], a_prev[rows], goals[rows]
            X, xx, dp = X[rows], xx[rows], dp[rows]
            book.keep(rows)
            bf.keep(rows)
        u0 = -kp * dp - kv * v  # LQR, the scalar-gain form: -kp (p - g) - kv v
        if not np.isfinite(u0).all():
            raise ValueError("u_nom must be finite (no NaN or inf)")
        res = bf.step(p, v, a_prev, u0, k, X, xx)
        st = res.status.max(axis=1)
        st_max = st.max()
        if st_max >= LEAST_INFEASIBLE:
            li = st >= LEAST_INFEASIBLE
            book.n_li += np.count_nonzero(res.status >= LEAST_INFEASIBLE, axis=1) * li
            inf = li & res.infeasible.any(axis=1)
            book.any_inf |= inf
            book.n_inf_steps += inf
            book.inf_agent += res.infeasible * inf[:, None]
        if st_max > NOMINAL:  # a QP was solved: the wall slack may be non-zero
            qp = st > NOMINAL
            book.slack_max[qp] = np.maximum(book.slack_max[qp], res.wall_slack[qp].max(axis=1))
        u = res.u
        u_abs = np.abs(u).max(axis=(1, 2))
        book.u_max = np.maximum(book.u_max, u_abs)
        if u_abs.max() > umax:  # the env's action box (dynamics.clip_accel)
            book.n_clip += np.count_nonzero(np.abs(u) > umax, axis=(1, 2))
            u = np.clip(u, -umax, umax)
        p_next, v = zoh_step(p, v, u, dt)
        dp = p_next - p
        book.path += np.sqrt(np.add.reduce(dp * dp, axis=2))
        p = p_next
        a_prev = u
        k += 1
    return out  # type: ignore[return-value]


def _result(
    book: _Book,
    r: int,
    k: int,
    converge_time: float | None,
    p: FloatArray,
    v: FloatArray,
    goals: FloatArray,
) -> dict[str, Any]:
    """Row r's result dict, as ``result_dict(run_trial(...))`` builds it."""
    h_min = float(book.h_min[r])
    out = {
        "converge_time": converge_time,
        "h_min": h_min,
        "infeasible": bool(book.any_inf[r]),
        "steps": int(k),
        "n_infeasible_steps": int(book.n_inf_steps[r]),
        "n_least_infeasible": int(book.n_li[r]),
        "collided": bool(h_min < 0.0),
        "n_clipped": int(book.n_clip[r]),
        "max_accel_used": float(book.u_max[r]),
        "max_wall_slack": float(book.slack_max[r]),
        "infeasible_per_agent": [int(x) for x in book.inf_agent[r]],
        "time_to_goal": [None if np.isnan(t) else float(t) for t in book.t_goal[r]],
        "path_length": [float(x) for x in book.path[r]],
        "h_min_after_start": float(book.h_after[r]),
        "h_obs_min": None,  # no obstacles (batchable)
        "n_deadlock_active": 0,
        "pair_h_min": [float(x) for x in book.pair_min[r]],
        "final_speed": [float(x) for x in np.linalg.norm(v, axis=1)],
        "final_dist": [float(x) for x in np.linalg.norm(p - goals, axis=1)],
    }
    if tuple(out) != RESULT_FIELDS:  # pragma: no cover - a field added in one place only
        raise RuntimeError("simulate_batch and RESULT_FIELDS disagree")
    return out
