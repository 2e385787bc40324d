"""The repository's hygiene: no tracked file holds an absolute path of a build machine, and every
relative link of README.md and docs/ leads to a file, and to a heading, that exists on GitHub.

(``mkdocs build --strict`` checks the links between the docs pages for the site; the README is
not part of the site, so its links into docs/ are checked here, with GitHub's anchors.)
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: a path under a build machine's top-level folders, not inside a longer name (``a/tmp/`` or
#: ``x.tmp/`` are fine); the same pattern as the project's before-stop hook
MACHINE_PATH = re.compile(r"(^|[^A-Za-z0-9_.])/(work|tmp|root|home|farm)/")
URL = re.compile(r"[a-z][a-z0-9+.-]*://\S*")
BINARY_SUFFIXES = {".png", ".gif", ".jpg", ".jpeg", ".pdf", ".zip", ".pt", ".pkl", ".npz"}


def machine_paths(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line with an absolute machine path outside a URL."""
    return [
        (n, line)
        for n, line in enumerate(text.splitlines(), 1)
        if MACHINE_PATH.search(URL.sub("", line))
    ]


def tracked_files() -> list[Path]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, check=True, capture_output=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [ROOT / p for p in out.decode().split("\0") if p]


def text_of(path: Path) -> str | None:
    """The file's text, or None for a binary (or missing) file."""
    if path.suffix.lower() in BINARY_SUFFIXES or not path.is_file():
        return None
    data = path.read_bytes()
    if b"\0" in data[:8192]:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def test_machine_paths_are_found_outside_urls_only():
    assert machine_paths("cmp DIR/table1.csv /wo" "rk/ref/tables/table1.csv") == [
        (1, "cmp DIR/table1.csv /wo" "rk/ref/tables/table1.csv")
    ]
    assert machine_paths('ok\n  "/ro' 'ot/.pyenv/bin/cbf-marl",') == [
        (2, '  "/ro' 'ot/.pyenv/bin/cbf-marl",')
    ]
    assert machine_paths("--out /t" "mp/x.md") and machine_paths("/ho" "me/u/x")
    assert not machine_paths("https://example.org/t" "mp/x and http://h/ho" "me/y")
    assert not machine_paths("results/t" "mp/x, my.t" "mp/y, /usr/bin/time, docs/results/")


def test_no_tracked_file_holds_a_machine_path():
    found = []
    for path in tracked_files():
        text = text_of(path)
        if text is not None:
            rel = path.relative_to(ROOT).as_posix()
            found += [f"{rel}:{n}: {line.strip()[:120]}" for n, line in machine_paths(text)]
    assert not found, "absolute machine paths (use repo-relative paths or a placeholder):\n" + (
        "\n".join(found)
    )


# -- links ------------------------------------------------------------------------------------

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~).*?^\1", flags=re.M | re.S)
HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", flags=re.M)


def github_slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: the rendered text lower-cased, everything but
    letters, digits, ``_``, ``-`` and spaces dropped, each space a ``-``."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link counts by its text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "").lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a Markdown file, repeated headings numbered as GitHub does."""
    seen: dict[str, int] = {}
    out = set()
    for heading in HEADING.findall(FENCE.sub("", path.read_text(encoding="utf-8"))):
        slug = github_slug(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def broken_links(doc: Path) -> list[str]:
    bad = []
    for target in LINK.findall(FENCE.sub("", doc.read_text(encoding="utf-8"))):
        if URL.match(target) or target.startswith("mailto:"):
            continue
        file, _, anchor = target.partition("#")
        dest = (doc.parent / file).resolve() if file else doc
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{target}: no heading with that anchor in {dest.name}")
    return bad


def test_github_slugs():
    assert github_slug("Tables I + II in lock step (`cbf-marl table`)") == (
        "tables-i--ii-in-lock-step-cbf-marl-table"
    )
    assert github_slug("The RL-ready variant (`arena_rl_v0`)") == "the-rl-ready-variant-arena_rl_v0"
    assert github_slug("3. Falsification") == "3-falsification"


def test_broken_links_are_found(tmp_path):
    (tmp_path / "a.md").write_text("# Top\n\n## Two words\n\n```\n# not a heading\n```\n")
    doc = tmp_path / "b.md"
    doc.write_text(
        "[ok](a.md) [ok](a.md#two-words) [ok](#here) ![x](missing.png) [x](a.md#not-a-heading) "
        "[ok](https://example.org/x.md)\n\n## Here\n"
    )
    assert broken_links(doc) == [
        "missing.png: no such file",
        "a.md#not-a-heading: no heading with that anchor in a.md",
    ]


@pytest.mark.parametrize(
    "doc",
    ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").rglob("*.md"))],
)
def test_links_lead_somewhere(doc):
    assert broken_links(ROOT / doc) == []


def test_train_config_records_the_program_by_name_only():
    pytest.importorskip("stable_baselines3")  # the rl extra; a broken import still fails
    from cbf_marl.rl import training

    argv = ["/op" "t/venv/bin/cbf-marl", "train", "--out", "runs/x"]
    assert training.recorded_argv(argv) == ["cbf-marl", "train", "--out", "runs/x"]
    assert training.recorded_argv([]) == []


def nav_pages(mkdocs_yml: str) -> set[str]:
    """The pages named in the ``nav:`` of mkdocs.yml (``- Title: page.md`` or ``- page.md``)."""
    nav = mkdocs_yml.split("\nnav:", 1)[1] if "\nnav:" in mkdocs_yml else ""
    return set(re.findall(r"^\s*-\s+(?:[^\n]*?:\s+)?([\w./-]+\.md)\s*$", nav, flags=re.M))


def test_nav_pages_are_parsed():
    yml = (
        "site_name: x\nnav:\n  - Home: index.md\n  - Guides:\n      - A b: a.md\n"
        "      - results/r.md\n"
    )
    assert nav_pages(yml) == {"index.md", "a.md", "results/r.md"}


def test_every_docs_page_is_in_the_site_nav():
    """A new guide or result page goes into mkdocs.yml's nav (``mkdocs build --strict`` in CI
    fails on a page left out, and so does this test, which needs no mkdocs)."""
    nav = nav_pages((ROOT / "mkdocs.yml").read_text(encoding="utf-8"))
    pages = {p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").rglob("*.md")}
    assert pages - nav == set(), "pages missing from mkdocs.yml's nav"
    assert nav - pages == set(), "mkdocs.yml's nav names pages that do not exist"


def test_every_result_page_is_listed_on_the_results_index():
    """docs/results/index.md names every generated page with the command that writes it."""
    index = ROOT / "docs" / "results" / "index.md"
    targets = LINK.findall(index.read_text(encoding="utf-8"))
    linked = {(index.parent / t.partition("#")[0]).resolve() for t in targets}
    pages = {p.resolve() for p in index.parent.glob("*.md") if p != index}
    assert sorted(p.name for p in pages - linked) == []
