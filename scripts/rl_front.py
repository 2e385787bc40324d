"""The LQR gain front under PCCA and Centralized, and a learned nominal against it (issue 11).

    python scripts/rl_front.py --model shipped --trials 100 --seed 1

For every gain lqr_q in 0.2 ... 20 and every filter this is the Table I row of
``cbf-marl table --policies pcca,centralized --tables 1 --trials N --seed S --param lqr_q=Q``
(the same cached Monte Carlo); the model's row is the same with ``--nominal rl:MODEL``. The bar
(per filter): the model converges in >= 99 % of the trials and its mean convergence time is at
least 1 s below that of the fastest gain whose h_min is at least as good as the model's (when
the model is safer than every gain: 1 s below the safest gain, see ``verdict``).
Writes docs/results/rl_front.md and docs/results/rl_front.json (``--out``); caches under
``--cache``/seedS.

``--gated-front``: the front is the LQR(q) *with the model's contact gate* instead (the model's
interface with its residual switched off: ``scripts/rl_respec.py --set accel_scale=1e-9 --set
residual_q=Q``, so u_0 = u_LQR(q) + 1e-9 pi(o), then gated), the stronger baseline for a model
that carries a gate; writes rl_front_gated_seedS.md/.json and leaves rl_front.md alone.

``--two-weight``: the front of the *two-weight* LQR instead, Q = diag(qp, qp, qv, qv)
(``--param lqr_q=QP --param lqr_qv=QV``; gains k_p = sqrt(qp), k_v = sqrt(qv + 2 sqrt(qp))),
over the grid ``--qp`` x ``--qv`` (default qp in 0.2, 2, 5, 20, 50, 100 and qv in 0.2, 1, 5,
qp; ``qp`` in ``--qv`` means qv = qp, the Q = q I4 point). With ``--gated-front`` each point is
the model's interface with residual_q = qp, residual_qv = qv and the residual off (the gated
two-weight LQR). Writes rl_front_2w[_gated]_seedS.md/.json and, with ``--plot [PNG]``, a t_mean
against h_min figure of the grid (the Q = q I4 points joined as a curve) with the model's point
(default PNG: docs/figures/rl_front_2w[_gated]_seedS.png, beside the other figures).

    python scripts/rl_front.py --model shipped --trials 100 --seed 12 --two-weight \
        [--gated-front] --out docs/results --plot docs/figures/rl_front_2w_seed12.png
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from _docs import finish_front_axes, save_figure
from rl_respec import respec

from cbf_marl.montecarlo import TableConfig, run_tables
from cbf_marl.params import scaled_params
from cbf_marl.policies.rl import read_spec, resolve_model_path

#: the page's hand-written notes start here; regenerating the page keeps them
KEEP_MARKER = "<!-- hand-written below: kept when scripts/rl_front.py regenerates this page -->"
GAINS = (0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
#: the two-weight grid (``--two-weight``); ``"qp"`` in QV_GRID is qv = qp (Q = q I4)
QP_GRID = (0.2, 2.0, 5.0, 20.0, 50.0, 100.0)
QV_GRID: tuple[float | str, ...] = (0.2, 1.0, 5.0, "qp")
FILTERS = ("pcca", "centralized")
LABEL = {"pcca": "PCCA", "centralized": "Centralized"}


def table_row(
    trials: int, seed: int, nominal: str, q: float, cache: Path, jobs: int,
    qv: float | None = None,
) -> dict:
    """The PCCA and Centralized Table I rows of ``nominal`` with ``lqr_q = q`` (and
    ``lqr_qv = qv``: None is qv = q, the paper's Q = q I4)."""
    params = replace(scaled_params(5), lqr_q=q, lqr_qv=qv)
    cfg = TableConfig(
        trials=trials, seed=seed, policies=FILTERS, nominal=nominal, tables=(1,), params=params
    )
    run = run_tables(cfg, cache, n_jobs=jobs, progress=False, write=False)
    out = {}
    for f in FILTERS:
        row = run.rows[1][f]
        out[f] = {
            "success": trials - row["n_no_converge"],
            "t_mean": row["t_mean"],
            "h_min": row["h_min"],
            "command": cfg.command(),
        }
    return out


def gated_front_nominals(model: str, cache: Path) -> dict[float, tuple[str, Path]]:
    """Per gain q, the gated front's nominal (``rl:DIR``: the model's interface with its
    residual switched off, u_0 = u_LQR(q) + 1e-9 pi(o), then the model's contact gate) and its
    cache directory; the respecified models are written under ``cache``."""
    name = model.strip("/").replace("/", "_")
    out = {}
    for q in GAINS:
        row_cache = cache / f"gated_{name}_q{q:g}"
        respec(model, {"accel_scale": 1e-9, "residual_q": q}, row_cache / "model")
        out[q] = (f"rl:{row_cache / 'model'}", row_cache)
    return out


def two_weight_points(qps: tuple[float, ...], qvs: tuple[float | str, ...]) -> dict[str, tuple[
    float, float | None
]]:
    """The grid's points by label ``"qp/qv"``: (qp, qv), qv None where it equals qp (Q = q I4,
    the one-weight front's point and its cache), each point once."""
    out: dict[str, tuple[float, float | None]] = {}
    for qp in qps:
        for qv in qvs:
            v = qp if qv == "qp" else float(qv)
            out.setdefault(f"{qp:g}/{v:g}", (qp, None if v == qp else v))
    return out


def gated_lqr_nominal(model: str) -> str:
    """The gated two-weight front's nominal: ``lqr:contact_gate=EPS,k_neighbors=K`` with the
    model's gate (:class:`cbf_marl.policies.nominal.GatedLQR`: the model's interface with the
    residual off, i.e. what :func:`gated_front_nominals` runs, without the policy's forward
    pass; tests/test_two_weight_lqr.py checks the two agree). The model must gate its whole
    nominal (``residual_contact_lqr``)."""
    spec = read_spec(resolve_model_path(model))
    if spec.residual_contact is None or not spec.residual_contact_lqr:
        raise SystemExit(f"--gated-front --two-weight: model {model!r} has no whole-nominal "
                         "contact gate (residual_contact with residual_contact_lqr)")
    return f"lqr:contact_gate={spec.residual_contact:g},k_neighbors={spec.k_neighbors}"


def parse_grid(text: str, allow_qp: bool = False) -> tuple:
    """A comma list of positive numbers (and ``qp`` when ``allow_qp``)."""
    out: list[float | str] = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        if allow_qp and item == "qp":
            out.append("qp")
            continue
        try:
            x = float(item)
        except ValueError:
            raise SystemExit(f"grid value {item!r}: a positive number"
                             + (" or qp" if allow_qp else "") + " expected") from None
        if not x > 0:
            raise SystemExit(f"grid value {item!r} must be > 0")
        out.append(x)
    if not out:
        raise SystemExit("a grid needs at least one value")
    return tuple(out)


def plot_two_weight(record: dict, path: Path) -> None:
    """t_mean against h_min per filter: every grid point (the Q = q I4 points joined), the
    gated points if present, and the model."""
    import matplotlib  # optional dependency (plots only)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the backend

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, f in zip(axes, FILTERS, strict=True):
        front = record["front"]
        diag = sorted((k for k in front if k.split("/")[0] == k.split("/")[1]),
                      key=lambda k: float(k.split("/")[0]))
        ax.plot([front[k][f]["h_min"] for k in diag], [front[k][f]["t_mean"] for k in diag],
                "k-o", ms=4, label="Q = q I4 (one weight)")
        others = [k for k in front if k not in diag and front[k][f]["t_mean"] is not None]
        ax.scatter([front[k][f]["h_min"] for k in others],
                   [front[k][f]["t_mean"] for k in others], s=18, color="C0",
                   label="two-weight qp/qv" + (" (gated)" if record.get("gated") else ""))
        for k in others + diag:
            if front[k][f]["t_mean"] is not None:
                ax.annotate(k, (front[k][f]["h_min"], front[k][f]["t_mean"]), fontsize=6,
                            xytext=(2, 2), textcoords="offset points")
        m = record.get("model")
        if m is not None and m[f]["t_mean"] is not None:
            ax.plot(m[f]["h_min"], m[f]["t_mean"], "r*", ms=12, label=f"rl:{m['spec']}")
        finish_front_axes(ax, f"behind {LABEL[f]}, seed {record['seed']}")
    save_figure(fig, path)


def verdict(model: dict, front: dict, trials: int) -> dict:
    """The bar against the front: the reference is the fastest gain whose h_min is at least as
    good as the model's; when the model is safer than every gain (``safer_than_front``), the
    safest gain, which the model must then beat by 1 s as well (a strict Pareto improvement on
    the front's safe end; before this the case counted as not met, with no reference)."""
    keys = [q for q in front if front[q]["t_mean"] is not None]  # a gain or a "qp/qv" label
    ok_h = [q for q in keys if front[q]["h_min"] >= model["h_min"]]
    pool = ok_h or [max(keys, key=lambda q: front[q]["h_min"])]
    best = min(pool, key=lambda q: front[q]["t_mean"])
    t_best = front[best]["t_mean"]
    t = model["t_mean"]  # None: no trial converged
    return {
        "reference_gain": best,
        "reference_t_mean": t_best,
        "safer_than_front": not ok_h,
        "margin_s": None if t_best is None or t is None else t_best - t,
        "meets_bar": bool(
            model["success"] >= 0.99 * trials
            and t is not None
            and t <= t_best - 1.0
        ),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="shipped", help="rl:MODEL (default shipped); '' for none")
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--cache", default="results/rl_front")
    ap.add_argument("--out", default="docs/results")
    ap.add_argument("--gated-front", action="store_true",
                    help="the front is LQR(q) with the model's contact gate (module docstring)")
    ap.add_argument("--two-weight", action="store_true",
                    help="the two-weight LQR's front over --qp x --qv (module docstring)")
    ap.add_argument("--qp", default=",".join(f"{q:g}" for q in QP_GRID),
                    help="--two-weight: the position weights (default %(default)s)")
    ap.add_argument("--qv", default=",".join(f"{q:g}" if q != "qp" else q for q in QV_GRID),
                    help="--two-weight: the velocity weights, 'qp' = qv equal to qp "
                    "(default %(default)s)")
    ap.add_argument("--plot", default=None, nargs="?", const=DEFAULT_PLOT, metavar="PNG",
                    help="--two-weight: write the t_mean against h_min figure here (bare "
                    "--plot: docs/figures/rl_front_2w[_gated]_seedS.png)")
    ap.add_argument("--summary", default=None, metavar="SEEDS",
                    help="write rl_front_2w.md under --out: the model against the two-weight "
                    "fronts (plain and gated) of these seeds' records there, e.g. 8,9,10,11,12")
    ap.add_argument("--tuning-seeds", default="12",
                    help="--summary: the seeds the grid was tuned on (labelled so)")
    ap.add_argument("--render", default=None, metavar="JSON",
                    help="rewrite the page (and --plot) of a two-weight record under --out "
                    "without running anything")
    args = ap.parse_args()
    if args.summary:
        seeds = [int(x) for x in args.summary.split(",") if x.strip()]
        tuning = {int(x) for x in args.tuning_seeds.split(",") if x.strip()}
        text = two_weight_summary(Path(args.out), seeds, tuning)
        (Path(args.out) / "rl_front_2w.md").write_text(text)
        print(text)
        return 0
    if args.render:
        rec = json.loads(Path(args.render).read_text())
        rec.setdefault("command", "python scripts/rl_front.py " + " ".join(sys.argv[1:]))
        rec.setdefault("nominal", "lqr")
        write_two_weight(rec, Path(args.out), args.plot)
        return 0
    if args.gated_front and not args.model:
        raise SystemExit("--gated-front needs --model (the gate and interface come from it)")
    if args.plot and not args.two_weight:
        raise SystemExit("--plot needs --two-weight")
    if args.two_weight:
        return two_weight_main(args)
    # one cache directory per (seed, row): a table cache holds one entry per (policy, trial)
    cache = Path(args.cache) / f"seed{args.seed}"
    if args.gated_front:
        front = {
            q: table_row(args.trials, args.seed, nominal, 0.2, row_cache, args.jobs)
            for q, (nominal, row_cache) in gated_front_nominals(args.model, cache).items()
        }
    else:
        front = {
            q: table_row(args.trials, args.seed, "lqr", q, cache / f"lqr_q{q:g}", args.jobs)
            for q in GAINS
        }
    model = None
    if args.model:
        name = args.model.strip("/").replace("/", "_")  # one cache directory per model
        model = table_row(
            args.trials, args.seed, f"rl:{args.model}", 0.2, cache / f"model_{name}", args.jobs
        )
    lines = [
        f"<!-- generated by: python scripts/rl_front.py --model {args.model or repr('')} "
        f"--trials {args.trials} --seed {args.seed}{' --gated-front' * args.gated_front} -->",
        f"{args.trials} trials, `--seed {args.seed}`, 5 agents, 100 s; each cell "
        "t_mean (s) / h_min, and the trials converged when not all."
        + (" The front is the LQR(q) **with the model's contact gate** (`--gated-front`)."
           if args.gated_front else ""),
        "",
        "| lqr_q | " + " | ".join(f"{q:g}" for q in GAINS) + " |",
        "|---|" + "---|" * len(GAINS),
    ]
    for f in FILTERS:
        cells = []
        for q in GAINS:
            r = front[q][f]
            extra = "" if r["success"] == args.trials else f" ({r['success']}/{args.trials})"
            cells.append(f"{r['t_mean']:.2f} / {r['h_min']:.3f}{extra}")
        lines.append(f"| {LABEL[f]} | " + " | ".join(cells) + " |")
    record: dict = {
        "trials": args.trials,
        "seed": args.seed,
        "front": {f"{q:g}": front[q] for q in GAINS},
    }
    if model is not None:
        record["model"] = {"spec": args.model, **model}
        lines += [
            "",
            f"Model `rl:{args.model}`:",
            "",
            "| filter | converged | t_mean (s) | h_min | fastest LQR gain with h_min at "
            "least as good (else the safest) | its t_mean | margin (s) | bar met |",
            "|---|---:|---:|---:|---:|---:|---:|---|",
        ]
        record["verdict"] = {}
        for f in FILTERS:
            v = verdict(model[f], {q: front[q][f] for q in GAINS}, args.trials)
            record["verdict"][f] = v
            m = model[f]
            ref = f"{v['reference_gain']:g}" + (" (safer than every gain)" * v["safer_than_front"])
            t_ref = f"{v['reference_t_mean']:.2f}"
            margin = "–" if v["margin_s"] is None else f"{v['margin_s']:.2f}"
            lines.append(
                f"| {LABEL[f]} | {m['success']}/{args.trials} | "
                f"{'–' if m['t_mean'] is None else format(m['t_mean'], '.2f')} | "
                f"{m['h_min']:.3f} | {ref} | {t_ref} | {margin} | "
                f"{'yes' if v['meets_bar'] else 'no'} |"
            )
    text = "\n".join(lines) + "\n"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"rl_front_gated_seed{args.seed}" if args.gated_front else "rl_front"
    page = out / f"{stem}.md"
    old = page.read_text() if page.exists() else ""
    if KEEP_MARKER in old and not args.gated_front:
        text += "\n" + old[old.index(KEEP_MARKER) :]
    page.write_text(text)
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1) + "\n")
    print(text)
    return 0


