"""Configuration of test-time adaptation: one dataclass, paper defaults.

Every field is validated in ``__post_init__`` so that a bad value fails at
``install()`` time, with the field's name in the message, and never inside the host's
chunk loop.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

__all__ = ["TTAConfig", "SOURCES", "FRAME_SELECTIONS", "OPTIMIZERS"]

SOURCES = ("previous", "current")
FRAME_SELECTIONS = ("center", "start", "end", "uniform")
OPTIMIZERS = ("adam", "adamw", "sgd")
_AUTO_FLAGS = ("auto", True, False)


@dataclass
class TTAConfig:
    """Test-time adaptation settings (defaults: the paper's protocol).

    Optimisation
        steps: optimiser steps per adapted chunk (T).
        lr: learning rate.  1e-4 is the paper's value for VGGT-1B; a tiny randomly
            initialised model needs a larger one (the tests use 3e-3).
        optimizer: 'adam' (paper), 'adamw' or 'sgd'.
        betas, weight_decay: optimiser settings.
        grad_clip: max global L2 norm of the gradients of the adapted parameters, or None.

    Frames
        n_frames: frames used per adaptation (n).
        resolution: width in pixels the frames are resized to, rounded down to a multiple of
            14 (VGGT's patch size); the height keeps the aspect ratio, rounded to a multiple
            of 14, and is centre-cropped to ``resolution`` if it would exceed it (VGGT's
            'crop' preprocessing).  Never above the host's own width: adaptation runs at
            ``min(resolution, host inference width, the frames' own width)`` (336 px for a
            518 px host, the paper's setting; 182 px for a host inferring at 182 px).
        frame_selection: which n frames of a chunk: 'center' (a contiguous run in the
            middle), 'start', 'end' or 'uniform' (spread over the chunk).
        frame_stride: step between selected frames of a contiguous run.

    Losses
        w_photo, w_geo, w_smooth: weights of photometric, geometric and smoothness terms.
        ssim_weight: weight of the SSIM term inside the photometric loss (1 - this for L1).
        ssim_window: 'uniform' (box) or 'gaussian' SSIM window.
        ssim_win_size: side of the uniform window (odd).
        ssim_sigma: standard deviation of the Gaussian window (its side is
            ``2 * int(3.5 * sigma + 0.5) + 1``, scikit-image's truncation).
        normalise_scale: divide the geometric and smoothness terms by the predicted scene
            or motion scale, so that neither can be lowered by shrinking the reconstruction
            (the photometric term is scale-invariant).

    Protocol
        source: 'previous' adapts on the previous chunk's frames before the next chunk is
            inferred (paper); 'current' adapts on the chunk about to be inferred.
        warmup_chunks: the first this many chunks are never adapted.
        accumulate: carry adapted parameters (and optimiser state) to later chunks; False
            resets them to the original values before every adaptation.

    Resources
        mixed_precision: 'auto' (autocast only where the model is on CUDA), True, False.
        gradient_checkpointing: 'auto' (only on CUDA), True, False.
        oom_min_frames: the out-of-memory ladder first drops frames down to this many ...
        oom_resolutions: ... then retries at these widths (descending), then skips the chunk.
        measure_after: run one extra no-grad forward to record the loss after adaptation
            (off by default: it costs a forward; the divergence guard runs one anyway).
        revert_on_divergence: run one no-grad forward after the steps (recorded as
            ``loss_after``), compare it with the first one of the chunk and put the
            parameters back to their values before the chunk when the adaptation diverged: a non-finite loss, fewer finite depth / point /
            pose outputs (by more than 1 %), less than half the valid photometric
            projections, or a median |depth| or |world point| changed more than 10x.  The loss masks non-finite predictions, so a too-large step can
            lower it while the model stops predicting; this guard catches that.
    """

    steps: int = 3
    lr: float = 1e-4
    optimizer: str = "adam"
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    grad_clip: float | None = 1.0

    n_frames: int = 3
    resolution: int = 336
    frame_selection: str = "center"
    frame_stride: int = 1

    w_photo: float = 1.0
    w_geo: float = 0.5
    w_smooth: float = 0.1
    ssim_weight: float = 0.85
    ssim_window: str = "uniform"
    ssim_win_size: int = 3
    ssim_sigma: float = 1.5
    normalise_scale: bool = True

    source: str = "previous"
    warmup_chunks: int = 0
    accumulate: bool = True

    mixed_precision: Any = "auto"
    gradient_checkpointing: Any = "auto"
    oom_min_frames: int = 2
    oom_resolutions: tuple[int, ...] = field(default=(252, 168))
    measure_after: bool = False
    revert_on_divergence: bool = True

    def __post_init__(self) -> None:
        try:
            self.betas = tuple(float(b) for b in self.betas)  # type: ignore[assignment]
        except (TypeError, ValueError):
            _check(False, "betas", self.betas, "two numbers in [0, 1)")
        try:
            self.oom_resolutions = tuple(_as_int(r) for r in self.oom_resolutions)
        except (TypeError, ValueError):
            _check(False, "oom_resolutions", self.oom_resolutions, "a sequence of widths (ints) >= 14")
        _check(_is_int(self.steps) and self.steps >= 0, "steps", self.steps, "an int >= 0")
        _check(_is_num(self.lr) and self.lr > 0, "lr", self.lr, "a finite number > 0")
        _check(self.optimizer in OPTIMIZERS, "optimizer", self.optimizer, f"one of {OPTIMIZERS}")
        _check(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas), "betas", self.betas,
               "two values in [0, 1)")
        _check(_is_num(self.weight_decay) and self.weight_decay >= 0, "weight_decay", self.weight_decay,
               "a finite number >= 0")
        _check(self.grad_clip is None or (_is_num(self.grad_clip) and self.grad_clip > 0), "grad_clip",
               self.grad_clip, "None or a finite number > 0")
        _check(_is_int(self.n_frames) and self.n_frames >= 2, "n_frames", self.n_frames,
               "an int >= 2 (the losses compare neighbouring frames)")
        _check(_is_int(self.resolution) and self.resolution >= 14, "resolution", self.resolution,
               "an int >= 14")
        _check(self.frame_selection in FRAME_SELECTIONS, "frame_selection", self.frame_selection,
               f"one of {FRAME_SELECTIONS}")
        _check(_is_int(self.frame_stride) and self.frame_stride >= 1, "frame_stride",
               self.frame_stride, "an int >= 1")
        for name in ("w_photo", "w_geo", "w_smooth"):
            _check(_is_num(getattr(self, name)) and getattr(self, name) >= 0, name, getattr(self, name),
                   "a finite number >= 0")
        _check(self.w_photo + self.w_geo + self.w_smooth > 0, "w_photo", self.w_photo,
               "a weight > 0 in at least one of w_photo, w_geo, w_smooth (all three are 0)")
        _check(_is_num(self.ssim_weight) and 0 <= self.ssim_weight <= 1, "ssim_weight", self.ssim_weight,
               "in [0, 1]")
        _check(self.ssim_window in ("uniform", "gaussian"), "ssim_window", self.ssim_window,
               "'uniform' or 'gaussian'")
        _check(_is_int(self.ssim_win_size) and self.ssim_win_size >= 1 and self.ssim_win_size % 2 == 1,
               "ssim_win_size", self.ssim_win_size, "an odd int >= 1")
        _check(_is_num(self.ssim_sigma) and self.ssim_sigma > 0, "ssim_sigma", self.ssim_sigma,
               "a finite number > 0")
        for name in ("normalise_scale", "accumulate", "measure_after", "revert_on_divergence"):
            _check(_is_bool(getattr(self, name)), name, getattr(self, name), "True or False")
        _check(self.source in SOURCES, "source", self.source, f"one of {SOURCES}")
        _check(_is_int(self.warmup_chunks) and self.warmup_chunks >= 0, "warmup_chunks",
               self.warmup_chunks, "an int >= 0")
        _check(self.mixed_precision in _AUTO_FLAGS, "mixed_precision", self.mixed_precision,
               "'auto', True or False")
        _check(self.gradient_checkpointing in _AUTO_FLAGS, "gradient_checkpointing",
               self.gradient_checkpointing, "'auto', True or False")
        _check(_is_int(self.oom_min_frames) and 2 <= self.oom_min_frames <= self.n_frames,
               "oom_min_frames", self.oom_min_frames, f"an int in [2, n_frames={self.n_frames}]")
        _check(all(r >= 14 for r in self.oom_resolutions), "oom_resolutions", self.oom_resolutions,
               "widths >= 14")

    def replace(self, **changes: Any) -> "TTAConfig":
        """A copy with ``changes`` applied (validated)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise TypeError(f"unknown TTAConfig field(s): {sorted(unknown)}")
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _is_int(x: Any) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _as_int(x: Any) -> int:
    if isinstance(x, bool) or not float(x) == int(x):
        raise ValueError(x)
    return int(x)


def _is_num(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def _is_bool(x: Any) -> bool:
    return not isinstance(x, str) and x in (True, False)


def _check(ok: bool, name: str, value: Any, expected: str) -> None:
    if not ok:
        raise ValueError(f"TTAConfig.{name}: expected {expected}, got {value!r}")
