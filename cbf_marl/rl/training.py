"""Training a shared nominal policy with stable-baselines3, the CBF shield in the loop.

One policy drives every agent (parameter sharing). The pipeline::

    arena_rl_v0.vector_env(n_envs)                (n_envs arenas as arrays, the shield batched)
      -> ArenaVecEnv                              (SB3 VecEnv, one slot per agent; seeds,
                                                   final infos, TimeLimit.truncated)
      -> VecMonitor                               (episode returns)
      -> PPO("MlpPolicy")

(``--vec-env supersuit``, and a comma list of shields: SharedPolicyEnv ->
``supersuit.pettingzoo_env_to_vec_env_v1`` -> ``concat_vec_envs_v1(n_envs)`` ->
:class:`SuperSuitVecEnv` instead of the first two lines; the same episodes.)

Timesteps are SB3's: one per agent per arena step (``--timesteps 1e6`` with 5 agents is 2e5
arena steps). Episodes are ``max_cycles`` = 400 steps (20 s) long unless every agent converges
first; at the horizon the value is bootstrapped (``TimeLimit.truncated``), at convergence not.

:func:`train` writes into its output directory ``model.zip`` (the SB3 model; its RLSpec is
stored inside), ``train_config.json`` (every setting, versions, wall time, a final evaluation),
``training_curve.csv`` and ``training_curve.png`` (mean episode return per agent and success
rate vs timesteps, one row per rollout).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import platform
import sys
import time
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import matplotlib
import numpy as np
import pettingzoo
import stable_baselines3
import supersuit
import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

import cbf_marl
from cbf_marl.envs.setup import check_max_accel
from cbf_marl.params import ArenaParams
from cbf_marl.policies import EXTRA_FILTERS, POLICIES
from cbf_marl.policies.rl import CONFIG_FILE, MODEL_FILE, SPEC_ATTR
from cbf_marl.rl.algos import ALGOS
from cbf_marl.rl.callbacks import (
    CURVE_COLUMNS,
    CURVE_FILE,
    CURVE_PLOT,
    CurveCallback,
    LagrangianCallback,
    TqdmCallback,
    rich_available,
)
from cbf_marl.rl.env import DEFAULT_MAX_CYCLES, SharedPolicyEnv, parse_scenes
from cbf_marl.rl.evaluation import evaluate
from cbf_marl.rl.features import RLSpec
from cbf_marl.rl.safe import LagrangeMultiplier
from cbf_marl.rl.vec_env import ArenaVecEnv, SuperSuitVecEnv
from cbf_marl.rl.vector import vector_env as rl_vector_env

logger = logging.getLogger(__name__)

#: how the arenas of a training run are simulated (TrainConfig.vec_env)
VEC_ENVS = ("auto", "arena", "supersuit")

#: the shields one can train under: no filter, or any policy of the registry
SHIELDS: tuple[str, ...] = (*EXTRA_FILTERS, *POLICIES)

#: reward weights of training (SharedPolicyEnv's docstring). The arena's defaults except the
#: collision weight: -10 per step of contact made a shielded pair that grazes at h ~ -0.01 for a
#: few seconds cost -1000, and those rare episodes swamped the return; -2 still outweighs the
#: whole progress reward (~1 per metre) after a few steps. Plus the team success bonus and the
#: shield-intervention penalty. Every weight of SharedPolicyEnv is listed, so that the defaults of
#: ``arena_rl_v0`` (:data:`cbf_marl.rl.rewards.ARENA_RL_REWARDS`) never change training.
DEFAULT_REWARDS: dict[str, float] = {
    "reward_progress": 1.0,
    "reward_collision": -2.0,
    "reward_wall": -1.0,
    "reward_arrival": 5.0,
    "reward_effort": -0.001,
    "reward_success": 10.0,
    "reward_intervention": -0.1,
    "reward_proximity": -0.1,
    "reward_overlap": 0.0,
    "reward_time": 0.0,
    "reward_distance": 0.0,
    "reward_goal": 0.0,
}


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (written to ``train_config.json``).

    Attributes:
        algo: key of :data:`ALGOS`.
        shield: the CBF filter in the loop (:data:`SHIELDS`), ``"none"`` for no filter; a
            comma list (``"pcca,centralized"``) cycles the filters over episodes.
        timesteps: SB3 timesteps (agent-steps).
        n_agents: agents per arena.
        seed: seeds torch, numpy and the arenas (arena k gets ``seed + k``).
        n_envs: arenas simulated side by side.
        max_cycles: episode horizon in steps (400 = 20 s).
        spec: the policy's observation/action interface.
        rewards: the arena's reward weights.
        hyperparameters: overrides of the algorithm's defaults.
        eval_trials: trials of the final deterministic evaluation (0: none).
        torch_threads: torch CPU threads (1 is fastest for a 64x64 MLP and spares the cores).
        cost_penalty: W >= 0, the fixed weight of the safety cost in the reward (r_i - W c_i).
        lagrangian: PPO-Lagrangian: the cost weight is a multiplier learned by dual ascent
            against ``cost_limit`` (:mod:`cbf_marl.rl.safe`).
        cost_limit: C, the budget of episode cost (sum over steps and agents) of PPO-Lagrangian.
        lagrange_lr: step size of the multiplier's dual ascent.
        eval_shields: the filters of the final evaluation (default: the training shield).
        max_accel: the env's per-component action bound (None: the env's default, 10 m/s^2;
            1e6 is the Monte Carlo's ``ArenaParams.max_accel``, unbounded in effect).
        checkpoint_every: also save the model every this many timesteps (rounded down to
            whole vector steps) as ``checkpoints/model_T_steps.zip`` (0: never); each is a
            usable ``rl:`` model. Training is the same with or without them.
        contact_gate_in_training: False: the spec's contact gate (``residual_contact``) is
            stored in the model and applied at evaluation and deployment only; the training env
            runs without it (``--residual-contact-test-only``; like a shield added at test time).
        deploy: RLSpec fields set in the saved model only (``--deploy-spec FIELD=VALUE``): the
            network is trained with ``spec`` and deployed (model.zip, its checkpoints and the
            final evaluation) with :attr:`deployed_spec`, e.g. a stiffer base LQR at test time.
            ``k_neighbors`` (the network's input size) cannot change.
        vec_env: how the ``n_envs`` arenas are simulated (``--vec-env``): ``"arena"``, the
            array vector env (:class:`~cbf_marl.rl.vec_env.ArenaVecEnv` over
            ``arena_rl_v0.vector_env``; the same episodes as SuperSuit's, faster);
            ``"supersuit"``, PettingZoo envs through SuperSuit
            (:class:`~cbf_marl.rl.vec_env.SuperSuitVecEnv`); ``"auto"``: arena, unless the
            shield is a comma list (cycled over episodes, which only SuperSuit's path does) or
            the residual's base is the path nominal (one per arena, not vectorised). Scenes
            run on both (the array env holds one map per arena, the same episodes).
        scenes: benchmark scenes (``--scene doorway,obstacles``) drawn in turn, one per
            episode (:class:`~cbf_marl.rl.env.SharedPolicyEnv`'s ``scenes``); () the random
            open-arena scenarios.
        normalize_reward: scale the rewards PPO learns from by a running estimate of the
            discounted return's standard deviation (SB3's ``VecNormalize(norm_obs=False,
            norm_reward=True)`` with its default clip of the scaled reward to +-10, the reward
            scaling of Engstrom et al., "Implementation matters in deep RL", ICLR 2020;
            ``--normalize-reward``). The observations are not
            normalised, so the saved model needs no statistics; the curves log the raw
            returns. Training only: a resumed run restarts the statistics.
    """

    algo: str = "ppo"
    shield: str = "centralized"
    timesteps: int = 1_000_000
    n_agents: int = 5
    seed: int = 0
    n_envs: int = 8
    max_cycles: int = DEFAULT_MAX_CYCLES
    spec: RLSpec = field(default_factory=RLSpec)
    rewards: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_REWARDS))
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    eval_trials: int = 20
    torch_threads: int = 1
    cost_penalty: float = 0.0
    lagrangian: bool = False
    cost_limit: float | None = None
    lagrange_lr: float = 0.01
    eval_shields: tuple[str, ...] = ()
    max_accel: float | None = None
    checkpoint_every: int = 0
    contact_gate_in_training: bool = True
    deploy: dict[str, Any] = field(default_factory=dict)
    vec_env: str = "auto"
    scenes: tuple[str, ...] = ()
    normalize_reward: bool = False

    @property
    def deployed_spec(self) -> RLSpec:
        """The interface stored in the model: ``spec`` with the ``deploy`` fields set."""
        return RLSpec.from_dict({**self.spec.to_dict(), **self.deploy})

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; known: {', '.join(ALGOS)}")
        for s in self.shield.split(","):
            if s.strip() not in SHIELDS:
                raise ValueError(f"unknown shield {s!r}; known: {', '.join(SHIELDS)}")
        for name in ("timesteps", "n_agents", "n_envs", "max_cycles", "torch_threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not self.contact_gate_in_training and self.spec.residual_contact is None:
            raise ValueError(
                "contact_gate_in_training=False needs a contact gate (spec.residual_contact)"
            )
        if "k_neighbors" in self.deploy:
            raise ValueError("deploy cannot change k_neighbors (the network's input size)")
        if (self.spec.residual_q is None) != (self.deployed_spec.residual_q is None):
            raise ValueError("deploy cannot turn a plain policy into a residual one or back")
        if self.vec_env not in VEC_ENVS:
            raise ValueError(f"vec_env must be one of {', '.join(VEC_ENVS)}, got {self.vec_env!r}")
        if self.vec_env == "arena" and "," in self.shield:
            raise ValueError("vec_env 'arena' takes one shield; a comma list needs 'supersuit'")
        object.__setattr__(self, "scenes", parse_scenes(self.scenes))
        if self.vec_env == "arena" and self.spec.residual_base != "lqr":
            raise ValueError(
                "vec_env 'arena' has no path base (the path nominal is not vectorised); "
                "--base-nominal path needs 'supersuit' (or 'auto')"
            )
        if "residual_base" in self.deploy or "k_obstacles" in self.deploy:
            raise ValueError("deploy cannot change residual_base or k_obstacles")
        ce = self.checkpoint_every
        if isinstance(ce, bool) or not isinstance(ce, int) or ce < 0:
            raise ValueError(f"checkpoint_every must be an integer >= 0, got {ce!r}")
        if isinstance(self.eval_trials, bool) or self.eval_trials < 0:
            raise ValueError(f"eval_trials must be >= 0, got {self.eval_trials!r}")
        unknown = sorted(set(self.rewards) - set(DEFAULT_REWARDS))
        if unknown:
            raise ValueError(f"unknown reward weights {unknown}; known: {list(DEFAULT_REWARDS)}")
        # checked here, before train() creates the output directory (issue 20 item 10)
        for k, v in self.rewards.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"reward weight {k} must be a finite number, got {v!r}")
        if self.max_accel is not None:
            check_max_accel(self.max_accel)
        lsi = self.hyperparameters.get("policy_kwargs", {}).get("log_std_init")
        if lsi is not None and not (isinstance(lsi, (int, float)) and -20 <= lsi <= 5):
            raise ValueError(f"log_std_init must be a number in [-20, 5], got {lsi!r}")
        for s in self.eval_shields:
            if s not in SHIELDS:
                raise ValueError(f"unknown eval shield {s!r}; known: {', '.join(SHIELDS)}")
        w = self.cost_penalty
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not w >= 0:
            raise ValueError(f"cost_penalty must be a number >= 0, got {w!r}")
        if self.lagrangian:
            if w:
                raise ValueError("cost_penalty and lagrangian exclude each other")
            if self.cost_limit is None or not self.cost_limit >= 0:
                raise ValueError(
                    f"lagrangian needs cost_limit (--cost-limit) >= 0, got {self.cost_limit!r}"
                )
            LagrangeMultiplier(self.cost_limit, self.lagrange_lr)  # checks both
        elif self.cost_limit is not None:
            raise ValueError("cost_limit is only used with lagrangian")

    @property
    def vec_env_used(self) -> str:
        """``vec_env`` with ``"auto"`` resolved (``"arena"`` or ``"supersuit"``)."""
        if self.vec_env != "auto":
            return self.vec_env
        path = self.spec.residual_base != "lqr"
        return "supersuit" if "," in self.shield or path else "arena"

    @property
    def algo_hyperparameters(self) -> dict[str, Any]:
        return {**ALGOS[self.algo].hyperparameters, **self.hyperparameters}

    @property
    def reward_weights(self) -> dict[str, float]:
        return {**DEFAULT_REWARDS, **self.rewards}

    @property
    def shields_evaluated(self) -> tuple[str, ...]:
        return self.eval_shields or tuple(s.strip() for s in self.shield.split(","))

    def command(self, out: str | Path) -> str:
        """The ``cbf-marl train`` command line of this configuration."""
        parts = [
            "cbf-marl train",
            f"--algo {self.algo}",
            f"--shield {self.shield}",
            f"--timesteps {self.timesteps}",
            f"--n-agents {self.n_agents}",
            f"--seed {self.seed}",
        ]
        default = TrainConfig()
        if self.n_envs != default.n_envs:
            parts.append(f"--n-envs {self.n_envs}")
        if self.max_cycles != default.max_cycles:
            parts.append(f"--max-cycles {self.max_cycles}")
        if self.eval_trials != default.eval_trials:
            parts.append(f"--eval-trials {self.eval_trials}")
        if self.max_accel is not None:
            parts.append(f"--max-accel {self.max_accel:g}")
        if self.eval_shields:
            parts.append(f"--eval-shield {','.join(self.eval_shields)}")
        if self.checkpoint_every:
            parts.append(f"--checkpoint-every {self.checkpoint_every}")
        if self.vec_env != default.vec_env:
            parts.append(f"--vec-env {self.vec_env}")
        if self.scenes:
            parts.append(f"--scene {','.join(self.scenes)}")
        sp = self.spec
        if sp.k_obstacles:
            parts.append(f"--k-obstacles {sp.k_obstacles}")
        if sp.residual_base != "lqr":
            parts.append(f"--base-nominal {sp.residual_base}")
        if sp.residual_q is not None:
            parts.append(f"--residual --residual-q {sp.residual_q:g}")
            parts.append(f"--residual-scale {sp.accel_scale:g}")
            parts.append(f"--residual-gate {sp.residual_gate:g}")
            if sp.residual_contact is not None:
                parts.append(f"--residual-contact {sp.residual_contact:g}")
            if sp.residual_contact_lqr:
                parts.append("--residual-contact-lqr")
            if not self.contact_gate_in_training:
                parts.append("--residual-contact-test-only")
            if sp.residual_park is not None:
                parts.append(f"--residual-park {sp.residual_park:g}")
                if sp.residual_park_speed != RLSpec().residual_park_speed:
                    parts.append(f"--residual-park-speed {sp.residual_park_speed:g}")
        elif sp.accel_scale != RLSpec().accel_scale:
            parts.append(f"--accel-scale {sp.accel_scale:g}")
        if self.cost_penalty:
            parts.append(f"--cost-penalty {self.cost_penalty:g}")
        if self.lagrangian:
            parts.append(f"--lagrangian --cost-limit {self.cost_limit:g}")
            if self.lagrange_lr != default.lagrange_lr:
                parts.append(f"--lagrange-lr {self.lagrange_lr:g}")
        if self.normalize_reward:
            parts.append("--normalize-reward")
        for k, v in sorted(self.rewards.items()):
            if v != DEFAULT_REWARDS[k]:
                parts.append(f"--reward {k}={v:g}")
        for k, v in sorted(self.deploy.items()):
            word = str(v).lower() if v is None or isinstance(v, bool) else f"{v:g}"
            parts.append(f"--deploy-spec {k}={word}")
        lsi = self.hyperparameters.get("policy_kwargs", {}).get("log_std_init")
        if lsi is not None:
            parts.append(f"--log-std-init {lsi:g}")
        parts.append(f"--out {out}")
        return " ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["spec"] = self.spec.to_dict()
        d["deployed_spec"] = self.deployed_spec.to_dict()
        d["rewards"] = self.reward_weights
        d["hyperparameters"] = self.algo_hyperparameters
        if not self.normalize_reward:  # absent: off (the runs written before the option)
            del d["normalize_reward"]
        return d


