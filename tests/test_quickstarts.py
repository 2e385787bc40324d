"""The quick starts of README.md and docs/env.md run verbatim, from any directory."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def python_blocks(doc: str, heading: str) -> list[str]:
    """The ```python blocks of the section ``heading`` (up to the next heading of its level)."""
    text = (ROOT / doc).read_text()
    level = heading.split(" ")[0]
    start = text.index(heading + "\n")
    nxt = re.search(rf"^{level} ", text[start + len(heading) :], flags=re.M)
    section = text[start : start + len(heading) + (nxt.start() if nxt else len(text))]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


CASES = [
    ("README.md", "## Quick start"),
    ("docs/env.md", "## Quick start"),
    ("docs/env.md", "## The RL-ready variant (`arena_rl_v0`)"),
    ("docs/env.md", "## Vectorised env"),
]


@pytest.mark.parametrize(("doc", "heading"), CASES)
def test_quick_start_runs_verbatim(doc, heading, tmp_path):
    blocks = python_blocks(doc, heading)
    assert blocks, f"no python block under {heading!r} in {doc}"
    for code in blocks:
        subprocess.run(
            [sys.executable, "-c", code],
            cwd=tmp_path,  # not the repository: imports must come from the installed package
            check=True,
            capture_output=True,
            text=True,
            timeout=300,
        )


def test_readme_quick_start_lists_the_real_info_keys():
    from cbf_marl.envs.infos import ARENA_INFO_KEYS

    code = python_blocks("README.md", "## Quick start")[0]
    comment = " ".join(line for line in code.splitlines() if line.startswith("#"))
    listed = set(re.findall(r"[a-z_]+", comment.split("infos are flat numbers:")[1]))
    assert set(ARENA_INFO_KEYS) <= listed


def test_docs_env_md_documents_every_info_key():
    from cbf_marl.envs.infos import ARENA_INFO_KEYS, SHIELD_INFO_KEYS

    text = (ROOT / "docs/env.md").read_text()
    rows = set(re.findall(r"^\| `([a-z_]+)` +\|", text, flags=re.M))
    assert set(ARENA_INFO_KEYS) | set(SHIELD_INFO_KEYS) <= rows
