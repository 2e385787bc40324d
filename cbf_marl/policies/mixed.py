"""Mixed populations: every agent runs its own decentralized policy (paper Sec. I motivation).

``Mixed(params, assignment=["pcca", "pcca", "pcca", "pcca", "none"])`` gives agent i the
on-board controller of ``assignment[i]``; ``"none"`` follows its nominal and ignores everyone
(a non-cooperating agent). A spec string ``"pcca:4,none:1"`` means the first four agents run
PCCA and the last one none (see :func:`parse_mix`). The Centralized policy needs every agent's
nominal control (communication), so it cannot be one agent's policy.
"""

from __future__ import annotations

from typing import Any

from cbf_marl.params import ArenaParams
from cbf_marl.policies.base import DecentralizedFilter, LocalAgent, SafetyFilter
from cbf_marl.policies.registry import POLICIES, get_policy_class, instantiate
from cbf_marl.policies.spec import accepted_options, parse_mix


class Mixed(DecentralizedFilter):
    """Per-agent decentralized policies. ``assignment[i]`` is agent i's registry key."""

    name = "mixed"
    display_name = "Mixed"
    equation = ""

    def __init__(
        self,
        params: ArenaParams | None = None,
        solver: str = "daqp",
        assignment: list[str] | str = "",
        **policy_options: Any,
    ) -> None:
        super().__init__(params, solver)
        if isinstance(assignment, str):
            names = parse_mix(assignment) if assignment else []
        else:
            names = list(assignment)
        if not names:
            raise ValueError("assignment must name one policy per agent, e.g. 'pcca:4,none:1'")
        for nm in names:
            cls = get_policy_class(nm)  # unknown names: ValueError listing the known ones
            if not issubclass(cls, DecentralizedFilter):
                raise ValueError(
                    f"policy {nm!r} cannot run on one agent of a mixed population: it is "
                    "centralized (it needs every agent's nominal control); use a decentralized "
                    f"policy ({', '.join(_decentralized_names())}) or none"
                )
        self.assignment = names
        self.policy_options = policy_options
        self.spec = ",".join(names)

    def reset(self, n_agents: int) -> None:
        if n_agents != len(self.assignment):
            raise ValueError(
                f"the mix assigns {len(self.assignment)} agents ({self.spec}) but the trial has "
                f"{n_agents}"
            )
        SafetyFilter.reset(self, n_agents)
        if self.deadlock is not None:  # non-cooperating agents have no filter to resolve with
            self.deadlock.reset(n_agents, enabled=[nm != "none" for nm in self.assignment])
        subs: dict[str, DecentralizedFilter] = {}
        for nm in dict.fromkeys(self.assignment):
            sub = instantiate(nm, self.params, solver=self.solver, **self._options_for(nm))
            sub.reset(n_agents)
            subs[nm] = sub  # type: ignore[assignment]
        self.agents: list[LocalAgent] = [subs[nm].agents[i] for i, nm in enumerate(self.assignment)]

    def _options_for(self, name: str) -> dict[str, Any]:
        accepted = accepted_options(name)
        return {k: v for k, v in self.policy_options.items() if k in accepted}

    def make_agent(self, i: int, n_agents: int) -> LocalAgent:  # pragma: no cover - see reset
        raise NotImplementedError


def _decentralized_names() -> list[str]:
    """Registry keys of the policies one agent of a mix can run."""
    return [k for k, cls in POLICIES.items() if issubclass(cls, DecentralizedFilter)]