def make_env(config: TrainConfig, params: ArenaParams | None = None) -> SharedPolicyEnv:
    """One training arena of ``config`` (PettingZoo ParallelEnv)."""
    return SharedPolicyEnv(
        **env_kwargs(config, params),
        reset_infos=False,  # SuperSuit merges reset infos into the final step's (see env)
    )


def env_kwargs(config: TrainConfig, params: ArenaParams | None = None) -> dict[str, Any]:
    """The keyword arguments of a training arena of ``config`` (SharedPolicyEnv's; the vector
    env's too)."""
    weights: dict[str, Any] = config.reward_weights
    spec = config.spec
    if not config.contact_gate_in_training:  # the gate is the deployed model's only
        spec = dataclasses.replace(
            spec, residual_contact=None, residual_contact_lqr=False, residual_contact_off=False
        )
    return {
        "shield": config.shield,
        "spec": spec,
        "params": params,
        # the paper's barrier (or params'), not arena_rl_v0's DEFAULT_BARRIER_MARGIN
        "barrier_margin": 0.0 if params is None else params.barrier_margin,
        "n_agents": config.n_agents,
        "max_cycles": config.max_cycles,
        "reward_cost": -config.cost_penalty,
        "max_accel": config.max_accel,
        **({"scenes": config.scenes} if config.scenes else {}),
        **weights,
    }


