"""Flat, numeric per-agent infos of the arena and the shield (documented in docs/env.md).

Every value is a Python ``float``, ``int`` or ``bool`` or a float64 array of shape (2,): no nested
dicts and no strings, so that TorchRL, RLlib, Tianshou and SB3 can batch them. The same keys are
present at ``reset`` and at every ``step``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from cbf_marl.policies.base import BRAKE, LEAST_INFEASIBLE, NOMINAL, QP, FilterResult

#: the arena's keys (:class:`cbf_marl.envs.arena.ArenaEnv`), in order
ARENA_INFO_KEYS = (
    "h",
    "h_min",
    "min_distance",
    "collided",
    "converged",
    "accel_clipped",
    "n_contacts",
    "outside",
    "cost",
    "cost_depth",
    "episode_cost",
    "n_obstacle_contacts",
)

#: ``filter_status`` before the shield's first step (reset)
STATUS_RESET = -1
#: the numeric status codes of ``filter_status`` (cbf_marl.policies.base)
STATUS_CODES = {
    "reset": STATUS_RESET,
    "nominal": NOMINAL,
    "qp": QP,
    "least_infeasible": LEAST_INFEASIBLE,
    "brake": BRAKE,
}

#: the shield's keys (:class:`cbf_marl.shield.SafetyShield`), added to the arena's
SHIELD_INFO_KEYS = (
    "filter_status",
    "filter_infeasible",
    "filter_violation",
    "filter_wall_slack",
    "filter_u_nominal",
    "filter_u_safe",
    "filter_n_infeasible",
)

#: the keys ``arena_rl_v0`` (:class:`cbf_marl.rl.env.SharedPolicyEnv`) adds to the shield's:
#: ``action_clipped``, the cumulative number of normalized action components outside [-1, 1]
#: this episode (clipped before scaling; the arena's ``accel_clipped`` counts its own box)
RL_INFO_KEYS = ("action_clipped",)


def arena_infos(env: Any) -> dict[str, dict[str, Any]]:
    """The flat infos of every agent of an :class:`ArenaEnv` at its current state."""
    cols = (
        env.h_agents.tolist(),
        env.h_min_agents.tolist(),
        env.min_distance.tolist(),
        env.collided.tolist(),
        env.converged.tolist(),
        env.accel_clipped.tolist(),
        env.violations.n_contacts.tolist(),
        env.violations.outside.tolist(),
        env.violations.cost.tolist(),
        env.violations.depth.tolist(),
        env.episode_cost.tolist(),
        env.violations.n_obstacle_contacts.tolist(),
    )
    return {
        name: dict(zip(ARENA_INFO_KEYS, row, strict=True))
        for name, row in zip(env.possible_agents, zip(*cols, strict=True), strict=True)
    }


def shield_infos(
    infos: dict[str, dict[str, Any]],
    res: FilterResult | None,
    u_nom: NDArray[np.float64] | None,
    n_infeasible: NDArray[np.int_],
) -> dict[str, dict[str, Any]]:
    """Add the shield's diagnostics (``filter_*`` keys) to ``infos`` in place; returns it.

    ``res`` and ``u_nom`` are None at reset (status :data:`STATUS_RESET`, zeros elsewhere).
    """
    for i, info in enumerate(infos.values()):
        if res is None or u_nom is None:
            info.update(
                filter_status=STATUS_RESET,
                filter_infeasible=False,
                filter_violation=0.0,
                filter_wall_slack=0.0,
                filter_u_nominal=np.zeros(2),
                filter_u_safe=np.zeros(2),
                filter_n_infeasible=0,
            )
        else:
            info.update(
                filter_status=int(res.status[i]),
                filter_infeasible=bool(res.infeasible[i]),
                filter_violation=float(res.violation[i]),
                filter_wall_slack=float(res.wall_slack[i]),
                filter_u_nominal=u_nom[i].copy(),
                filter_u_safe=res.u[i].copy(),
                filter_n_infeasible=int(n_infeasible[i]),
            )
    return infos
