"""The RL-ready arena as a BenchMARL task (with or without a CBF shield).

``ArenaTask.ARENA_RL`` (no shield) and ``ArenaTask.ARENA_RL_PCCA`` (behind the PCCA shield)
build :class:`~cbf_marl.integrations.torchrl_env.ArenaTorchRLEnv`, BenchMARL's vectorised
path (no ``SerialEnv``): ``experiment.on_policy_n_envs_per_worker`` arenas per batch.
Their configuration is :class:`ArenaTaskConfig` (``get_task()`` without arguments uses its
defaults, ``get_task({...})`` overrides them; BenchMARL's yaml folder is not needed)::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig
    task = ArenaTask.ARENA_RL_PCCA.get_task()
    Experiment(task, MappoConfig.get_from_yaml(), MlpConfig.get_from_yaml(),
               MlpConfig.get_from_yaml(), seed=0, config=ExperimentConfig.get_from_yaml()).run()

``log_info`` adds the arena's safety and success numbers to BenchMARL's collection logs
(:func:`~cbf_marl.integrations.torchrl_env.episode_metrics`: ``arena/success``, ``arena/cost``,
``arena/h_min`` over the episodes that ended in the batch).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase

from cbf_marl.integrations.torchrl_env import GROUP, ArenaTorchRLEnv, episode_metrics

__all__ = ["ArenaClass", "ArenaTask", "ArenaTaskConfig"]


@dataclass
class ArenaTaskConfig:
    """The task's settings (BenchMARL's ``TaskConfig``).

    Args:
        max_steps: the episode length (``max_cycles``), also BenchMARL's evaluation horizon.
        n_agents: N, the agents per arena.
        shield: a CBF policy key (``"pcca"``, ``"centralized"``, ...) or None (no filter).
        env_kwargs: further keyword arguments of ``arena_rl_v0.vector_env`` (reward weights,
            ``spec``, ...).
    """

    max_steps: int = 200
    n_agents: int = 5
    shield: str | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)


class ArenaClass(TaskClass):
    """BenchMARL's task class of the arena (continuous actions, one ``"agents"`` group)."""

    def _config(self) -> ArenaTaskConfig:
        fields = {f.name for f in dataclasses.fields(ArenaTaskConfig)}
        unknown = sorted(set(self.config) - fields)
        if unknown:
            raise ValueError(f"unknown arena task config keys {unknown}; allowed: {sorted(fields)}")
        return ArenaTaskConfig(**copy.deepcopy(dict(self.config)))

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
    ) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError("the arena has continuous actions only (continuous_actions=True)")
        cfg = self._config()

        def make() -> EnvBase:
            return ArenaTorchRLEnv(
                num_envs=num_envs,
                shield=cfg.shield,
                device=device,
                seed=seed,
                n_agents=cfg.n_agents,
                max_cycles=cfg.max_steps,
                **cfg.env_kwargs,
            )

        return make

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return self._config().max_steps

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return {GROUP: list(env.group_map[GROUP])} if hasattr(env, "group_map") else {}

    @staticmethod
    def _group_spec(env: EnvBase, drop: str) -> Composite:
        """The env's unbatched observation spec with the group's entries only, less ``drop``."""
        spec = env.full_observation_spec_unbatched.clone()
        for key in [k for k in spec.keys() if k != GROUP]:
            del spec[key]
        del spec[(GROUP, drop)]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._group_spec(env, "info")

    def info_spec(self, env: EnvBase) -> Composite | None:
        return self._group_spec(env, "observation")

    def state_spec(self, env: EnvBase) -> Composite | None:
        spec = env.full_observation_spec_unbatched
        if "state" not in spec.keys():
            return None
        return Composite(state=spec["state"].clone())

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    @staticmethod
    def env_name() -> str:
        return "cbf_marl"

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        metrics = episode_metrics(batch)
        return {f"arena/{k}": v for k, v in metrics.items() if k not in ("episodes", "return")}


class ArenaTask(Task):
    """The arena's BenchMARL tasks: without a shield and behind PCCA (module docstring)."""

    ARENA_RL = None
    ARENA_RL_PCCA = None

    @staticmethod
    def associated_class() -> type[ArenaClass]:
        return ArenaClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        """The task with :class:`ArenaTaskConfig`'s defaults (or a yaml file's values)."""
        if path is not None:
            return super().get_from_yaml(path)
        config = dataclasses.asdict(ArenaTaskConfig(shield=_SHIELDS[self.name]))
        return self.get_task(config=config)


_SHIELDS: dict[str, str | None] = {"ARENA_RL": None, "ARENA_RL_PCCA": "pcca"}
