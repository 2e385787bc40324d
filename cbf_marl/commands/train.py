"""``cbf-marl train``: train a shared nominal policy with SB3, a CBF shield in the loop."""

from __future__ import annotations

import argparse

from cbf_marl.commands.paths import check_output_dir
from cbf_marl.policies import EXTRA_FILTERS, POLICIES
from cbf_marl.rl.algos import ALGOS
from cbf_marl.rl.features import RLSpec, parse_spec_fields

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
        type=_shield_list,
        metavar="{" + ",".join(_SHIELDS) + "}",
        help="safety filter in the training loop (default centralized); a comma list, e.g. "
        "pcca,centralized, cycles the filters over episodes (arena k starts at the k-th)",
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
    p.add_argument(
        "--eval-shield",
        default=None,
        metavar="NAMES",
        help="comma-separated filters of the final evaluation, each for RL and LQR (default: "
        "the training shield; 'none' evaluates unshielded)",
    )
    g = p.add_argument_group("residual policy (u_0 = u_LQR + gate * scale * pi(o))")
    g.add_argument(
        "--residual",
        action="store_true",
        help="the policy is a residual on the LQR: the free-space approach and the parking at "
        "the goal are the LQR's; the residual is scaled by min(1, |e|^2 / gate^2)",
    )
    g.add_argument("--residual-q", type=float, default=5.0, help="base LQR: Q = q I4 (default 5)")
    g.add_argument(
        "--residual-scale", type=float, default=3.0, help="residual of a unit action, m/s^2 (3)"
    )
    g.add_argument(
        "--residual-gate", type=float, default=0.3, help="gate radius around the goal, m (0.3)"
    )
    g.add_argument(
        "--residual-contact",
        type=float,
        default=None,
        metavar="EPS",
        help="contact gate: remove the residual's component into every observed neighbour j "
        "with h_ij = |p_j - p_i|^2 - (2 r0)^2 < EPS (m^2), in training and evaluation alike "
        "(default: off)",
    )
    g.add_argument(
        "--residual-contact-lqr",
        action="store_true",
        help="the contact gate acts on the whole nominal u_LQR + residual, not the residual "
        "alone: u_0 never pushes into a neighbour in contact (needs --residual-contact)",
    )
    g.add_argument(
        "--residual-contact-test-only",
        action="store_true",
        help="train without the contact gate and store it in the model: it acts at evaluation "
        "and deployment only, like a shield added at test time (needs --residual-contact)",
    )
    g.add_argument(
        "--residual-park",
        type=float,
        default=None,
        metavar="R",
        help="park gate: within R m of the goal, the residual's push away from the goal is cut "
        "in proportion as the agent is slower than --residual-park-speed, so no agent rests "
        "off its goal by its own residual (default: off)",
    )
    g.add_argument(
        "--residual-park-speed",
        type=float,
        default=0.5,
        metavar="V",
        help="park gate's speed scale, m/s (0.5)",
    )
    g.add_argument(
        "--deploy-spec",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="RLSpec field set in the saved model only, e.g. residual_q=7: the network is "
        "trained with the flags above and evaluated and deployed with this (repeatable; a "
        "number, true, false or none)",
    )
    g.add_argument(
        "--base-nominal",
        choices=("lqr", "path"),
        default="lqr",
        help="the nominal the residual is added to: the LQR of --residual-q (default) or "
        "'path', the arena's LQR along the shortest path around the obstacles",
    )
    p.add_argument(
        "--scene",
        default=None,
        metavar="NAMES",
        help="train on benchmark scenes drawn in turn, one per episode (comma list, e.g. "
        "doorway,obstacles,crossing; default: the random open-arena scenarios)",
    )
    p.add_argument(
        "--k-obstacles",
        type=int,
        default=0,
        metavar="K",
        help="the K nearest obstacles in the observation (the map; default 0)",
    )
    p.add_argument(
        "--accel-scale",
        type=float,
        default=None,
        help="plain policy: nominal acceleration of a unit action, m/s^2 (default 5)",
    )
    safe = p.add_argument_group("safe RL without a shield (or on top of one)")
    safe.add_argument(
        "--cost-penalty",
        type=float,
        default=0.0,
        metavar="W",
        help="reward r_i - W c_i, c_i the env's safety cost per step (default 0)",
    )
    safe.add_argument(
        "--lagrangian",
        action="store_true",
        help="PPO-Lagrangian: the cost weight is a multiplier learned by dual ascent on the "
        "episode cost against --cost-limit",
    )
    safe.add_argument(
        "--cost-limit",
        type=float,
        default=None,
        metavar="C",
        help="budget of episode cost (sum over steps and agents) for --lagrangian",
    )
    safe.add_argument(
        "--lagrange-lr", type=float, default=0.01, help="dual ascent step size (default 0.01)"
    )
    safe.add_argument(
        "--normalize-reward",
        action="store_true",
        help="scale the rewards by a running std of the discounted return, clipped to +-10 "
        "(SB3 VecNormalize's defaults, rewards only; training only, the model needs no "
        "statistics)",
    )
    p.add_argument(
        "--reward",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a reward weight, e.g. reward_overlap=-1 (repeatable; see docs/rl.md)",
    )
    p.add_argument(
        "--max-accel",
        type=float,
        default=None,
        help="per-component bound on the applied acceleration in training (default: the env's "
        "10 m/s^2; 1e6: the Monte Carlo's, unbounded in effect)",
    )
    p.add_argument(
        "--log-std-init", type=float, default=None, help="initial log std of the Gaussian policy"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--checkpoint-every", type=int, default=0, metavar="N",
        help="also save the model every N timesteps as DIR/checkpoints/model_T_steps.zip "
        "(default 0: never)",
    )
    p.add_argument(
        "--vec-env", choices=("auto", "arena", "supersuit"), default="auto",
        help="arena: the array vector env (arena_rl_v0.vector_env, the same episodes, faster); "
        "supersuit: PettingZoo envs through SuperSuit; auto (default): arena unless --shield "
        "is a comma list",
    )
    p.add_argument(
        "--resume", action="store_true",
        help="continue a killed run from its latest checkpoint in --out (needs the same flags, "
        "--checkpoint-every included; trains the rest of --timesteps; none yet: from scratch)",
    )
    p.set_defaults(func=run)


