"""``none``: no safety filter, every agent applies its nominal control (unshielded baseline)."""

from __future__ import annotations

from cbf_marl.policies.base import (
    NOMINAL,
    DecentralizedFilter,
    FilterResult,
    FloatArray,
    LocalAgent,
    LocalObservation,
)


class _NominalAgent(LocalAgent):
    def act(self, obs: LocalObservation) -> tuple[FloatArray, int, bool, float, float]:
        return obs.u0_i, NOMINAL, False, 0.0, 0.0


class Passthrough(DecentralizedFilter):
    """Follows the nominal, ignores everyone (a non-cooperating agent in a mixed population)."""

    display_name = "none"
    equation = ""

    def make_agent(self, i: int, n_agents: int) -> LocalAgent:
        return _NominalAgent(i, n_agents, self.params, self.solver)

    def __call__(self, state, u_nom):  # type: ignore[no-untyped-def]
        # same result as the per-agent loop, without its overhead
        u_nom = self._check(state, u_nom)
        res = FilterResult.empty(state.n_agents)
        res.u[:] = u_nom
        return res
