"""Why the random obstacle fields gridlock (issue 21): the stuck agents of failed trials.

    python scripts/gridlock_diagnose.py --scene obstacles_dense --n-agents 8 --seeds 100-119 \\
        --policies centralized,pcca [--option "{...}"]

Trial s is trial 0 of ``scene_trials(scene, 1, seed=s)``, run with ``nominal="path"`` and
``deadlock_resolution=True`` (or ``{"rule": "turns", **OPTION}``). Tuning seeds only (100-199);
the evaluation seed 0 goes through scripts/scene_tables.py. For a trial that does not converge,
every agent away from its goal at the end (|p_i - g_i| > 0.5) gets one cause, the first that
holds:

* ``walled_off``: no path to its goal on the map with the agents parked at their goals as
  discs of radius r0 (margin 0), though the map alone has one: parked agents close the way;
* ``no_path_margin``: the planner's map (margin 0.3) has no path but the map with margin 0 has:
  the inflation closed a gap an agent fits through;
* ``jam``: another agent away from its goal within 2 r0 + 0.5 (two or more unfinished agents
  pressed together: a head-on or crowd gridlock); ``head_on`` when their directions to their
  goals point against each other (cosine < 0), else ``jam_same_way``; with the suffix ``_lane``
  when the pair's midpoint lies in a one-lane passage (its distance to the wall plus its
  distance to the nearest obstacle's surface is below 4 r0: two agents cannot pass side by side);
* ``at_parked``: pressed against an agent parked at its goal (a way exists around it);
* ``at_obstacle``: pressed against an obstacle (the CBF's local minimum);
* ``moving``: none of these, moving at the end (mean speed over the last 5 s > 0.05);
* ``other``.
"""

from __future__ import annotations

import argparse
import ast
import time
from collections import Counter

import numpy as np
from giveway_tune import seeds_of  # the tuning seeds' "100-119" syntax

from cbf_marl.montecarlo import run_trial
from cbf_marl.policies.path import Roadmap
from cbf_marl.scenes import scene_trials


def classify(p_end, v_tail, goals, obstacles, params):  # noqa: ANN001, ANN201
    """One cause per agent away from its goal at the end (module docstring)."""
    r0 = params.agent_radius
    off = np.linalg.norm(p_end - goals, axis=1) > 0.5
    parked = np.flatnonzero(~off)
    causes: dict[int, str] = {}
    rm0 = Roadmap(obstacles, params, margin=0.0)
    rm3 = Roadmap(obstacles, params)
    for i in np.flatnonzero(off):
        blockers = np.vstack(
            [obstacles, np.column_stack([p_end[parked], np.full(len(parked), r0)])]
        )
        if (
            rm0.plan(p_end[i], goals[i]) is not None
            and Roadmap(blockers, params, 0.0).plan(p_end[i], goals[i]) is None
        ):
            causes[int(i)] = "walled_off"
            continue
        if rm3.plan(p_end[i], goals[i]) is None and rm0.plan(p_end[i], goals[i]) is not None:
            causes[int(i)] = "no_path_margin"
            continue
        d = np.linalg.norm(p_end - p_end[i], axis=1)
        near = (d < 2 * r0 + 0.5) & (np.arange(len(p_end)) != i)
        jam = np.flatnonzero(near & off)
        if len(jam):
            gi = goals[i] - p_end[i]
            cos = [float(gi @ (goals[j] - p_end[j])) for j in jam]
            k = int(jam[int(np.argmin(cos))])
            m = 0.5 * (p_end[i] + p_end[k])
            width = params.arena_radius - float(np.linalg.norm(m))
            if len(obstacles):
                width += float(
                    np.min(np.linalg.norm(obstacles[:, :2] - m, axis=1) - obstacles[:, 2])
                )
            lane = "_lane" if width < 4 * r0 else ""
            causes[int(i)] = ("head_on" if min(cos) < 0 else "jam_same_way") + lane
            continue
        if np.any(near & ~off):
            causes[int(i)] = "at_parked"
            continue
        do = np.linalg.norm(obstacles[:, :2] - p_end[i], axis=1) - obstacles[:, 2]
        if len(do) and do.min() < r0 + 0.5:
            causes[int(i)] = "at_obstacle"
            continue
        speed = float(np.mean(np.linalg.norm(v_tail[:, i], axis=1)))
        causes[int(i)] = "moving" if speed > 0.05 else "other"
    return causes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="obstacles_dense")
    ap.add_argument("--n-agents", type=int, default=8)
    ap.add_argument("--seeds", default="100-119")
    ap.add_argument("--policies", default="centralized,pcca")
    ap.add_argument("--option", default=None, help="protocol options (a dict literal)")
    args = ap.parse_args(argv)
    option: object = (
        True if args.option is None else {"rule": "turns", **ast.literal_eval(args.option)}
    )
    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    per_agent: dict[str, Counter[str]] = {p: Counter() for p in policies}
    per_trial: dict[str, Counter[str]] = {p: Counter() for p in policies}
    stats = {p: [0, 0, np.inf, np.inf] for p in policies}
    t0 = time.time()
    for s in seeds_of(args.seeds):
        sc = scene_trials(args.scene, 1, s, n_agents=args.n_agents)[0]
        params = sc.default_params()
        for pol in policies:
            r = run_trial(pol, sc, nominal="path", deadlock_resolution=option)
            st = stats[pol]
            st[0] += 1
            st[1] += int(r.converge_time is not None)
            st[2] = min(st[2], r.h_min)
            st[3] = min(st[3], r.h_obs_min)
            line = (
                f"{args.scene} N={args.n_agents} seed={s} {pol}: t={r.converge_time} "
                f"h_min={r.h_min:.4f} h_obs_min={r.h_obs_min:.4f}"
            )
            if r.converge_time is None:
                assert r.p is not None and r.v is not None
                tail = max(1, round(5.0 / params.dt))
                c = classify(
                    np.asarray(r.p)[-1], np.asarray(r.v)[-tail:], sc.goals, sc.obstacles, params
                )
                per_agent[pol].update(c.values())
                per_trial[pol].update(set(c.values()) or {"none_away"})
                line += " " + " ".join(f"{i}:{k}" for i, k in sorted(c.items()))
            print(line, flush=True)
    for pol in policies:
        n, c, h, ho = stats[pol]
        print(
            f"SUMMARY {args.scene} N={args.n_agents} {pol}: {c}/{n} converged, "
            f"h_min {h:.4f}, h_obs_min {ho:.4f}"
        )
        print(f"  agents by cause: {dict(per_agent[pol].most_common())}")
        print(f"  failed trials with the cause: {dict(per_trial[pol].most_common())}")
    print(f"wall {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
