"""A copy of a trained model with fields of its RLSpec changed (evaluation-only experiments).

    python scripts/rl_respec.py --model runs/E_s0 --set residual_contact=0.3 --out runs/E_s0_c0.3

The policy network is untouched; only the interface stored in ``model.zip`` (and in the copied
``train_config.json``) changes, so ``nominal="rl:OUT"`` runs the same network with, e.g., the
contact gate of ``cbf-marl train --residual-contact`` switched on at test time. Used to measure
a change cheaply before training with it (docs/results/rl_front.md).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import zipfile
from pathlib import Path

from cbf_marl.policies.rl import CONFIG_FILE, MODEL_FILE, SPEC_ATTR, read_spec, resolve_model_path
from cbf_marl.rl.features import RLSpec, parse_spec_fields


def parse_sets(items: list[str]) -> dict[str, float | bool | None]:
    """``FIELD=VALUE`` items: a number, ``true``/``false`` or ``none``."""
    try:
        return parse_spec_fields(items, "--set")
    except ValueError as exc:
        raise SystemExit(str(exc)) from None


def respec(model: str, sets: dict[str, float | bool | None], out: Path,
           note: list[str] | None = None) -> RLSpec:
    """Copy ``model`` (a model.zip or a train directory) to ``out`` with the RLSpec fields
    ``sets`` changed; returns the new spec (validated)."""
    src = resolve_model_path(model)
    spec = RLSpec.from_dict({**read_spec(src).to_dict(), **sets})  # validates
    out.mkdir(parents=True, exist_ok=True)
    # written aside and renamed: runs that share a respecified model (rl_tune.py --front-of)
    # never read a half-written zip
    tmp = out / f"{MODEL_FILE}.{os.getpid()}.tmp"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(tmp, "w") as zout:
        for item in zin.infolist():
            raw = zin.read(item.filename)
            if item.filename == "data":
                data = json.loads(raw.decode())
                data[SPEC_ATTR] = spec.to_dict()
                raw = json.dumps(data, indent=4).encode()
            zout.writestr(item, raw)
    os.replace(tmp, out / MODEL_FILE)
    cfg = src.parent / CONFIG_FILE
    if cfg.is_file():
        record = json.loads(cfg.read_text())
        record["spec"] = spec.to_dict()
        record["respec"] = {"from": str(src), "set": note or [f"{k}={v}" for k, v in sets.items()]}
        tmp_cfg = out / f"{CONFIG_FILE}.{os.getpid()}.tmp"
        tmp_cfg.write_text(json.dumps(record, indent=2) + "\n")
        os.replace(tmp_cfg, out / CONFIG_FILE)
    for extra in ("training_curve.csv", "training_curve.png"):
        if (src.parent / extra).is_file():
            shutil.copy2(src.parent / extra, out / extra)
    return spec


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True, help="a model.zip or a cbf-marl train directory")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", required=True)
    ap.add_argument("--out", required=True, help="output directory (model.zip, train_config.json)")
    args = ap.parse_args()
    out = Path(args.out)
    spec = respec(args.model, parse_sets(args.set), out, args.set)
    print(f"wrote {out / MODEL_FILE}: {spec}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
