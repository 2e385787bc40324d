"""examples/: each script trains briefly with a CBF shield and prints its episode cost."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
TINY = {  # script: (the library it needs, tiny-budget arguments)
    "sb3_supersuit_ppo.py": ("stable_baselines3", ["--timesteps", "400", "--max-cycles", "40"]),
    "torchrl_ppo.py": (
        "torchrl",
        "--batches 2 --max-cycles 40 --num-envs 2 "
        "--frames-per-batch 80 --epochs 2 --eval-episodes 2".split(),
    ),
    "tianshou_ppo.py": ("tianshou", ["--epochs", "2", "--max-cycles", "40"]),
    "benchmarl_mappo.py": (
        "benchmarl",
        "--frames 120 --frames-per-batch 60 --n-envs 3 "
        "--minibatch 60 --minibatch-iters 1 --max-cycles 20 "
        "--eval-episodes 2".split(),
    ),
    # ray start-up alone takes ~40 s on 2 cores; tests/test_integrations.py covers RLlib in CI
    "rllib_ppo.py": ("ray.rllib", ["--iterations", "1", "--max-cycles", "40"]),
}


@pytest.mark.parametrize(
    "script",
    [pytest.param(s, marks=pytest.mark.slow) if s == "rllib_ppo.py" else s for s in TINY],
)
def test_example_runs_and_prints_its_episode_cost(script, tmp_path):
    module, argv = TINY[script]
    pytest.importorskip(module)
    assert len((EXAMPLES / script).read_text().splitlines()) <= 60
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *argv],
        cwd=tmp_path,  # from any directory
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    ).stdout
    costs = re.findall(r"episode cost (-?[0-9.]+|nan)", out)
    assert costs, out
    assert all(float(c) >= 0 for c in costs), out
