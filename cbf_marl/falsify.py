"""Falsification: a CMA-ES search for starts and goals that make a policy collide.

The paper could not find a multi-agent case in which PCCA violates the constraints by more
than the discrete-time error (Sec. IV, "we could not find a multi-agent case ..."); this module
looks for one with a black-box optimizer on the real closed loop.

Decision vector x in R^{4N}: 2N points z_k in R^2 (the N starts, then the N goals), each mapped
into the disc of admissible centres |p| <= R = R0 - r0 by a smooth radial squashing

    p_k = R tanh(|z_k|) z_k / |z_k|                                      (:func:`squash`)

then the starts (and, separately, the goals) are pushed apart: every overlapping pair is moved
symmetrically along its centre line to 2 r0 (+ 1e-6) and projected back into the disc, for up
to ``SEPARATION_SWEEPS`` sweeps (:func:`separate`). Configurations that stay overlapping get
the fitness ``PENALTY`` + total overlap, so CMA-ES is pushed away from them.

Fitness (minimised): ``run_trial(policy, scenario, params, max_steps=horizon / dt).h_min``,
min over pairs and samples of |xi_ij|^2 - (2 r0)^2. The search uses a shorter horizon than the
paper's 100 s (default 30 s): h_min is a minimum over time, so the full-horizon value of a
scenario is at most the searched one; the top-k are replayed at the full horizon too.

CMA-ES runs with restarts from fresh random scenarios (``sample_trials``) until ``budget``
trial evaluations are spent: a run ends on CMA-ES's own stopping rules or when its best h_min
has not improved by more than ``PATIENCE_TOL`` for ``patience`` generations (the objective is
rugged and CMA-ES otherwise keeps polishing one local minimum). Each generation's population is
evaluated in parallel with joblib (ordered results). The top-k are the worst scenario of each
run, worst first (distinct basins rather than k copies of one), filled up with the next worst
evaluations when there are fewer runs than k. Everything derives from ``seed``: the same seed,
budget and policy give the same evaluations and the same worst scenarios for any ``n_jobs``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cma
import numpy as np
from numpy.typing import NDArray

from cbf_marl.montecarlo import parallel
from cbf_marl.montecarlo.report import (
    atomic_write_text,
    scenario_dict,
)
from cbf_marl.montecarlo.trial import run_trial
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.policies import make_policy
from cbf_marl.scenarios import Scenario, sample_trials

FloatArray = NDArray[np.float64]

#: fitness of a configuration whose agents still overlap after separation (plus the overlap)
PENALTY = 1.0e3
#: push-apart sweeps before a configuration counts as overlapping
SEPARATION_SWEEPS = 200
#: gap added to 2 r0 when separating (Scenario.validate needs distance >= 2 r0)
_GAP = 1e-6
#: |p| / R of an inverse-mapped point is clipped to this (artanh(1) is infinite)
_MAX_FRACTION = 0.995
#: the search horizon (s) unless given: h_min over a shorter horizon bounds the full one
DEFAULT_HORIZON = 30.0
#: generations without an improvement of a run's best h_min by more than PATIENCE_TOL: restart
DEFAULT_PATIENCE = 30
PATIENCE_TOL = 1e-3


def squash(z: FloatArray, radius: float) -> FloatArray:
    """p = R tanh(|z|) z / |z| per row of z (shape (k, 2)); smooth, onto the open disc."""
    z = np.asarray(z, dtype=float)
    rho = np.linalg.norm(z, axis=1, keepdims=True)
    # tanh(rho) / rho -> 1 as rho -> 0
    scale = np.where(rho > 1e-12, np.tanh(rho) / np.maximum(rho, 1e-300), 1.0)
    return radius * scale * z


def unsquash(p: FloatArray, radius: float) -> FloatArray:
    """An inverse of :func:`squash` (|p| / R clipped below 1)."""
    p = np.asarray(p, dtype=float)
    rho = np.linalg.norm(p, axis=1, keepdims=True)
    frac = np.minimum(rho / radius, _MAX_FRACTION)
    scale = np.where(rho > 1e-12, np.arctanh(frac) / np.maximum(rho, 1e-300), 1.0 / radius)
    return scale * p


def _overlap(pts: FloatArray, d: float) -> float:
    n = pts.shape[0]
    iu, ju = np.triu_indices(n, 1)
    dist = np.linalg.norm(pts[iu] - pts[ju], axis=1)
    return float(np.maximum(d - dist, 0.0).sum())


def separate(
    pts: FloatArray, d: float, radius: float, sweeps: int = SEPARATION_SWEEPS
) -> tuple[FloatArray, float]:
    """Push overlapping points apart to distance >= d inside the disc |p| <= radius.

    Returns (points, remaining total overlap); deterministic (a pair at the same spot is split
    along the direction of their index difference).
    """
    pts = np.array(pts, dtype=float)
    n = pts.shape[0]
    target = d + _GAP
    for _ in range(sweeps):
        moved = False
        for i in range(n):
            for j in range(i + 1, n):
                delta = pts[j] - pts[i]
                dist = math.hypot(delta[0], delta[1])
                if dist >= target:
                    continue
                if dist < 1e-12:
                    ang = 2.0 * math.pi * (j - i) / max(n, 2)
                    unit = np.array([math.cos(ang), math.sin(ang)])
                else:
                    unit = delta / dist
                push = 0.5 * (target - dist) + 1e-9
                pts[i] -= push * unit
                pts[j] += push * unit
                moved = True
        norms = np.linalg.norm(pts, axis=1)
        out = norms > radius
        if out.any():
            pts[out] *= (radius / norms[out])[:, None]
        if not moved:
            break
    return pts, _overlap(pts, d)


def decode(x: FloatArray, n_agents: int, params: ArenaParams) -> tuple[Scenario | None, float]:
    """The scenario of a decision vector (module docstring), or (None, overlap) if the agents
    could not be separated."""
    x = np.asarray(x, dtype=float)
    if x.shape != (4 * n_agents,):
        raise ValueError(f"x must have shape ({4 * n_agents},), got {x.shape}")
    R, d = params.wall_radius, 2.0 * params.agent_radius
    pts = squash(x.reshape(2 * n_agents, 2), R)
    starts, o1 = separate(pts[:n_agents], d, R)
    goals, o2 = separate(pts[n_agents:], d, R)
    if o1 > 0 or o2 > 0:
        return None, o1 + o2
    try:
        sc = Scenario(starts, goals).validate(params)
    except ValueError:
        return None, max(o1 + o2, 1e-9)
    return sc, 0.0


def encode(scenario: Scenario, params: ArenaParams) -> FloatArray:
    """A decision vector that decodes to (about) ``scenario``: the CMA-ES start points."""
    R = params.wall_radius
    pts = np.concatenate([scenario.starts, scenario.goals])
    return unsquash(pts, R).ravel()


# ----- evaluation (runs in the workers) -------------------------------------------------------
def evaluate(
    x: FloatArray,
    policy: str,
    n_agents: int,
    params: ArenaParams,
    max_steps: int,
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Fitness of one decision vector: the trial's h_min, or the penalty (module docstring)."""
    sc, overlap = decode(x, n_agents, params)
    if sc is None:
        return {
            "fitness": PENALTY + overlap,
            "h_min": None,
            "converge_time": None,
            "starts": None,
            "goals": None,
        }
    res = run_trial(policy, sc, params, record=False, max_steps=max_steps, **(options or {}))
    return {
        "fitness": float(res.h_min),
        "h_min": float(res.h_min),
        "converge_time": res.converge_time,
        "infeasible": bool(res.infeasible),
        "starts": sc.starts.tolist(),
        "goals": sc.goals.tolist(),
    }


