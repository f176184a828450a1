"""What the docs test (tests/doc_blocks.py, run on README.md and docs/*.md) relies on: every
fenced block has a language it runs or parses, every skip says why, every quoted figure with a
``<!-- figures ... -->`` comment matches its results file, and the pages describe the
software, not its development."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from doc_blocks import LANGUAGES, ROOT, doc_files
from doc_figures import COMMENT, Figure, figures_in, problem, value_of

FENCE = re.compile(r"^[ \t]*(`{3,}|~{3,})(?P<info>[^\n`]*)$", re.M)
SKIP = re.compile(r"^[ \t]*<!--\s*skip:(?P<rest>.*?)-->", re.S | re.M)     # Sybil's: a line of its own
DOCS = doc_files()


def _fences(text: str) -> list[tuple[int, str]]:
    """(line, language) of every opening fence."""
    out, inside = [], False
    for m in FENCE.finditer(text):
        if not inside:
            out.append((text.count("\n", 0, m.start()) + 1, m["info"].strip()))
        inside = not inside
    return out


def test_the_docs_test_covers_readme_and_every_page():
    assert DOCS[0] == ROOT / "README.md" and set(DOCS[1:]) == set((ROOT / "docs").glob("*.md")) and len(DOCS) > 5


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_fenced_block_has_a_language_the_docs_test_knows(doc):
    bad = [(line, lang) for line, lang in _fences(doc.read_text()) if lang not in LANGUAGES]
    assert not bad, f"{doc.name}: blocks at lines {bad} have no language of {LANGUAGES} (they would not be run)"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_skip_says_why_and_is_followed_by_a_block(doc):
    text = doc.read_text()
    for m in SKIP.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        assert re.fullmatch(r'\s*next\s+"[^"]{5,}"\s*', m["rest"]), \
            f'{doc.name}:{line}: write <!-- skip: next "reason" --> (the reason says what the block needs)'
        after = text[m.end():].lstrip("\n")
        assert FENCE.match(after.split("\n", 1)[0]), f"{doc.name}:{line}: the skip is not right before a code block"


FIGURES = [f for doc in DOCS for f in figures_in(doc)]


@pytest.mark.parametrize("fig", FIGURES, ids=lambda f: f"{f.doc.name}:{f.line}:{f.expr}")
def test_quoted_figure_matches_its_results_file(fig):
    assert problem(fig) is None, problem(fig)


def test_figures_are_quoted_in_readme_and_docs():
    assert {f.doc.name for f in FIGURES} >= {"README.md", "benchmarks.md", "sgia.md", "tta.md"}


def test_the_figure_check_fails_on_a_changed_number(tmp_path, monkeypatch):
    import doc_figures

    (tmp_path / "r.json").write_text(json.dumps({"rows": [{"k": "a", "v": 0.0981}, {"k": "b", "v": -0.2}],
                                                 "s": {"x": 4.14}}))
    monkeypatch.setattr(doc_figures, "RESULTS", tmp_path)
    doc = tmp_path / "d.md"
    doc.write_text("It is 4.1x faster, and +9.8 % on the worst seed.\n"
                   "<!-- figures r.json: s/x = 4.1; max(rows/*/v)*100 = 9.8; rows/[k=b]/v = -0.2 -->\n")
    figs = figures_in(doc)
    assert [f.shown for f in figs] == ["4.1", "9.8", "-0.2"]
    assert problem(figs[0]) is None and problem(figs[1]) is None
    assert "not in the text" in problem(figs[2])                 # -0.2 is not quoted above
    (tmp_path / "r.json").write_text(json.dumps({"rows": [{"k": "a", "v": 0.0981}], "s": {"x": 4.16}}))
    assert "says 4.16" in problem(figs[0])
    assert value_of({"a": [{"b": 1}, {"b": 3}]}, "len(a/*/b)") == 2.0
    assert COMMENT.search("<!-- figures x.json: a = 1 -->")["file"] == "x.json"
    assert isinstance(figs[0], Figure)


HISTORY = re.compile(r"issue #|issue [0-9]|this round|previous round|earlier in this issue", re.I)


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_docs_describe_the_software_not_its_history(doc):
    hits = [f"{doc.name}:{n}: {line.strip()[:80]}" for n, line in enumerate(doc.read_text().splitlines(), 1)
            if HISTORY.search(line)]
    assert not hits, "\n".join(hits)


def test_benchmarks_page_lists_every_benchmark_and_its_quick_mode():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    scripts = sorted(p.name for p in (ROOT / "benchmarks").glob("bench_*.py"))
    table, quick = text.split("## Quick modes", 1)
    missing = [s for s in scripts if f"| `{s}` |" not in table]
    missing_quick = [s for s in scripts if f"| `{s}` |" not in quick.split("## The suite", 1)[0]]
    assert not missing and not missing_quick, (missing, missing_quick)
    n = len(scripts) + 1                                                   # and run_suite.py --tiny
    assert f"quick modes: {n} runs" in text
