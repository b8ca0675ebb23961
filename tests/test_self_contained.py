"""The repository stands on its own: no text cites a document outside it, no doc link is dead."""

from __future__ import annotations

import fnmatch
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve().relative_to(ROOT).as_posix()
# Documents that live beside the repository, not in it (working notes, the paper's text): a
# docstring or comment that cites one points nowhere for whoever reads the repository alone.
OUTSIDE = ("DESIGN section", "API-NOTES", "STYLE.md", "../shared", "shared/", "paper.txt")
LINK = re.compile(r"\]\(([^)\s]+)\)")  # [text](target) and ![alt](target)


def tracked(*patterns: str) -> list[str]:
    """Repository files matching the patterns: git's tracked ones and new ones it does not ignore,
    or outside a checkout a walk that skips hidden folders (.venv, .git) and build output."""
    try:
        done = subprocess.run(
            ["git", "ls-files", "-z", "-co", "--exclude-standard", "--", *patterns],
            cwd=ROOT,
            capture_output=True,
            check=True,
        )
        names = [n for n in done.stdout.decode().split("\0") if n]
    except (OSError, subprocess.CalledProcessError):
        names = [
            p.relative_to(ROOT).as_posix()
            for p in ROOT.rglob("*")
            if p.is_file()
            and not any(
                part.startswith(".") or part == "__pycache__" or part.endswith(".egg-info")
                for part in p.relative_to(ROOT).parts
            )
        ]
        names = [n for n in names if any(fnmatch.fnmatch(n, pat) for pat in patterns)]
    return sorted(n for n in names if (ROOT / n).is_file())  # a file deleted but not yet staged


def outside_references(text: str) -> list[tuple[int, str]]:
    """(line number, line) for each line that names a document outside the repository."""
    return [
        (i, line.strip())
        for i, line in enumerate(text.splitlines(), 1)
        if any(name in line for name in OUTSIDE)
    ]


def dead_links(path: Path) -> list[str]:
    """Relative link targets of a markdown file that name no file or folder of the repository."""
    dead = []
    for target in LINK.findall(path.read_text()):
        if target.startswith("#") or re.match(r"[a-z][a-z0-9+.-]*:", target):
            continue  # an anchor in the same page, or a URL (https:, mailto:)
        if not (path.parent / target.split("#")[0]).exists():
            dead.append(target)
    return dead


def test_the_checks_see_what_they_look_for(tmp_path):
    assert outside_references("ok\n# see shared/DESIGN.md, Keys\n") == [
        (2, "# see shared/DESIGN.md, Keys")
    ]
    assert outside_references('"""Exact visibility (docs/design.md, Visibility)."""') == []
    page = tmp_path / "page.md"
    (tmp_path / "there.md").write_text("")
    page.write_text("[a](there.md#x) [b](gone.md) ![c](img/gone.png) [d](#top) [e](https://x.org)")
    assert dead_links(page) == ["gone.md", "img/gone.png"]
    assert THIS in tracked("*.py") and "README.md" in tracked("README.md")


def test_no_text_cites_a_document_outside_the_repository():
    found = [
        f"{name}:{i}: {line}"
        for name in tracked("*.py", "*.md", "*.toml")
        if name != THIS
        for i, line in outside_references((ROOT / name).read_text())
    ]
    assert found == []


def test_every_relative_link_in_the_docs_names_a_file_of_the_repository():
    pages = tracked("README.md", "docs/*.md")
    assert "docs/design.md" in pages
    dead = [f"{name}: {t}" for name in pages for t in dead_links(ROOT / name)]
    assert dead == []
