"""Where a nominal's convergence time goes, and what its residual does in a stall (issue 11).

    python scripts/rl_anatomy.py free --nominal rl:shipped --nominal lqr --q 20 --trials 40 --seed 2
    python scripts/rl_anatomy.py stall --model shipped --trial 361 --seed 2 --filter centralized

``free``: per nominal, the mean convergence time of ``sample_trials(TRIALS, SEED)`` unshielded
(``none``: the agents pass through each other, so this is the free-space time of the nominal
alone) and under each ``--filter``, the trials converged and h_min; the difference is what the
interactions cost. ``--q`` sets ``lqr_q`` for the ``lqr`` nominals.

``stall``: replays one trial with ``rl:MODEL`` and, for the agent that arrives last, splits
its nominal every ``--every`` seconds into the base LQR, the residual and the deployed nominal
u_0 (after the gates) along the unit normal n towards its nearest neighbour and the tangent t:
a residual whose tangential part cancels the LQR's holds the pair in contact
(docs/results/rl_front.md, "Beating the gated front").
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import numpy as np

from cbf_marl.montecarlo import run_trial
from cbf_marl.params import scaled_params
from cbf_marl.scenarios import sample_trials


def free(args: argparse.Namespace) -> None:
    from cbf_marl.rl.evaluation import evaluate_nominal

    trials = sample_trials(args.trials, seed=args.seed)
    params = replace(scaled_params(5), lqr_q=args.q)
    for nominal in args.nominal:
        cells = []
        for policy in ("none", *args.filter):
            r = evaluate_nominal(nominal, policy, trials, params)
            t = r["converge_time_mean"]
            cells.append(
                f"{policy} {'none' if t is None else f'{t:.2f}'} s "
                f"({round(r['success_rate'] * len(trials))}/{len(trials)}, h_min {r['h_min']:+.3f})"
            )
        label = f"lqr(q={args.q:g})" if nominal == "lqr" else nominal
        print(f"{label:24s} " + "; ".join(cells))


def stall(args: argparse.Namespace) -> None:
    from cbf_marl.policies.rl import load_policy, predict_deterministic, resolve_model_path
    from cbf_marl.rl.features import lqr_axis_gains, nominal_accel, rl_features

    params = scaled_params(5)
    sc = sample_trials(args.trial + 1, seed=args.seed)[args.trial]
    path = resolve_model_path(args.model)
    r = run_trial(args.filter, sc, params=params, nominal=f"rl:{path}", record=True)
    tg = np.array([np.nan if t is None else t for t in r.time_to_goal])
    print(f"trial {args.trial} of seed {args.seed} under {args.filter}: converged at "
          f"{r.converge_time} s; time to goal per agent {np.round(tg, 2)}")
    policy, spec = load_policy(path)
    kp, kv = lqr_axis_gains(spec.residual_q or 0.0)
    i = int(np.nanargmax(tg)) if np.isfinite(tg).any() else 0
    for t in np.arange(args.every, min(r.p.shape[0] * params.dt, args.until), args.every):
        k = int(round(t / params.dt))
        P, V, U = r.p[k], r.v[k], r.u[k - 1]
        a = predict_deterministic(policy, rl_features(P, V, sc.goals, U, params, spec))
        u0 = nominal_accel(a, P, V, sc.goals, spec, params)[i]
        u_lqr = kp * (sc.goals[i] - P[i]) - kv * V[i]
        res = spec.accel_scale * np.clip(a[i], -1.0, 1.0)
        d = np.linalg.norm(P - P[i], axis=1)
        d[i] = np.inf
        j = int(np.argmin(d))
        n = (P[j] - P[i]) / d[j]
        tan = np.array([-n[1], n[0]])
        h = d[j] ** 2 - params.true_r_sq
        print(f"t={t:5.2f} agent {i}: |e| {np.linalg.norm(sc.goals[i] - P[i]):5.2f} m, "
              f"speed {np.linalg.norm(V[i]):4.2f}, nearest {j} at h {h:+.3f}"
              f" | n/t: LQR {u_lqr @ n:+6.2f} {u_lqr @ tan:+5.2f}, residual {res @ n:+5.2f} "
              f"{res @ tan:+5.2f}, u_0 {u0 @ n:+6.2f} {u0 @ tan:+5.2f}, applied {U[i] @ n:+5.2f} "
              f"{U[i] @ tan:+5.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("free", help="free-space and shielded convergence times per nominal")
    f.add_argument("--nominal", action="append", required=True, help="lqr or rl:MODEL")
    f.add_argument("--q", type=float, default=0.2, help="lqr_q of the lqr nominals")
    f.add_argument("--filter", action="append", default=None, help="(pcca, centralized)")
    f.add_argument("--trials", type=int, default=40)
    f.add_argument("--seed", type=int, default=2)
    s = sub.add_parser("stall", help="a trial's last agent: LQR, residual and u_0 along n, t")
    s.add_argument("--model", default="shipped")
    s.add_argument("--trial", type=int, required=True)
    s.add_argument("--seed", type=int, default=2)
    s.add_argument("--filter", default="centralized")
    s.add_argument("--every", type=float, default=2.0, help="seconds between samples")
    s.add_argument("--until", type=float, default=10.0, help="last sample (s)")
    args = ap.parse_args()
    if args.cmd == "free":
        args.filter = args.filter or ["pcca", "centralized"]
        free(args)
    else:
        stall(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
