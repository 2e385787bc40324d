"""cbf_marl: safe multi-agent navigation with control barrier functions.

Implements Jankovic & Santillo, "Collision Avoidance and Liveness of Multi-agent Systems with
CBF-based Controllers": a PettingZoo arena (:mod:`cbf_marl.arena_v0`), the paper's six CBF
policies as safety filters (:mod:`cbf_marl.policies`), and Monte Carlo reproduction of its
tables (:mod:`cbf_marl.montecarlo`).
"""

from cbf_marl.params import ArenaParams

__all__ = ["ArenaParams"]
__version__ = "0.1.0"
