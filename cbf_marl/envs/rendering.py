"""Matplotlib drawing of the arena (the look of the paper's Fig. 1), frames and animations.

Only imported by render paths and figure code, so ``import cbf_marl`` does not load matplotlib.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from numpy.typing import ArrayLike, NDArray

from cbf_marl.params import ArenaParams

FloatArray = NDArray[np.float64]

__all__ = [
    "ArenaRenderer",
    "agent_color",
    "draw_arena",
    "save_animation",
    "save_panels_animation",
]

_FIGSIZE = (5.0, 5.0)
_DPI = 100


def agent_color(i: int) -> tuple[float, float, float, float]:
    """Colour of agent i (tab10, cycling)."""
    return matplotlib.colormaps["tab10"](i % 10)


def _as_paths(x: ArrayLike | None, n: int, name: str) -> FloatArray | None:
    """Paths as an array (T, N, 2); accepts an array or a list of (N, 2) snapshots."""
    if x is None:
        return None
    arr = np.asarray(x, dtype=float)
    if arr.size == 0:
        return None
    if arr.ndim != 3 or arr.shape[1:] != (n, 2):
        raise ValueError(f"{name} must have shape (T, {n}, 2), got {arr.shape}")
    return arr


def _near(paths: FloatArray | None, lim: float) -> FloatArray | None:
    """Paths with points far outside the view (|x| > 3 lim) cut out (NaN): the rasterizer
    overflows on huge coordinates, and such segments are off-screen anyway."""
    if paths is None:
        return None
    far = np.abs(paths).max(axis=-1, keepdims=True) > 3.0 * lim
    return np.where(far, np.nan, paths)


def draw_arena(
    ax: Axes,
    params: ArenaParams,
    p: ArrayLike,
    goals: ArrayLike,
    starts: ArrayLike | None = None,
    trails: ArrayLike | None = None,
    future: ArrayLike | None = None,
    title: str | None = None,
    obstacles: ArrayLike | None = None,
    rings: bool = True,
) -> Axes:
    """Draw the arena circle, the agents to scale, their goals, starts and paths on ``ax``,
    the static obstacles (grey discs), and red rings around agents in contact (centre distance
    < 2 r0) and obstacles being touched (|p_i - c_k| < r0 + rho_k), with a legend line.

    Args:
        ax: matplotlib axes (cleared first).
        params: arena parameters (R0, r0).
        p: current positions, shape (N, 2).
        goals: goals, shape (N, 2), drawn as x markers.
        starts: start positions, shape (N, 2), drawn as small hollow circles.
        trails: past paths, solid lines: shape (T, N, 2) or a list of T (N, 2) snapshots.
        future: future paths, dashed, same format.
        title: axes title.
        obstacles: static obstacles, shape (M, 3) rows [x, y, radius] (None: none).
        rings: draw the red contact rings.

    Returns:
        ax.
    """
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"p must have shape (N, 2), got {p.shape}")
    n = p.shape[0]
    goals = np.asarray(goals, dtype=float)
    if goals.shape != (n, 2):
        raise ValueError(f"goals must have shape ({n}, 2), got {goals.shape}")
    R0, r0 = params.arena_radius, params.agent_radius
    ax.clear()
    ax.add_patch(Circle((0.0, 0.0), R0, fill=False, color="black", lw=1.5, zorder=1))
    trail_paths = _as_paths(trails, n, "trails")
    future_paths = _as_paths(future, n, "future")
    if starts is not None:
        starts = np.asarray(starts, dtype=float)
        if starts.shape != (n, 2):
            raise ValueError(f"starts must have shape ({n}, 2), got {starts.shape}")
    lim = 1.05 * R0
    trail_paths, future_paths = _near(trail_paths, lim), _near(future_paths, lim)
    for i in range(n):
        c = agent_color(i)
        if trail_paths is not None and len(trail_paths) > 1:
            ax.plot(trail_paths[:, i, 0], trail_paths[:, i, 1], "-", color=c, lw=1.2, zorder=2)
        if future_paths is not None and len(future_paths) > 1:
            ax.plot(future_paths[:, i, 0], future_paths[:, i, 1], "--", color=c, lw=1.0, zorder=2)
        if starts is not None:
            ax.plot(*starts[i], "o", mfc="none", mec=c, ms=5, zorder=3)
        ax.plot(*goals[i], "x", color=c, ms=8, mew=2, zorder=3)
        if np.abs(p[i]).max() <= lim + r0:
            ax.add_patch(Circle(tuple(p[i]), r0, fc=(*c[:3], 0.35), ec=c, lw=1.5, zorder=4))
            ax.text(p[i, 0], p[i, 1], str(i), ha="center", va="center", fontsize=8, zorder=5)
        else:  # out of view (the wall is soft): a triangle on the frame, pointing at the agent
            edge = p[i] * (0.97 * lim / np.abs(p[i]).max())
            ang = np.degrees(np.arctan2(p[i, 1], p[i, 0])) - 90.0
            ax.plot(*edge, marker=(3, 0, ang), color=c, ms=10, zorder=5, ls="none")
    obst = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, float).reshape(-1, 3)
    for x, y, rho in obst:
        ax.add_patch(Circle((x, y), rho, fc="0.6", ec="0.3", lw=1.0, zorder=3))
    if rings:
        _contact_rings(ax, p, r0, obst)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    if title:
        ax.set_title(title)
    return ax


#: overlap (in length units) below which the rings ignore a contact: the sample-time error of
#: the good filters (h ~ -0.01, an overlap of ~0.001) is not drawn as a collision
CONTACT_TOL = 0.01


def _contact_rings(ax: Axes, p: FloatArray, r0: float, obstacles: FloatArray) -> int:
    """Red rings around agents in contact and obstacles being touched (overlap more than
    :data:`CONTACT_TOL`); returns how many."""
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    agents = np.flatnonzero((d < 2.0 * r0 - CONTACT_TOL).any(axis=1))
    touched = np.zeros(0, dtype=np.intp)
    if len(obstacles):
        dc = np.linalg.norm(p[:, None, :] - obstacles[None, :, :2], axis=2)
        hit = dc < r0 + obstacles[:, 2] - CONTACT_TOL
        touched = np.flatnonzero(hit.any(axis=0))
        agents = np.union1d(agents, np.flatnonzero(hit.any(axis=1)))
    for i in agents:
        ax.add_patch(Circle(tuple(p[i]), r0 * 1.12, fill=False, ec="red", lw=2.0, zorder=6))
    for k in touched:
        x, y, rho = obstacles[k]
        ax.add_patch(Circle((x, y), rho * 1.15 + 0.1, fill=False, ec="red", lw=2.0, zorder=6))
    if agents.size:
        ax.text(
            0.01,
            0.01,
            "red rings: in contact",
            transform=ax.transAxes,
            fontsize=7,
            color="red",
            va="bottom",
            zorder=7,
        )
    return int(agents.size + touched.size)


def _new_agg_figure() -> tuple[Figure, FigureCanvasAgg]:
    fig = Figure(figsize=_FIGSIZE, dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    return fig, canvas


def _canvas_rgb(canvas: FigureCanvasAgg) -> NDArray[np.uint8]:
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _interactive_backend() -> bool:
    """True when pyplot's backend can open windows."""
    import matplotlib.pyplot as plt  # noqa: F401  importing pyplot resolves the backend

    backend = matplotlib.get_backend().lower()
    try:  # the backend registry of matplotlib >= 3.9
        from matplotlib.backends import BackendFilter, backend_registry

        non_interactive = set(backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE))
    except ImportError:  # matplotlib < 3.9
        from matplotlib import rcsetup  # its older list of backends

        non_interactive = set(vars(rcsetup).get("non_interactive_bk", ()))
    return backend not in non_interactive and "inline" not in backend


