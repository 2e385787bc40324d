"""Every CCS2/PCCA host's joint-QP rows at one sample as flat, host-major arrays.

An *entry* e is one (host, agent) variable pair: host h's entries are
``ent_start[h]:ent_start[h + 1]`` (everyone, or its neighbours within the sensing radius), and
every row refers to entries of one host only, so host h's problem is its own slice. The rows of
each host are those :func:`cbf_marl.policies.joint.joint_rows` gives its per-host loop, in the
same order, with the same floats (:class:`HostRows`, :func:`host_layout`, :func:`host_values`);
:mod:`cbf_marl.policies.hosts` solves them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cbf_marl.barriers import ObstacleTerms, WallTerms, pair_terms
from cbf_marl.policies.rows import JointRows

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


class HostRows(NamedTuple):
    """The rows of every host's joint QP at one sample (module docstring).

    Attributes:
        n_agents: N (global agent indices 0..N-1); one host per agent.
        ent_host, ent_agent: (E,) the host and the global agent of each entry (host-major, the
            agents of a host sorted); ``ent_start`` (N + 1,) host h's entries' slice.
        pair_host, pair_e1, pair_e2: (Rp,) a pair row's host and its two entries (e1 < e2),
            ``pair_a`` (Rp,), ``pair_b`` (Rp, 2) its terms; host-major, each host's rows in
            :func:`cbf_marl.barriers.pair_index` order of its agents.
        agent_host, agent_e: (Ra,) an agent row's host and entry, ``agent_a``, ``agent_b``,
            ``agent_soft`` (the wall: slack) and ``agent_kind`` (0: wall, 1 + k: obstacle k);
            host-major, per host walls then obstacles (agent-major), as ``joint_rows``.
        rho: the slack penalty.
    """

    n_agents: int
    ent_host: IntArray
    ent_agent: IntArray
    ent_start: IntArray
    pair_host: IntArray
    pair_e1: IntArray
    pair_e2: IntArray
    pair_a: FloatArray
    pair_b: FloatArray
    agent_host: IntArray
    agent_e: IntArray
    agent_a: FloatArray
    agent_b: FloatArray
    agent_soft: NDArray[np.bool_]
    agent_kind: IntArray
    rho: float

    def own_entries(self) -> IntArray:
        """(N,) the entry of each host's own control (host h, agent h)."""
        return np.flatnonzero(self.ent_agent == self.ent_host)

    def pair_keys(self) -> NDArray[np.int64]:
        """A pair row's identity across samples: (host, agent j, agent k)."""
        n = np.int64(self.n_agents)
        j, k = self.ent_agent[self.pair_e1], self.ent_agent[self.pair_e2]
        return (self.pair_host.astype(np.int64) * n + j) * n + k

    def agent_keys(self) -> NDArray[np.int64]:
        """An agent row's identity across samples: (host, agent, kind)."""
        n = np.int64(self.n_agents)
        kinds = np.int64(1 + int(self.agent_kind.max(initial=0)))
        a = self.ent_agent[self.agent_e]
        return (self.agent_host.astype(np.int64) * n + a) * kinds + self.agent_kind

    def host_rows(self, h: int) -> JointRows:
        """Host h's rows as the :class:`JointRows` of its entries (local indices)."""
        s = int(self.ent_start[h])
        p = slice(*np.searchsorted(self.pair_host, [h, h + 1]))
        a = slice(*np.searchsorted(self.agent_host, [h, h + 1]))
        return JointRows(
            int(self.ent_start[h + 1]) - s,
            self.pair_e1[p] - s,
            self.pair_e2[p] - s,
            self.pair_a[p],
            self.pair_b[p],
            self.agent_e[a] - s,
            self.agent_a[a],
            self.agent_b[a],
            self.agent_soft[a],
            self.rho,
        )


