"""pytest at the repository root: README.md and docs/*.md are tests too (tests/doc_blocks.py)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent / "tests"))

from doc_blocks import doc_folder, doc_inputs, pytest_collect_file  # noqa: E402,F401  (the collector, fixtures)


def pytest_terminal_summary(terminalreporter):
    """List every skipped documentation block with its reason (``<!-- skip: next "reason" -->``)."""
    from doc_blocks import skipped_blocks

    lines = skipped_blocks(terminalreporter.stats)
    if lines:
        terminalreporter.section(f"documentation blocks skipped: {len(lines)}")
        for line in lines:
            terminalreporter.line(line)
