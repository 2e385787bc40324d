"""Output files of a table run and reading them back: CSV, Markdown, JSON, atomic writes.

Every file is written atomically (:func:`atomic_write`: a temporary file in the same
directory, then :func:`os.replace`), so a crash leaves the previous file or the new one.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

import cbf_marl
from cbf_marl.montecarlo.config import TablesRun
from cbf_marl.montecarlo.outcomes import (
    LIVENESS_COLUMNS,
    OUTCOME_COLUMNS,
    SAFETY_COLUMNS,
    SERIOUS_H_MIN,
)
from cbf_marl.paper import PAPER_TABLES, PAPER_TRIALS, TABLE_COLUMNS
from cbf_marl.params import ArenaParams
from cbf_marl.policies.deadlock import deadlock_enabled
from cbf_marl.policies.spec import row_label
from cbf_marl.scenarios import Scenario

#: the CSV header of table1.csv / table2.csv
TABLE_CSV_COLUMNS: tuple[str, ...] = ("policy", *TABLE_COLUMNS)

#: the CSV header of trials.csv (one row per table, policy and trial)
TRIAL_CSV_COLUMNS: tuple[str, ...] = (
    "table",
    "policy",
    "trial",
    "converge_time",
    "h_min",
    "infeasible",
    "steps",
    "collided",
    "margin",
    "n_infeasible_steps",
    "n_least_infeasible",
    "n_clipped",
    "max_accel_used",
    "max_wall_slack",
    *OUTCOME_COLUMNS,
)

#: trials.csv's extra columns: with static obstacles (h_obs_min) and with deadlock resolution
OBSTACLE_COLUMNS: tuple[str, ...] = ("h_obs_min",)
DEADLOCK_COLUMNS: tuple[str, ...] = ("n_deadlock_active",)


def trial_csv_columns(config: Any, scenarios: Sequence[Any]) -> tuple[str, ...]:
    """trials.csv's header: :data:`TRIAL_CSV_COLUMNS`, plus ``h_obs_min`` when a trial has
    static obstacles and ``n_deadlock_active`` when a row resolves deadlocks (the paper's
    columns stay exactly as they are otherwise)."""
    cols = TRIAL_CSV_COLUMNS
    if any(sc.n_obstacles for sc in scenarios):
        cols += OBSTACLE_COLUMNS
    if any(deadlock_enabled(config.options(p).get("deadlock_resolution"))
           for p in config.policies):
        cols += DEADLOCK_COLUMNS
    return cols


def obstacle_summary(results: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """``{"h_obs_min": min over trials}`` when the trials have static obstacles, else ``{}``."""
    hs = [r["h_obs_min"] for r in results if r.get("h_obs_min") is not None]
    return {"h_obs_min": min(hs)} if hs else {}


def _table_columns(run: TablesRun) -> tuple[str, ...]:
    """The paper's TABLE_COLUMNS, plus h_obs_min for a scene with static obstacles."""
    first = next(iter(run.rows[run.config.computed_tables[0]].values()))
    return (*TABLE_COLUMNS, *(c for c in OBSTACLE_COLUMNS if c in first))


#: the CSV headers of liveness.csv and safety.csv (one row per table and policy)
LIVENESS_CSV_COLUMNS: tuple[str, ...] = ("table", "policy", *LIVENESS_COLUMNS)
SAFETY_CSV_COLUMNS: tuple[str, ...] = ("table", "policy", *SAFETY_COLUMNS)

#: format of tables.json
TABLES_JSON_FORMAT = 1


# ----- atomic files ---------------------------------------------------------------------------
def _file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


#: permissions of the files we write (mkstemp would leave them 0600)
_FILE_MODE = _file_mode()