class ArenaRenderer:
    """The env's drawing surface: an Agg figure for frames, a pyplot window for ``human``."""

    def __init__(self, params: ArenaParams, human: bool = False) -> None:
        self.params = params
        self.human = human
        self._fig: Any = None
        self._canvas: Any = None
        self._ax: Any = None
        self._plt: Any = None
        self._headless = False

    def _draw(self, p, goals, starts, trails, title, obstacles=None) -> None:
        draw_arena(self._ax, self.params, p, goals, starts, trails or None, None, title, obstacles)

    def frame(self, p, goals, starts, trails, title=None, obstacles=None) -> NDArray[np.uint8]:
        """Draw and return a uint8 (H, W, 3) RGB frame."""
        if self._fig is None:
            self._fig, self._canvas = _new_agg_figure()
            self._ax = self._fig.add_subplot(111)
        self._draw(p, goals, starts, trails, title, obstacles)
        return _canvas_rgb(self._canvas)

    def show(self, p, goals, starts, trails, title=None, fps: float = 20.0, obstacles=None) -> bool:
        """Draw in a pyplot window; False (and no drawing) when there is no display."""
        if self._headless:
            return False
        if self._fig is None:
            if not _interactive_backend():
                self._headless = True
                return False
            import matplotlib.pyplot as plt  # only for a window (the human render mode)

            self._plt = plt
            self._fig = plt.figure(figsize=_FIGSIZE, dpi=_DPI)
            self._ax = self._fig.add_subplot(111)
            plt.ion()
        self._draw(p, goals, starts, trails, title, obstacles)
        self._fig.canvas.draw_idle()
        self._plt.pause(1.0 / fps)
        return True

    def close(self) -> None:
        if self._plt is not None and self._fig is not None:
            self._plt.close(self._fig)
        self._fig = self._canvas = self._ax = self._plt = None


