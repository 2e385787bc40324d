"""SB3 callbacks of training: the learning curve (with the safety cost paid while training), the
PPO-Lagrangian multiplier update, and a tqdm progress bar."""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from cbf_marl.rl.safe import LagrangeMultiplier

logger = logging.getLogger(__name__)

CURVE_FILE = "training_curve.csv"
CURVE_PLOT = "training_curve.png"
CURVE_COLUMNS = (
    "timesteps",
    "episodes",
    "return_mean",
    "return_std",
    "length_mean",
    "success_rate",
    "collision_rate",
    "infeasible_rate",
    "h_min_mean",
    "cost_mean",
    "training_cost",
    "cost_weight",
)


class CurveCallback(BaseCallback):
    """Records every finished arena episode; one curve row per rollout (:data:`CURVE_COLUMNS`).

    A row summarises the last ``window`` finished episodes (a rollout of 8 arenas x 128 steps
    ends only 2-3 episodes of 400 steps); ``episodes`` is the number finished so far. An
    episode's return is the mean over its agents of their undiscounted returns. With
    ``csv_path``, every row is appended to that CSV as soon as it exists (to watch a long run).

    Cost: an episode's cost is the sum of ``infos[agent]["cost"]`` over its steps and agents
    (``cost_mean``: over the window); ``training_cost`` is the cost of every agent-step trained
    on so far, finished episode or not (the safety price paid for learning); ``cost_weight``
    is the reward's cost weight during the rollout (``-lambda`` under PPO-Lagrangian).
    """

    def __init__(self, n_agents: int, csv_path: Path | None = None, window: int = 32) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.csv_path = csv_path
        self.window = window
        self.rows: list[dict[str, float]] = []
        self.episodes: list[dict[str, float]] = []
        self._new = 0
        self.training_cost = 0.0
        self.cost_weight = 0.0  # set by the trainer / LagrangianCallback
        self._episode_cost: np.ndarray | None = None
        self._episode_offset = 0  # episodes of the rows kept by resume_from
        self._resumed = False

    def resume_from(self, timesteps: int) -> None:
        """Keep the rows of ``csv_path`` up to ``timesteps`` (a resumed run): they stay in the
        file and in :attr:`rows`, and training appends after them."""
        self._resumed = True
        if self.csv_path is None or not self.csv_path.is_file():
            return
        lines = self.csv_path.read_text().splitlines()
        kept = [ln for ln in lines[1:] if ln and float(ln.split(",", 1)[0]) <= timesteps]
        for row in csv.DictReader([lines[0], *kept]):
            r: dict[str, float] = {}
            for k in CURVE_COLUMNS:
                r[k] = int(row[k]) if k in ("timesteps", "episodes") else float(row[k])
            self.rows.append(r)
        if self.rows:
            self.training_cost = self.rows[-1]["training_cost"]
            self._episode_offset = int(self.rows[-1]["episodes"])
        self.csv_path.write_text("\n".join([lines[0], *kept]) + "\n")  # as they were written

    def _on_training_start(self) -> None:
        if self._resumed:
            return
        if self.csv_path is not None:
            with self.csv_path.open("w", newline="") as fh:
                csv.writer(fh).writerow(CURVE_COLUMNS)

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        dones = self.locals["dones"]
        n = self.n_agents
        step_cost = np.array([float(g.get("cost", 0.0)) for g in infos]).reshape(-1, n).sum(1)
        if self._episode_cost is None:
            self._episode_cost = np.zeros_like(step_cost)
        self._episode_cost += step_cost
        self.training_cost += float(step_cost.sum())
        for k in range(0, len(dones), n):
            if not dones[k]:
                continue
            group = infos[k : k + n]
            cost, self._episode_cost[k // n] = float(self._episode_cost[k // n]), 0.0
            ep = {
                "timesteps": float(self.num_timesteps),
                "return": float(np.mean([g["episode"]["r"] for g in group])),
                "length": float(group[0]["episode"]["l"]),
                "converged": float(not group[0]["TimeLimit.truncated"]),
                "collided": float(any(g.get("collided", False) for g in group)),
                "infeasible": float(any(g.get("filter_n_infeasible", 0) > 0 for g in group)),
                "h_min": float(min(g.get("h_min", math.inf) for g in group)),
                "cost": cost,
            }
            self.episodes.append(ep)
            self._new += 1
        return True

    def _on_rollout_end(self) -> None:
        if not self._new:
            return
        self._new = 0
        w = self.episodes[-self.window :]
        ret = np.array([e["return"] for e in w])
        self.rows.append(
            {
                "timesteps": self.num_timesteps,
                "episodes": len(self.episodes) + self._episode_offset,
                "return_mean": float(ret.mean()),
                "return_std": float(ret.std()),
                "length_mean": float(np.mean([e["length"] for e in w])),
                "success_rate": float(np.mean([e["converged"] for e in w])),
                "collision_rate": float(np.mean([e["collided"] for e in w])),
                "infeasible_rate": float(np.mean([e["infeasible"] for e in w])),
                "h_min_mean": float(np.mean([e["h_min"] for e in w])),
                "cost_mean": float(np.mean([e["cost"] for e in w])),
                "training_cost": self.training_cost,
                "cost_weight": self.cost_weight,
            }
        )
        r = self.rows[-1]
        if self.csv_path is not None:
            with self.csv_path.open("a", newline="") as fh:
                csv.writer(fh).writerow([r[k] for k in CURVE_COLUMNS])
        logger.info(
            "%d timesteps: return %.2f, success %.2f, collisions %.2f",
            r["timesteps"],
            r["return_mean"],
            r["success_rate"],
            r["collision_rate"],
        )


class LagrangianCallback(BaseCallback):
    """PPO-Lagrangian's dual step: after every rollout, lambda <- max(0, lambda + lr (mean J_c -
    C)) on the episodes the rollout finished (:class:`cbf_marl.rl.safe.LagrangeMultiplier`),
    and the envs' reward cost weight becomes ``-lambda`` for the next rollout.

    Args:
        multiplier: the multiplier (its ``value`` is the initial lambda).
        curve: the run's :class:`CurveCallback` (listed before this one), whose episodes carry
            their cost.
    """

    def __init__(self, multiplier: LagrangeMultiplier, curve: CurveCallback) -> None:
        super().__init__()
        self.multiplier = multiplier
        self.curve = curve
        self._seen = 0

    def _set_weight(self) -> None:
        self.curve.cost_weight = -self.multiplier.value
        self.training_env.set_attr("reward_cost", -self.multiplier.value)

    def _on_training_start(self) -> None:
        self._seen = len(self.curve.episodes)
        self._set_weight()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        new = self.curve.episodes[self._seen :]
        self._seen = len(self.curve.episodes)
        self.multiplier.update([e["cost"] for e in new])
        self._set_weight()


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over timesteps (SB3's own needs ``rich``)."""

    def __init__(self) -> None:
        super().__init__()
        self.bar: Any = None

    def _on_training_start(self) -> None:
        total = self.locals["total_timesteps"] - self.model.num_timesteps
        self.bar = tqdm(total=total, unit="step", dynamic_ncols=True, disable=None)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def rich_available() -> bool:
    try:  # optional: SB3's own progress bar needs rich
        import rich  # noqa: F401
        import tqdm.rich  # noqa: F401
    except ImportError:
        return False
    return True