def atomic_write(
    path: str | Path, content: str | bytes | Callable[[IO[bytes]], None], fsync: bool = True
) -> Path:
    """Write ``content`` to ``path`` atomically: a temp file in the same directory, then replace.

    ``content``: text (UTF-8), bytes, or a function that writes into the binary file it is given
    (e.g. ``lambda f: fig.savefig(f, format="png")``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            if isinstance(content, str):
                f.write(content.encode("utf-8"))
            elif isinstance(content, bytes):
                f.write(content)
            else:
                content(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str, fsync: bool = True) -> Path:
    """:func:`atomic_write` of a text (UTF-8, newlines as given)."""
    return atomic_write(path, text, fsync)


# ----- output files ---------------------------------------------------------------------------
def _fmt(x: Any) -> str:
    """CSV cell: empty for None, 0/1 for booleans, floats with 10 significant digits."""
    if x is None:
        return ""
    if isinstance(x, bool):
        return str(int(x))
    if isinstance(x, float):
        return f"{x:.10g}"
    return str(x)


def _csv(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([_fmt(x) for x in row])
    return buf.getvalue()


def _json_safe(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def _md_cell(ours: Any, paper: Any, col: str) -> str:
    def f(x: Any) -> str:
        if x is None:
            return "–"
        if col.startswith("n_"):
            return str(int(x))
        if col in ("h_min", "h_obs_min"):
            return f"{x:.3f}" if abs(x) >= 5e-4 or x == 0 else f"{x:.1e}"
        return f"{x:.2f}"

    return f"{f(ours)} ({f(paper)})" if paper is not None else f(ours)


def tables_markdown(run: TablesRun) -> str:
    """tables.md: our numbers with the paper's in parentheses, display names from the registry."""
    cfg = run.config
    scene = cfg.scene
    cols = _table_columns(run)
    lines = [
        "# Monte Carlo tables (paper Sec. V)" if scene is None else f"# Scene {scene}",
        "",
        f"Command: `{cfg.command()}`",
        "",
        f"{cfg.trials} trials, seed {cfg.seed}, {cfg.n_agents} agents, nominal `{cfg.nominal}`, "
        f"horizon {cfg.params.horizon:g} s. "
        + ("Each cell: ours (paper). " if scene is None else "")
        + "Times are over converged trials only; h_min is min |xi_ij|^2 - (2 r0)^2 over trials "
        "and time" + ("; h_obs_min the same of |p_i - c_k|^2 - (r0 + rho_k)^2 over the "
                      "obstacles." if "h_obs_min" in cols else "."),
    ]
    if cfg.trials != PAPER_TRIALS and scene is None:
        lines.append(
            f"The paper's counts are out of {PAPER_TRIALS} trials, ours out of {cfg.trials}."
        )
    head = "| Policy | t_min | t_max | t_mean | h_min | # no converge | # infeasible |"
    if "h_obs_min" in cols:
        head += " h_obs_min |"
    for t in cfg.computed_tables:
        title = {1: "Table I: no radius margin", 2: "Table II: margin m = |h_min| of Table I"}
        if cfg.table1_margin:
            title[1] = f"Table I with radius margin m = {cfg.table1_margin:g} for every row"
        lines += ["", f"## {title[t]}", "", head, "|---" * len(cols) + "|---|"]
        paper = PAPER_TABLES[t] if scene is None else {}
        for p in cfg.policies:
            row = run.rows[t][p]
            cells = [_md_cell(row[c], paper.get(p, {}).get(c), c) for c in cols]
            lines.append(f"| {row_label(p)} | " + " | ".join(cells) + " |")
        if t == 2:
            lines += ["", "Margins m (r^2 = (2 r0)^2 + m): " + ", ".join(
                f"{row_label(p)} {run.margins[p]:.4g}" for p in cfg.policies
            )]
    if run.liveness:
        lines += ["", "## Liveness (liveness.csv)", "", _LIVENESS_MD_NOTE, ""]
        lines += markdown_table(
            ["Table", "Policy", "converged", "gridlock", "moving", "t_mean", "agent t_mean",
             "agent t_max", "agents unreached", "path ratio mean", "path ratio max"],
            [[t, row_label(p), *(_md_num(run.liveness[t][p][c]) for c in LIVENESS_COLUMNS[1:])]
             for t in cfg.computed_tables for p in cfg.policies],
        )
    if run.safety:
        lines += ["", "## Collisions by pair type (safety.csv)", "", _SAFETY_MD_NOTE, ""]
        lines += markdown_table(
            ["Table", "Policy", "h_min", "# h<0", f"# h<{SERIOUS_H_MIN:g}", "h_min coop",
             "# coop h<0", "h_min vs none", "# vs none h<0", f"# vs none h<{SERIOUS_H_MIN:g}",
             "h_min none-none"],
            [[t, row_label(p), *(_md_num(run.safety[t][p][c]) for c in SAFETY_COLUMNS)]
             for t in cfg.computed_tables for p in cfg.policies],
        )
    return "\n".join(lines) + "\n"


