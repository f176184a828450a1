"""Loop-closure bookkeeping with the hosts' names and conventions (written from their
documented behaviour, not copied):

* ``loop_closures.txt`` (VGGT-Long's loop detector output): ``#`` comment lines and one
  ``i, j, similarity`` line per loop, i the later frame;
* :func:`process_loop_list`: frame pairs -> ``(chunk_idx_1, range_1, chunk_idx_2,
  range_2)`` with a window of ``2 * half_window`` frames around each frame, inside its chunk;
* :func:`remove_duplicates`: drop items within one chunk and repeated chunk pairs;
* :func:`compute_sim3_ab`: ``S_b o S_a^-1`` for ``S_a``: loop chunk -> a and ``S_b``: loop
  chunk -> b, i.e. the transform that maps chunk **a into chunk b** (what both hosts store
  in ``loop_sim3_list``);
* :func:`loop_chunk_filename`: ``loop_{a0}_{a1}_{b0}_{b1}.npy`` in ``_tmp_results_loop/``.
"""

from __future__ import annotations

import bisect
import logging
import os
import re
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from chunk_adapters.core.sim3 import Sim3

log = logging.getLogger(__name__)

__all__ = ["find_chunk_index", "get_frame_range", "process_loop_list", "remove_duplicates", "compute_sim3_ab",
           "loop_chunk_filename", "parse_loop_chunk_filename", "read_loop_closures", "write_loop_closures"]


def find_chunk_index(chunks: Sequence[Sequence[int]], idx: int) -> int:
    """0-based index of the last chunk starting at or before frame ``idx``.

    Raises:
        ValueError: no chunk holds ``idx``.
    """
    starts = [int(c[0]) for c in chunks]
    pos = bisect.bisect_right(starts, int(idx)) - 1
    if pos < 0 or pos >= len(chunks) or not int(chunks[pos][0]) <= int(idx) <= int(chunks[pos][1]):
        raise ValueError(f"frame {idx} is in no chunk")
    return pos


def get_frame_range(chunk: Sequence[int], idx: int, half_window: int = 10) -> tuple[int, int]:
    """``2 * half_window`` frames centred on ``idx``, shifted to stay inside ``chunk``."""
    begin, end = int(chunk[0]), int(chunk[1])
    if idx - half_window < begin:
        return begin, min(end, begin + 2 * half_window)
    if idx + half_window > end:
        return max(begin, end - 2 * half_window), end
    return int(idx) - half_window, int(idx) + half_window


def process_loop_list(chunk_index: Sequence[Sequence[int]], loop_list: Iterable[Sequence[int]],
                      half_window: int = 10) -> list[tuple[int, tuple[int, int], int, tuple[int, int]]]:
    """Frame pairs -> ``(chunk_idx_1, range_1, chunk_idx_2, range_2)``; a pair outside every
    chunk is skipped with a warning."""
    out = []
    for idx1, idx2 in loop_list:
        try:
            c1 = find_chunk_index(chunk_index, int(idx1))
            c2 = find_chunk_index(chunk_index, int(idx2))
        except ValueError as exc:
            log.warning("loop pair (%s, %s) skipped: %s", idx1, idx2, exc)
            continue
        out.append((c1, get_frame_range(chunk_index[c1], int(idx1), half_window),
                    c2, get_frame_range(chunk_index[c2], int(idx2), half_window)))
    return out


def remove_duplicates(items: Iterable[tuple]) -> list[tuple]:
    """Drop items whose two chunks are one chunk, and later repeats of a chunk pair."""
    seen, out = set(), []
    for item in items:
        if item[0] == item[2] or (item[0], item[2]) in seen:
            continue
        seen.add((item[0], item[2]))
        out.append(item)
    return out


def compute_sim3_ab(S_a: Sequence, S_b: Sequence) -> tuple[float, np.ndarray, np.ndarray]:
    """``S_b o S_a^-1`` as ``(s, R, t)``: with ``S_a`` loop chunk -> a and ``S_b`` loop
    chunk -> b this maps chunk a into chunk b."""
    return Sim3.from_tuple(S_b).compose(Sim3.from_tuple(S_a).inverse()).as_tuple()


def loop_chunk_filename(range_1: Sequence[int], range_2: Sequence[int]) -> str:
    """VGGT-Long's loop chunk file name ``loop_{a0}_{a1}_{b0}_{b1}.npy``."""
    return f"loop_{int(range_1[0])}_{int(range_1[1])}_{int(range_2[0])}_{int(range_2[1])}.npy"


_LOOP_FILE_RE = re.compile(r"loop_(\d+)_(\d+)_(\d+)_(\d+)\.npy")


def parse_loop_chunk_filename(name: str) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """The two frame ranges ``((a0, a1), (b0, b1))`` of a :func:`loop_chunk_filename`, or None."""
    m = _LOOP_FILE_RE.fullmatch(name)
    if m is None:
        return None
    a0, a1, b0, b1 = (int(x) for x in m.groups())
    return (a0, a1), (b0, b1)


def read_loop_closures(path: str | os.PathLike) -> list[tuple[int, int]]:
    """Frame pairs ``(i, j)`` from a ``loop_closures.txt``: lines ``i, j[, similarity]``;
    ``#`` comments and blank lines are skipped.

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the line that is not two frame numbers (and a similarity).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"loop file not found: {p}")
    pairs = []
    for n, raw in enumerate(p.read_text().splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [x for x in line.replace(",", " ").split() if x]
        try:
            i, j = int(parts[0]), int(parts[1])
            if len(parts) > 3 or (len(parts) == 3 and not np.isfinite(float(parts[2]))):
                raise ValueError
        except (ValueError, IndexError):
            raise ValueError(f"{p}:{n}: expected 'i, j[, similarity]' frame numbers, got {raw!r}") from None
        if i < 0 or j < 0 or i == j:
            raise ValueError(f"{p}:{n}: frame numbers must be two different numbers >= 0, got {i}, {j}")
        pairs.append((i, j))
    return pairs


def write_loop_closures(path: str | os.PathLike, pairs: Iterable[Sequence[float]]) -> Path:
    """Write frame pairs (``(i, j)`` or ``(i, j, similarity)``) in VGGT-Long's layout, i >= j."""
    lines = ["# Loop Detection Results (index1, index2, similarity)", "", "# Loop pairs:"]
    for pair in pairs:
        i, j = int(pair[0]), int(pair[1])
        sim = float(pair[2]) if len(pair) > 2 else 1.0
        lines.append(f"{max(i, j)}, {min(i, j)}, {sim:.4f}")
    p = Path(path)
    p.write_text("\n".join(lines) + "\n")
    return p