def save_animation(
    trajectory: ArrayLike,
    goals: ArrayLike,
    starts: ArrayLike | None,
    params: ArenaParams,
    path: str | Path,
    fps: int = 20,
    stride: int = 1,
    show_future: bool = True,
    policy: str | None = None,
    obstacles: ArrayLike | None = None,
    dpi: int = _DPI,
) -> Path:
    """Write an animation of a trajectory: a GIF (PillowWriter), or an MP4 when ``path`` ends
    in ``.mp4`` and ffmpeg is installed.

    Args:
        trajectory: positions over time, shape (T, N, 2) (T >= 1).
        goals: goals, shape (N, 2).
        starts: starts, shape (N, 2), or None (then ``trajectory[0]``).
        params: arena parameters (R0, r0, dt for the time stamps).
        path: output file, ``.gif`` or ``.mp4``.
        fps: frames per second of the file.
        stride: draw every ``stride``-th step (the last step is always drawn).
        show_future: also draw each agent's future path dashed (the paper's Fig. 1).
        policy: the label every frame's title starts with (the policy's name).
        obstacles: static obstacles, shape (M, 3) rows [x, y, radius].
        dpi: resolution (the figure is 5 x 5 inches: 100 -> 500 x 500 pixels).

    Every frame's title reads ``"POLICY: t = 4.40 s (playback 4x)"``, with playback speed
    ``stride dt fps`` times real time; agents in contact and touched obstacles are ringed red.

    Returns:
        The path written.
    """
    return save_panels_animation(
        [(policy, trajectory)], goals, starts, params, path, fps, stride, show_future,
        obstacles, dpi,
    )


def save_panels_animation(
    panels: Sequence[tuple[str | None, ArrayLike]],
    goals: ArrayLike,
    starts: ArrayLike | None,
    params: ArenaParams,
    path: str | Path,
    fps: int = 20,
    stride: int = 1,
    show_future: bool = True,
    obstacles: ArrayLike | None = None,
    dpi: int = _DPI,
) -> Path:
    """:func:`save_animation` of several runs of the same scenario side by side, one panel per
    ``(label, trajectory)`` (e.g. a learned nominal next to the LQR on the same trial). The
    panels share the clock; a run that ends earlier (it converged) holds its last frame, its
    title saying when it stopped. Arguments as :func:`save_animation`'s (``starts=None``: the
    first panel's ``trajectory[0]``)."""
    from matplotlib.animation import FFMpegWriter, PillowWriter  # only when saving a video

    if not panels:
        raise ValueError("panels must hold at least one (label, trajectory)")
    trajs = [np.asarray(t, dtype=float) for _, t in panels]
    for traj in trajs:
        if traj.ndim != 3 or traj.shape[2] != 2 or traj.shape[0] < 1:
            raise ValueError(f"trajectory must have shape (T, N, 2) with T >= 1, got {traj.shape}")
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
    if not (isinstance(fps, (int, float)) and fps > 0):
        raise ValueError(f"fps must be > 0, got {fps!r}")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        writer: Any = PillowWriter(fps=fps)
    elif suffix == ".mp4":
        if shutil.which("ffmpeg") is None:
            raise ValueError(
                f"cannot write {path}: MP4 needs ffmpeg, which is not on PATH; "
                "install ffmpeg or use a .gif path"
            )
        writer = FFMpegWriter(fps=fps)
    else:
        raise ValueError(f"path must end in .gif or .mp4, got {str(path)!r}")
    starts = trajs[0][0] if starts is None else starts
    T = max(traj.shape[0] for traj in trajs)
    frames = list(range(0, T, stride))
    if frames[-1] != T - 1:
        frames.append(T - 1)
    fig, _canvas = _new_agg_figure()
    fig.set_size_inches(_FIGSIZE[0] * len(trajs), _FIGSIZE[1])
    axes = [fig.add_subplot(1, len(trajs), j + 1) for j in range(len(trajs))]
    path.parent.mkdir(parents=True, exist_ok=True)
    speed = stride * params.dt * fps
    with writer.saving(fig, str(path), dpi=dpi):
        for k in frames:
            for ax, (policy, _), traj in zip(axes, panels, trajs, strict=True):
                kk = min(k, traj.shape[0] - 1)  # a finished run holds its last frame
                label = f"{policy}: " if policy else ""
                when = (f"stopped at t = {kk * params.dt:.2f} s" if kk < k
                        else f"t = {kk * params.dt:.2f} s (playback {speed:g}x)")
                draw_arena(
                    ax,
                    params,
                    traj[kk],
                    goals,
                    starts,
                    trails=traj[: kk + 1],
                    future=traj[kk:] if show_future else None,
                    title=label + when,
                    obstacles=obstacles,
                )
            writer.grab_frame()
    return path
