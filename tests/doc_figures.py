"""Figures the docs quote, checked against the results files they come from.

Convention (docs/benchmarks.md, "Figures in the docs"): right after the paragraph, list item or
table that quotes a figure, an HTML comment names the results file (under
``benchmarks/results/``) and, for each figure, where it is in that file and how it is printed::

    <!-- figures irls.json: speedup_numpy = 3.1; speedup_numba = 3.7 -->

Each ``EXPR = SHOWN`` pair holds when (1) ``SHOWN`` appears in the text just above the comment
(back to the previous blank line) and (2) the value ``EXPR`` names, rounded to ``SHOWN``'s
decimals, is ``SHOWN``.  ``EXPR`` is a path into the JSON, its keys separated by ``/`` (a list
index is a number; ``*`` takes every item of a list or every value of a dict; ``[key=value]``
keeps the dicts of a list whose ``key`` is ``value``), optionally wrapped in ``min(...)``,
``max(...)`` or ``len(...)`` and followed by ``*FACTOR`` (e.g. ``*100`` for a percentage).
So a changed result, or a figure edited without its comment, fails the docs test.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
COMMENT = re.compile(r"^[ \t]*<!--\s*figures\s+(?P<file>[\w./-]+):\s*(?P<body>.*?)\s*-->", re.S | re.M)
_EXPR = re.compile(r"^(?:(?P<fn>min|max|len)\((?P<inner>.+)\)|(?P<plain>.+?))(?:\*(?P<factor>[-+\d.eE]+))?$")
_FILTER = re.compile(r"^\[(?P<key>[^=\]]+)=(?P<value>[^\]]*)\]$")


@dataclass(frozen=True)
class Figure:
    """One quoted figure: where it is (document, line), its results file, path and text."""

    doc: Path
    line: int
    file: str
    expr: str
    shown: str
    context: str


def figures_in(doc: Path) -> list[Figure]:
    """Every figure of ``doc``'s ``<!-- figures FILE: EXPR = SHOWN; ... -->`` comments."""
    text = doc.read_text()
    out = []
    for m in COMMENT.finditer(text):
        before = text[:m.start()].rstrip("\n")
        para = before[before.rfind("\n\n") + 2:] if "\n\n" in before else before
        para = COMMENT.sub("", para)         # a comment above this one is not the quoted text
        line = text.count("\n", 0, m.start()) + 1
        for pair in filter(None, (p.strip() for p in m["body"].split(";"))):
            expr, sep, shown = pair.rpartition("=")
            if not sep:
                raise ValueError(f"{doc}:{line}: figure {pair!r} is not 'EXPR = SHOWN'")
            out.append(Figure(doc, line, m["file"], expr.strip(), shown.strip(), para))
    return out


def _walk(node: Any, parts: list[str]) -> list[Any]:
    if not parts:
        return [node]
    head, rest = parts[0], parts[1:]
    f = _FILTER.match(head)
    if f:
        items = [node] if isinstance(node, dict) else node        # a dict met after a filter: keep it or not
        kept = [x for x in items if isinstance(x, dict) and str(x.get(f["key"])) == f["value"]]
        return [v for x in kept for v in _walk(x, rest)]
    if head == "*":
        items = node.values() if isinstance(node, dict) else node
        return [v for x in items for v in _walk(x, rest)]
    if isinstance(node, list):
        return _walk(node[int(head)], rest)
    if head not in node:
        raise KeyError(head)
    return _walk(node[head], rest)


def value_of(data: Any, expr: str) -> float:
    """The number ``expr`` names in ``data`` (see the module docstring)."""
    m = _EXPR.match(expr.strip())
    if m is None:
        raise ValueError(f"bad figure expression {expr!r}")
    path = (m["inner"] or m["plain"]).strip()
    values = _walk(data, [p for p in path.split("/") if p])
    if m["fn"] == "len":           # the items of the one list or dict named, else the values named
        one = len(values) == 1 and isinstance(values[0], (list, dict))
        v = float(len(values[0]) if one else len(values))
    elif m["fn"]:
        v = float({"min": min, "max": max}[m["fn"]](float(x) for x in values))
    else:
        if len(values) != 1:
            raise ValueError(f"{expr!r} names {len(values)} values; wrap it in min(), max() or len()")
        v = float(values[0])
    return v * float(m["factor"]) if m["factor"] else v


def problem(fig: Figure) -> str | None:
    """Why ``fig`` does not hold, or None."""
    where = f"{fig.doc.name}:{fig.line}: {fig.file}: {fig.expr} = {fig.shown}"
    path = RESULTS / fig.file
    if not path.is_file():
        return f"{where}: no results file {path}"
    try:
        value = value_of(json.loads(path.read_text()), fig.expr)
    except (KeyError, IndexError, ValueError, TypeError) as exc:
        return f"{where}: {type(exc).__name__}: {exc}"
    number = fig.shown.replace(",", "").lstrip("+")
    try:
        shown = float(number)
    except ValueError:
        return f"{where}: {fig.shown!r} is not a number"
    mantissa, _, exponent = number.lower().partition("e")
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    step = 10.0 ** (int(exponent or 0) - decimals)               # the last printed digit's unit
    if abs(value - shown) > 0.5 * step + 1e-9 * max(1.0, abs(value)):
        return f"{where}: the results file says {value:.6g}"
    if not re.search(r"(?<![\w.\-])" + re.escape(fig.shown) + r"(?![\d])", fig.context):
        return f"{where}: {fig.shown!r} is not in the text above the comment"
    return None
