"""Named fixture states (as qpsolvers keeps its named problems), shared by the tests."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import settings

from cbf_marl.params import ArenaParams
from cbf_marl.policies import PublicState

# CI: derandomized property tests, so a red run is always reproducible
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


def state(p, v=None, a_prev=None, step=0) -> PublicState:
    p = np.asarray(p, dtype=float)
    v = np.zeros_like(p) if v is None else np.asarray(v, dtype=float)
    a_prev = np.zeros_like(p) if a_prev is None else np.asarray(a_prev, dtype=float)
    return PublicState(p, v, a_prev, step)


#: two agents approaching head-on along x, 6 apart, closing at 4 units/s
HEAD_ON = dict(p=[[-3.0, 0.0], [3.0, 0.0]], v=[[2.0, 0.0], [-2.0, 0.0]])
#: an agent moving fast towards the arena wall (R0 - r0 = 9)
WALL_CONTACT = dict(p=[[8.5, 0.0]], v=[[3.0, 0.0]])
#: two agents overlapping (h < 0): outside C*, past the point of collision
OVERLAP = dict(p=[[0.0, 0.0], [3.0, 0.0]], v=[[0.0, 0.0], [0.0, 0.0]])
#: five agents far apart, at rest
FAR_APART = dict(p=[[-8.0, 0.0], [8.0, 0.0], [0.0, 8.0], [0.0, -8.0], [0.0, 0.0]])
#: three agents in a row squeezed, the middle one boxed in (DF infeasible)
SQUEEZE = dict(
    p=[[0.0, 0.0], [-4.2, 0.0], [4.2, 0.0], [0.0, 4.2], [0.0, -4.2]],
    v=[[0.0, 0.0], [3.0, 0.0], [-3.0, 0.0], [0.0, -3.0], [0.0, 3.0]],
)


@pytest.fixture
def params() -> ArenaParams:
    return ArenaParams()
