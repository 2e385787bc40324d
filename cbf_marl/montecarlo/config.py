"""What a table run computes (:class:`TableConfig`) and what it produced (:class:`TablesRun`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from cbf_marl.limits import check_memory, largest_fitting
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.policies import POLICIES, Mixed, get_policy_class
from cbf_marl.policies.spec import canonical_row, is_mix, option_accepted, parse_mix
from cbf_marl.scenarios import Scenario, sample_trials
from cbf_marl.scenes import SCENE_N_RANGE, SCENES, named_scenario, scene_trials


def table_memory_bytes(trials: int, n_agents: int, n_rows: int, n_tables: int) -> float:
    """Estimated bytes of a table run: per trial its scenario, and per row and table its result
    dict and trials.csv record (Python floats: ~32 bytes each, per-agent lists and the
    N (N - 1) / 2 pair minima)."""
    n = float(n_agents)
    per_result = 2000.0 + 6 * 32 * n + 32 * n * (n - 1) / 2
    return float(trials) * (2 * n_rows * n_tables * per_result + 600 + 48 * n)


#: display names of the tables
TABLE_NAMES = {1: "Table I", 2: "Table II"}


@dataclass(frozen=True)
class TableConfig:
    """What a table run computes; everything here (and only this) determines the numbers.

    Attributes:
        trials: number of Monte Carlo trials (paper: 100).
        seed: seed of :func:`cbf_marl.scenarios.sample_trials`.
        policies: the rows, run in this order: registry keys (default: every registered policy)
            and mixed populations (``"pcca:4,none:1"``, counts summing to ``n_agents``).
        nominal: nominal controller spec, ``"lqr"`` or ``"rl:PATH"``.
        n_agents: agents per trial (paper: 5).
        tables: which tables to report, a subset of (1, 2); Table II implies Table I.
        params: arena and controller parameters (``n_agents`` is set by the run). Its
            ``barrier_margin`` m is Table I's radius margin for every row (r^2 = (2 r0)^2 + m;
            default 0, the paper's Table I); m > 0 only with ``tables=(1,)``, since Table II
            sets each row's own margin (|h_min| of its Table I row).
        policy_options: per policy, keyword options of its filter (e.g.
            ``{"pcca_lpf": {"lowpass_tau": 0.1}}``).
        max_steps: optional cap on the control steps per trial (default: the horizon).
        scene: a named benchmark scene (:data:`cbf_marl.scenes.SCENES`) instead of the paper's
            random trials: trial k is the scene perturbed by the k-th child of ``seed``
            (:func:`cbf_marl.scenes.scene_trials`). None: the paper's.
        scene_jitter: radius of the scene's start/goal perturbation (None: the scene's default
            0.1; 0: the exact symmetric scene, every trial the same).
        scene_options: the scene builder's layout options (``named_scenario(**options)``, e.g.
            ``{"angle": 30, "offset": 2}`` for the doorway, ``{"blocked": True}``).
    """

    trials: int = 100
    seed: int = 0
    policies: tuple[str, ...] = tuple(POLICIES)
    nominal: str = "lqr"
    n_agents: int = 5
    tables: tuple[int, ...] = (1, 2)
    params: ArenaParams = field(default_factory=ArenaParams)
    policy_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    max_steps: int | None = None
    scene: str | None = None
    scene_jitter: float | None = None
    scene_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ValueError(f"trials must be a positive integer, got {self.trials!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if isinstance(self.n_agents, bool) or not isinstance(self.n_agents, int):
            raise ValueError(f"n_agents must be an integer, got {self.n_agents!r}")
        if self.n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {self.n_agents!r}")
        policies = tuple(canonical_row(p) for p in self.policies)
        if not policies:
            raise ValueError("policies must name at least one policy")
        for p in policies:
            if is_mix(p):
                Mixed(assignment=p)  # unknown or centralized policies: ValueError
                if len(parse_mix(p)) != self.n_agents:
                    raise ValueError(
                        f"mix {p!r} assigns {len(parse_mix(p))} agents, but n_agents is "
                        f"{self.n_agents}"
                    )
            else:
                get_policy_class(p)  # ValueError listing the known policies
        if len(set(policies)) != len(policies):
            raise ValueError(f"policies must not repeat, got {', '.join(policies)}")
        object.__setattr__(self, "policies", policies)
        tables = tuple(sorted(set(self.tables)))
        if not tables or any(t not in (1, 2) for t in tables):
            raise ValueError(f"tables must be a non-empty subset of 1, 2; got {self.tables!r}")
        object.__setattr__(self, "tables", tables)
        opts = {canonical_row(p): dict(o) for p, o in self.policy_options.items()}
        for p in opts:
            if p not in policies:
                raise ValueError(f"policy_options given for {p!r}, which is not run")
        object.__setattr__(self, "policy_options", opts)
        if self.params.barrier_margin and 2 in tables:
            raise ValueError(
                f"barrier_margin {self.params.barrier_margin!r} is a Table I margin: it needs "
                "tables (1,) (Table II sets each row's margin to |h_min| of its Table I row)"
            )
        if self.max_steps is not None and self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {self.max_steps!r}")
        if not isinstance(self.nominal, str):
            raise ValueError(f"nominal must be a spec string, got {self.nominal!r}")
        if self.scene is not None:
            if self.scene not in SCENES:
                raise ValueError(f"scene must be one of {', '.join(SCENES)}, got {self.scene!r}")
            lo, hi = SCENE_N_RANGE[self.scene]
            if not lo <= self.n_agents <= hi:
                raise ValueError(
                    f"n_agents for scene {self.scene!r} must be in {lo}..{hi}, got {self.n_agents}"
                )
            named_scenario(self.scene, self.n_agents, self.run_params, 0, self.scene_jitter,
                           **self.scene_options)
        elif self.scene_jitter is not None:
            raise ValueError("scene_jitter needs a scene")
        elif self.scene_options:
            raise ValueError("scene_options need a scene")
        object.__setattr__(self, "scene_options", dict(self.scene_options))

    def memory_bytes(self, trials: int | None = None) -> float:
        """Estimated bytes the run holds in memory (:func:`table_memory_bytes`)."""
        return table_memory_bytes(self.trials if trials is None else trials, self.n_agents,
                                  len(self.policies), len(self.computed_tables))

    def check_size(self, flag: str = "trials") -> None:
        """ValueError naming ``flag`` when the run's results would not fit in memory (before the
        trial set is drawn; issue 20 item 7)."""
        need = self.memory_bytes()
        if need > 1e8:
            check_memory(
                f"{flag} {self.trials} ({len(self.policies)} rows x "
                f"{len(self.computed_tables)} tables of N = {self.n_agents} trials, all held "
                "until the tables are written)",
                need,
                largest_fitting(self.memory_bytes, 1, self.trials),
            )

    def trial_set(self) -> list[Scenario]:
        """The trials every row runs: the paper's random ones, or the scene's."""
        if self.scene is not None:
            return scene_trials(self.scene, self.trials, self.seed, self.run_params,
                                self.n_agents, self.scene_jitter, **self.scene_options)
        return sample_trials(self.trials, self.seed, self.run_params, self.n_agents)

    @property
    def run_params(self) -> ArenaParams:
        """``params`` with this run's number of agents and no margin."""
        return replace(self.params, n_agents=self.n_agents, barrier_margin=0.0)

    @property
    def table1_margin(self) -> float:
        """Table I's barrier margin m of every row (``params.barrier_margin``; 0: the paper's)."""
        return float(self.params.barrier_margin)

    @property
    def computed_tables(self) -> tuple[int, ...]:
        """Tables that must be simulated: Table II needs Table I's h_min for its margins."""
        return (1, 2) if 2 in self.tables else (1,)

    def options(self, policy: str) -> dict[str, Any]:
        return dict(self.policy_options.get(policy, {}))

    def command(self) -> str:
        """A ``cbf-marl table`` command line that reproduces these numbers."""
        parts = ["cbf-marl table", f"--trials {self.trials}", f"--seed {self.seed}"]
        if self.scene is not None:
            parts.append(f"--scene {self.scene}")
        if self.scene_jitter is not None:
            parts.append(f"--scene-jitter {self.scene_jitter:g}")
        parts += [f"--scene-option {k}={v!r}" for k, v in sorted(self.scene_options.items())]
        plain = tuple(p for p in self.policies if not is_mix(p))
        if plain:
            parts.append("--policies " + ("all" if plain == tuple(POLICIES) else ",".join(plain)))
        parts += [f"--mix {p}" for p in self.policies if is_mix(p)]
        if self.nominal != "lqr":
            parts.append(f"--nominal {self.nominal}")
        parts.append(f"--n-agents {self.n_agents}")
        parts.append("--tables " + ",".join(str(t) for t in self.tables))
        # the CLI scales the arena with n_agents (scaled_params): name it only when it differs
        base = scaled_params(self.n_agents)
        prm = replace(self.params, n_agents=self.n_agents, barrier_margin=0.0)
        if prm.arena_radius != base.arena_radius:
            parts.append(f"--arena-radius {prm.arena_radius:g}")
        if prm.horizon != base.horizon:
            parts.append(f"--horizon {prm.horizon:g}")
        extra = []
        if self.table1_margin:
            parts.append(f"--param barrier_margin={self.table1_margin!r}")
        for f in dataclasses.fields(prm):  # every other ArenaParams field is a --param flag
            if f.name not in ("horizon", "arena_radius", "n_agents", "barrier_margin"):
                value = getattr(prm, f.name)
                if value != getattr(base, f.name):
                    parts.append(f"--param {f.name}={value!r}")
        # options given alike to every row that takes them are --policy-option flags
        flat: dict[str, Any] = {}
        for o in self.policy_options.values():
            flat.update(o)
        uniform = all(
            self.options(p) == {k: v for k, v in flat.items() if option_accepted(p, k)}
            for p in self.policies
        )
        if flat and uniform:
            parts += [f"--policy-option {k}={v!r}" for k, v in sorted(flat.items())]
        elif flat:
            extra.append("policy options (see tables.json)")
        if self.max_steps is not None:
            extra.append(f"max_steps={self.max_steps}")
        cmd = " ".join(parts)
        return cmd if not extra else f"{cmd}  # plus {', '.join(extra)} via the Python API"


