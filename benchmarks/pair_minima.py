"""The end-of-trial per-pair minimum (``outcomes.trajectory_extras``) against the former
gathered form, on the same random trajectory, the same floats checked (docs/scale.md).

    python benchmarks/pair_minima.py --n-agents 1000 --samples 2001
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cbf_marl.barriers import pair_index
from cbf_marl.montecarlo.outcomes import _CHUNK_ELEMENTS, trajectory_extras


def gathered(p: np.ndarray, r_sq: float) -> np.ndarray:
    """The former code: every pair gathered by pair_index, in chunks of samples."""
    iu, ju = pair_index(p.shape[1])
    out = np.full(len(iu), np.inf)
    chunk = max(1, _CHUNK_ELEMENTS // len(iu))
    for t0 in range(0, p.shape[0], chunk):
        pt = p[t0 : t0 + chunk]
        xi = pt[:, iu, :] - pt[:, ju, :]
        np.minimum(out, (np.einsum("tpk,tpk->tp", xi, xi) - r_sq).min(axis=0), out=out)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-agents", type=int, default=1000)
    ap.add_argument("--samples", type=int, default=2001)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    p = rng.uniform(-129.0, 129.0, (a.samples, a.n_agents, 2))
    t = time.process_time()
    old = gathered(p, 16.0)
    t_old = time.process_time() - t
    t = time.process_time()
    new = trajectory_extras(p, p, p[0], 16.0)["pair_h_min"]
    t_new = time.process_time() - t
    same = list(old) == new
    print(f"N = {a.n_agents}, {a.samples} samples: gathered {t_old:.1f} s CPU, "
          f"trajectory_extras {t_new:.1f} s ({t_old / t_new:.2f}x), identical: {same}")


if __name__ == "__main__":
    main()