def two_weight_main(args: argparse.Namespace) -> int:
    """``--two-weight``: the (qp, qv) grid, plain or gated, and the model against it."""
    points = two_weight_points(parse_grid(args.qp), parse_grid(args.qv, allow_qp=True))
    cache = Path(args.cache) / f"seed{args.seed}"
    nominal = gated_lqr_nominal(args.model) if args.gated_front else "lqr"
    front = {}
    for k, (qp, qv) in points.items():
        tag = f"lqr_q{qp:g}" if qv is None else f"lqr_q{qp:g}_qv{qv:g}"
        if args.gated_front:
            tag = "gated_" + tag
        front[k] = table_row(args.trials, args.seed, nominal, qp, cache / tag, args.jobs, qv)
    flags = (f"--trials {args.trials} --seed {args.seed} --two-weight --qp {args.qp} "
             f"--qv {args.qv}{' --gated-front' * args.gated_front}")
    record: dict = {
        "command": f"python scripts/rl_front.py --model {args.model or repr('')} {flags}",
        "trials": args.trials, "seed": args.seed, "gated": bool(args.gated_front),
        "nominal": nominal, "front": front,
    }
    if args.model:
        name = args.model.strip("/").replace("/", "_")
        model = table_row(
            args.trials, args.seed, f"rl:{args.model}", 0.2, cache / f"model_{name}", args.jobs
        )
        record["model"] = {"spec": args.model, **model}
        record["verdict"] = {
            f: verdict(model[f], {k: front[k][f] for k in front}, args.trials) for f in FILTERS
        }
    write_two_weight(record, Path(args.out), args.plot)
    return 0


