"""Pictures of the named scenes (issue 13): a Fig. 1-style snapshot and a GIF per scene.

Both re-simulate trial ``trial`` of a scene's seeded perturbations (the very trial
``cbf-marl table --scene NAME --seed SEED`` runs) under a policy and draw the obstacles, red
rings around agents in contact and obstacles being touched, and a title naming the policy, the
time and (GIFs) the playback speed. Matplotlib is imported by the drawing functions only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from cbf_marl.montecarlo.trial import TrialResult, run_trial
from cbf_marl.params import ArenaParams, scaled_params
from cbf_marl.policies.deadlock import deadlock_enabled
from cbf_marl.policies.spec import row_label
from cbf_marl.scenarios import Scenario
from cbf_marl.scenes import scene_trials


def scene_run(
    name: str,
    n_agents: int,
    policy: str = "pcca",
    seed: int = 0,
    trial: int = 0,
    jitter: float | None = None,
    nominal: str = "lqr",
    **policy_options: Any,
) -> tuple[TrialResult, Scenario, ArenaParams]:
    """(recorded TrialResult, Scenario, params) of trial ``trial`` of a scene table."""
    params = replace(scaled_params(n_agents), barrier_margin=0.0)
    sc = scene_trials(name, trial + 1, seed, params, n_agents, jitter)[trial]
    res = run_trial(policy, sc, params, nominal=nominal, record=True, **policy_options)
    return res, sc, params


def policy_label(policy: str, policy_options: dict[str, Any]) -> str:
    """``"PCCA"``, ``"PCCA + deadlock res."``."""
    label = row_label(policy)
    on = deadlock_enabled(policy_options.get("deadlock_resolution"))
    return label + " + deadlock res." if on else label


def scene_snapshot(
    name: str,
    n_agents: int,
    policy: str = "pcca",
    seed: int = 0,
    trial: int = 0,
    at: float = 0.35,
    **policy_options: Any,
) -> Any:
    """Fig. 1-style snapshot at fraction ``at`` of the run: paths so far solid, the rest dashed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # matplotlib: figures only
    from matplotlib.figure import Figure

    from cbf_marl.envs.rendering import draw_arena  # imports matplotlib

    res, sc, params = scene_run(name, n_agents, policy, seed, trial, **policy_options)
    p = res.trajectory()[0]
    k = int(round(at * (len(p) - 1)))
    fig = Figure(figsize=(5.0, 5.3), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    outcome = (f"all at their goals at {res.converge_time:.1f} s" if res.converged
               else f"not converged in {params.horizon:g} s")
    draw_arena(ax, params, p[k], sc.goals, sc.starts, trails=p[: k + 1], future=p[k:],
               title=f"{policy_label(policy, policy_options)}, {name} (N = {n_agents}): "
               f"t = {k * params.dt:.1f} s\n{outcome}", obstacles=sc.obstacles)
    return fig


def scene_gif(
    name: str,
    n_agents: int,
    path: str | Path,
    policy: str = "pcca",
    seed: int = 0,
    trial: int = 0,
    stride: int = 10,
    fps: int = 8,
    max_time: float | None = 40.0,
    dpi: int = 50,
    jitter: float | None = None,
    nominal: str = "lqr",
    **policy_options: Any,
) -> Path:
    """A GIF of the trial: ``stride`` steps per frame at ``fps`` (playback ``stride dt fps``
    times real time: 4x by default), cut at ``max_time`` seconds (None: the whole run)."""
    from cbf_marl.envs.rendering import save_animation  # imports matplotlib

    res, sc, params = scene_run(name, n_agents, policy, seed, trial, jitter, nominal,
                                **policy_options)
    traj = res.trajectory()[0]
    if max_time is not None:
        traj = traj[: int(round(max_time / params.dt)) + 1]
    label = policy_label(policy, policy_options)
    if nominal != "lqr":
        label += f", {nominal} nominal"
    return save_animation(traj, sc.goals, sc.starts, params, path, fps=fps, stride=stride,
                          policy=label, obstacles=sc.obstacles, dpi=dpi)


def write_scene_pictures(
    scenes: Sequence[str], n_agents: int, out_dir: str | Path, seed: int = 0
) -> list[Path]:
    """Per scene: ``<scene>_pcca.png`` (snapshot) and ``<scene>_pcca.gif`` under PCCA; and the
    exact (unperturbed) swap without and with deadlock resolution: ``swap_exact_pcca.gif``,
    ``swap_exact_pcca_dr.gif``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in scenes:
        fig = scene_snapshot(name, n_agents, "pcca", seed)
        png = out / f"{name}_pcca.png"
        fig.savefig(png, dpi=100, bbox_inches="tight")
        paths.append(png)
        paths.append(scene_gif(name, n_agents, out / f"{name}_pcca.gif", "pcca", seed))
    for dr, suffix in ((False, ""), (True, "_dr")):
        paths.append(scene_gif("swap", n_agents, out / f"swap_exact_pcca{suffix}.gif", "pcca",
                               seed, jitter=0.0, deadlock_resolution=dr))
    return paths
