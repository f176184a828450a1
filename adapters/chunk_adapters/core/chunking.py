"""VGGT-Long's chunking rule, the one definition every module uses."""

from __future__ import annotations

__all__ = ["chunk_windows", "DEFAULT_CHUNK_SIZE", "DEFAULT_OVERLAP"]

#: VGGT-Long's default chunk length and overlap, in frames (``Model.chunk_size`` /
#: ``Model.overlap`` of its base config); every default in this distribution reads these.
DEFAULT_CHUNK_SIZE = 60
DEFAULT_OVERLAP = 30


def chunk_windows(n_frames: int, chunk_size: int, overlap: int) -> list[tuple[int, int]]:
    """Half-open frame ranges ``[start, end)`` of the chunks of an ``n_frames`` sequence.

    ``step = chunk_size - overlap``; chunk i covers ``[i*step, min(i*step + chunk_size, N))``;
    one chunk ``[0, N)`` when ``N <= chunk_size``, else
    ``num_chunks = (N - overlap + step - 1) // step``.

    :raises ValueError: for ``n_frames < 1``, ``chunk_size < 1`` or overlap outside [0, chunk_size).
    """
    n, size, ov = int(n_frames), int(chunk_size), int(overlap)
    if n < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if not 0 <= ov < size:
        raise ValueError(f"overlap ({overlap}) must be in [0, chunk_size={size})")
    if n <= size:
        return [(0, n)]
    step = size - ov
    num = (n - ov + step - 1) // step
    return [(i * step, min(i * step + size, n)) for i in range(num)]