def _evaluate_chunk(xs: Sequence[FloatArray], *args: Any) -> list[dict[str, Any]]:
    return [evaluate(x, *args) for x in xs]


# ----- the search ----------------------------------------------------------------------------
@dataclass
class Found:
    """One evaluated scenario of the search."""

    index: int
    restart: int
    generation: int
    h_min: float
    starts: list[list[float]]
    goals: list[list[float]]
    converge_time: float | None = None
    h_min_full: float | None = None
    converge_time_full: float | None = None


@dataclass
class FalsifyResult:
    """Outcome of :func:`falsify`.

    Attributes:
        policy, n_agents, budget, seed, horizon, patience: the search's setting.
        evaluations: trial evaluations spent (== budget).
        history: per evaluation (index, restart, generation, fitness).
        worst: the top-k lowest-h_min scenarios, worst first.
        restarts: CMA-ES runs started.
        wall_seconds: wall time of the search.
        params: the arena and controller parameters.
    """

    policy: str
    n_agents: int
    budget: int
    seed: int
    horizon: float
    params: ArenaParams
    patience: int | None = None
    evaluations: int = 0
    restarts: int = 0
    history: list[tuple[int, int, int, float]] = field(default_factory=list)
    worst: list[Found] = field(default_factory=list)
    wall_seconds: float = 0.0
    n_penalised: int = 0


