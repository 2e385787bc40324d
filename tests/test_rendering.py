"""Rendering: rgb_array frames, headless human mode, draw_arena, animations, the demo command."""

from __future__ import annotations

import warnings

import matplotlib

matplotlib.use("Agg")  # headless, whatever the machine has

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from PIL import Image  # noqa: E402

from cbf_marl.cli import main  # noqa: E402
from cbf_marl.envs import rendering  # noqa: E402
from cbf_marl.envs.arena import ArenaEnv  # noqa: E402
from cbf_marl.envs.rendering import (  # noqa: E402
    agent_color,
    draw_arena,
    save_animation,
    save_panels_animation,
)
from cbf_marl.params import ArenaParams  # noqa: E402


def test_rgb_array_frame():
    env = ArenaEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 100
    # not blank: white background plus the arena, and every agent's colour somewhere
    assert (frame < 250).any(axis=2).mean() > 0.02
    for i in range(5):
        c = np.array(agent_color(i)[:3]) * 255
        assert (np.abs(frame.astype(float) - c).max(axis=2) < 8).any(), f"agent {i} not drawn"
    for _ in range(10):
        env.step({a: np.array([5.0, 5.0]) for a in env.agents})
    frame2 = env.render()
    assert frame2.shape == frame.shape and not np.array_equal(frame, frame2)
    assert env.trajectory().shape == (11, 5, 2)
    env.close()


def test_no_history_without_render_mode():
    env = ArenaEnv()
    env.reset(seed=0)
    env.step_accelerations(np.zeros((5, 2)))
    with pytest.raises(RuntimeError, match="render_mode"):
        env.trajectory()
    with pytest.warns(UserWarning, match="without a render_mode"):
        assert env.render() is None


def test_human_mode_headless_warns_once():
    env = ArenaEnv(render_mode="human", max_cycles=5)
    with pytest.warns(UserWarning, match="interactive matplotlib backend") as rec:
        env.reset(seed=0)
        for _ in range(3):
            env.step_accelerations(np.zeros((5, 2)))
        assert env.render() is None
    assert sum("interactive matplotlib backend" in str(w.message) for w in rec) == 1
    env.close()


def test_draw_arena_with_paths():
    params = ArenaParams()
    traj = np.cumsum(np.random.default_rng(0).normal(scale=0.1, size=(30, 5, 2)), axis=0)
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    draw_arena(ax, params, traj[10], traj[-1], traj[0], traj[:11], traj[10:], title="snap",
               rings=False)
    assert ax.get_title() == "snap"
    assert len(ax.lines) == 5 * 4  # trail, future, start, goal per agent
    assert len(ax.patches) == 1 + 5  # arena + agents
    assert ax.patches[1].radius == params.agent_radius  # agents to scale
    assert ax.patches[0].radius == params.arena_radius
    with pytest.raises(ValueError, match="goals"):
        draw_arena(ax, params, traj[0], traj[0][:3])
    with pytest.raises(ValueError, match="trails"):
        draw_arena(ax, params, traj[0], traj[0], trails=traj[:, :3])


def test_save_animation_gif(tmp_path):
    params = ArenaParams()
    traj = np.linspace(0, 1, 7)[:, None, None] * np.ones((1, 5, 2)) + np.arange(5)[None, :, None]
    out = save_animation(traj, traj[-1], None, params, tmp_path / "a.gif", fps=10, stride=3)
    assert out.stat().st_size > 1000
    assert out.read_bytes()[:4] == b"GIF8"
    with Image.open(out) as im:
        assert im.n_frames == 3  # steps 0, 3, 6


