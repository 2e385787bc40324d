"""CBF safety filters of the paper (Sec. IV) and the policy registry.

``POLICIES`` maps each registry key to its filter class; the CLI's choices, the tests'
parametrisation and the tables' rows all iterate over it. Adding a policy is one module and one
line here.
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
from cbf_marl.policies.ccs2 import CCS2
from cbf_marl.policies.centralized import Centralized
from cbf_marl.policies.deadlock import make_deadlock_resolution
from cbf_marl.policies.decentralized import DecentralizedFollower, DecentralizedReciprocal
from cbf_marl.policies.passthrough import Passthrough
from cbf_marl.policies.pcca import PCCA, PCCALowPass

POLICIES: dict[str, type[SafetyFilter]] = {
    "centralized": Centralized,  # eq. rQPc
    "df": DecentralizedFollower,  # eq. rQPd
    "dr": DecentralizedReciprocal,  # eq. rQPr
    "ccs2": CCS2,  # eq. rQPccs
    "pcca": PCCA,  # eq. rQPp, one-sample delay
    "pcca_lpf": PCCALowPass,  # eq. rQPp, 0.2 s low-pass filter
}


#: filters that are not policies of the paper but are accepted wherever a policy name is
EXTRA_FILTERS: dict[str, type[SafetyFilter]] = {"none": Passthrough}


def display_name(policy: str) -> str:
    """Table label of a registry key (``"pcca_lpf"`` -> ``"PCCA_0.2"``)."""
    return get_policy_class(policy).display_name


def get_policy_class(policy: str) -> type[SafetyFilter]:
    cls = POLICIES.get(policy) or EXTRA_FILTERS.get(policy)
    if cls is None:
        known = ", ".join([*POLICIES, *EXTRA_FILTERS])
        raise ValueError(f"unknown policy {policy!r}; known policies: {known}")
    return cls


def make_policy(policy: str, params: ArenaParams | None = None, **options: Any) -> SafetyFilter:
    """Instantiate a registered filter: ``make_policy("pcca_lpf", params, lowpass_tau=0.1)``.

    A spec with counts (``"pcca:4,none:1"``) makes a :class:`~cbf_marl.policies.mixed.Mixed`
    population: agent i runs the i-th listed policy. ``pos_noise``, ``vel_noise`` and
    ``noise_seed`` give a decentralized policy's agents noisy views of the others
    (:class:`~cbf_marl.policies.base.Sensing`). ``deadlock_resolution=True`` (or a dict of
    options) turns on the right-hand-rule deadlock resolution of every agent with a filter
    (:mod:`cbf_marl.policies.deadlock`; default off, the paper's).
    """
    noise = {k: options.pop(k) for k in ("pos_noise", "vel_noise", "noise_seed") if k in options}
    deadlock = options.pop("deadlock_resolution", None)
    if ":" in policy or "," in policy:  # a mixed population, e.g. "pcca:4,none:1"
        from cbf_marl.policies.mixed import Mixed

        filt: SafetyFilter = Mixed(params, assignment=policy, **options)
    else:
        cls = get_policy_class(policy)
        try:
            filt = cls(params, **options)
        except TypeError as exc:
            raise ValueError(f"bad option for policy {policy!r}: {exc}") from None
    resolver = make_deadlock_resolution(deadlock, filt.params.dt)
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
