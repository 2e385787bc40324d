"""solve_stack's DAQP loop through DAQP's C entry (cbf_marl.qp._daqp_c_stack): the very exit
flags and bits of daqp.solve one problem at a time, and the fallback to daqp.solve."""

from __future__ import annotations

import daqp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbf_marl import qp


def daqp_one_by_one(H, f, A, lb):  # noqa: ANN001, ANN201
    """What solve_stack did before the C loop: daqp.solve per problem."""
    K, n = f.shape
    ub = np.full(lb.shape[1], 1e30)
    found, X = np.zeros(K, dtype=bool), np.zeros((K, n))
    for k in range(K):
        x, _fval, exitflag, _info = daqp.solve(H, f[k], A[k], ub, lb[k])
        if exitflag == 1:
            X[k], found[k] = x, True
    return found, X


def qps(seed: int, K: int, m: int, n: int):  # noqa: ANN201
    rng = np.random.default_rng(seed)
    H = np.diag(rng.uniform(0.1, 1000.0, n))
    f = rng.normal(scale=3.0, size=(K, n))
    A = rng.normal(size=(K, m, n))
    lb = rng.normal(scale=2.0, size=(K, m))
    bad = rng.random(K) < 0.2  # infeasible: a'z >= 1 and -a'z >= 1
    if m >= 2:
        A[bad, 1] = -A[bad, 0]
        lb[bad, :2] = 1.0
    return H, f, A, lb


def need_c_entry() -> None:
    if qp._daqp_c() is None:
        pytest.skip("DAQP's C entry is not used with this daqp version")


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10**6),
    K=st.integers(1, 40),
    m=st.integers(1, 16),
    n=st.integers(1, 16),
)
def test_c_loop_is_daqp_solve_bit_for_bit(seed, K, m, n):  # noqa: ANN001
    need_c_entry()
    H, f, A, lb = qps(seed, K, m, n)
    found, X = qp.solve_stack(H, f, A, lb)
    ref_found, ref_X = daqp_one_by_one(H, f, A, lb)
    assert np.array_equal(found, ref_found)
    assert X.tobytes() == ref_X.tobytes()  # every bit, zeros where not found


def test_c_loop_is_used_and_inputs_untouched(monkeypatch):  # noqa: ANN001
    need_c_entry()
    H, f, A, lb = qps(1, 50, 15, 15)
    copies = [a.copy() for a in (H, f, A, lb)]

    def forbidden(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise AssertionError("daqp.solve called")

    monkeypatch.setattr(qp.daqp, "solve", forbidden)
    found, _ = qp.solve_stack(H, f, A, lb)
    assert found.any() and not found.all()
    for a, b in zip((H, f, A, lb), copies, strict=True):
        assert a.tobytes() == b.tobytes()


def test_fallback_without_the_c_entry(monkeypatch):  # noqa: ANN001
    """Another daqp version (or CBF_MARL_DAQP_C=0) or inputs that are not C-contiguous float64
    take daqp.solve, with the same answers."""
    H, f, A, lb = qps(2, 30, 6, 5)
    ref = daqp_one_by_one(H, f, A, lb)
    monkeypatch.setattr(qp, "_DAQP_C", [None, False])
    monkeypatch.setattr(qp, "_DAQP_C_VERSIONS", ())
    assert qp._daqp_c() is None
    got = qp.solve_stack(H, f, A, lb)
    assert np.array_equal(got[0], ref[0]) and got[1].tobytes() == ref[1].tobytes()
    monkeypatch.setattr(qp, "_DAQP_C", [None, False])
    monkeypatch.setattr(qp, "_DAQP_C_VERSIONS", (qp.importlib.metadata.version("daqp"),))
    monkeypatch.setenv("CBF_MARL_DAQP_C", "0")
    assert qp._daqp_c() is None
    monkeypatch.setattr(qp, "_DAQP_C", [None, False])
    monkeypatch.delenv("CBF_MARL_DAQP_C")
    Af = np.asfortranarray(A)  # not C-contiguous: daqp.solve (which copies it per problem)
    got = qp.solve_stack(H, f, Af, lb)
    assert np.array_equal(got[0], ref[0]) and got[1].tobytes() == ref[1].tobytes()