def test_panels_animation_side_by_side_and_the_shorter_run_holds(tmp_path):
    params = ArenaParams()
    long = np.linspace(0, 1, 7)[:, None, None] * np.ones((1, 3, 2)) + np.arange(3)[None, :, None]
    short = long[:4]
    out = save_panels_animation([("A", long), ("B", short)], long[-1], None, params,
                                tmp_path / "p.gif", fps=10, stride=3)
    with Image.open(out) as im:
        assert im.n_frames == 3  # the longer run's steps 0, 3, 6
        assert im.size[0] == 2 * im.size[1]  # two square panels
    with pytest.raises(ValueError, match="panels"):
        save_panels_animation([], long[-1], None, params, tmp_path / "q.gif")
    with pytest.raises(ValueError, match="trajectory"):
        save_panels_animation([("A", long), ("B", long[0])], long[-1], None, params,
                              tmp_path / "q.gif")


def test_save_animation_errors(tmp_path, monkeypatch):
    params = ArenaParams()
    traj = np.zeros((3, 2, 2))
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        save_animation(traj, traj[0], None, params, tmp_path / "a.avi")
    with pytest.raises(ValueError, match="stride"):
        save_animation(traj, traj[0], None, params, tmp_path / "a.gif", stride=0)
    with pytest.raises(ValueError, match="trajectory"):
        save_animation(traj[0], traj[0], None, params, tmp_path / "a.gif")
    monkeypatch.setattr(rendering.shutil, "which", lambda name: None)
    with pytest.raises(ValueError, match="ffmpeg"):
        save_animation(traj, traj[0], None, params, tmp_path / "a.mp4")


def test_demo_command_writes_gif(tmp_path, capsys):
    out = tmp_path / "demo.gif"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rc = main(["demo", "--seed", "1", "--out", str(out), "--steps", "12", "--stride", "6"])
    assert rc == 0 and out.stat().st_size > 0
    text = capsys.readouterr().out
    assert str(out) in text and "h_min" in text and "not converged after 0.60 s" in text
    assert main(["demo", "--out", str(tmp_path / "x.gif"), "--stride", "0"]) == 2


def _red_rings(ax):
    return [pt for pt in ax.patches if not pt.get_fill() and pt.get_edgecolor()[:3] == (1, 0, 0)]


def test_draw_arena_rings_contacts_and_touched_obstacles():
    params = ArenaParams()
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    p = np.array([[0.0, 0.0], [3.0, 0.0], [-6.0, 6.0], [6.0, -6.0]])  # 0-1 overlap (3 < 4)
    obst = np.array([[-6.0, 3.5, 1.0], [0.0, 8.0, 1.0]])  # agent 2 touches obstacle 0
    draw_arena(ax, params, p, p, obstacles=obst)
    rings = _red_rings(ax)
    assert len(rings) == 3 + 1  # agents 0, 1, 2 and obstacle 0
    assert any("in contact" in t.get_text() for t in ax.texts)
    draw_arena(ax, params, np.array([[-5.0, 0.0], [5.0, 0.0]]), np.zeros((2, 2)), obstacles=obst)
    assert not _red_rings(ax)  # apart: no rings, no legend line
    assert not any("in contact" in t.get_text() for t in ax.texts)
    assert sum(pt.radius == 1.0 and pt.get_fill() for pt in ax.patches) == 2  # the obstacles


def test_animation_and_render_titles_name_policy_time_and_speed(tmp_path, monkeypatch):
    from cbf_marl.shield import shielded_env

    titles = []
    real = rendering.draw_arena

    def spy(ax, *a, **k):
        out = real(ax, *a, **k)
        titles.append(ax.get_title())
        return out

    monkeypatch.setattr(rendering, "draw_arena", spy)
    params = ArenaParams()
    traj = np.zeros((9, 2, 2)) + np.array([[-5.0, 0.0], [5.0, 0.0]])
    save_animation(traj, traj[0], None, params, tmp_path / "a.gif", fps=10, stride=4,
                   policy="PCCA")
    assert titles[0] == "PCCA: t = 0.00 s (playback 2x)"  # 4 steps of 0.05 s per frame, 10 fps
    env = shielded_env("pcca", render_mode="rgb_array")
    env.reset(seed=0)
    env.unwrapped.render()
    assert titles[-1] == "PCCA: t = 0.00 s (playback 1x at 20 fps)"
