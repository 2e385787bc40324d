"""``cbf-marl demo``: one episode of LQR agents (no safety filter) in the arena, saved as a GIF."""

from __future__ import annotations

import argparse

import numpy as np

from cbf_marl.commands.paths import check_output_file
from cbf_marl.envs.arena import ArenaEnv
from cbf_marl.params import ArenaParams
from cbf_marl.policies.nominal import LQR


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="animate one random trial of LQR agents with no safety filter",
        description="Run one random trial of the paper's LQR nominal agents with no collision "
        "avoidance and save it as an animation (agents may overlap: that is what the safety "
        "filters are for).",
    )
    p.add_argument("--seed", type=int, default=0, help="trial seed (default 0)")
    p.add_argument("--out", default="demo.gif", help="output .gif (or .mp4 with ffmpeg)")
    p.add_argument("--steps", type=int, default=400, help="max control steps (default 400)")
    p.add_argument("--stride", type=int, default=4, help="draw every k-th step (default 4)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cbf_marl.envs.rendering import save_animation  # matplotlib, only for drawing

    check_output_file(args.out, "--out")
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if args.stride < 1:
        raise ValueError(f"--stride must be >= 1, got {args.stride}")
    params = ArenaParams()
    env = ArenaEnv(params, max_cycles=args.steps)
    env.reset(seed=args.seed)
    lqr = LQR(params)
    lqr.reset(env.goals)
    traj = [env.p]
    terminated = truncated = False
    while not (terminated or truncated):
        u = lqr(env.p, env.v, env.a_prev)
        _, _, terminated, truncated = env.step_accelerations(u, observe=False)
        traj.append(env.p)
    path = save_animation(
        np.stack(traj), env.goals, env.starts, params, args.out, stride=args.stride,
        policy="LQR nominal, no filter",
    )
    print(f"wrote {path} ({len(traj)} states, every {args.stride}th drawn)")
    n = params.n_agents
    if terminated:
        print(f"converged: all {n} agents at t = {env.time:.2f} s")
    else:
        print(
            f"not converged after {env.time:.2f} s "
            f"({int(env.converged.sum())}/{n} agents at their goals)"
        )
    verdict = "agents overlapped" if env.h_min < 0 else "no overlap"
    print(f"h_min = {env.h_min:.3f} ({verdict}; no safety filter)")
    return 0
