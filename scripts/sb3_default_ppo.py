"""SB3 PPO with its default hyperparameters on ``arena_rl_v0`` through PettingZoo's own SuperSuit
recipe, then deterministic episodes on unseen seeds, unshielded and behind a shield.

Exactly what a new user does (docs/env.md, "Learnable out of the box")::

    env = arena_rl_v0.parallel_env()                      # the defaults
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    venv = ss.concat_vec_envs_v1(venv, k, base_class="stable_baselines3")
    model = PPO("MlpPolicy", venv, verbose=args.verbose)                          # SB3's defaults
    model.learn(1_000_000)                                  # agent-steps

SuperSuit's SB3 wrapper has no ``seed`` (``PPO(..., seed=s)`` raises), so the run is seeded from
outside the recipe: SB3's ``set_random_seed(s)`` (torch, numpy, random) before the model is
built and one seeded reset of SuperSuit's vector env (arena j gets seed s + j) before
``learn``. Evaluation: ``--eval-episodes`` episodes of ``arena_rl_v0.parallel_env(shield=...)``
reset with seeds ``eval_seed, eval_seed + 1, ...``, every agent acting with
``model.predict(obs, deterministic=True)``; per filter it prints the share of agents converged
(``infos[agent]["converged"]``: within 0.1 m of the goal at under 0.1 m/s) at the episode's end,
the share within 0.1 m, episodes with every agent home, h_min, collisions and the episode cost::

    python scripts/sb3_default_ppo.py --timesteps 1000000 --eval-episodes 20 --eval-seed 1000

``--out R.json --md docs/results/sb3_default_ppo.md`` keep the record and write the page;
``--render R.json --md PAGE`` writes the page of a saved record.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def evaluate(model: Any, shield: str, episodes: int, seed: int, env_kw: dict) -> dict[str, Any]:
    """Deterministic episodes of ``model`` on ``arena_rl_v0.parallel_env(shield=shield)``."""
    from cbf_marl import arena_rl_v0

    env = arena_rl_v0.parallel_env(shield=shield, **env_kw)
    converged, near, all_home, h_min, cost, collided, steps = [], [], 0, np.inf, [], 0, []
    for ep in range(episodes):
        obs, infos = env.reset(seed=seed + ep)
        last = dict(infos)
        while env.agents:
            live = list(env.agents)
            actions, _ = model.predict(np.stack([obs[a] for a in live]), deterministic=True)
            obs, _, _, _, infos = env.step(dict(zip(live, actions, strict=True)))
            last.update(infos)
        arena = env.unwrapped.arena if hasattr(env.unwrapped, "arena") else env.arena
        conv = [bool(last[a]["converged"]) for a in env.possible_agents]
        dist = np.linalg.norm(arena.p - arena.goals, axis=1)
        converged.append(float(np.mean(conv)))
        near.append(float(np.mean(dist < arena.params.goal_pos_tol)))
        all_home += int(all(conv))
        ep_h = min(float(last[a]["h_min"]) for a in env.possible_agents)
        h_min = min(h_min, ep_h)
        collided += int(ep_h < 0.0)
        cost.append(float(sum(last[a]["episode_cost"] for a in env.possible_agents)))
        steps.append(arena.num_steps)
    env.close()
    return {
        "shield": shield,
        "barrier_margin": float(env.params.barrier_margin),  # m of the shield's r^2
        "episodes": episodes,
        "eval_seeds": [seed, seed + episodes - 1],
        "agents_converged": float(np.mean(converged)),
        "agents_within_tol": float(np.mean(near)),
        "episodes_all_home": all_home,
        "h_min": float(h_min),
        "episodes_collided": collided,
        "episode_cost_mean": float(np.mean(cost)),
        "episode_steps_mean": float(np.mean(steps)),
    }


#: issue 19's targets: share of agents converged at the end (and h_min behind PCCA)
TARGETS = {"none": (0.90, None), "pcca": (0.95, -0.05)}


def _rows(results: list[dict[str, Any]]) -> list[str]:
    rows = [
        "| shield | m | agents converged at the end | within 0.1 m | episodes all home | h_min "
        "| episodes with contact | episode cost | steps |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        m = "-" if r["shield"] == "none" else f"{r.get('barrier_margin', 0.0):g}"
        rows.append(
            f"| {r['shield']} | {m} | {100 * r['agents_converged']:.1f} % "
            f"| {100 * r['agents_within_tol']:.1f} % | {r['episodes_all_home']}/{r['episodes']} "
            f"| {r['h_min']:+.3f} | {r['episodes_collided']} | {r['episode_cost_mean']:.1f} "
            f"| {r['episode_steps_mean']:.0f} |"
        )
    return rows


def targets(results: list[dict[str, Any]]) -> str:
    """Issue 19's targets checked on ``results`` (rows without a target are left out)."""
    parts = []
    for r in results:
        if r["shield"] not in TARGETS:
            continue
        share, h = TARGETS[r["shield"]]
        ok = r["agents_converged"] >= share and (h is None or r["h_min"] >= h)
        want = f">= {100 * share:.0f} %" + ("" if h is None else f" with h_min >= {h:g}")
        got = f"{100 * r['agents_converged']:.1f} %" + (
            "" if h is None else f", h_min {r['h_min']:+.3f}"
        )
        parts.append(f"`{r['shield']}` {want}: {'met' if ok else 'NOT met'} ({got})")
    return "Targets of issue 19 on these seeds: " + "; ".join(parts) + "." if parts else ""


