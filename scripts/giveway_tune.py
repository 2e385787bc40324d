"""Convergence of the recommended stack on scene trials, one line per trial (issue 21 tuning).

    python scripts/giveway_tune.py --scene obstacles_dense --n-agents 8 --seeds 100-109 \\
        --trials 2 --policies centralized,pcca [--give-way "{'window': 2.0}"]

Trial (s, k) is trial k of ``scene_trials(scene, trials, seed=s)`` (the k-th child of
``SeedSequence(s)``, as ``cbf-marl table --scene S --seed s`` draws it), run with
``nominal="path"`` and ``deadlock_resolution={"rule": "turns", "give_way": GIVE_WAY}`` (``False``:
the same as ``deadlock_resolution=True``; the rule is opt-in). Tune only on seeds 100-199; the
evaluation seed (3000) goes through scripts/scene_tables.py.
"""

from __future__ import annotations

import argparse
import ast
import time

import numpy as np

from cbf_marl.montecarlo import run_trial
from cbf_marl.scenes import scene_trials


def seeds_of(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, dash, hi = part.partition("-")
        out.extend(range(int(lo), int(hi) + 1) if dash else [int(lo)])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="obstacles")
    ap.add_argument("--n-agents", type=int, default=8)
    ap.add_argument("--seeds", default="100-109")
    ap.add_argument("--trials", type=int, default=1, help="trials per seed")
    ap.add_argument("--policies", default="centralized,pcca")
    ap.add_argument("--give-way", default="True", help="a Python literal: True, False or a dict")
    ap.add_argument("--option", default="{}", help="more protocol options (a dict literal)")
    ap.add_argument("--save-failures", default=None, help="an .npz of the failed trials' runs")
    args = ap.parse_args(argv)
    gw = ast.literal_eval(args.give_way)
    option = {"rule": "turns", "give_way": gw, **ast.literal_eval(args.option)}
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    stats = {p: [0, 0, np.inf, np.inf] for p in policies}
    saved: dict[str, np.ndarray] = {}
    t0 = time.time()
    for s in seeds_of(args.seeds):
        for k, sc in enumerate(scene_trials(args.scene, args.trials, s, n_agents=args.n_agents)):
            for pol in policies:
                r = run_trial(
                    pol,
                    sc,
                    nominal="path",
                    record=args.save_failures is not None,
                    deadlock_resolution=option,
                )
                st = stats[pol]
                st[0] += 1
                st[1] += int(r.converge_time is not None)
                st[2] = min(st[2], r.h_min)
                st[3] = min(st[3], r.h_obs_min)
                home = sum(t is not None for t in r.time_to_goal)
                print(
                    f"{args.scene} N={args.n_agents} seed={s} k={k} {pol}: "
                    f"converged={r.converge_time is not None} t={r.converge_time} "
                    f"home={home}/{len(r.time_to_goal)} h_min={r.h_min:.4f} "
                    f"h_obs_min={r.h_obs_min:.4f} active={r.n_deadlock_active}",
                    flush=True,
                )
                if r.converge_time is None and r.p is not None:
                    key = f"{pol}_s{s}_k{k}"
                    saved[key + "_p"] = np.asarray(r.p)[::10]
                    saved[key + "_goals"] = sc.goals
                    saved[key + "_obst"] = sc.obstacles
    for pol, (n, c, h, ho) in stats.items():
        print(
            f"SUMMARY {args.scene} N={args.n_agents} {pol}: {c}/{n} converged "
            f"({100.0 * c / max(n, 1):.0f} %), h_min {h:.4f}, h_obs_min {ho:.4f}"
        )
    print(f"wall {time.time() - t0:.0f} s")
    if args.save_failures and saved:
        np.savez_compressed(args.save_failures, **saved)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
