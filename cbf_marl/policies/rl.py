"""A learned nominal controller: one stable-baselines3 policy shared by every agent.

The policy's interface (observation features and action scaling) is :class:`RLSpec`, and
:func:`rl_features` is the *only* implementation of the observation: the training env
(:mod:`cbf_marl.envs.shared_policy`) and :class:`RLNominal` both call it, so a model sees at
test time exactly what it saw in training.

Observation of agent i (``RLSpec.dim = 13 + 6 K`` floats, all O(1), clipped to ``±clip``):

| Index        | Feature                                              | Scale                     |
|--------------|------------------------------------------------------|---------------------------|
| 0:2          | goal offset e_i = g_i - p_i                          | / pos_scale               |
| 2:4          | e_i, fine: e_i / (fine_pos + |e_i|)                  | ~ e_i / fine_pos near goal|
| 4:6          | own velocity v_i                                     | / vel_scale               |
| 6:8          | v_i, fine: v_i / (fine_vel + |v_i|)                  | ~ v_i / fine_vel when slow|
| 8:10         | own position p_i (the wall's direction)              | / pos_scale               |
| 10           | distance to the arena wall, (R0 - r0) - |p_i|        | / pos_scale               |
| 11:13        | own last applied acceleration a_i (shows the shield) | / accel_scale             |
| 13 + 6k ...  | k-th nearest other agent, k = 0..K-1:                |                           |
|   +0         |   present (1) or padding (0)                         |                           |
|   +1:+3      |   relative position p_j - p_i                        | / pos_scale               |
|   +3:+5      |   relative velocity v_j - v_i                        | / vel_scale               |
|   +5         |   gap to contact, |p_j - p_i| - 2 r0                 | / pos_scale               |

Others are sorted by distance (nearest first), so the features do not depend on how the agents
are numbered. With fewer than K others the missing slots are padding (present 0, zeros, and the
gap of an agent across the arena, 2 R0 - 2 r0). The fine goal and velocity terms give the
policy resolution at the scale of the convergence tolerance (0.1) without blowing up far away.
No agent sees another agent's goal or nominal control.

Action: a normalized ``a_i`` in [-1, 1]^2; the nominal acceleration is
``u_0i = accel_scale * clip(a_i, -1, 1)``.

Usage::

    from cbf_marl.montecarlo import run_trial
    run_trial("pcca", scenario, nominal="rl:shipped")          # the model shipped with cbf_marl
    run_trial("pcca", scenario, nominal="rl:runs/me/model.zip")  # your own
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import zipfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbf_marl.params import ArenaParams

FloatArray = NDArray[np.float64]

#: the spec string (after ``rl:``) naming the model shipped in ``cbf_marl/data``
SHIPPED = "shipped"
#: where the shipped model lives inside the package
SHIPPED_DIR = "data/rl_centralized"
#: the file name ``cbf-marl train`` writes its model to
MODEL_FILE = "model.zip"
#: the file name ``cbf-marl train`` writes its configuration to
CONFIG_FILE = "train_config.json"
#: the attribute of a saved SB3 model that carries its RLSpec (stored inside model.zip)
SPEC_ATTR = "cbf_marl_spec"

_RL_EXTRA_HINT = "the learned nominal needs the rl extra: pip install -e '.[rl]'"


@dataclass(frozen=True)
class RLSpec:
    """The observation and action interface of a shared policy (module docstring).

    Attributes:
        k_neighbors: K, how many nearest other agents the policy observes.
        pos_scale: positions and distances are divided by this (m).
        vel_scale: velocities are divided by this (m/s).
        fine_pos: length scale of the fine goal-offset feature (m).
        fine_vel: speed scale of the fine velocity feature (m/s).
        accel_scale: nominal acceleration of a unit action (m/s^2), per component.
        clip: every feature is clipped to [-clip, clip].
    """

    k_neighbors: int = 4
    pos_scale: float = 10.0
    vel_scale: float = 5.0
    fine_pos: float = 0.1
    fine_vel: float = 0.1
    accel_scale: float = 5.0
    clip: float = 10.0

    def __post_init__(self) -> None:
        k = self.k_neighbors
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"k_neighbors must be an integer >= 0, got {k!r}")
        for f in dataclasses.fields(self):
            if f.name == "k_neighbors":
                continue
            x = getattr(self, f.name)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise ValueError(f"{f.name} must be a finite number, got {x!r}")
            if x <= 0:
                raise ValueError(f"{f.name} must be > 0, got {x!r}")

    @property
    def dim(self) -> int:
        """Observation size per agent, 13 + 6 K."""
        return OWN_DIM + NEIGHBOR_DIM * self.k_neighbors

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RLSpec:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown RLSpec fields {unknown}")
        return cls(**d)


#: features of the agent itself, and per observed neighbour (module docstring)
OWN_DIM = 13
NEIGHBOR_DIM = 6


def rl_features(
    p: FloatArray,
    v: FloatArray,
    goals: FloatArray,
    a_prev: FloatArray,
    params: ArenaParams,
    spec: RLSpec | None = None,
) -> NDArray[np.float32]:
    """Every agent's observation for the shared policy (module docstring), shape (N, spec.dim).

    Args:
        p, v: positions and velocities, shape (N, 2).
        goals: goal positions, shape (N, 2).
        a_prev: accelerations applied at the previous sample, shape (N, 2).
        params: the arena (``agent_radius``, ``arena_radius``).
        spec: the interface (default :class:`RLSpec()`).
    """
    spec = spec or RLSpec()
    p = np.asarray(p, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    n = p.shape[0]
    K = spec.k_neighbors
    ips, ivs = 1.0 / spec.pos_scale, 1.0 / spec.vel_scale
    e = np.asarray(goals, dtype=np.float64) - p
    e_norm = np.sqrt(np.einsum("ij,ij->i", e, e))[:, None]
    v_norm = np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]
    p_norm = np.sqrt(np.einsum("ij,ij->i", p, p))[:, None]
    parts = [
        e * ips,
        e / (spec.fine_pos + e_norm),
        v * ivs,
        v / (spec.fine_vel + v_norm),
        p * ips,
        (params.wall_radius - p_norm) * ips,
        np.asarray(a_prev, dtype=np.float64) * (1.0 / spec.accel_scale),
    ]
    m = min(K, n - 1)
    contact = 2.0 * params.agent_radius
    if m > 0:
        D = p[None, :, :] - p[:, None, :]  # D[i, j] = p_j - p_i
        dist = np.sqrt(np.einsum("ijk,ijk->ij", D, D))
        ranked = dist + np.diag(np.full(n, np.inf))  # never oneself
        order = np.argsort(ranked, axis=1, kind="stable")[:, :m]  # nearest first
        rows = np.arange(n)[:, None]
        # per pair (present, p_j - p_i, v_j - v_i, gap), gathered in distance order
        pair = np.concatenate(
            [
                np.ones((n, m, 1)),
                D[rows, order] * ips,
                (v[order] - v[:, None, :]) * ivs,
                ((dist[rows, order] - contact) * ips)[:, :, None],
            ],
            axis=2,
        )
        parts.append(pair.reshape(n, m * NEIGHBOR_DIM))
    if K > m:  # padding: an absent agent, as far as two agents can be inside the arena
        pad = np.zeros((K - m, NEIGHBOR_DIM))
        pad[:, 5] = (2.0 * params.arena_radius - contact) * ips
        parts.append(np.broadcast_to(pad.reshape(1, -1), (n, (K - m) * NEIGHBOR_DIM)))
    out = np.concatenate(parts, axis=1)
    np.clip(out, -spec.clip, spec.clip, out=out)
    return out.astype(np.float32)


def actions_to_accel(actions: NDArray[Any], spec: RLSpec) -> FloatArray:
    """Normalized actions (N, 2) -> nominal accelerations ``accel_scale * clip(a, -1, 1)``."""
    return spec.accel_scale * np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)


# ----- model files -----------------------------------------------------------------------------
def shipped_model_path() -> Path:
    """Path of the model shipped with cbf_marl (``cbf_marl/data/rl_centralized/model.zip``)."""
    path = Path(str(resources.files("cbf_marl").joinpath(SHIPPED_DIR, MODEL_FILE)))
    if not path.is_file():
        raise FileNotFoundError(
            f"the shipped RL model {path} is missing (is package-data 'data/**/*' installed?)"
        )
    return path


def resolve_model_path(path: str | os.PathLike[str]) -> Path:
    """The model file a spec names: ``"shipped"``, a ``.zip``, the zip without its suffix,
    or a training output directory (its ``model.zip``). Raises FileNotFoundError."""
    if str(path) == SHIPPED:
        return shipped_model_path()
    p = Path(path).expanduser()
    for cand in (p, p / MODEL_FILE, p.with_name(p.name + ".zip")):
        if cand.is_file():
            return cand.resolve()
    raise FileNotFoundError(
        f"RL model {str(path)!r} not found (give a model.zip, its directory, or 'shipped')"
    )


def read_spec(model_path: Path) -> RLSpec:
    """The RLSpec stored in a model zip (``data`` JSON), else in the sibling train_config.json."""
    try:
        with zipfile.ZipFile(model_path) as zf:
            data = json.loads(zf.read("data").decode())
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{model_path} is not a stable-baselines3 model zip: {exc}") from None
    if isinstance(data.get(SPEC_ATTR), dict):
        return RLSpec.from_dict(data[SPEC_ATTR])
    cfg = model_path.parent / CONFIG_FILE
    if cfg.is_file():
        spec = json.loads(cfg.read_text()).get("spec")
        if isinstance(spec, dict):
            return RLSpec.from_dict(spec)
    raise ValueError(
        f"{model_path} carries no cbf_marl RLSpec and there is no {CONFIG_FILE} next to it; "
        "train it with `cbf-marl train`"
    )


def _algo_name(model_path: Path) -> str:
    cfg = model_path.parent / CONFIG_FILE
    if cfg.is_file():
        return str(json.loads(cfg.read_text()).get("algo", "ppo"))
    return "ppo"


#: per process: (path, mtime, size) -> (SB3 policy, RLSpec); models load lazily, once
_POLICY_CACHE: dict[tuple[str, int, int], tuple[Any, RLSpec]] = {}


def load_policy(model_path: str | os.PathLike[str]) -> tuple[Any, RLSpec]:
    """Load (once per process) the SB3 policy network and RLSpec of a model zip, on the CPU.

    Sets torch to one thread: the batches are tiny (one row per agent) and joblib workers must
    not oversubscribe the cores.
    """
    path = resolve_model_path(model_path)
    st = path.stat()
    key = (str(path), st.st_mtime_ns, st.st_size)
    hit = _POLICY_CACHE.get(key)
    if hit is not None:
        return hit
    spec = read_spec(path)
    try:
        import torch

        from cbf_marl.training import ALGOS
    except ImportError as exc:
        raise ImportError(f"{_RL_EXTRA_HINT} ({exc})") from None
    torch.set_num_threads(1)
    algo = _algo_name(path)
    if algo not in ALGOS:
        raise ValueError(f"{path}: unknown algorithm {algo!r}; known: {', '.join(ALGOS)}")
    model = ALGOS[algo].cls.load(str(path), device="cpu")
    policy = model.policy
    policy.set_training_mode(False)
    if policy.observation_space.shape != (spec.dim,):
        raise ValueError(
            f"{path}: the policy observes {policy.observation_space.shape} but its RLSpec "
            f"gives ({spec.dim},)"
        )
    _POLICY_CACHE[key] = (policy, spec)
    return policy, spec


class RLNominal:
    """A trained shared policy as a nominal controller (``nominal="rl:PATH"``).

    Same protocol as :class:`cbf_marl.policies.nominal.LQR`: ``reset(goals)``, then
    ``u0 = nominal(p, v, a_prev)`` of shape (n_agents, 2). All agents go through one batched,
    deterministic forward pass. The model loads lazily in the process that first calls it and
    is cached there, so an RLNominal pickles as its path (joblib workers load it themselves).

    Args:
        path: a model zip, a ``cbf-marl train`` output directory, or ``"shipped"``.
        params: the arena (the features use its radii).

    Raises:
        FileNotFoundError: no such model. ImportError: the rl extra is not installed.
    """

    def __init__(self, path: str | os.PathLike[str], params: ArenaParams | None = None) -> None:
        self.path = resolve_model_path(path)
        self.params = params or ArenaParams()
        self.spec = read_spec(self.path)
        self.goals: FloatArray | None = None
        self._policy: Any = None
        try:  # fail now, not in the first trial step, when the extra is missing
            import stable_baselines3  # noqa: F401
            import torch  # noqa: F401
        except ImportError as exc:
            raise ImportError(f"{_RL_EXTRA_HINT} ({exc})") from None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_policy"] = None  # reloaded (once per process) on first use
        return state

    def __repr__(self) -> str:
        return f"RLNominal({str(self.path)!r})"

    def reset(self, goals: FloatArray) -> None:
        self.goals = np.array(goals, dtype=float)

    def __call__(
        self, p: FloatArray, v: FloatArray, a_prev: FloatArray | None = None
    ) -> FloatArray:
        if self.goals is None:
            raise RuntimeError("RLNominal.reset(goals) must be called before use")
        if self._policy is None:
            self._policy, _ = load_policy(self.path)
        if a_prev is None:
            a_prev = np.zeros_like(p)
        obs = rl_features(p, v, self.goals, a_prev, self.params, self.spec)
        return actions_to_accel(predict_deterministic(self._policy, obs), self.spec)


def predict_deterministic(policy: Any, obs: NDArray[np.float32]) -> NDArray[np.float32]:
    """The policy's deterministic actions for a batch of observations (B, D) -> (B, 2)."""
    import torch

    with torch.no_grad():
        obs_t = torch.from_numpy(obs)
        if _is_gaussian_actor_critic(policy):
            # the mean of the Gaussian: the same as policy._predict(deterministic=True), minus
            # the distribution object (3x faster on a 5-row batch)
            features = policy.extract_features(obs_t, policy.pi_features_extractor)
            actions = policy.action_net(policy.mlp_extractor.forward_actor(features))
        else:
            actions = policy._predict(obs_t, deterministic=True)
    return actions.numpy()


def _is_gaussian_actor_critic(policy: Any) -> bool:
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy

    return isinstance(policy, ActorCriticPolicy) and isinstance(
        policy.action_dist, DiagGaussianDistribution
    )


__all__ = [
    "RLNominal",
    "RLSpec",
    "actions_to_accel",
    "load_policy",
    "read_spec",
    "resolve_model_path",
    "rl_features",
    "shipped_model_path",
]