def page(record: dict[str, Any]) -> str:
    """The results page (docs/results/sb3_default_ppo.md) of a run's record."""
    first, last = record["results"][0]["eval_seeds"]
    train_shield = record.get("train_shield", "default")
    trained = "unshielded" if train_shield in ("default", "none") else f"behind `{train_shield}`"
    tuning = record.get("tuning") or []
    lines = [
        "# SB3 PPO with its defaults on `arena_rl_v0`",
        "",
        "PettingZoo's SuperSuit recipe on `arena_rl_v0.parallel_env()` with every default "
        "(5 agents, no shield, 400-step episodes, the rewards and observations of docs/env.md), "
        f"`ss.concat_vec_envs_v1(venv, {record['n_arenas']}, "
        'base_class="stable_baselines3")`, '
        f'`PPO("MlpPolicy", venv)` with SB3\'s default hyperparameters, '
        f"{record['timesteps']} agent-steps (training seed {record['seed']}; trained "
        f"{trained}), then {record['results'][0]['episodes']} deterministic episodes on the "
        f"unseen seeds {first}-{last} of `arena_rl_v0.parallel_env(shield=...)` per row (the "
        "same policy; `pcca`: the PCCA filter put in the loop at evaluation only, with its "
        "barrier margin m of r^2 = (2 r0)^2 + m, the env's default unless stated). Converged: "
        'within 0.1 m of the goal at under 0.1 m/s (`infos[agent]["converged"]`) at the '
        "episode's end; h_min: the minimum over the episodes of |xi_ij|^2 - (2 r0)^2 (the true "
        "size, whatever m); episode cost: the safety cost summed over agents and steps.",
        "",
        *_rows(record["results"]),
        "",
    ]
    t = targets(record["results"])
    if t:
        lines += [t, ""]
    if tuning:
        tf, tl = tuning[0]["eval_seeds"]
        lines += [
            f"Tuning of m (`--tune-margins`): the same policy on the tuning seeds {tf}-{tl}, "
            "disjoint from the evaluation seeds above (the rows above use the env's default m, "
            "`cbf_marl.rl.env.DEFAULT_BARRIER_MARGIN`, unless `--env-kw` sets it).",
            "",
            *_rows(tuning),
            "",
        ]
    lines += [
        (
            "Evaluation"
            if record["train_wall_s"] is None
            else f"Training {record['train_wall_s']:.0f} s, evaluation"
        )
        + f" {record['eval_wall_s']:.0f} s "
        f"wall on the shared 2-core machine (load {record.get('load', '?')}), Python "
        f"{record['python']}, SB3 {record.get('sb3', '?')}, SuperSuit "
        f"{record.get('supersuit', '?')}.",
        "",
        *([record["note"], ""] if record.get("note") else []),
        *(
            [
                "The run was cut off and resumed (`--resume`) from its checkpoints at "
                + ", ".join(str(t) for t in record["resumed_from"])
                + " agent-steps (arenas reseeded there; the training wall above is the last"
                " segment's).",
                "",
            ]
            if record.get("resumed_from")
            else []
        ),
        "```",
        record["command"],
        "```",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=1_000_000, help="agent-steps of training")
    ap.add_argument(
        "--n-arenas",
        type=int,
        default=8,
        help="k of concat_vec_envs_v1 (default 8; with --eval-model: the training run's, recorded)",
    )
    ap.add_argument("--seed", type=int, default=0, help="training seed (torch, numpy, arenas)")
    ap.add_argument("--train-shield", default=None, help="shield of training (default: env's)")
    ap.add_argument("--eval-shields", default="none,pcca", help="comma list (default none,pcca)")
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--eval-seed", type=int, default=1000, help="first evaluation seed")
    ap.add_argument("--env-kw", default="{}", help="JSON kwargs of parallel_env (default: none)")
    ap.add_argument(
        "--tune-margins",
        default="",
        help="comma list of barrier margins m evaluated behind --tune-shield on --tune-seed",
    )
    ap.add_argument("--tune-seed", type=int, default=1000, help="first tuning seed (default 1000)")
    ap.add_argument("--tune-shield", default="pcca", help="shield of the margin tuning (pcca)")
    ap.add_argument("--torch-threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="also write the record as JSON here")
    ap.add_argument("--save", default=None, help="save the model here (.zip)")
    ap.add_argument("--verbose", type=int, default=0, help="SB3's verbose (1: a table per rollout)")
    ap.add_argument("--md", default=None, help="also write the results page here")
    ap.add_argument(
        "--checkpoint-every", type=int, default=0, help="save DIR/model_T_steps.zip (with --save)"
    )
    ap.add_argument(
        "--resume",
        action="store_true",
        help="continue from the latest DIR/model_T_steps.zip of --save (a run cut off; the"
        " arenas are reseeded, so not bit for bit the uninterrupted run; recorded)",
    )
    ap.add_argument("--eval-model", default=None, help="evaluate this saved model, no training")
    ap.add_argument("--note", default="", help="a sentence for the page (e.g. the training run)")
    ap.add_argument("--render", default=None, help="only write --md from this saved --out JSON")
    args = ap.parse_args(argv)
    if args.render:
        if not args.md:
            raise SystemExit("--render needs --md")
        Path(args.md).write_text(page(json.loads(Path(args.render).read_text())))
        return 0

    import stable_baselines3
    import supersuit as ss
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    from cbf_marl import arena_rl_v0

    env_kw = json.loads(args.env_kw)
    if not isinstance(env_kw, dict):
        raise SystemExit("--env-kw must be a JSON object")
    torch.set_num_threads(args.torch_threads)
    train_kw = dict(env_kw)
    if args.train_shield is not None:
        train_kw["shield"] = args.train_shield

    t0 = time.perf_counter()
    resumed_from: list[int] = []
    env = arena_rl_v0.parallel_env(**train_kw)
    if args.eval_model:  # a saved model (e.g. a checkpoint): evaluation only
        model = PPO.load(args.eval_model, device="cpu")
        args.timesteps = int(model.num_timesteps)
    else:
        set_random_seed(args.seed)
        venv = ss.pettingzoo_env_to_vec_env_v1(env)
        venv = ss.concat_vec_envs_v1(venv, args.n_arenas, base_class="stable_baselines3")
        venv.venv.reset(seed=args.seed)  # SuperSuit's SB3 wrapper cannot seed (docstring)
        model = PPO("MlpPolicy", venv, verbose=args.verbose)
        done = 0
        if args.resume and args.save:  # continue from the latest checkpoint (a cut-off run)
            ckpts = sorted(
                Path(args.save).parent.glob("model_*_steps.zip"),
                key=lambda q: int(q.stem.split("_")[1]),
            )
            if ckpts:
                model = PPO.load(ckpts[-1], env=venv, device="cpu", verbose=args.verbose)
                done = int(model.num_timesteps)
                resumed_from.append(done)
                print(f"resumed from {ckpts[-1]} ({done} agent-steps)")
        callback = None
        if args.checkpoint_every and args.save:
            from stable_baselines3.common.callbacks import CheckpointCallback

            every = max(args.checkpoint_every // venv.num_envs, 1)
            callback = CheckpointCallback(every, str(Path(args.save).parent), "model")
        model.learn(  # callbacks do not change training
            max(args.timesteps - done, 0), callback=callback, reset_num_timesteps=done == 0
        )
    train_wall = time.perf_counter() - t0
    if args.save and not args.eval_model:
        model.save(args.save)

    t1 = time.perf_counter()
    margins = [float(m) for m in args.tune_margins.split(",") if m.strip()]
    if (
        margins
        and args.tune_seed < args.eval_seed + args.eval_episodes
        and (args.eval_seed < args.tune_seed + args.eval_episodes)
    ):
        raise SystemExit("--tune-seed's episodes overlap --eval-seed's: keep them apart")
    tuning = [
        evaluate(
            model,
            args.tune_shield,
            args.eval_episodes,
            args.tune_seed,
            {**env_kw, "barrier_margin": m},
        )
        for m in margins
    ]
    results = [
        evaluate(model, s.strip(), args.eval_episodes, args.eval_seed, env_kw)
        for s in args.eval_shields.split(",")
    ]
    eval_wall = time.perf_counter() - t1
    cmd = "python scripts/sb3_default_ppo.py " + " ".join(sys.argv[1:] if argv is None else argv)
    record = {
        "command": cmd,
        "timesteps": args.timesteps,
        "n_arenas": args.n_arenas,
        "n_agents": len(env.possible_agents),
        "seed": args.seed,
        "train_shield": train_kw.get("shield", "default"),
        "env_kw": env_kw,
        "train_wall_s": None if args.eval_model else round(train_wall, 1),
        "eval_wall_s": round(eval_wall, 1),
        "python": platform.python_version(),
        "sb3": stable_baselines3.__version__,
        "supersuit": getattr(ss, "__version__", "?"),
        "resumed_from": resumed_from,
        "load": " ".join(f"{x:.1f}" for x in os.getloadavg()),
        "results": results,
        "tuning": tuning,
        "note": args.note,
    }
    what = "loaded" if args.eval_model else "trained"
    print(f"{what} {args.timesteps} agent-steps in {train_wall:.0f} s ({cmd})")
    for r in [*tuning, *results]:
        print(
            f"shield={r['shield']:<12} m={r['barrier_margin']:<5g} agents converged at the end"
            f" {100 * r['agents_converged']:5.1f} %"
            f"  within 0.1 m {100 * r['agents_within_tol']:5.1f} %"
            f"  all home {r['episodes_all_home']}/{r['episodes']}"
            f"  h_min {r['h_min']:+.3f}  collided {r['episodes_collided']}"
            f"  cost {r['episode_cost_mean']:.1f}  steps {r['episode_steps_mean']:.0f}"
            f"  (seeds {r['eval_seeds'][0]}-{r['eval_seeds'][1]})"
        )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(record, indent=2) + "\n")
    if args.md:
        Path(args.md).write_text(page(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
