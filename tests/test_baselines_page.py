"""scripts/baselines.py plot: the baselines page's table and figure from the runs' logs.

Synthetic logs (no training): a run with ``Curve``'s deterministic evaluation (``eval_*``) and an
older one with training episodes only.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")
SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import baselines  # noqa: E402


def _write(out: Path, name: str, rows: list[dict], passes=None, stopped=None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    meta = {"name": name, "command": f"python examples/x.py --run {name}", "commit": "abc1234",
            "wall_s": 600.0, "load_start": 4.0, "load_end": 5.0, "passes": passes,
            "stopped_at_max_minutes": stopped}  # fmt: skip
    (out / f"{name}.json").write_text(json.dumps(meta))


def test_plot_tables_the_last_evaluation_and_the_training_tail(tmp_path, monkeypatch):
    monkeypatch.setattr(baselines, "ROOT", tmp_path)  # the page names paths from the root
    out = tmp_path / "runs"
    train = [{"frames": 6000 * (k + 1), "success": 0.1 * k, "cost": 10.0 - k,
              "return": -5.0 + k} for k in range(4)]  # fmt: skip
    evals = [dict(r, eval_success=0.2 * k, eval_cost=3.0 * k, eval_return=-1.0 * k)
             for k, r in enumerate(train)]  # fmt: skip
    evals[-1] = {k: v for k, v in evals[-1].items() if not k.startswith("eval_")}  # not every batch
    _write(out, "benchmarl_ippo-none", evals, stopped=10.0)
    _write(out, "torchrl_mappo-pcca", train, passes=4)
    doc, png = tmp_path / "page.md", tmp_path / "page.png"
    doc.write_text("head\n<!-- baselines:begin -->\nold\n<!-- baselines:end -->\ntail\n")
    baselines.plot(doc, png, out)
    text = doc.read_text()
    assert png.is_file() and text.startswith("head\n") and "old" not in text
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in text.splitlines() if line.startswith("| `")}  # fmt: skip
    # passes, frames, wall, stopped, load, eval success / cost / return (the last evaluated
    # batch: the third), training success / cost / return (the mean of the last three), commit
    assert rows["`benchmarl_ippo-none`"] == [
        "45 (default)", "24000", "600", "at 10 min", "4-5", "0.40", "6.0", "-2.0",
        "0.20", "8.0", "-3.0", "abc1234",
    ]  # fmt: skip
    assert rows["`torchrl_mappo-pcca`"][:2] == ["4", "24000"]
    assert rows["`torchrl_mappo-pcca`"][3] == "–" and rows["`torchrl_mappo-pcca`"][5:8] == ["–"] * 3
    assert "python examples/x.py --run benchmarl_ippo-none" in text
