"""The safety shield: any nominal controller -> a CBF filter -> the arena.

:class:`SafetyShield` is a PettingZoo ParallelEnv wrapper. The caller (an RL policy, the LQR, a
person) gives every agent's *nominal* acceleration; the shield applies the chosen filter of
:mod:`cbf_marl.policies` and steps the wrapped arena with the safe accelerations. Every
``infos[agent]`` then also carries the filter's diagnostics for that agent, as flat numeric keys
(:data:`cbf_marl.envs.infos.SHIELD_INFO_KEYS`; present at reset too, with status -1):

| key                 | meaning                                                          |
|---------------------|------------------------------------------------------------------|
| filter_status       | int: -1 reset, 0 nominal (no QP needed), 1 qp, 2 least_infeasible, 3 brake |
| filter_infeasible   | bool: the agent's QP was infeasible at this step                 |
| filter_violation    | largest constraint violation of the applied least-infeasible point |
| filter_wall_slack   | the agent's arena-wall slack s_i                                 |
| filter_u_nominal    | float64 (2,): the nominal acceleration it was given              |
| filter_u_safe       | float64 (2,): the filter's choice (before the env's ±max_accel clip) |
| filter_n_infeasible | int: samples so far this episode at which its QP was infeasible  |

The safety cost (``cost``, ``episode_cost``) is the arena's: the shield changes the actions, not
how violations are counted.

Example::

    from cbf_marl.shield import shielded_env
    env = shielded_env("pcca", n_agents=5)
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: my_policy(obs[a]) for a in env.agents}
        obs, rew, term, trunc, infos = env.step(actions)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from cbf_marl.envs.arena import ArenaEnv
from cbf_marl.envs.arena import parallel_env as arena_parallel_env
from cbf_marl.envs.infos import shield_infos
from cbf_marl.envs.setup import MAX_NOMINAL
from cbf_marl.policies import PublicState, SafetyFilter, make_policy
from cbf_marl.policies.base import FilterResult


def check_nominal(u_nom: np.ndarray, names: list[str]) -> None:
    """ValueError naming the agents whose nominal (N, 2) is not finite or beyond MAX_NOMINAL."""
    bad = ~np.isfinite(u_nom).all(axis=-1)
    if bad.any():
        agents = [names[i] for i in np.flatnonzero(bad)]
        raise ValueError(f"nominal actions of {agents} are not finite (NaN or inf)")
    big = (np.abs(u_nom) > MAX_NOMINAL).any(axis=-1)
    if big.any():
        agents = [names[i] for i in np.flatnonzero(big)]
        raise ValueError(
            f"nominal actions of {agents} exceed {MAX_NOMINAL:g} m/s^2 in a component (the CBF "
            "QP is meaningless at that scale); give nominals within the action box"
        )


class SafetyShield(BaseParallelWrapper):
    """Wraps an :class:`ArenaEnv` so that every step goes through a CBF safety filter.

    Args:
        env: the arena (``cbf_marl.arena_v0.parallel_env(...)``), possibly wrapped.
        policy: a policy registry key (``"centralized"``, ``"pcca"``, ...) or a SafetyFilter;
            ``"none"`` passes the nominal through (diagnostics still reported).
        **policy_options: passed to the policy (e.g. ``lowpass_tau=0.1``).
    """

    def __init__(self, env: Any, policy: str | SafetyFilter = "centralized", **policy_options: Any):
        base = getattr(env, "unwrapped", env)
        if not isinstance(base, ArenaEnv):
            raise ValueError(f"env must be a cbf_marl arena env, got {type(base).__name__}")
        super().__init__(env)
        self.arena: ArenaEnv = base
        if isinstance(policy, SafetyFilter):
            if policy_options:
                raise ValueError("policy_options are only accepted with a policy name")
            self.filter = policy
        else:
            if math.isfinite(base.sensing_radius):  # the env's sensing radius, unless given
                policy_options.setdefault("sensing_radius", base.sensing_radius)
            self.filter = make_policy(policy, base.params, **policy_options)
        self.last_result: FilterResult | None = None
        self._n_inf = np.zeros(base.n, dtype=int)
        base.render_label = self.filter.display_name or self.filter.name  # render() titles

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[override]
        obs, infos = self.env.reset(seed=seed, options=options)
        self.filter.reset(self.arena.n)
        self._n_inf = np.zeros(self.arena.n, dtype=int)
        self.last_result = None
        return obs, shield_infos(infos, None, None, self._n_inf)

    def filter_actions(self, u_nom: np.ndarray) -> FilterResult:
        """The filter's answer for nominal accelerations ``u_nom`` (N, 2) at the current state."""
        a = self.arena
        state = PublicState(a.p, a.v, a.a_prev, a.num_steps, a.scenario.obstacles)
        return self.filter(state, u_nom)

    def step(self, actions: dict[str, Any]):  # type: ignore[override]
        a = self.arena
        if not a.agents:
            raise RuntimeError("the episode is over (all agents are done); call reset()")
        u_nom = a.actions_to_array(actions)
        check_nominal(u_nom, a.possible_agents)
        res = self.filter_actions(u_nom)
        self.last_result = res
        self._n_inf += res.infeasible
        names = a.possible_agents
        obs, rew, term, trunc, infos = self.env.step(dict(zip(names, res.u, strict=True)))
        return obs, rew, term, trunc, shield_infos(infos, res, u_nom, self._n_inf)


def shielded_env(
    policy: str | SafetyFilter = "centralized",
    *,
    policy_options: dict[str, Any] | None = None,
    **env_kwargs: Any,
) -> SafetyShield:
    """``SafetyShield(arena_v0.parallel_env(**env_kwargs), policy, **policy_options)``."""
    return SafetyShield(arena_parallel_env(**env_kwargs), policy, **(policy_options or {}))
