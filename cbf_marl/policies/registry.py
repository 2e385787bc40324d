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


def register(key: str, cls: type[SafetyFilter], paper: bool = True) -> type[SafetyFilter]:
    """Add a filter under ``key`` (``paper=False``: to ``EXTRA_FILTERS``, not a default table
    row); the class takes its ``name`` from the key. Returns the class."""
    if not key.isidentifier():
        raise ValueError(f"a policy key must be an identifier (no ':' or ','), got {key!r}")
    if "name" in vars(cls) and vars(cls)["name"] not in ("", key):
        raise ValueError(f"{cls.__name__} names itself {vars(cls)['name']!r}, not {key!r}")
    cls.name = key
    (POLICIES if paper else EXTRA_FILTERS)[key] = cls
    return cls


# every filter class takes its key (``name``: results, cache directories, errors) from here
for _key, _cls in list(POLICIES.items()):
    register(_key, _cls)
for _key, _cls in list(EXTRA_FILTERS.items()):
    register(_key, _cls, paper=False)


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