def host_layout(
    n: int,
    neighbours: list[IntArray] | None,
    others_wall: bool,
    n_obstacles: int,
    rho: float,
) -> HostRows:
    """The index arrays of every host's rows (values zero; :func:`host_values` fills them):
    all pairs among its agents (everyone, or ``neighbours[h]``, sorted, h included), the walls
    of its agents (``others_wall``) or its own, every agent's obstacle rows. Without a radius
    the layout is the same at every sample (keep it)."""
    if neighbours is None:
        counts = np.full(n, n, dtype=np.intp)
        ent_agent = np.tile(np.arange(n), n)
    else:
        counts = np.fromiter((nb.size for nb in neighbours), dtype=np.intp, count=n)
        ent_agent = np.concatenate(neighbours).astype(np.intp)
    ent_start = np.concatenate([[0], np.cumsum(counts)])
    ent_host = np.repeat(np.arange(n), counts)
    # pairs (a < b) of local indices, pair_index order, for every host at once
    kmax = int(counts.max(initial=0))
    ia, ib = np.triu_indices(kmax, 1)
    if neighbours is None:
        ph, pk = np.repeat(np.arange(n), ia.size), np.tile(np.arange(ia.size), n)
    else:
        ph, pk = np.nonzero(ib[None, :] < counts[:, None])  # (n, kmax (kmax - 1) / 2)
    e1 = ent_start[ph] + ia[pk]
    e2 = ent_start[ph] + ib[pk]
    # agent rows: walls (every entry, or each host's own), then obstacles agent-major
    E = ent_agent.size
    we = np.arange(E) if others_wall else np.flatnonzero(ent_agent == ent_host)
    agent_e = np.concatenate([we, np.repeat(np.arange(E), n_obstacles)])
    kind = np.concatenate([np.zeros(we.size, np.intp), 1 + np.tile(np.arange(n_obstacles), E)])
    order = np.argsort(ent_host[agent_e], kind="stable")  # host-major, walls first per host
    agent_e, kind = agent_e[order], kind[order]
    zp, za = np.zeros(e1.size), np.zeros(agent_e.size)
    return HostRows(
        n, ent_host, ent_agent, ent_start, ph.astype(np.intp), e1, e2, zp,
        np.zeros((e1.size, 2)), ent_host[agent_e], agent_e, za, np.zeros((za.size, 2)),
        kind == 0, kind, float(rho),
    )  # fmt: skip


def host_values(
    L: HostRows,
    p: FloatArray,
    v: FloatArray,
    wall: WallTerms,
    obstacles: ObstacleTerms | None,
    r_sq: float,
    l0: float,
    l1: float,
    all_pairs: bool,
) -> HostRows:
    """``L`` with this sample's terms. Pair terms as :func:`cbf_marl.barriers.pair_terms`
    (the same floats, bit for bit: gathered, or with ``all_pairs`` computed once and tiled)."""
    n = L.n_agents
    if all_pairs:
        t = pair_terms(p, v, r_sq, l0, l1)
        a, b = np.tile(t.a, n), np.tile(t.b, (n, 1))
    else:
        X = np.concatenate([p, v], axis=1)
        ga = L.ent_agent
        X = np.take(X, np.take(ga, L.pair_e1), axis=0) - np.take(X, np.take(ga, L.pair_e2), axis=0)
        xi, vjk = X[:, :2], X[:, 2:]
        h = np.add.reduce(xi * xi, axis=1) - r_sq
        a = np.add.reduce(vjk * (2.0 * vjk + (2.0 * l1) * xi), axis=1) + l0 * h
        b = 2.0 * xi
    ag = np.take(L.ent_agent, L.agent_e)
    aa, ab = np.empty(ag.size), np.empty((ag.size, 2))
    w = L.agent_soft
    aa[w], ab[w] = wall.a[ag[w]], wall.b[ag[w]]
    if obstacles is not None and not w.all():
        o, k = ag[~w], L.agent_kind[~w] - 1
        aa[~w], ab[~w] = obstacles.a[o, k], obstacles.b[o, k]
    return L._replace(pair_a=a, pair_b=b, agent_a=aa, agent_b=ab)