@dataclass
class PolicyStats:
    """Bookkeeping of one (table, policy): how many trials were reused or computed, and time."""

    cached: int = 0
    computed: int = 0
    corrupt: int = 0
    stale: int = 0
    compute_seconds: float = 0.0
    finished_at: float = 0.0


@dataclass
class TablesRun:
    """Everything a table run produced (also written to the output directory).

    Attributes:
        config: the configuration.
        rows: per table, per policy, the row (``TABLE_COLUMNS``).
        margins: per policy, the Table II barrier margin m (0 for Table I).
        records: one dict per (table, policy, trial) in ``TRIAL_CSV_COLUMNS`` order.
        results: per (table, policy), the full per-trial results (``RESULT_FIELDS``).
        stats: per (table, policy), cache and timing bookkeeping.
        wall_seconds: per table, the wall time of its simulation phase.
        n_workers: parallel workers used.
        code_version: the code version the trials' cache keys were made with.
        files: the output files written.
        liveness, safety: per table, per row, the liveness.csv / safety.csv row.
    """

    config: TableConfig
    rows: dict[int, dict[str, dict[str, Any]]]
    margins: dict[str, float]
    records: list[dict[str, Any]]
    results: dict[tuple[int, str], list[dict[str, Any]]]
    stats: dict[tuple[int, str], PolicyStats]
    wall_seconds: dict[int, float]
    n_workers: int
    code_version: str = ""
    files: list[Path] = field(default_factory=list)
    liveness: dict[int, dict[str, dict[str, Any]]] = field(default_factory=dict)
    safety: dict[int, dict[str, dict[str, Any]]] = field(default_factory=dict)

