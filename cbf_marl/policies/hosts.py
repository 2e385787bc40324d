"""Every CCS2/PCCA host's joint QP at one sample, built and solved together.

Host h of a joint-host policy solves the joint QP of :mod:`cbf_marl.policies.rows` over its
agents (everyone, or its neighbours with a sensing radius); :class:`~cbf_marl.policies.hostrows.
HostRows` holds the rows of all hosts at once, each host's its own slice. :func:`solve_hosts` runs
exactly the algorithm of :func:`cbf_marl.policies.rows.solve_rows` for all hosts in lock-step:

* the "nominal" screen (every row holds at the cost centre: z = zref, no QP) for all hosts in
  one vectorised pass; the row values are computed as ``solve_rows`` does, so the decision is
  the same bit for bit;
* constraint generation in rounds: each host still in play solves the QP of its working rows
  (one DAQP call per host; the dense matrices of all hosts are filled in one vectorised pass
  into one buffer), then all hosts' full row sets are checked at once and the rows an answer
  violates join the working set;
* warm start (the same optimum to solver tolerance: any start set reaches it): a host's
  working set starts from the rows active at its previous answer (rows keyed by host and
  agents), and DAQP starts from the rows active at the host's previous round or sample
  (``sense``, DAQP's own warm start);
* a host whose reduced QP is infeasible or fails, or that needs more than ``MAX_ROUNDS``
  rounds, is handed to :func:`~cbf_marl.policies.rows.solve_rows` on its full problem (its
  least-infeasible fallback), as before.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.policies.base import BRAKE, NOMINAL, QP
from cbf_marl.policies.hostrows import HostRows
from cbf_marl.policies.rows import solve_rows
from cbf_marl.qp import get_backend, solve_daqp_warm

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

_ROW_TOL = 1e-9  # as rows.solve_rows
MAX_ROUNDS = 20
#: flat pair rows above which the filters keep the per-host loop (memory: ~100 B per row)
MAX_FLAT_ROWS = 2_000_000


class HostWarm:
    """The rows active at each host's previous answer, kept between samples: as masks while
    the layout stays the same object (no radius), else as keys (host and agents)."""

    def __init__(self) -> None:
        self.rows: HostRows | None = None
        self.act_p: NDArray[np.bool_] = np.zeros(0, dtype=bool)
        self.act_a: NDArray[np.bool_] = np.zeros(0, dtype=bool)
        self.scratch = [np.zeros(0)]  # solve_hosts' zero buffer of the dense matrices

    def start(self, R: HostRows) -> tuple[NDArray[np.bool_] | None, NDArray[np.bool_] | None]:
        """The rows of ``R`` active at the previous answers (None: none kept)."""
        old = self.rows
        if old is None or not (self.act_p.any() or self.act_a.any()):
            return None, None
        if old.pair_e1 is R.pair_e1 and old.agent_e is R.agent_e:  # the same layout
            return self.act_p.copy(), self.act_a.copy()
        held_p = old.pair_keys()[self.act_p]  # sorted: keys are host-major, then agents
        held_a = np.sort(old.agent_keys()[self.act_a])
        return _member(R.pair_keys(), held_p), _member(R.agent_keys(), held_a)

    def keep(self, R: HostRows, act_p: NDArray[np.bool_], act_a: NDArray[np.bool_]) -> None:
        self.rows, self.act_p, self.act_a = R, act_p, act_a


class HostAnswers(NamedTuple):
    """:func:`solve_hosts`' result: z per entry (E, 2), the largest slack of each entry's soft
    rows (E,), and per host status, infeasible, violation (N,)."""

    z: FloatArray
    slack: FloatArray
    status: NDArray[np.int8]
    infeasible: NDArray[np.bool_]
    violation: FloatArray


def _rank(group: IntArray, n_groups: int) -> tuple[IntArray, IntArray]:
    """For items sorted by ``group``: per-group counts and each item's rank within its group."""
    counts = np.bincount(group, minlength=n_groups)
    start = np.cumsum(counts) - counts
    return counts, np.arange(group.size) - start[group]