def make_vec_env(config: TrainConfig, monitor: bool = True) -> VecEnv:
    """``config.n_envs`` arenas as one SB3 VecEnv with ``n_envs * n_agents`` slots
    (``config.vec_env_used``: the array vector env or SuperSuit's)."""
    venv: VecEnv
    if config.vec_env_used == "arena":
        venv = ArenaVecEnv(rl_vector_env(config.n_envs, **env_kwargs(config)))
    else:
        vec = supersuit.pettingzoo_env_to_vec_env_v1(make_env(config))
        vec = supersuit.concat_vec_envs_v1(vec, config.n_envs, num_cpus=0, base_class="gymnasium")
        venv = SuperSuitVecEnv(vec, config.n_agents)
    return VecMonitor(venv) if monitor else venv


# ----- outputs ---------------------------------------------------------------------------------
def recorded_argv(argv: Sequence[str] | None = None) -> list[str]:
    """The command line for ``train_config.json``: the program by its name only (``sys.argv[0]``
    is the interpreter's or the script's absolute path on the machine that trained)."""
    argv = list(sys.argv if argv is None else argv)
    return [Path(argv[0]).name, *argv[1:]] if argv else []


def versions() -> dict[str, str]:
    """Versions of everything a model depends on."""
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cbf_marl": cbf_marl.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "supersuit": getattr(supersuit, "__version__", "?"),
        "pettingzoo": pettingzoo.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
    }


