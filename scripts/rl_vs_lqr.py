"""RL vs LQR nominal, unshielded and under each CBF policy, on the same trials.

Writes docs/results/rl_vs_lqr.md (the table, the commands, a verdict per policy) and a JSON record::

    python scripts/rl_vs_lqr.py                      # the shipped model, 100 trials, seed 0
    python scripts/rl_vs_lqr.py --model runs/x/model.zip --trials 20 --out out/cmp.md
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

from cbf_marl.compare import DEFAULT_POLICIES, compare_nominals, comparison_markdown, verdicts
from cbf_marl.policies.rl import SHIPPED, resolve_model_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=SHIPPED, help="RL model (default: the shipped one)")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="joblib workers (default 2)")
    ap.add_argument("--out", default="docs/results/rl_vs_lqr.md")
    args = ap.parse_args(argv)

    model = resolve_model_path(args.model)
    rl = f"rl:{args.model}"
    labels = {"lqr": "LQR", rl: "RL"}
    t0 = time.perf_counter()
    summaries = compare_nominals(
        ["lqr", rl], DEFAULT_POLICIES, trials=args.trials, seed=args.seed, n_jobs=args.jobs
    )
    wall = time.perf_counter() - t0

    cfg_path = model.parent / "train_config.json"
    cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    cmd = "python scripts/rl_vs_lqr.py " + " ".join(
        [f"--model {args.model}", f"--trials {args.trials}", f"--seed {args.seed}"]
        + ([f"--out {args.out}"] if args.out != "docs/results/rl_vs_lqr.md" else [])
    )
    lines = [
        "# RL vs LQR nominal under the CBF policies",
        "",
        f"The same {args.trials} trials (`sample_trials({args.trials}, seed={args.seed})`, 5 "
        "agents, the paper's 100 s horizon and parameters) for each nominal controller, "
        "unshielded and under each of the six policies. Columns: `success` = trials in which "
        "every agent converged; `t_mean` = mean convergence time of the converged trials; "
        "`h_min` = min over trials of |xi_ij|^2 - (2 r0)^2; `collisions` = trials with "
        "h_min < 0; `infeasible` = trials with at least one infeasible QP.",
        "",
        f"RL model: `{args.model}` (`{model.name}`), trained with "
        f"`{cfg.get('command', '?')}` ({cfg.get('wall_seconds', '?')} s on "
        f"{cfg.get('versions', {}).get('platform', '?')}); see docs/rl.md.",
        "",
        comparison_markdown(summaries, labels),
        "## Where RL is better or worse than LQR",
        "",
        *verdicts(summaries, rl, "lqr", labels),
        "",
        "`t_mean` in the table averages each nominal over its own converged trials; the "
        "sentences above compare the times on the trials both converged. A collision trial "
        "may be a graze (h_min a few hundredths below 0, which the discrete-time filters "
        "allow) or a real overlap: see the h_min column. Why the RL nominal fails where it "
        "does, and how it was trained: docs/rl.md.",
        "",
        "## Reproduce",
        "",
        "```",
        cfg.get("command", "cbf-marl train ..."),
        cmd,
        "```",
        "",
        f"This run: {wall:.0f} s wall with {args.jobs} joblib workers, Python "
        f"{platform.python_version()}.",
        "",
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    record = {
        "command": cmd,
        "trials": args.trials,
        "seed": args.seed,
        "model": str(args.model),
        "summaries": [
            {k: v for k, v in dataclasses.asdict(s).items() if k != "converge_times"}
            for s in summaries
        ],
        "converge_times": {f"{s.nominal}|{s.policy}": s.converge_times for s in summaries},
    }
    out.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {out} and {out.with_suffix('.json')} ({wall:.0f} s)")
    print(comparison_markdown(summaries, labels))
    return 0


if __name__ == "__main__":
    sys.exit(main())