def falsify(
    policy: str,
    n_agents: int = 5,
    budget: int = 2000,
    seed: int = 0,
    n_jobs: int = 1,
    horizon: float = DEFAULT_HORIZON,
    top_k: int = 5,
    sigma0: float = 0.5,
    popsize: int | None = None,
    params: ArenaParams | None = None,
    replay: bool = True,
    options: dict[str, Any] | None = None,
    progress: Any = None,
    patience: int | None = DEFAULT_PATIENCE,
) -> FalsifyResult:
    """Minimise h_min of ``policy`` over starts and goals with CMA-ES (module docstring).

    Args:
        policy: a registry key or a mix spec (``"pcca:4,none:1"``).
        n_agents: agents per scenario.
        budget: trial evaluations in total (over all restarts).
        seed: seeds the restarts' start scenarios and CMA-ES.
        n_jobs: joblib workers for each generation's population.
        horizon: simulated seconds per evaluation.
        top_k: worst scenarios kept.
        sigma0: CMA-ES initial step size (in the squashed coordinates, |z| ~ 1 is mid-disc).
        popsize: CMA-ES population (default: its own, 4 + 3 ln(4N)).
        params: arena parameters (default: :func:`cbf_marl.params.scaled_params` of n_agents).
        replay: rerun the top-k at the full horizon of ``params``.
        options: policy options (e.g. ``{"vel_noise": 0.01}``).
        progress: a callable ``(evaluations, best h_min)`` called after each generation.
        patience: restart after this many generations without improvement (None: never).
    """
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive integer, got {budget!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not horizon > 0:
        raise ValueError(f"horizon must be > 0 seconds, got {horizon!r}")
    if top_k < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k!r}")
    if patience is not None and patience < 1:
        raise ValueError(f"patience must be None or >= 1, got {patience!r}")
    params = replace(params or scaled_params(n_agents), n_agents=n_agents)
    make_policy(policy, params, **(options or {})).reset(n_agents)  # fail early: bad names/mix
    max_steps = int(round(horizon / params.dt))
    out = FalsifyResult(policy, n_agents, budget, seed, float(horizon), params, patience)
    found: list[Found] = []
    t0 = time.perf_counter()
    n_workers = parallel.effective_n_jobs(n_jobs)
    args = (policy, n_agents, params, max_steps, options)
    best = math.inf
    restart = 0
    while out.evaluations < budget:
        # a fresh random start scenario per restart, from (seed, restart) only
        (sc0,) = sample_trials(
            1, seed=10_000 * seed + restart, params=params, n_agents=n_agents
        )
        opts = {
            "seed": 1_000_003 * seed + restart + 1,
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
            "maxfevals": budget - out.evaluations,
        }
        if popsize:
            opts["popsize"] = popsize
        es = cma.CMAEvolutionStrategy(encode(sc0, params), sigma0, opts)
        gen = 0
        run_best, stale = math.inf, 0
        while not es.stop() and out.evaluations < budget:
            xs = es.ask()
            xs = xs[: budget - out.evaluations]
            chunks = [xs[k::n_workers] for k in range(n_workers)]
            res_chunks = parallel.parallel_ordered(
                _evaluate_chunk, [(c, *args) for c in chunks if c], n_jobs
            )
            # undo the round-robin split: candidate m is chunk m % W, position m // W
            results = [res_chunks[m % n_workers][m // n_workers] for m in range(len(xs))]
            fit = [r["fitness"] for r in results]
            for r in results:
                out.history.append((out.evaluations, restart, gen, r["fitness"]))
                if r["h_min"] is None:
                    out.n_penalised += 1
                else:
                    found.append(
                        Found(
                            out.evaluations,
                            restart,
                            gen,
                            r["h_min"],
                            r["starts"],
                            r["goals"],
                            r["converge_time"],
                        )
                    )
                    best = min(best, r["h_min"])
                out.evaluations += 1
            if len(xs) == es.popsize:
                es.tell(xs, fit)
            gen += 1
            if min(fit) < run_best - PATIENCE_TOL:
                run_best, stale = min(fit), 0
            else:
                stale += 1
                if patience is not None and stale >= patience:
                    break
            if progress is not None:
                progress(out.evaluations, best)
        restart += 1
    out.restarts = restart
    found.sort(key=lambda f: (f.h_min, f.index))
    best_of_run: dict[int, Found] = {}
    for f in found:
        best_of_run.setdefault(f.restart, f)
    picked = sorted(best_of_run.values(), key=lambda f: (f.h_min, f.index))[:top_k]
    chosen = {f.index for f in picked}
    picked += [f for f in found if f.index not in chosen][: top_k - len(picked)]
    out.worst = sorted(picked, key=lambda f: (f.h_min, f.index))
    if replay:
        for f in out.worst:
            res = run_trial(
                policy,
                Scenario(np.asarray(f.starts, dtype=float), np.asarray(f.goals, dtype=float)),
                params,
                record=False,
                **(options or {}),
            )
            f.h_min_full, f.converge_time_full = float(res.h_min), res.converge_time
    out.wall_seconds = time.perf_counter() - t0
    return out


# ----- files ---------------------------------------------------------------------------------
def write_result(result: FalsifyResult, out_dir: str | Path) -> list[Path]:
    """worst_01.json ... (replayable scenarios), history.csv and falsify.json (the summary)."""
    out_dir = Path(out_dir)
    files = []
    worst = []
    for rank, f in enumerate(result.worst, 1):
        name = f"falsify {result.policy} seed {result.seed} rank {rank}"
        path = out_dir / f"worst_{rank:02d}.json"
        files.append(
            atomic_write_text(
                path, json.dumps(scenario_dict(f.starts, f.goals, name), indent=1) + "\n"
            )
        )
        worst.append({"rank": rank, "file": path.name, **dataclasses.asdict(f)})
    lines = ["evaluation,restart,generation,fitness"]
    lines += [f"{i},{r},{g},{fit:.17g}" for i, r, g, fit in result.history]
    files.append(atomic_write_text(out_dir / "history.csv", "\n".join(lines) + "\n"))
    summary = {
        "policy": result.policy,
        "n_agents": result.n_agents,
        "budget": result.budget,
        "seed": result.seed,
        "horizon": result.horizon,
        "patience": result.patience,
        "evaluations": result.evaluations,
        "restarts": result.restarts,
        "n_penalised": result.n_penalised,
        "wall_seconds": result.wall_seconds,
        "params": dataclasses.asdict(result.params),
        "worst": worst,
    }
    files.append(atomic_write_text(out_dir / "falsify.json", json.dumps(summary, indent=1)))
    return files