def render_two_weight(record: dict) -> str:
    """The page of a two-weight front record (per filter a qp x qv table, then the verdict)."""
    front, trials = record["front"], record["trials"]
    lines = [
        f"<!-- generated by: {record['command']} -->",
        f"{trials} trials, `--seed {record['seed']}`, 5 agents, 100 s. The two-weight LQR, "
        "Q = diag(qp, qp, qv, qv), R = I (k_p = sqrt(qp), k_v = sqrt(qv + 2 sqrt(qp)))"
        + (f", **with the model's contact gate** (`--gated-front`: nominal "
           f"`{record['nominal']}`)" if record["gated"] else "")
        + ". Each cell t_mean (s) / h_min, and the trials converged when not all; the column "
        "qv = qp is Q = q I4 (the one-weight front).",
    ]
    qps = sorted({k.split("/")[0] for k in front}, key=float)
    qvs = sorted({k.split("/")[1] for k in front if k.split("/")[0] != k.split("/")[1]},
                 key=float)
    cols = [*qvs, "= qp"]
    for f in FILTERS:
        lines += ["", f"{LABEL[f]}:", "", "| qp \\ qv | " + " | ".join(cols) + " |",
                  "|---|" + "---|" * len(cols)]
        for qp in qps:
            cells = []
            for qv in cols:
                r = front.get(f"{qp}/{qp if qv == '= qp' else qv}", {}).get(f)
                if r is None:
                    cells.append("")
                    continue
                extra = "" if r["success"] == trials else f" ({r['success']}/{trials})"
                t = "–" if r["t_mean"] is None else f"{r['t_mean']:.2f}"
                cells.append(f"{t} / {r['h_min']:.3f}{extra}")
            lines.append(f"| {qp} | " + " | ".join(cells) + " |")
    model = record.get("model")
    if model is not None:
        lines += [
            "",
            f"Model `rl:{model['spec']}` against this front (the bar: >= 99 % converged and "
            "t_mean at least 1 s below the reference):",
            "",
            "| filter | converged | t_mean (s) | h_min | fastest qp/qv with h_min at least as good "
            "(else the safest) | its t_mean | margin (s) | bar met |",
            "|---|---:|---:|---:|---:|---:|---:|---|",
        ]
        for f in FILTERS:
            v, m = record["verdict"][f], model[f]
            ref = str(v["reference_gain"]) + " (safer than every point)" * v["safer_than_front"]
            margin = "–" if v["margin_s"] is None else f"{v['margin_s']:.2f}"
            lines.append(
                f"| {LABEL[f]} | {m['success']}/{trials} | "
                f"{'–' if m['t_mean'] is None else format(m['t_mean'], '.2f')} | "
                f"{m['h_min']:.3f} | {ref} | {v['reference_t_mean']:.2f} | {margin} | "
                f"{'yes' if v['meets_bar'] else 'no'} |"
            )
    return "\n".join(lines) + "\n"