_LIVENESS_MD_NOTE = (
    "Outcome of each trial: converged, gridlock (not converged and at the end every agent "
    "slower than 0.05) or moving. t_mean over converged trials; agent t_mean / t_max: time "
    "each agent first reached its goal (agents that did); path ratio: path length / "
    "straight-line distance, agents with a goal >= 1 away."
)
_SAFETY_MD_NOTE = (
    f"Trials with h_min < 0 and < {SERIOUS_H_MIN:g} (\"serious\"); h_min split by pair type: "
    "both agents cooperating (coop), a cooperating agent and a non-cooperating one (policy "
    "none, \"vs none\"), two non-cooperating agents."
)


def _md_num(x: Any) -> str:
    if x is None:
        return "–"
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return str(int(x))
    return f"{x:.3f}" if abs(x) >= 5e-4 or x == 0 else f"{x:.1e}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    """Lines of a Markdown table (cells formatted by the caller or with ``str``)."""
    out = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def tables_json(run: TablesRun) -> dict[str, Any]:
    """tables.json: configuration, parameters, margins, our rows and the paper's."""
    cfg = run.config
    return _json_safe(
        {
            "format": TABLES_JSON_FORMAT,
            "package_version": cbf_marl.__version__,
            "code_version": run.code_version,
            "command": cfg.command(),
            "trials": cfg.trials,
            "seed": cfg.seed,
            "n_agents": cfg.n_agents,
            "scene": cfg.scene,
            "scene_jitter": cfg.scene_jitter,
            **({"scene_options": dict(cfg.scene_options)} if cfg.scene_options else {}),
            "nominal": cfg.nominal,
            "policies": list(cfg.policies),
            "tables": list(cfg.computed_tables),
            "policy_options": {p: dict(o) for p, o in cfg.policy_options.items()},
            "max_steps": cfg.max_steps,
            "params": dataclasses.asdict(cfg.run_params),
            "margins": run.margins,
            "results": {str(t): run.rows[t] for t in cfg.computed_tables},
            "paper": {str(t): PAPER_TABLES[t] for t in (1, 2)},
            "display_names": {p: row_label(p) for p in cfg.policies},
            "liveness": {str(t): run.liveness.get(t, {}) for t in cfg.computed_tables},
            "safety": {str(t): run.safety.get(t, {}) for t in cfg.computed_tables},
        }
    )


def write_outputs(run: TablesRun, out_dir: str | Path) -> list[Path]:
    """Write table<t>.csv, trials.csv, liveness.csv, safety.csv, tables.md and tables.json
    atomically (tables.json last)."""
    out_dir = Path(out_dir)
    files = []
    for t in run.config.computed_tables:
        cols = _table_columns(run)
        rows = [[p, *(run.rows[t][p][c] for c in cols)] for p in run.config.policies]
        files.append(atomic_write_text(out_dir / f"table{t}.csv", _csv(("policy", *cols), rows)))
    tcols = tuple(run.records[0]) if run.records else TRIAL_CSV_COLUMNS
    trows = [[r[c] for c in tcols] for r in run.records]
    files.append(atomic_write_text(out_dir / "trials.csv", _csv(tcols, trows)))
    for name, table, cols in (("liveness", run.liveness, LIVENESS_COLUMNS),
                              ("safety", run.safety, SAFETY_COLUMNS)):
        rows = [[t, p, *(table[t][p][c] for c in cols)]
                for t in run.config.computed_tables for p in run.config.policies]
        files.append(atomic_write_text(out_dir / f"{name}.csv", _csv(("table", "policy", *cols),
                                                                      rows)))
    files.append(atomic_write_text(out_dir / "tables.md", tables_markdown(run)))
    text = json.dumps(tables_json(run), indent=2, sort_keys=False) + "\n"
    files.append(atomic_write_text(out_dir / "tables.json", text))
    return files