def write_curve(rows: Sequence[dict[str, float]], out_dir: Path) -> tuple[Path, Path]:
    """``training_curve.csv`` and ``training_curve.png`` from the curve rows."""
    csv_path = out_dir / CURVE_FILE
    with csv_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CURVE_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in CURVE_COLUMNS})

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt  # after choosing the Agg backend

    png_path = out_dir / CURVE_PLOT
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    t = np.array([r["timesteps"] for r in rows], dtype=float)
    if rows:
        m = np.array([r["return_mean"] for r in rows])
        s = np.array([r["return_std"] for r in rows])
        ax1.plot(t, m, color="C0")
        ax1.fill_between(t, m - s, m + s, color="C0", alpha=0.2)
        ax2.plot(t, [r["success_rate"] for r in rows], label="all agents converged")
        ax2.plot(t, [r["collision_rate"] for r in rows], label="collision (h_min < 0)")
        ax2.legend(loc="best", fontsize=8)
    ax1.set_ylabel("episode return per agent")
    ax1.grid(alpha=0.3)
    ax2.set_ylabel("fraction of episodes")
    ax2.set_xlabel("timesteps (agent-steps)")
    ax2.set_ylim(-0.05, 1.05)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return csv_path, png_path


def fit_batch_size(hp: dict[str, Any], n_slots: int) -> dict[str, Any]:
    """``hp`` with ``batch_size`` lowered to the largest divisor of the rollout size
    (``n_steps * n_slots``) not above it, so no minibatch is truncated."""
    if "n_steps" not in hp or "batch_size" not in hp:
        return hp
    rollout = hp["n_steps"] * n_slots
    b = min(hp["batch_size"], rollout)
    while rollout % b:
        b -= 1
    return {**hp, "batch_size": b}


