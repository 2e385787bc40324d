"""The population-spec grammar of table rows, in one place.

A row is a registry key (``"pcca"``) or a mixed population (``"pcca:4,none:1"``: agents 0-3
run PCCA, agent 4 no filter; a count of 1 may be omitted, runs of one name are merged by
:func:`canonical_row`). ``--policies`` takes ``all`` or comma-separated keys
(:func:`parse_policy_list`), ``--mix`` one or more ``;``-separated mixes (:func:`parse_mixes`).
"""

from __future__ import annotations

import inspect
from typing import Any

from cbf_marl.policies.base import DecentralizedFilter
from cbf_marl.policies.registry import POLICIES, display_name, get_policy_class

#: options that make_policy takes for every decentralized filter (measurement noise)
SENSING_OPTIONS: tuple[str, ...] = ("pos_noise", "vel_noise", "noise_seed")


def is_mix(row: str) -> bool:
    """A mixed-population row (``"pcca:4,none:1"``) rather than a registry key."""
    return ":" in row or "," in row


def parse_mix(spec: str) -> list[str]:
    """``"pcca:4,none:1"`` -> ``["pcca"] * 4 + ["none"]`` (a count of 1 may be omitted)."""
    out: list[str] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        name, _, count = part.partition(":")
        try:
            k = int(count) if count else 1
        except ValueError:
            raise ValueError(f"mix: bad count in {part!r} (expected policy:count)") from None
        if k < 1:
            raise ValueError(f"mix: count must be >= 1 in {part!r}")
        out += [name.strip()] * k
    if not out:
        raise ValueError(f"mix: empty spec {spec!r} (expected e.g. 'pcca:4,none:1')")
    return out


def canonical_row(row: str) -> str:
    """A registry key as is; a mix spec with counts, runs merged: ``"pcca,pcca:3,none"`` ->
    ``"pcca:4,none:1"`` (order kept: agent i runs the i-th listed policy)."""
    row = row.strip()
    if not is_mix(row):
        return row
    runs: list[list[Any]] = []
    for name in parse_mix(row):
        if runs and runs[-1][0] == name:
            runs[-1][1] += 1
        else:
            runs.append([name, 1])
    return ",".join(f"{name}:{k}" for name, k in runs)


def assignment_of(row: str, n_agents: int) -> list[str]:
    """Per-agent policy of a table row: a mix spec (``"pcca:4,none:1"``) or one policy for all."""
    return parse_mix(row) if is_mix(row) else [row] * n_agents


def row_label(row: str) -> str:
    """Table label: the registry's display name, or per run of a mix (``"PCCA:4,none:1"``)."""
    if not is_mix(row):
        return display_name(row)
    runs = (r.partition(":") for r in canonical_row(row).split(","))
    return ",".join(f"{display_name(name)}:{k}" for name, _, k in runs)


def accepted_options(policy: str) -> set[str]:
    """Keyword options the constructor of a registry key's filter takes."""
    params = inspect.signature(get_policy_class(policy).__init__).parameters
    return {k for k in params if k not in ("self", "params")}


def option_accepted(row: str, key: str) -> bool:
    """Whether the filter of ``row`` takes option ``key`` (``--policy-option`` goes only there).

    Measurement noise (``pos_noise``, ``vel_noise``, ``noise_seed``) applies to every
    decentralized filter and every mix; ``deadlock_resolution`` to every row with a filter;
    other options to a policy whose constructor has that
    parameter, or to a mix with at least one such policy (the mix passes it to those only).
    """
    names = parse_mix(row) if is_mix(row) else [row]
    classes = [get_policy_class(name) for name in dict.fromkeys(names)]
    if key in SENSING_OPTIONS:
        return is_mix(row) or issubclass(classes[0], DecentralizedFilter)
    if key == "deadlock_resolution":  # every filter (make_policy); "none" has no filter
        return any(name != "none" for name in names)
    return any(key in accepted_options(name) for name in dict.fromkeys(names))


def parse_policy_list(spec: str) -> tuple[str, ...]:
    """``"all"`` or comma-separated keys -> registry keys in registry order (``none`` last)."""
    if spec.strip() == "all":
        return tuple(POLICIES)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    if not names:
        raise ValueError("--policies needs 'all' or at least one policy name")
    for n in names:
        get_policy_class(n)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--policies names {', '.join(dup)} more than once")
    order = {k: i for i, k in enumerate([*POLICIES, "none"])}
    return tuple(sorted(dict.fromkeys(names), key=lambda k: order.get(k, len(order))))


def parse_mixes(values: list[str]) -> tuple[str, ...]:
    """``--mix`` values (each possibly ``;``-separated) -> canonical mix specs, in order."""
    out: list[str] = []
    for value in values:
        for spec in value.split(";"):
            if not spec.strip():
                continue
            if not is_mix(spec):
                raise ValueError(
                    f"--mix {spec!r}: expected policy:count pairs, e.g. pcca:4,none:1"
                )
            row = canonical_row(spec)
            if row in out:
                raise ValueError(f"--mix {spec.strip()!r} is given more than once")
            out.append(row)
    return tuple(out)
