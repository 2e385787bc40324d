"""The doorway taken in turns (issue 21): GIFs for docs/scenes.md.

    python scripts/turns_gifs.py

Trial 0 (seed 0) of ``cbf-marl table --scene doorway --n-agents 8`` under PCCA and under
Centralized with ``--nominal path --policy-option deadlock_resolution=True``, the whole run
at 8x, into docs/figures/scenes/doorway_turns_{pcca,centralized}.gif; prints each outcome.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

from cbf_marl.scene_figures import scene_gif, scene_run  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/figures/scenes")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    for policy in ("pcca", "centralized"):
        path = Path(args.out) / f"doorway_turns_{policy}.gif"
        res, _, _ = scene_run("doorway", 8, policy, args.seed, 0, nominal="path",
                              deadlock_resolution=True)
        scene_gif("doorway", 8, path, policy, args.seed, stride=20, max_time=None, dpi=45,
                  nominal="path",
                  deadlock_resolution=True)
        print(f"wrote {path} ({path.stat().st_size // 1024} KB): converged at "
              f"{res.converge_time} s, h_min {res.h_min:.3f}, h_obs_min {res.h_obs_min:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
