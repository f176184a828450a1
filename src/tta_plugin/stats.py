"""What one chunk's adaptation did: :class:`ChunkStats` (JSON-ready with ``to_dict``)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

__all__ = ["ChunkStats"]


@dataclass
class ChunkStats:
    """What happened when the model was adapted before one chunk's inference.

    Attributes:
        chunk: index of the chunk about to be inferred (the hook's ``chunk_index``).
        source_chunk: the chunk whose frames were adapted on (chunk - 1 under the
            'previous' protocol), or None.
        steps: optimiser steps actually taken.
        skipped_steps: steps skipped by the NaN/inf guard.
        loss_before: total loss at the parameters before the first step (None if never
            evaluated).
        loss_after: total loss after the last step (needs ``measure_after``).
        terms_before / terms_after: the unweighted photo / geo / smooth terms.
        seconds: wall time of the adaptation.
        skip_reason: None when all steps ran; otherwise why steps were skipped or the
            chunk was not adapted ('warmup', 'no previous chunk', 'no model',
            'non-finite loss', 'out of memory ...', 'error: ...').
        n_frames, image_hw: frames and (H, W) actually used (after any OOM fallback).
        frame_indices: global frame numbers of the frames used.
        oom_retries: rungs of the out-of-memory ladder that failed.
        grad_norm: global gradient norm (before clipping) of the last step taken.
        reverted: the steps were undone by the divergence guard (``skip_reason`` says why).
        grad_repairs: steps whose gradient still held non-finite entries after the loss
            was finite (the losses are built so that this does not happen; if it does, the
            entries are zeroed, logged, and the step is taken).
        scaler_retries: float16 gradient-scaler overflows retried at a lower scale.
        model_dtype: the adapted parameters' dtype ('float32', 'bfloat16', 'float16').
        autocast: the autocast dtype of the forward, or None without autocast.
    """

    chunk: int
    source_chunk: int | None = None
    steps: int = 0
    skipped_steps: int = 0
    loss_before: float | None = None
    loss_after: float | None = None
    terms_before: dict[str, float] = field(default_factory=dict)
    terms_after: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    skip_reason: str | None = None
    n_frames: int = 0
    image_hw: tuple[int, int] | None = None
    frame_indices: list[int] = field(default_factory=list)
    oom_retries: int = 0
    grad_norm: float | None = None
    reverted: bool = False
    grad_repairs: int = 0
    scaler_retries: int = 0
    model_dtype: str | None = None
    autocast: str | None = None

    @property
    def adapted(self) -> bool:
        """True when steps were taken and kept (not undone by the divergence guard)."""
        return self.steps > 0 and not self.reverted

    def note(self, reason: str) -> None:
        """Record a skip reason (the first one is kept, later ones are appended once)."""
        if self.skip_reason is None:
            self.skip_reason = reason
        elif reason not in self.skip_reason:
            self.skip_reason = f"{self.skip_reason}; {reason}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly (non-finite floats become None)."""
        def clean(v: Any) -> Any:
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            return v
        return clean(asdict(self))