# ----- reading a run back ---------------------------------------------------------------------
def read_json(path: Path, missing: str) -> Any:
    """A JSON file; FileNotFoundError ``missing`` / ValueError naming the file otherwise."""
    if not path.is_file():
        raise FileNotFoundError(missing)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from None


def load_tables_json(out_dir: str | Path) -> dict[str, Any]:
    """tables.json of a table run (FileNotFoundError / ValueError with a clear message)."""
    path = Path(out_dir) / "tables.json"
    meta = read_json(path, f"{path} not found: run `cbf-marl table --out {out_dir}` first")
    if not isinstance(meta, dict) or meta.get("format") != TABLES_JSON_FORMAT:
        raise ValueError(f"{path} is not a tables.json of this version of cbf_marl")
    return meta


def params_from_json(meta: Mapping[str, Any]) -> ArenaParams:
    """The ArenaParams stored in tables.json (margin 0)."""
    known = {f.name for f in dataclasses.fields(ArenaParams)}
    # _json_safe wrote an infinite field (lqr_max_speed's default) as "inf"
    kw: dict[str, Any] = {
        k: float(v) if v == "inf" else v for k, v in meta["params"].items() if k in known
    }
    return ArenaParams(**kw)


def load_trials_csv(out_dir: str | Path) -> list[dict[str, Any]]:
    """trials.csv as typed dicts (converge_time None when the trial did not converge)."""
    path = Path(out_dir) / "trials.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: run `cbf-marl table --out {out_dir}` first")
    ints = {"table", "trial", "steps", "n_infeasible_steps", "n_least_infeasible", "n_clipped",
            "n_reached"}
    bools = {"infeasible", "collided"}
    out = []
    with path.open(newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            rec: dict[str, Any] = {}
            for k, v in row.items():
                if k in ("policy", "outcome"):
                    rec[k] = v
                elif v == "":
                    rec[k] = None
                elif k in ints:
                    rec[k] = int(v)
                elif k in bools:
                    rec[k] = v == "1"
                else:
                    rec[k] = float(v)
            out.append(rec)
    return out


# ----- scenario files ------------------------------------------------------------------------
def scenario_dict(starts: Any, goals: Any, name: str = "") -> dict[str, Any]:
    """The JSON form of a scenario: exactly :class:`Scenario`'s fields, so ``Scenario(**d)``."""
    return {
        "starts": np.asarray(starts, float).tolist(),
        "goals": np.asarray(goals, float).tolist(),
        "velocities": np.zeros_like(np.asarray(starts, float)).tolist(),
        "name": name,
    }


def save_scenario(path: str | Path, scenario: Scenario) -> Path:
    d = scenario_dict(scenario.starts, scenario.goals, scenario.name)
    d["velocities"] = np.asarray(scenario.velocities).tolist()
    if scenario.n_obstacles:  # [x, y, radius] rows; absent for the paper's open arena
        d["obstacles"] = np.asarray(scenario.obstacles).tolist()
    if scenario.arena_radius is not None:  # the arena it was made for (named scenes)
        d["arena_radius"] = scenario.arena_radius
    return atomic_write_text(path, json.dumps(d, indent=1) + "\n")


def load_scenario(path: str | Path) -> Scenario:
    """A scenario JSON file (``Scenario(**json)``; other keys are ignored)."""
    path = Path(path)
    d = read_json(path, f"scenario file {path} not found")
    if not isinstance(d, dict) or "starts" not in d or "goals" not in d:
        raise ValueError(f"{path}: expected a JSON object with 'starts' and 'goals'")
    keys = ("starts", "goals", "velocities", "name", "obstacles", "arena_radius")
    return Scenario(**{k: d[k] for k in keys if k in d and d[k] is not None})
