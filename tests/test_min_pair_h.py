"""The running h_min of a trial from a k-d tree (neighbors.min_pair_h_below) is exact."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import cbf_marl.neighbors as neighbors
from cbf_marl.barriers import pair_h
from cbf_marl.montecarlo.trial import result_dict, run_trial
from cbf_marl.neighbors import min_pair_h_below
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.scenarios import sample_trials

R_SQ = 16.0


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(neighbors.MIN_TREE_AGENTS, 400),
    side=st.floats(5.0, 300.0),
    seed=st.integers(0, 2**31 - 1),
    where=st.sampled_from(["below", "at", "above", "quantile", "tiny", "neg"]),
)
def test_min_pair_h_below_is_the_all_pairs_minimum(n: int, side: float, seed: int, where: str):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-side, side, (n, 2))
    if seed % 3 == 0:  # a tight crowd, overlaps included
        p[: n // 4] = rng.normal(0.0, 2.0, (n // 4, 2))
    h = pair_h(p, R_SQ)
    full = float(h.min())
    bound = {
        "below": full - 1e-3,
        "at": full,
        "above": np.nextafter(full, math.inf),
        "quantile": float(np.quantile(h, 0.01)),
        "tiny": full + 1e-12 * (1.0 + abs(full)),
        "neg": -R_SQ - 1.0,
    }[where]
    got = min_pair_h_below(p, R_SQ, bound)
    if full < bound:
        assert got == full  # the same float, not merely close
    else:
        assert got >= bound


def test_min_pair_h_below_without_a_bound_or_with_few_agents():
    p = np.random.default_rng(1).uniform(-30, 30, (neighbors.MIN_TREE_AGENTS + 5, 2))
    assert min_pair_h_below(p, R_SQ, math.inf) == float(pair_h(p, R_SQ).min())
    q = p[:10]
    assert min_pair_h_below(q, R_SQ, -1e9) == float(pair_h(q, R_SQ).min())
    assert min_pair_h_below(p[:1], R_SQ, 0.0) == math.inf
    far = np.array([[0.0, 0.0], [1e3, 0.0]] * 100) + np.arange(200)[:, None] * 50.0
    assert min_pair_h_below(far, R_SQ, 0.0) == math.inf


def test_trial_results_unchanged_by_the_tree(monkeypatch):
    """A 140-agent DF trial (it collides: negative running minima) gives the same result
    dict with the tree and with every pair computed at every sample."""
    params = scaled_params(140, replace(ArenaParams(), lqr_max_speed=6.0))
    (sc,) = sample_trials(1, seed=3, params=params, n_agents=140)

    def run() -> dict:
        res = run_trial("df", sc, params, max_steps=80, sensing_radius=10.0)
        return result_dict(res)

    tree = run()
    monkeypatch.setattr(neighbors, "MIN_TREE_AGENTS", 10**9)
    plain = run()
    assert tree == plain
    assert tree["h_min_after_start"] < 0.0  # the negative bounds were exercised