@dataclass
class TrainResult:
    model_path: Path
    config_path: Path
    curve_csv: Path
    curve_png: Path
    rows: list[dict[str, float]]
    record: dict[str, Any]


#: the configuration of a run that writes checkpoints, saved at its start (``--resume``)
RESUME_FILE = "resume_config.json"


def _complete_checkpoint(path: Path) -> bool:
    """Whether ``path`` is a whole SB3 save (a zip with its ``data`` and ``policy.pth``): a run
    killed while SB3 wrote a checkpoint leaves a torn file."""
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            return {"data", "policy.pth"} <= names and z.testzip() is None
    except (OSError, zipfile.BadZipFile, EOFError):
        return False


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The complete checkpoint of ``out_dir`` with the most timesteps
    (``checkpoints/model_T_steps.zip``), or None; a torn newer one (the run was killed while
    writing it) is skipped with a warning."""
    found: list[tuple[int, Path]] = []
    for f in (Path(out_dir) / "checkpoints").glob("model_*_steps.zip"):
        try:
            found.append((int(f.name[len("model_") : -len("_steps.zip")]), f))
        except ValueError:
            continue
    for _, f in sorted(found, reverse=True):
        if _complete_checkpoint(f):
            return f
        warnings.warn(f"checkpoint {f} is incomplete (the run was killed while writing it); "
                      "resuming from an earlier one", RuntimeWarning, stacklevel=2)
    return None


def _check_resumable(config: TrainConfig, out_dir: Path) -> Path | None:
    """The checkpoint to resume from (None: none yet, train from scratch); ValueError when the
    run in ``out_dir`` had another configuration or cannot be resumed."""
    if config.lagrangian:
        raise ValueError("--resume: a PPO-Lagrangian run cannot be resumed (the multiplier is "
                         "not checkpointed); rerun it from scratch")
    if not config.checkpoint_every:
        raise ValueError("--resume needs --checkpoint-every N (the checkpoints it resumes from)")
    ckpt = latest_checkpoint(out_dir)
    if ckpt is None:
        return None
    saved = out_dir / RESUME_FILE
    try:
        before = json.loads(saved.read_text())
    except (OSError, ValueError):
        raise ValueError(f"--resume: {saved} is missing or unreadable, so {ckpt} cannot be "
                         "matched to this configuration") from None
    now = json.loads(json.dumps(config.to_dict()))
    diff = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
    if diff:
        raise ValueError(f"--resume: {out_dir} was trained with other settings "
                         f"({', '.join(diff)} differ)")
    return ckpt


def train(
    config: TrainConfig, out_dir: str | Path, progress: bool = True, resume: bool = False
) -> TrainResult:
    """Train a shared policy per ``config``; write the outputs (module docstring) to ``out_dir``.

    ``resume``: continue from the latest checkpoint in ``out_dir`` (``--resume``; needs
    ``checkpoint_every`` and the same configuration, checked against ``resume_config.json``):
    the model (weights, optimizer state, timesteps done) is loaded and trained for the rest of
    ``timesteps``; the curve keeps its rows up to the checkpoint. The arenas and the rollout
    buffer start afresh, so the result is a valid model of the same budget, not the floats of
    an uninterrupted run. Without a checkpoint yet, training starts from scratch.
    """
    out_dir = Path(out_dir)
    ckpt = _check_resumable(config, out_dir) if resume else None
    out_dir.mkdir(parents=True, exist_ok=True)
    if config.checkpoint_every and ckpt is None:
        (out_dir / RESUME_FILE).write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    torch.set_num_threads(config.torch_threads)
    venv = make_vec_env(config)
    hp = fit_batch_size(config.algo_hyperparameters, venv.num_envs)
    if config.normalize_reward:  # outside VecMonitor: the logged episode returns stay raw
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True,
                            gamma=float(hp.get("gamma", 0.99)))
    cls = ALGOS[config.algo].load_class()
    if ckpt is not None:
        model = cls.load(ckpt, env=venv, device="cpu")
    else:
        model = cls(
            "MlpPolicy",
            venv,
            seed=config.seed,  # seeds torch/numpy, the action space and (at reset) the arenas
            device="cpu",
            verbose=0,
            **hp,
        )
    done_before = int(model.num_timesteps)
    # saved in model.zip's data (and the checkpoints'): the interface it is deployed with
    setattr(model, SPEC_ATTR, config.deployed_spec.to_dict())
    curve = CurveCallback(config.n_agents, out_dir / CURVE_FILE)
    if ckpt is not None:  # the rows written before the checkpoint
        curve.resume_from(done_before)
    curve.cost_weight = -config.cost_penalty
    callbacks: list[BaseCallback] = [curve]
    multiplier = None
    if config.lagrangian:
        assert config.cost_limit is not None  # checked by TrainConfig
        multiplier = LagrangeMultiplier(config.cost_limit, config.lagrange_lr)
        callbacks.append(LagrangianCallback(multiplier, curve))
    if config.checkpoint_every:
        callbacks.append(
            CheckpointCallback(
                max(config.checkpoint_every // venv.num_envs, 1), str(out_dir / "checkpoints"),
                name_prefix="model",
            )
        )
    rich = progress and rich_available()
    if progress and not rich:
        callbacks.append(TqdmCallback())
    t0 = time.perf_counter()
    model.learn(max(config.timesteps - done_before, 0), callback=CallbackList(callbacks),
                progress_bar=rich, reset_num_timesteps=ckpt is None)
    wall = time.perf_counter() - t0
    model_path = out_dir / MODEL_FILE
    model.save(model_path)
    venv.close()
    csv_path, png_path = write_curve(curve.rows, out_dir)

    record: dict[str, Any] = {
        "command": config.command(out_dir),
        "argv": recorded_argv(),
        **config.to_dict(),
        "hyperparameters": hp,
        "timesteps_unit": "agent-steps (one per agent per arena step)",
        "timesteps_done": int(model.num_timesteps),
        "arena_params": dataclasses.asdict(ArenaParams(n_agents=config.n_agents)),
        "dt": ArenaParams().dt,
        "versions": versions(),
        "wall_seconds": round(wall, 1),
        "episodes": len(curve.episodes),
        "training_cost": curve.training_cost,
        "lagrange_multiplier": None if multiplier is None else multiplier.value,
        "final_rollout": curve.rows[-1] if curve.rows else None,
        "resumed_from": None if ckpt is None else {"checkpoint": ckpt.name,
                                                   "timesteps": done_before},
    }
    config_path = out_dir / CONFIG_FILE
    config_path.write_text(json.dumps(record, indent=2) + "\n")
    if config.eval_trials:
        record["eval"] = evaluate(
            model_path, config.shields_evaluated, config.eval_trials, 10_000, config.n_agents
        )
        config_path.write_text(json.dumps(record, indent=2) + "\n")
    return TrainResult(model_path, config_path, csv_path, png_path, curve.rows, record)