def _shield_list(text: str) -> str:
    names = [s.strip() for s in text.split(",")]
    bad = [s for s in names if s not in _SHIELDS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown shield {bad[0] if bad else text!r}; choose from {', '.join(_SHIELDS)}"
        )
    return ",".join(names)


def _rewards(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        key, eq, val = item.partition("=")
        try:
            out[key.strip()] = float(val)
        except ValueError:
            raise ValueError(f"--reward needs KEY=NUMBER, got {item!r}") from None
        if not eq:
            raise ValueError(f"--reward needs KEY=NUMBER, got {item!r}")
    return out


def run(args: argparse.Namespace) -> int:
    out = args.out
    if out is None:
        out = f"runs/rl_{args.shield.replace(',', '+')}_s{args.seed}"
    check_output_dir(out, "--out")  # before torch is imported and the model built
    try:  # torch and stable-baselines3 (the rl extra)
        from cbf_marl.rl.training import DEFAULT_REWARDS, TrainConfig, train
    except ImportError as exc:
        raise ValueError(f"training needs the rl extra: pip install -e '.[rl]' ({exc})") from None
    if args.residual_contact is not None and not args.residual:
        raise ValueError("--residual-contact needs --residual (it gates the residual)")
    if (args.residual_contact_lqr or args.residual_contact_test_only) and (
        args.residual_contact is None
    ):
        raise ValueError(
            "--residual-contact-lqr and --residual-contact-test-only need --residual-contact EPS"
        )
    if args.residual_park is not None and not args.residual:
        raise ValueError("--residual-park needs --residual (it gates the residual)")
    if args.base_nominal != "lqr" and not args.residual:
        raise ValueError("--base-nominal path needs --residual (the residual's base)")
    if args.residual:
        spec = RLSpec(
            k_obstacles=args.k_obstacles,
            residual_base=args.base_nominal,
            accel_scale=args.residual_scale,
            residual_q=args.residual_q,
            residual_gate=args.residual_gate,
            residual_contact=args.residual_contact,
            residual_contact_lqr=args.residual_contact_lqr,
            residual_park=args.residual_park,
            residual_park_speed=args.residual_park_speed,
        )
    else:
        spec = RLSpec(k_obstacles=args.k_obstacles) if args.accel_scale is None else RLSpec(
            accel_scale=args.accel_scale, k_obstacles=args.k_obstacles
        )
    hp = {}
    if args.log_std_init is not None:
        base = ALGOS[args.algo].hyperparameters if args.algo in ALGOS else {}
        pk = dict(base.get("policy_kwargs", {}))
        hp["policy_kwargs"] = {**pk, "log_std_init": args.log_std_init}
    eval_shields = tuple(s.strip() for s in (args.eval_shield or "").split(",") if s.strip())
    config = TrainConfig(
        algo=args.algo,
        shield=args.shield,
        timesteps=args.timesteps,
        n_agents=args.n_agents,
        seed=args.seed,
        n_envs=args.n_envs,
        max_cycles=args.max_cycles,
        eval_trials=args.eval_trials,
        spec=spec,
        rewards={**DEFAULT_REWARDS, **_rewards(args.reward)},
        hyperparameters=hp,
        cost_penalty=args.cost_penalty,
        lagrangian=args.lagrangian,
        cost_limit=args.cost_limit,
        lagrange_lr=args.lagrange_lr,
        normalize_reward=args.normalize_reward,
        eval_shields=eval_shields,
        max_accel=args.max_accel,
        checkpoint_every=args.checkpoint_every,
        contact_gate_in_training=not args.residual_contact_test_only,
        deploy=parse_spec_fields(args.deploy_spec, "--deploy-spec"),
        vec_env=args.vec_env,
        scenes=tuple(s.strip() for s in (args.scene or "").split(",") if s.strip()),
    )
    res = train(config, out, progress=not args.no_progress, resume=args.resume)
    if res.record.get("resumed_from"):
        r = res.record["resumed_from"]
        print(f"resumed from {r['checkpoint']} ({r['timesteps']} timesteps done before)")
    rec = res.record
    print(f"wrote {res.model_path} ({rec['timesteps_done']} timesteps, {rec['wall_seconds']} s)")
    print(f"wrote {res.curve_csv}, {res.curve_png}, {res.config_path}")
    final = rec.get("final_rollout")
    if final:
        print(
            f"last rollout: return {final['return_mean']:.2f} per agent, "
            f"success {final['success_rate']:.0%}, collisions {final['collision_rate']:.0%}"
        )
    for shield, ev in (rec.get("eval") or {}).items():
        for name in ("rl", "lqr"):
            e = ev[name]
            t = e["converge_time_mean"]
            print(
                f"eval {name.upper():3s} under {shield}: {e['success_rate']:.0%} converged"
                f" of {e['trials']}, mean time {'-' if t is None else f'{t:.2f} s'}, "
                f"h_min {e['h_min']:.3f}, {e['collisions']} collision trials, "
                f"episode cost {e['episode_cost_mean']:.1f}"
            )
    print(f"use it: run_trial(policy, scenario, nominal='rl:{res.model_path}')")
    return 0
