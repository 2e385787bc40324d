"""A learned nominal controller: one stable-baselines3 policy shared by every agent.

The adapter only: model files, loading (torch and SB3 imported on first use) and
:class:`RLNominal`. The observation and action interface is :mod:`cbf_marl.rl.features`;
training lives in :mod:`cbf_marl.rl.training`, which this module never imports.

Usage::

    from cbf_marl.montecarlo import run_trial
    run_trial("pcca", scenario, nominal="rl:shipped")          # the model shipped with cbf_marl
    run_trial("pcca", scenario, nominal="rl:runs/me/model.zip")  # your own
"""

from __future__ import annotations

import json
import os
import zipfile
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbf_marl.params import ArenaParams
from cbf_marl.rl.algos import ALGOS
from cbf_marl.rl.features import RLSpec, actions_to_accel, nominal_accel, rl_features

FloatArray = NDArray[np.float64]

#: the spec string (after ``rl:``) naming the model shipped in ``cbf_marl/data``
SHIPPED = "shipped"
#: where the shipped model lives inside the package
SHIPPED_DIR = "data/rl_shipped"
#: the file name ``cbf-marl train`` writes its model to
MODEL_FILE = "model.zip"
#: the file name ``cbf-marl train`` writes its configuration to
CONFIG_FILE = "train_config.json"
#: the attribute of a saved SB3 model that carries its RLSpec (stored inside model.zip)
SPEC_ATTR = "cbf_marl_spec"

_RL_EXTRA_HINT = "the learned nominal needs the rl extra: pip install -e '.[rl]'"


# ----- model files -----------------------------------------------------------------------------
def shipped_model_path() -> Path:
    """Path of the model shipped with cbf_marl (``cbf_marl/data/rl_shipped/model.zip``)."""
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
    try:  # the optional rl extra
        import torch
    except ImportError as exc:
        raise ImportError(f"{_RL_EXTRA_HINT} ({exc})") from None
    torch.set_num_threads(1)
    algo = _algo_name(path)
    if algo not in ALGOS:
        raise ValueError(f"{path}: unknown algorithm {algo!r}; known: {', '.join(ALGOS)}")
    model = ALGOS[algo].load_class().load(str(path), device="cpu")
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
        base: the residual's base nominal when ``spec.residual_base`` is ``"path"`` (a
            :class:`~cbf_marl.policies.nominal.PathNominal`; ``make_nominal`` passes it).

    Raises:
        FileNotFoundError: no such model. ImportError: the rl extra is not installed.
    """

    def __init__(
        self, path: str | os.PathLike[str], params: ArenaParams | None = None, base: Any = None
    ) -> None:
        self.path = resolve_model_path(path)
        self.params = params or ArenaParams()
        self.spec = read_spec(self.path)
        self.goals: FloatArray | None = None
        self._policy: Any = None
        #: the static map (``set_obstacles``; observed with ``spec.k_obstacles``)
        self.obstacles: FloatArray = np.zeros((0, 3))
        #: the residual's base when it is the path nominal (``spec.residual_base``)
        self.base: Any = base
        if (self.spec.residual_base == "path") != (base is not None):
            raise ValueError(
                f"{self.path}: residual_base {self.spec.residual_base!r} needs base= the path "
                "nominal (make_nominal passes PathNominal(params)), and only then"
            )
        try:  # the optional rl extra: fail now, not in the first trial step, when it is missing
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

    def set_obstacles(self, obstacles: FloatArray) -> None:
        """The trial's static obstacles (M, 3), before ``reset`` (``reset_nominal``)."""
        self.obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        if self.base is not None:
            self.base.set_obstacles(self.obstacles)

    def reset(self, goals: FloatArray) -> None:
        self.goals = np.array(goals, dtype=float)
        if self.base is not None:
            self.base.reset(self.goals)

    def __call__(
        self, p: FloatArray, v: FloatArray, a_prev: FloatArray | None = None
    ) -> FloatArray:
        if self.goals is None:
            raise RuntimeError("RLNominal.reset(goals) must be called before use")
        if self._policy is None:
            self._policy, _ = load_policy(self.path)
        if a_prev is None:
            a_prev = np.zeros_like(p)
        obs = rl_features(p, v, self.goals, a_prev, self.params, self.spec, self.obstacles)
        actions = predict_deterministic(self._policy, obs)
        u_base = None if self.base is None else self.base(p, v, a_prev)
        # residual: + the LQR's (or the path nominal's) u_0
        return nominal_accel(actions, p, v, self.goals, self.spec, self.params, u_base)


def predict_deterministic(policy: Any, obs: NDArray[np.float32]) -> NDArray[np.float32]:
    """The policy's deterministic actions for a batch of observations (B, D) -> (B, 2)."""
    import torch  # the optional rl extra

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
    from stable_baselines3.common.distributions import DiagGaussianDistribution  # the rl extra
    from stable_baselines3.common.policies import ActorCriticPolicy  # the rl extra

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
