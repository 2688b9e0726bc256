"""Committed files name no absolute path of one machine (a report that says where a run's
files were on the machine that made it tells a reader on another machine nothing)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MACHINE_PATH = re.compile(r"(?<![\w.])/(?:work|root|home/[\w.-]+)/[\w.-]")


def committed_text_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"not a git checkout: {exc}")
    files = []
    for name in out.decode().split("\0"):
        p = REPO / name
        if name and p.is_file() and b"\0" not in p.read_bytes()[:4096]:
            files.append(p)
    return files


# Paths that are not of this machine, with the reason.
ALLOWED = {
    "tests/test_systemd_boot.py": "root's pip cache, a path inside the booted container",
}


def test_no_committed_file_names_a_machine_path():
    offenders = []
    for p in committed_text_files():
        if str(p.relative_to(REPO)) in ALLOWED:
            continue
        for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if MACHINE_PATH.search(line):
                offenders.append(f"{p.relative_to(REPO)}:{n}: {line.strip()[:100]}")
    assert not offenders, "absolute machine paths:\n" + "\n".join(offenders[:20])


def test_the_check_sees_a_machine_path():
    assert MACHINE_PATH.search('"suite": "/' 'work/main/services/x.yaml"')   # split: not a hit here
    assert MACHINE_PATH.search("geometry: CAD (/" "root/shared/reference)")
    assert not MACHINE_PATH.search("OWNERS = Path('/tmp/cellguard-netns')")
    assert not MACHINE_PATH.search("see services/cellguard/work/notes")


def test_the_check_covers_the_benchmark_results():
    """bench/results (reports written on one machine, e.g. a scenario report naming where the
    reference meshes were) is among the files the machine-path check reads."""
    checked = {str(p.relative_to(REPO)) for p in committed_text_files()}
    results = [name for name in checked if name.startswith("bench/results/")]
    assert "bench/results/README.md" in results
    assert any(name.endswith(".md") and name != "bench/results/README.md" for name in results)
    assert any(name.endswith(".json") for name in results)
    assert not any(name.startswith("bench/results/") for name in ALLOWED)


# Markdown links: [text](target) with a relative target (not a URL, not a bare anchor).
MD_LINK = re.compile(r"(?<!!)\[[^\]\n]*\]\(([^)\s]+)\)")


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to dashes."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    return {_slug(m.group(1)) for m in re.finditer(r"^#+\s+(.*)$", path.read_text(), re.M)}


def linked_docs() -> list[Path]:
    """README.md, docs/*.md, the services' docs, bench/results/README.md: every committed
    Markdown file (deploy/, rapid/, proto/ too)."""
    return [p for p in committed_text_files() if p.suffix == ".md"]


def broken_links(doc: Path) -> list[str]:
    """The relative links of one Markdown file that point nowhere."""
    broken = []
    text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
    for target in MD_LINK.findall(text):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        if not dest.exists():
            broken.append(f"{doc.name}: {target} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{doc.name}: {target} (no such heading)")
    return broken


def test_relative_markdown_links_resolve():
    """Every relative link in README.md, docs/*.md, the services' docs, bench/results/README.md
    and every other committed Markdown file points to a file that exists, and a #anchor into a
    Markdown file to one of its headings."""
    docs = linked_docs()
    assert REPO / "README.md" in docs and REPO / "docs" / "scenarios.md" in docs
    broken = [f"{d.relative_to(REPO).parent}/{b}" for d in docs for b in broken_links(d)]
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_the_link_check_sees_a_broken_link(tmp_path):
    assert MD_LINK.findall("see [a](docs/x.md#y) and ![img](p.png)") == ["docs/x.md#y"]
    assert _slug("The loop, sensing to actuation") == "the-loop-sensing-to-actuation"
    assert _slug("Checklist: what needs a real controller or RobotStudio") == \
        "checklist-what-needs-a-real-controller-or-robotstudio"
    (tmp_path / "other.md").write_text("# A heading\n")
    doc = tmp_path / "doc.md"
    doc.write_text("[ok](other.md#a-heading) [web](https://example.org/x) [top](#title)\n# Title\n"
                   "[gone](missing.md) [bad anchor](other.md#nope)\n```\n[in code](nowhere.md)\n```\n")
    assert broken_links(doc) == ["doc.md: missing.md (no such file)", "doc.md: other.md#nope (no such heading)"]
