"""Time one call of a learned nominal (``RLNominal``): features, the policy's deterministic
action and ``nominal_accel`` with the model's gates, for 5 agents.

    python benchmarks/rl_nominal_call.py [--model shipped] [--calls 2000] [--repeat 7]

Prints the best-of-``repeat`` time per call in microseconds. Compare versions in the same minute
(``PYTHONPATH=<other checkout> python benchmarks/rl_nominal_call.py``): timings vary by 40 %
between machines here.
"""

from __future__ import annotations

import argparse
import timeit

import numpy as np

from cbf_marl.params import ArenaParams
from cbf_marl.policies.rl import RLNominal


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="shipped")
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    nominal = RLNominal(args.model, ArenaParams())
    p, v = rng.uniform(-8, 8, (5, 2)), rng.normal(0, 1, (5, 2))
    p[1] = p[0] + [3.99, 0.0]  # one pair in contact, so the contact gates act
    nominal.reset(rng.uniform(-8, 8, (5, 2)))
    nominal(p, v)  # load the model
    best = min(timeit.repeat(lambda: nominal(p, v), number=args.calls, repeat=args.repeat))
    print(f"{args.model}: {1e6 * best / args.calls:.1f} us per call (best of {args.repeat})")


if __name__ == "__main__":
    main()
