"""Why PCCA hosts still collide with a non-cooperating agent: the worst instants of the serious
cooperating/non-cooperating violations of a mix table run, and the same trials at smaller dt.

Reads trials.csv of a ``cbf-marl table --mix ...`` run (``--from``), re-simulates every Table I
trial of ``--mix`` whose h_min between a cooperating and a non-cooperating agent is below
``--below``, and writes the table between the ``mixdiag`` markers of docs/beyond.md::

    python scripts/mix_diagnose.py --from results/beyond/mix --mix pcca:4,none:1
    python scripts/mix_diagnose.py --trace 61 --host 3 --intruder 4   # print one trial's loop

``--trace`` prints, every other sample before the worst instant, what PCCA host ``--host``
believes of ``--intruder``: its copy u*_ij, the correction w_hat_j, their sum (the predicted
acceleration) and what the intruder really applied (no file is written).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
from _docs import fmt, replace_section

from cbf_marl.montecarlo import StepInfo, run_trial
from cbf_marl.montecarlo.outcomes import worst_pair
from cbf_marl.montecarlo.report import load_tables_json, load_trials_csv, params_from_json
from cbf_marl.policies.spec import assignment_of, canonical_row
from cbf_marl.scenarios import sample_trials


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="src", default="results/beyond/mix")
    ap.add_argument("--mix", default="pcca:4,none:1")
    ap.add_argument("--below", type=float, default=-1.0)
    ap.add_argument("--dts", default="0.05,0.025,0.0125")
    ap.add_argument("--wall-weight", type=float, default=1.0, help="a weaker wall penalty rho")
    ap.add_argument("--trace", type=int, default=None, help="trial to trace (see docstring)")
    ap.add_argument("--host", type=int, default=3)
    ap.add_argument("--intruder", type=int, default=4)
    ap.add_argument("--doc", default="docs/beyond.md")
    args = ap.parse_args(argv)
    mix = canonical_row(args.mix)
    meta = load_tables_json(args.src)
    params = params_from_json(meta)
    n = meta["n_agents"]
    asg = assignment_of(mix, n)
    recs = [
        r
        for r in load_trials_csv(args.src)
        if r["table"] == 1 and r["policy"] == mix and (r["h_min_noncoop"] or 0.0) < args.below
    ]
    scs = sample_trials(meta["trials"], meta["seed"], params, n)
    if args.trace is not None:
        return trace(mix, scs[args.trace], params, args.host, args.intruder)
    dts = [float(x) for x in args.dts.split(",")]
    head = "| trial | h_min vs none | t (s) | host | host's gap to the wall | " + " | ".join(
        [f"h_min vs none, dt = {dt:g}" for dt in dts] + [f"rho = {args.wall_weight:g}"]
    )
    lines = [
        f"Command: `python scripts/mix_diagnose.py --from {args.src} --mix {mix} --below "
        f"{args.below:g} --dts {args.dts} --wall-weight {args.wall_weight:g}` (Table I "
        f"trials of {mix} with h_min between a "
        f"cooperating and a non-cooperating agent < {args.below:g}; dt < 0.05 over the first "
        "10 s, which hold every worst instant; the last column: dt = 0.05 with the wall "
        f"penalty rho = {args.wall_weight:g} instead of {params.wall_weight:g}).",
        "",
        head + " |",
        "|---" * (6 + len(dts)) + "|",
    ]
    for r in recs:
        sc = scs[r["trial"]]
        res = run_trial(mix, sc, params, record=True)
        h, k, i, _ = worst_pair(res.p, asg, params.true_r_sq)
        gap = params.wall_radius - float(np.linalg.norm(res.p[k, i]))
        cells = []
        for dt in dts:
            prm = replace(params, dt=dt, horizon=10.0)
            rr = run_trial(mix, sc, prm, record=True)
            cells.append(fmt(worst_pair(rr.p, asg, prm.true_r_sq)[0]))
        prm = replace(params, wall_weight=args.wall_weight)
        rr = run_trial(mix, sc, prm, record=True)
        cells.append(fmt(worst_pair(rr.p, asg, prm.true_r_sq)[0]))
        lines.append(
            f"| {r['trial']} | {fmt(h)} | {k * params.dt:.2f} | {i} | {gap:.2f} | "
            + " | ".join(cells)
            + " |"
        )
    replace_section(args.doc, "mixdiag", "\n".join(lines))
    print("\n".join(lines))
    return 0


def trace(mix: str, sc, params, host: int, intruder: int) -> int:  # noqa: ANN001
    """Print host's copy of the intruder's control against the intruder's real one."""
    log = []

    def spy(info: StepInfo) -> None:  # after each step: the PCCA host's belief (public hook)
        copy, w_hat = info.filter.agents[host].prediction(intruder)
        log.append((info.state.step, copy, w_hat, info.result.u[intruder].copy(),
                    info.result.u[host].copy()))

    res = run_trial(mix, sc, params, record=True, on_step=spy)
    h, k_worst, _, _ = worst_pair(res.p, assignment_of(mix, sc.n_agents), params.true_r_sq)
    print(f"worst h vs none {h:.3f} at t = {k_worst * params.dt:.2f} s")
    print("t | copy u*_ij | w_hat_j | predicted u_j | real u_j | host u_i")
    for k, us, w, uj, ui in log[max(0, k_worst - 30) : k_worst + 1 : 2]:
        print(
            f"{k * params.dt:.2f} | {us.round(2)} | {w.round(2)} | {(us + w).round(2)} | "
            f"{uj.round(2)} | {ui.round(2)}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
