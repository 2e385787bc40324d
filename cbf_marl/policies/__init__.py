"""CBF safety filters of the paper (Sec. IV) and the policy registry.

``POLICIES`` (:mod:`cbf_marl.policies.registry`) maps each registry key to its filter class;
the CLI's choices, the tests' parametrisation and the tables' rows all iterate over it. Adding a
policy is one module and one line in the registry.
"""

from __future__ import annotations

from typing import Any

from cbf_marl.params import ArenaParams
from cbf_marl.policies.base import (
    DecentralizedFilter,
    FilterResult,
    LocalObservation,
    PublicState,
    SafetyFilter,
    Sensing,
)
from cbf_marl.policies.bottleneck import make_deadlock_resolution
from cbf_marl.policies.mixed import Mixed
from cbf_marl.policies.passthrough import Passthrough
from cbf_marl.policies.registry import (
    EXTRA_FILTERS,
    POLICIES,
    display_name,
    get_policy_class,
    instantiate,
)
from cbf_marl.policies.spec import SENSING_OPTIONS, is_mix


def make_policy(policy: str, params: ArenaParams | None = None, **options: Any) -> SafetyFilter:
    """Instantiate a registered filter: ``make_policy("pcca_lpf", params, lowpass_tau=0.1)``.

    A spec with counts (``"pcca:4,none:1"``) makes a :class:`~cbf_marl.policies.mixed.Mixed`
    population: agent i runs the i-th listed policy. ``pos_noise``, ``vel_noise`` and
    ``noise_seed`` give a decentralized policy's agents noisy views of the others
    (:class:`~cbf_marl.policies.base.Sensing`). ``deadlock_resolution=True`` turns on turn
    taking at the map's bottlenecks with the right-hand rule elsewhere for every agent with a
    filter (:mod:`cbf_marl.policies.bottleneck`), ``"right_hand"`` (or a dict of options) the
    right-hand rule alone (:mod:`cbf_marl.policies.deadlock`); default off, the paper's.
    """
    noise = {k: options.pop(k) for k in SENSING_OPTIONS if k in options}
    deadlock = options.pop("deadlock_resolution", None)
    filt: SafetyFilter
    if is_mix(policy):  # a mixed population, e.g. "pcca:4,none:1"
        filt = Mixed(params, assignment=policy, **options)
    else:
        filt = instantiate(policy, params, **options)
    resolver = make_deadlock_resolution(deadlock, filt.params.dt, filt.params)
    if resolver is not None:
        if isinstance(filt, Passthrough):
            raise ValueError("deadlock_resolution needs a safety filter; policy 'none' has none")
        filt.deadlock = resolver
    if noise:
        if not isinstance(filt, DecentralizedFilter):
            raise ValueError(
                f"pos_noise/vel_noise apply to decentralized policies; {policy!r} is not"
            )
        filt.sensing = Sensing(
            noise.get("pos_noise", 0.0), noise.get("vel_noise", 0.0), noise.get("noise_seed", 0)
        )
    return filt


__all__ = [
    "EXTRA_FILTERS",
    "POLICIES",
    "Mixed",
    "Passthrough",
    "DecentralizedFilter",
    "FilterResult",
    "LocalObservation",
    "PublicState",
    "SafetyFilter",
    "display_name",
    "get_policy_class",
    "make_policy",
]
