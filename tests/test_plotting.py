"""Figures 1-5 and the animate command, from a tiny table run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbf_marl.cli import main
from cbf_marl.plotting import FIGURE_NAMES

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny")
    rc = main(["table", "--trials", "2", "--horizon", "3", "--policies", "centralized,pcca",
               "--jobs", "1", "--no-progress", "--out", str(out)])
    assert rc == 0
    return out


def test_figures_command_writes_every_figure(tiny_run, tmp_path):
    out = tmp_path / "figs"
    assert main(["figures", "--from", str(tiny_run), "--out", str(out)]) == 0
    for name in FIGURE_NAMES:
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == PNG_MAGIC
        assert (out / f"{name}.pdf").read_bytes()[:4] == b"%PDF"
    assert not list(out.glob(".*"))  # no temporary files left behind


def test_figures_without_a_table_run_is_a_one_line_error(tmp_path, capsys):
    assert main(["figures", "--from", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "cbf-marl table" in err


def test_animate_writes_a_gif(tiny_run, tmp_path, capsys):
    gif = tmp_path / "a.gif"
    rc = main(["animate", "--policy", "pcca", "--trial", "1", "--horizon", "1.5",
               "--stride", "10", "--out", str(gif)])
    assert rc == 0
    assert gif.read_bytes()[:3] == b"GIF"
    # Table II margins are read from the table run
    gif2 = tmp_path / "b.gif"
    rc = main(["animate", "--policy", "centralized", "--trial", "0", "--table", "2",
               "--from", str(tiny_run), "--horizon", "1", "--stride", "10", "--out", str(gif2)])
    assert rc == 0 and gif2.is_file()
    assert "margin" in capsys.readouterr().out


def test_animate_vs_draws_two_nominals_on_the_same_trial(tmp_path, capsys):
    from PIL import Image

    gif = tmp_path / "vs.gif"
    rc = main(["animate", "--policy", "pcca", "--trial", "0", "--horizon", "1", "--stride",
               "10", "--nominal", "lqr", "--vs", "lqr", "--param", "lqr_q=2", "--out", str(gif)])
    assert rc == 0
    with Image.open(gif) as im:
        assert im.size[0] == 2 * im.size[1]
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 and all("nominal lqr" in line for line in out)
    assert main(["animate", "--param", "lqr_q=x", "--out", str(tmp_path / "x.gif")]) == 2
    assert "lqr_q" in capsys.readouterr().err


def test_animate_bad_policy(capsys):
    assert main(["animate", "--policy", "warp"]) == 2
    assert "unknown policy" in capsys.readouterr().err


def test_figs_2_3_integer_ticks_and_separate_no_converge_markers():
    import matplotlib

    matplotlib.use("Agg")
    from cbf_marl.plotting import fig2_convergence, fig3_hmin

    recs = [
        {"table": 1, "policy": p, "trial": k, "converge_time": t, "h_min": -0.1 * k}
        for p, times in (("df", [None, 12.0, 20.0]), ("dr", [None, None, 15.0]))
        for k, t in enumerate(times)
    ]
    fig = fig2_convergence(recs, ["df", "dr"], horizon=100.0)
    ax = fig.axes[0]
    fig.canvas.draw()
    ticks = [t for t in ax.get_xticks() if 1 <= t <= 3]
    assert ticks and all(float(t).is_integer() for t in ticks)
    # trial 0 failed under both: their x markers sit at different heights
    marks = [ln for ln in ax.lines if ln.get_marker() == "x"]
    assert len(marks) == 2
    ys = [set(np.round(ln.get_ydata(), 6)) for ln in marks]
    assert ys[0].isdisjoint(ys[1]) and min(min(y) for y in ys) > 100.0
    ax3 = fig3_hmin(recs, ["df", "dr"]).axes[0]
    ax3.figure.canvas.draw()
    assert all(float(t).is_integer() for t in ax3.get_xticks())
