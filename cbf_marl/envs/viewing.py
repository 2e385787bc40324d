"""The arena's render(), trajectory() and close(): a mixin of :class:`ArenaEnv`.

matplotlib is imported only when a frame is drawn (:mod:`cbf_marl.envs.rendering`).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class RenderMixin:
    """Rendering of an env with ``params``, ``p``, ``goals``, ``starts``, ``scenario``, ``time``,
    ``render_mode``, ``render_label``, ``metadata`` and the recorded ``_history``."""

    render_mode: str | None
    render_label: str
    metadata: dict[str, Any]
    params: Any
    p: FloatArray
    goals: FloatArray
    starts: FloatArray
    scenario: Any
    _started: bool
    _history: list[FloatArray]
    _renderer: Any
    _warned_headless: bool

    @property
    def time(self) -> float:  # pragma: no cover - ArenaEnv defines it
        raise NotImplementedError

    def trajectory(self) -> FloatArray:
        """Positions so far, shape (num_steps + 1, N, 2); recorded only when rendering."""
        if not self._history:
            raise RuntimeError("positions are recorded only when render_mode is set")
        return np.stack(self._history)

    def render(self) -> NDArray[np.uint8] | None:  # type: ignore[override]
        """``"rgb_array"``: a uint8 (H, W, 3) frame; ``"human"``: draw in a window, return None."""
        if self.render_mode is None:
            warnings.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or "
                "'human' to the constructor",
                stacklevel=2,
            )
            return None
        if not self._started:
            raise RuntimeError("call reset() before render()")
        from cbf_marl.envs.rendering import ArenaRenderer  # matplotlib, only when rendering

        if self._renderer is None:
            self._renderer = ArenaRenderer(self.params, human=self.render_mode == "human")
        fps = self.metadata["render_fps"]
        speed = fps * self.params.dt  # one frame per step, played at render_fps
        title = f"{self.render_label}: t = {self.time:.2f} s (playback {speed:g}x at {fps} fps)"
        obst = self.scenario.obstacles
        if self.render_mode == "rgb_array":
            return self._renderer.frame(self.p, self.goals, self.starts, self._history, title, obst)
        shown = self._renderer.show(
            self.p, self.goals, self.starts, self._history, title, fps, obst
        )
        if not shown and not self._warned_headless:
            self._warned_headless = True
            warnings.warn(
                "render_mode='human' needs an interactive matplotlib backend and a display; "
                "none is available, so nothing is shown (use render_mode='rgb_array')",
                stacklevel=2,
            )
        return None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
