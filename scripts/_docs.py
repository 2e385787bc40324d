"""Helpers of the scripts that refresh tables in the docs (not part of the library).

``replace_section`` rewrites the text between ``<!-- name:begin -->`` and ``<!-- name:end -->``
of a Markdown file; ``fmt`` formats a table cell. Scripts import them as ``from _docs import
...`` (``python scripts/X.py`` puts this directory on ``sys.path``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl.montecarlo.report import atomic_write_text


def replace_section(path: str | Path, name: str, text: str) -> Path:
    """Put ``text`` between ``<!-- name:begin -->`` and ``<!-- name:end -->`` in a Markdown file
    (appended with the markers when absent), so a script can refresh its table in place."""
    path = Path(path)
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    doc = path.read_text(encoding="utf-8") if path.is_file() else ""
    block = f"{begin}\n{text.rstrip()}\n{end}"
    if begin in doc and end in doc:
        head, rest = doc.split(begin, 1)
        _, tail = rest.split(end, 1)
        doc = head + block + tail
    else:
        doc = (doc.rstrip() + "\n\n" if doc.strip() else "") + block + "\n"
    return atomic_write_text(path, doc)


def fmt(x: Any, digits: int = 3) -> str:
    """A Markdown cell: – for None, integers as is, floats with ``digits`` decimals."""
    if x is None:
        return "–"
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if x != 0 and abs(x) < 0.5 * 10**-digits:
        return f"{x:.1e}"
    return f"{x:.{digits}f}"


def finish_front_axes(ax: Any, title: str) -> None:
    """The axes of a t_mean-against-h_min front plot (rl_front.py, safe_rl_table.py)."""
    ax.set_title(title)
    ax.set_xlabel("h_min (worst overlap over the trials; right is safer)")
    ax.set_ylabel("mean convergence time (s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")


def save_figure(fig: Any, path: Path) -> None:
    """Lay out, write (110 dpi, parent folders made) and close a matplotlib figure."""
    import matplotlib.pyplot as plt  # optional dependency (plots only)

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
