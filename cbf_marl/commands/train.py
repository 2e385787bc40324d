"""``cbf-marl train``: train a shared nominal policy with SB3, a CBF shield in the loop."""

from __future__ import annotations

import argparse

from cbf_marl.policies import EXTRA_FILTERS, POLICIES

_SHIELDS = [*EXTRA_FILTERS, *POLICIES]


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a learned nominal policy (PPO, shared by all agents) under a CBF shield",
        description="Train one stable-baselines3 policy shared by every agent. The policy's "
        "nominal accelerations go through the chosen CBF safety filter before the arena steps "
        "(--shield none: no filter). Writes DIR/model.zip, DIR/train_config.json and "
        "DIR/training_curve.csv/.png; use the model as nominal='rl:DIR/model.zip'. "
        "Needs the rl extra (pip install -e '.[rl]').",
    )
    p.add_argument("--algo", default="ppo", help="SB3 algorithm (default ppo)")
    p.add_argument(
        "--shield",
        default="centralized",
        choices=_SHIELDS,
        help="safety filter in the training loop (default centralized)",
    )
    p.add_argument(
        "--timesteps",
        type=int,
        default=1_000_000,
        help="SB3 timesteps, one per agent per arena step (default 1000000)",
    )
    p.add_argument("--n-agents", type=int, default=5, help="agents per arena (default 5)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default=None, help="output directory (default runs/rl_SHIELD_sSEED)")
    p.add_argument("--n-envs", type=int, default=8, help="arenas simulated side by side (8)")
    p.add_argument(
        "--max-cycles", type=int, default=400, help="episode horizon in steps (400 = 20 s)"
    )
    p.add_argument(
        "--eval-trials",
        type=int,
        default=20,
        help="trials of the final evaluation written to train_config.json (default 20, 0: none)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:  # torch and stable-baselines3 (the rl extra)
        from cbf_marl.rl.training import TrainConfig, train
    except ImportError as exc:
        raise ValueError(f"training needs the rl extra: pip install -e '.[rl]' ({exc})") from None

    config = TrainConfig(
        algo=args.algo,
        shield=args.shield,
        timesteps=args.timesteps,
        n_agents=args.n_agents,
        seed=args.seed,
        n_envs=args.n_envs,
        max_cycles=args.max_cycles,
        eval_trials=args.eval_trials,
    )
    out = args.out or f"runs/rl_{args.shield}_s{args.seed}"
    res = train(config, out, progress=not args.no_progress)
    rec = res.record
    print(f"wrote {res.model_path} ({rec['timesteps_done']} timesteps, {rec['wall_seconds']} s)")
    print(f"wrote {res.curve_csv}, {res.curve_png}, {res.config_path}")
    final = rec.get("final_rollout")
    if final:
        print(
            f"last rollout: return {final['return_mean']:.2f} per agent, "
            f"success {final['success_rate']:.0%}, collisions {final['collision_rate']:.0%}"
        )
    ev = rec.get("eval")
    if ev:
        for name in ("rl", "lqr"):
            e = ev[name]
            t = e["converge_time_mean"]
            print(
                f"eval {name.upper():3s} under {args.shield}: {e['success_rate']:.0%} converged"
                f" of {e['trials']}, mean time {'-' if t is None else f'{t:.2f} s'}, "
                f"h_min {e['h_min']:.3f}, {e['collisions']} collisions"
            )
    print(f"use it: run_trial(policy, scenario, nominal='rl:{res.model_path}')")
    return 0
