"""The policy registry: registry key -> filter class.

``POLICIES`` holds the paper's policies (the tables' default rows, the CLI's choices, the tests'
parametrisation all iterate over it); ``EXTRA_FILTERS`` the filters accepted wherever a policy
name is but that are not rows of the paper. Adding a policy is one module and one line here:
the class takes its key (``name``) from the registry, and an entry in :mod:`cbf_marl.paper` is
optional (only the paper's own policies have one).
"""

from __future__ import annotations

from typing import Any

from cbf_marl.params import ArenaParams
from cbf_marl.policies.base import SafetyFilter
from cbf_marl.policies.ccs2 import CCS2
from cbf_marl.policies.centralized import Centralized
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

# every filter class takes its key (``name``: results, cache directories, errors) from here
for _key, _cls in (*POLICIES.items(), *EXTRA_FILTERS.items()):
    if "name" in vars(_cls) and vars(_cls)["name"] != _key:
        raise RuntimeError(f"{_cls.__name__} is registered as {_key!r} but names itself")
    _cls.name = _key


def get_policy_class(policy: str) -> type[SafetyFilter]:
    """The filter class of a registry key (ValueError listing the known keys)."""
    cls = POLICIES.get(policy) or EXTRA_FILTERS.get(policy)
    if cls is None:
        known = ", ".join([*POLICIES, *EXTRA_FILTERS])
        raise ValueError(f"unknown policy {policy!r}; known policies: {known}")
    return cls


def display_name(policy: str) -> str:
    """Table label of a registry key (``"pcca_lpf"`` -> ``"PCCA_0.2"``)."""
    return get_policy_class(policy).display_name


def instantiate(policy: str, params: ArenaParams | None = None, **options: Any) -> SafetyFilter:
    """The filter of one registry key (no mixes, no sensing noise: see ``make_policy``)."""
    cls = get_policy_class(policy)
    try:
        return cls(params, **options)
    except TypeError as exc:
        raise ValueError(f"bad option for policy {policy!r}: {exc}") from None