def _offsets(size: IntArray) -> IntArray:
    return np.cumsum(size) - size


_EYE: dict[int, FloatArray] = {}


def _eye(k: int) -> FloatArray:
    """The identity H of a k-variable host QP (the slacks are scaled to unit weight)."""
    eye = _EYE.get(k)
    if eye is None:
        eye = _EYE[k] = np.eye(k)
    return eye


def _round(
    R: HostRows,
    hosts: NDArray[np.bool_],
    rp: IntArray,
    ra: IntArray,
    zref: FloatArray,
    lbp: FloatArray,
    lba: FloatArray,
    sense_p: NDArray[np.bool_],
    sense_a: NDArray[np.bool_],
    solver: str,
    scratch: list[FloatArray],
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
    """One round of constraint generation: every host of ``hosts`` solves the QP of its working
    rows rp, ra (host-major). Variables per host: the controls of the entries its rows touch,
    then one slack per soft row. Returns (x (E, 2) = zref where no QP, slack per agent row,
    failed hosts, active pair rows, active agent rows of the answers). ``scratch[0]``: a zero
    buffer for the dense matrices, kept between rounds and samples (fresh pages each round cost
    more than the solves in a crowded sample at N = 1000) and left zero again."""
    n, E = R.n_agents, R.ent_agent.size
    used = np.zeros(E, dtype=bool)
    used[R.pair_e1[rp]] = True
    used[R.pair_e2[rp]] = True
    used[R.agent_e[ra]] = True
    ue = np.flatnonzero(used)
    uh = R.ent_host[ue]
    m, urank = _rank(uh, n)
    col = np.empty(E, dtype=np.intp)
    col[ue] = 2 * urank
    hp, ha = R.pair_host[rp], R.agent_host[ra]
    n_p, prank = _rank(hp, n)
    n_a, arank = _rank(ha, n)
    soft = R.agent_soft[ra]
    rs = ra[soft]
    n_s, srank = _rank(ha[soft], n)
    nz, nr = 2 * m + n_s, n_p + n_a
    oA, oZ, oL = _offsets(nr * nz), _offsets(nz), _offsets(nr)
    size = int((nr * nz).sum())
    if scratch[0].size < size:
        scratch[0] = np.zeros(max(size, 2 * scratch[0].size))
    Abuf = scratch[0]
    bp = R.pair_b[rp]
    base = oA[hp] + prank * nz[hp]
    c1, c2 = base + col[R.pair_e1[rp]], base + col[R.pair_e2[rp]]
    Abuf[c1], Abuf[c1 + 1] = bp[:, 0], bp[:, 1]
    Abuf[c2], Abuf[c2 + 1] = -bp[:, 0], -bp[:, 1]
    ar = n_p[ha] + arank
    base = oA[ha] + ar * nz[ha]
    ca = base + col[R.agent_e[ra]]
    Abuf[ca], Abuf[ca + 1] = R.agent_b[ra, 0], R.agent_b[ra, 1]
    hs = ha[soft]
    # slack variable t = sqrt(rho) s: cost rho s^2 = t^2 (H = I), row coefficient 1 / sqrt(rho)
    inv = 1.0 / np.sqrt(R.rho)
    Abuf[base[soft] + 2 * m[hs] + srank] = inv
    Lbuf = np.empty(int(nr.sum()))
    Lbuf[oL[hp] + prank] = lbp[rp]
    Lbuf[oL[ha] + ar] = lba[ra]
    Sbuf = np.zeros(Lbuf.size, dtype=np.int32)
    Sbuf[oL[hp] + prank] = np.where(sense_p[rp], 3, 0)  # 3: active at the lower bound
    Sbuf[oL[ha] + ar] = np.where(sense_a[ra], 3, 0)
    Fbuf = np.zeros(int(nz.sum()))
    zpos = oZ[uh] + 2 * urank
    Fbuf[zpos], Fbuf[zpos + 1] = -zref[ue, 0], -zref[ue, 1]
    spos = 2 * m[hs] + srank
    Xbuf = np.zeros(Fbuf.size)
    lam = np.zeros(Lbuf.size)
    failed = np.zeros(n, dtype=bool)
    backend = None if solver == "daqp" else get_backend(solver)
    todo = np.flatnonzero(hosts & (nr > 0))
    for h, a0, z0, l0, kz, kr in zip(
        todo.tolist(),
        oA[todo].tolist(),
        oZ[todo].tolist(),
        oL[todo].tolist(),
        nz[todo].tolist(),
        nr[todo].tolist(),
        strict=True,
    ):
        Hh = _eye(kz)
        Ah = Abuf[a0 : a0 + kr * kz].reshape(kr, kz)
        fh, lh = Fbuf[z0 : z0 + kz], Lbuf[l0 : l0 + kr]
        lm: FloatArray | None
        if backend is None:
            x, lm = solve_daqp_warm(Hh, fh, Ah, lh, Sbuf[l0 : l0 + kr])
        else:
            x, lm = backend(Hh, fh, Ah, lh).solution, None
            if x is not None:  # the rows that hold with equality (to 1e-6) at the answer
                lm = ((Ah @ x - lh) <= 1e-6 * (1.0 + np.abs(lh))).astype(float)
        if x is None:
            failed[h] = True
            continue
        Xbuf[z0 : z0 + kz] = x
        lam[l0 : l0 + kr] = lm
    Abuf[c1], Abuf[c1 + 1], Abuf[c2], Abuf[c2 + 1], Abuf[ca], Abuf[ca + 1] = 0.0, 0, 0, 0, 0, 0
    Abuf[base[soft] + 2 * m[hs] + srank] = 0.0
    x = zref.copy()
    ok = ~failed[uh]
    x[ue[ok], 0], x[ue[ok], 1] = Xbuf[zpos[ok]], Xbuf[zpos[ok] + 1]
    slack = np.zeros(R.agent_e.size)
    slack[rs] = Xbuf[oZ[hs] + spos] * inv
    act_p = np.zeros(R.pair_e1.size, dtype=bool)
    act_p[rp] = lam[oL[hp] + prank] != 0.0
    act_a = np.zeros(R.agent_e.size, dtype=bool)
    act_a[ra] = lam[oL[ha] + ar] != 0.0
    return x, slack, failed, act_p, act_a


def _member(keys: NDArray[np.int64], held: NDArray[np.int64]) -> NDArray[np.bool_]:
    """keys in ``held`` (sorted)."""
    if held.size == 0:
        return np.zeros(keys.size, dtype=bool)
    idx = np.minimum(np.searchsorted(held, keys), held.size - 1)
    return np.take(held, idx) == keys


class _Cols:
    """Rows' b columns and entries, contiguous, for the row values b.(y_e1 - y_e2), b.y_e."""

    def __init__(self, R: HostRows) -> None:
        self.b0, self.b1 = R.pair_b[:, 0].copy(), R.pair_b[:, 1].copy()
        self.ab0, self.ab1 = R.agent_b[:, 0].copy(), R.agent_b[:, 1].copy()
        self.R = R

    def pair(self, y: FloatArray, rows: IntArray | None = None) -> FloatArray:
        """b_r (y_e1 - y_e2) per pair row (as rows._lhs: the same floats)."""
        b0, b1, e1, e2 = self.b0, self.b1, self.R.pair_e1, self.R.pair_e2
        if rows is not None:
            b0, b1, e1, e2 = b0[rows], b1[rows], e1[rows], e2[rows]
        y0, y1 = y[:, 0], y[:, 1]
        return b0 * (np.take(y0, e1) - np.take(y0, e2)) + b1 * (np.take(y1, e1) - np.take(y1, e2))

    def agent(self, y: FloatArray, rows: IntArray | None = None) -> FloatArray:
        """b_r y_e per agent row."""
        b0, b1, e = self.ab0, self.ab1, self.R.agent_e
        if rows is not None:
            b0, b1, e = b0[rows], b1[rows], e[rows]
        return b0 * np.take(y[:, 0], e) + b1 * np.take(y[:, 1], e)


def solve_hosts(
    R: HostRows,
    zref: FloatArray,
    c: FloatArray,
    cw: FloatArray,
    solver: str,
    warm: HostWarm | None = None,
) -> HostAnswers:
    """Every host's joint QP (module docstring); zref, c, cw: (E, 2) per entry, host h's from
    host h's own data only. Same answers as ``solve_rows`` per host (NOMINAL decided bit for
    bit the same; QP answers to the solver's tolerance)."""
    n, E = R.n_agents, R.ent_agent.size
    C = _Cols(R)
    vp = R.pair_a + C.pair(zref + c)
    va = R.agent_a + C.agent(zref + cw)
    work_p, work_a = vp < 0.0, va < 0.0
    need = np.zeros(n, dtype=bool)
    need[R.pair_host[work_p]] = True
    need[R.agent_host[work_a]] = True
    status = np.where(need, QP, NOMINAL).astype(np.int8)
    infeasible, violation = np.zeros(n, dtype=bool), np.zeros(n)
    z, slack_e = zref.copy(), np.zeros(E)
    sense_p, sense_a = warm.start(R) if warm is not None else (None, None)
    if sense_p is None or sense_a is None:
        sense_p, sense_a = np.zeros(vp.size, dtype=bool), np.zeros(va.size, dtype=bool)
    else:
        sense_p &= np.take(need, R.pair_host)
        sense_a &= np.take(need, R.agent_host)
        work_p |= sense_p
        work_a |= sense_a
    lbp = -R.pair_a - C.pair(c)
    lba = -R.agent_a - C.agent(cw)
    scratch = [np.zeros(0)] if warm is None else warm.scratch
    live = need.copy()
    fallback = np.zeros(n, dtype=bool)
    done_p = np.zeros(vp.size, dtype=bool)
    done_a = np.zeros(va.size, dtype=bool)
    for _ in range(MAX_ROUNDS):
        if not live.any():
            break
        lp = np.flatnonzero(np.take(live, R.pair_host))
        la = np.flatnonzero(np.take(live, R.agent_host))
        rp, ra = lp[work_p[lp]], la[work_a[la]]
        x, slack, failed, act_p, act_a = _round(
            R, live, rp, ra, zref, lbp, lba, sense_p, sense_a, solver, scratch
        )
        fallback |= failed
        live &= ~failed
        # check every row of the hosts still in play at their answers
        lp = lp[live[R.pair_host[lp]]]
        la = la[live[R.agent_host[la]]]
        lb = lbp[lp]
        bp = lp[C.pair(x, lp) < lb - _ROW_TOL * (1.0 + np.abs(lb))]
        lb = lba[la]
        ba = la[C.agent(x, la) + slack[la] < lb - _ROW_TOL * (1.0 + np.abs(lb))]
        bad = np.zeros(n, dtype=bool)
        bad[R.pair_host[bp]] = True
        bad[R.agent_host[ba]] = True
        fin = live & ~bad
        fe = np.take(fin, R.ent_host)
        z[fe] = x[fe]
        fs = np.take(fin, R.agent_host) & R.agent_soft
        np.maximum.at(slack_e, R.agent_e[fs], np.maximum(slack[fs], 0.0))
        done_p |= act_p & np.take(fin, R.pair_host)
        done_a |= act_a & np.take(fin, R.agent_host)
        live &= bad
        work_p[bp] = True
        work_a[ba] = True
        sense_p, sense_a = act_p, act_a
    fallback |= live
    for h in np.flatnonzero(fallback).tolist():
        s, t = int(R.ent_start[h]), int(R.ent_start[h + 1])
        zh, sh, st, inf, viol = solve_rows(
            R.host_rows(h), zref[s:t], c[s:t], cw[s:t], get_backend(solver), solver
        )
        z[s:t], slack_e[s:t] = (zref[s:t] if st == BRAKE else zh), sh
        status[h], infeasible[h], violation[h] = st, inf, viol
    if warm is not None:
        warm.keep(R, done_p, done_a)
    return HostAnswers(z, slack_e, status, infeasible, violation)
