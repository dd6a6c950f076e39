"""The docs describe the product as it is: every file or folder they name exists, every
relative link resolves, the README stays a front door, and no text reads as a lab notebook."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOT_OURS = {".venv", ".cache", "node_modules"}  # installed or generated: other people's docs
DOCS = sorted(
    [ROOT / "README.md", ROOT / "CHANGELOG.md", *(ROOT / "docs").glob("*.md")]
    + [p for p in ROOT.glob("*/**/README.md") if not NOT_OURS & set(p.parts)]
)
TOP = ("service", "model", "index", "bench", "clients", "docker", "docs", "tests", "viewer")
# `service/pipeline.py`, `bench/drill/`: a path from the repository root, in backticks.
PATH = re.compile(r"`((?:" + "|".join(TOP) + r")/[\w./-]*)`")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_path_a_doc_names_exists(doc):
    text = doc.read_text()
    # CHANGELOG names what was moved away: only its new places must exist.
    if doc.name == "CHANGELOG.md":
        text = re.sub(r"\(was\s[^)]*\)|were\s`[^.]*", "", text)
    missing = [p for p in PATH.findall(text) if not (ROOT / p.rstrip("/.")).exists()]
    assert not missing, f"{doc.relative_to(ROOT)} names {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(doc):
    links = [u for u in LINK.findall(doc.read_text()) if "://" not in u]
    broken = [u for u in links if not (doc.parent / u).exists()]
    assert not broken, f"{doc.relative_to(ROOT)} links to {broken}"


def test_the_readme_is_a_front_door():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 300


def test_no_work_period_in_the_product():
    # Markdown: the word at all. Code: the phrasings of a work period ("session 11", "this
    # session"), not onnxruntime's InferenceSession or pytest's scope="session".
    anywhere = re.compile(r"\bsessions?\b", re.I)
    in_code = re.compile(r"\bsession[- ]\d+|\b(this|last|next|earlier|previous) sessions?\b", re.I)
    found = []
    suffixes = {".py", ".md", ".toml", ".yaml", ".conf", ".ts", ".html", ".css", ".mjs", ".json"}
    for folder in TOP:
        for path in (ROOT / folder).rglob("*"):
            if not path.is_file() or path.suffix not in suffixes or NOT_OURS & set(path.parts):
                continue
            if "static" in path.parts or path.name == "package-lock.json":
                continue  # the viewer's bundle and lock file hold three.js's text, not ours
            if path == Path(__file__).resolve():
                continue  # the patterns themselves
            word = anywhere if path.suffix == ".md" else in_code
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if word.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    for doc in (ROOT / "README.md", ROOT / "CHANGELOG.md"):
        found += [
            f"{doc.name}: {line}" for line in doc.read_text().splitlines() if anywhere.search(line)
        ]
    assert not found, "\n".join(found)
