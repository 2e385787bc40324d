"""The per-pair minimum of a trajectory is computed in chunks of samples (memory at N = 1000)."""

import numpy as np

from cbf_marl.barriers import pair_index
from cbf_marl.montecarlo import outcomes


def test_pair_h_min_in_chunks_equals_the_whole_array(monkeypatch):
    rng = np.random.default_rng(3)
    p = rng.normal(scale=5.0, size=(37, 9, 2))
    v = rng.normal(size=(37, 9, 2))
    goals = rng.normal(size=(9, 2))
    iu, ju = pair_index(9)
    xi = p[:, iu] - p[:, ju]
    expected = (np.einsum("tpk,tpk->tp", xi, xi) - 16.0).min(axis=0)
    whole = outcomes.trajectory_extras(p, v, goals, 16.0)
    monkeypatch.setattr(outcomes, "_CHUNK_ELEMENTS", 50)  # 1 sample per chunk (36 pairs)
    chunked = outcomes.trajectory_extras(p, v, goals, 16.0)
    monkeypatch.setattr(outcomes, "_CHUNK_ELEMENTS", 200)  # 5 samples per chunk, last one short
    chunked5 = outcomes.trajectory_extras(p, v, goals, 16.0)
    assert whole["pair_h_min"] == list(expected)
    assert chunked["pair_h_min"] == list(expected)
    assert chunked5["pair_h_min"] == list(expected)


def test_pair_h_min_by_slices_equals_the_gathered_pairs(monkeypatch):
    """Agent i's pairs are computed as one broadcast of slices: the same floats as gathering
    every pair by pair_index, for crowded and spread-out agents and every chunking."""
    rng = np.random.default_rng(7)
    for n, T in ((2, 5), (13, 40), (60, 31)):
        p = rng.uniform(-30.0, 30.0, size=(T, n, 2))
        p[:, : n // 2] = rng.normal(scale=2.0, size=(T, n // 2, 2))  # overlaps
        iu, ju = pair_index(n)
        xi = p[:, iu] - p[:, ju]
        expected = list((np.einsum("tpk,tpk->tp", xi, xi) - 16.0).min(axis=0))
        for elements in (1, 7, 100, 2_000_000):
            monkeypatch.setattr(outcomes, "_CHUNK_ELEMENTS", elements)
            got = outcomes.trajectory_extras(p, p, p[0], 16.0)["pair_h_min"]
            assert got == expected, (n, T, elements)