def two_weight_summary(out: Path, seeds: list[int], tuning: set[int]) -> str:
    """The model against the plain and the gated two-weight front of every seed (the records
    rl_front_2w_seedS.json and rl_front_2w_gated_seedS.json under ``out``)."""
    lines = [
        "<!-- generated by: python scripts/rl_front.py --summary "
        f"{','.join(map(str, seeds))} --tuning-seeds {','.join(map(str, sorted(tuning)))} "
        "--out docs/results -->",
        "The shipped model against the two-weight LQR front, Q = diag(qp, qp, qv, qv), per seed "
        "and filter: the reference is the fastest grid point whose h_min is at least as good as "
        "the model's (`*`: the model is safer than every point, so the safest point); the bar "
        "is >= 99 % converged and a margin >= 1 s. The per-seed pages list every point.",
        "",
        "| seed | use | filter | model t_mean / h_min | plain front: reference (t_mean / h_min) "
        "| margin (s) | met | gated front: reference (t_mean / h_min) | margin (s) | met |",
        "|---|---|---|---|---|---:|---|---|---:|---|",
    ]
    for seed in seeds:
        recs = {}
        for kind in ("", "_gated"):
            f = out / f"rl_front_2w{kind}_seed{seed}.json"
            recs[kind] = json.loads(f.read_text()) if f.is_file() else None
        for f in FILTERS:
            m = next((r["model"][f] for r in recs.values() if r and "model" in r), None)
            if m is None:
                continue
            cells = [f"{m['t_mean']:.2f} / {m['h_min']:.3f}" + (
                "" if m["success"] == 100 else f" ({m['success']}/100)")]
            for kind in ("", "_gated"):
                r = recs[kind]
                if r is None or "verdict" not in r:
                    cells += ["–", "–", "–"]
                    continue
                v = r["verdict"][f]
                ref = r["front"][str(v["reference_gain"])][f]
                cells += [f"{v['reference_gain']}{'*' * v['safer_than_front']} "
                          f"({ref['t_mean']:.2f} / {ref['h_min']:.3f})",
                          "–" if v["margin_s"] is None else f"{v['margin_s']:.2f}",
                          "yes" if v["meets_bar"] else "**no**"]
            use = "tuning" if seed in tuning else "clean"
            lines.append(f"| {seed} | {use} | {LABEL[f]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


#: ``--plot`` without a path: docs/figures/rl_front_2w[_gated]_seedS.png
DEFAULT_PLOT = "<docs/figures>"


def write_two_weight(record: dict, out: Path, plot: str | None) -> None:
    """rl_front_2w[_gated]_seedS.md/.json under ``out`` (and the figure at ``plot``)."""
    text = render_two_weight(record)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"rl_front_2w{'_gated' * record['gated']}_seed{record['seed']}"
    (out / f"{stem}.md").write_text(text)
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1) + "\n")
    if plot:
        if plot == DEFAULT_PLOT:  # beside the other figures (docs/figures)
            plot = str(Path("docs") / "figures" / f"{stem}.png")
        plot_two_weight(record, Path(plot))
    print(text)


if __name__ == "__main__":
    sys.exit(main())
