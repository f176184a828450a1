"""The adaptation loop (:class:`TestTimeAdapter`): T optimiser steps on a model's normalisation parameters.

``adapt(images)`` prepares the frames, runs the model, decodes its outputs, computes the
self-supervised loss and steps.  It never raises: a failure becomes the chunk's
``skip_reason`` and the last good parameters stay.  The guards (non-finite steps, the
divergence check, the out-of-memory ladder) and the precisions: docs/tta.md.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
import weakref
from typing import Any, Callable

import torch
from torch import nn

from .checkpointing import gradient_checkpointing, use_checkpointing
from .config import TTAConfig
from .decoding import OutputAdapter, decode_vggt_outputs
from .frames import PreparedFrames, prepare_frames
from .losses import LossTerms, compute_losses
from .params import NormParameters, ParameterSnapshot, frozen_except, select_norm_parameters
from .precision import MasterCopies, autocast, autocast_dtype, autocast_in_use, model_dtype, use_autocast
from .stats import ChunkStats

log = logging.getLogger(__name__)

__all__ = ["ChunkStats", "TestTimeAdapter", "is_out_of_memory", "ModelForward", "MAX_SCALE_CHANGE"]

ModelForward = Callable[[nn.Module, torch.Tensor], Any]
"""``forward(model, images)`` with images (1,S,3,H,W) in [0,1]; returns the raw outputs."""


def _default_forward(model: nn.Module, images: torch.Tensor) -> Any:
    return model(images)


def is_out_of_memory(exc: BaseException) -> bool:
    """True for CUDA/CPU allocator out-of-memory errors."""
    oom_type = getattr(torch, "OutOfMemoryError", None) or getattr(torch.cuda, "OutOfMemoryError", None)
    if oom_type is not None and isinstance(exc, oom_type):
        return True
    return isinstance(exc, RuntimeError) and "out of memory" in str(exc).lower()


class TestTimeAdapter:
    """Adapts one model's normalisation parameters with self-supervised losses.

    :param model: the torch module (VGGT or any model whose output the output adapter
        decodes).  Its parameters' values and requires_grad flags at construction are
        the originals that :meth:`restore` puts back.
    :param config: :class:`TTAConfig` (paper defaults when None).
    :param output_adapter: ``adapter(outputs, image_hw) -> DecodedOutputs``; default
        :func:`~tta_plugin.decoding.decode_vggt_outputs`.
    :param forward: ``forward(model, images (1,S,3,H,W)) -> outputs``; default ``model(images)``.
    :param weak: hold the model through a weak reference, so that a host that deletes its
        model (VGGT-Long does, after the last chunk) really frees it.
    :param host_resolution: the width the host infers at, if known; adaptation never runs
        above it (nor above the frames' own width).

    Precision: inputs are cast to the model's dtype (its first floating-point parameter);
    float32, bfloat16 and float16 models are supported, with or without autocast (ours,
    ``mixed_precision``, or a host's active autocast region).  Half-precision norm
    parameters are stepped through float32 master copies and written back in their dtype.
    """

    __test__ = False  # not a pytest test class

    def __init__(self, model: nn.Module, config: TTAConfig | None = None,
                 output_adapter: OutputAdapter | None = None, forward: ModelForward | None = None,
                 weak: bool = False, host_resolution: int | None = None) -> None:
        self.config = config or TTAConfig()
        self.host_resolution = host_resolution
        self.output_adapter: OutputAdapter = output_adapter or decode_vggt_outputs
        self.forward: ModelForward = forward or _default_forward
        self._model_strong = None if weak else model
        self._model_ref = weakref.ref(model)
        self.norm: NormParameters = select_norm_parameters(model)
        self.original: ParameterSnapshot = self.norm.snapshot()
        # float32 master copies of half-precision norm parameters (see tta_plugin.precision)
        self.masters = MasterCopies(self.norm.params)
        self._opt_params: list[torch.Tensor] = self.masters.opt_params
        self.optimizer = self._make_optimizer()
        self.stats: list[ChunkStats] = []
        self.last_grad_norms: dict[str, float] = {}
        self._last_good: ParameterSnapshot | None = None
        self._health: tuple = (1.0, True, {})       # of the latest forward, see _output_health
        self._health_before: tuple | None = None    # the chunk's first forward, + valid fraction
        if not len(self.norm):
            log.warning("TTA: %s has no normalisation parameters; adaptation will do nothing",
                        type(model).__name__)

    # ------------------------------------------------------------------ state
    @property
    def model(self) -> nn.Module | None:
        return self._model_ref()

    def _make_optimizer(self) -> torch.optim.Optimizer | None:
        cfg = self.config
        params = self._opt_params
        if not params:
            return None
        if cfg.optimizer == "adam":
            return torch.optim.Adam(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
        if cfg.optimizer == "adamw":
            return torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
        return torch.optim.SGD(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    def reset(self) -> None:
        """Original parameter values and a fresh optimiser (flags untouched)."""
        self._restore_values(self.original)
        self.optimizer = self._make_optimizer()

    def restore(self) -> None:
        """Original values and requires_grad flags, fresh optimiser (uninstall); bit-exact in
        every dtype (the saved copies are in the parameters' own dtype)."""
        self.original.restore()
        self.masters.sync()
        self.optimizer = self._make_optimizer()

    def _restore_values(self, snap: ParameterSnapshot) -> None:
        snap.restore_values()
        self.masters.sync()

    def optimizer_steps(self) -> int:
        """Steps the optimiser has taken since it was (re)created (Adam's step counter)."""
        if self.optimizer is None or not self._opt_params:
            return 0
        state = self.optimizer.state.get(self._opt_params[0], {})
        step = state.get("step", 0)
        return int(step.item() if isinstance(step, torch.Tensor) else step)

    # --------------------------------------------------------------- devices
    def _device(self, model: nn.Module) -> torch.device:
        for p in self.norm.params:
            return p.device
        for p in model.parameters():
            return p.device
        return torch.device("cpu")

    def model_dtype(self, model: nn.Module | None = None) -> torch.dtype:
        """The dtype inputs are cast to: that of the model's first floating-point parameter."""
        return model_dtype(model if model is not None else self.model)

    # --------------------------------------------------------------- losses
    def _loss(self, model: nn.Module, frames: PreparedFrames, device: torch.device) -> LossTerms:
        cfg = self.config
        dtype = self.model_dtype(model)
        with autocast(self.config.mixed_precision, device, dtype):
            outputs = self.forward(model, frames.images[None].to(dtype))
            decoded = self.output_adapter(outputs, frames.image_hw)
        self._health = _output_health(decoded)
        return compute_losses(frames.images[None], decoded, w_photo=cfg.w_photo, w_geo=cfg.w_geo,
                              w_smooth=cfg.w_smooth, ssim_weight=cfg.ssim_weight, ssim_window=cfg.ssim_window,
                              ssim_win_size=cfg.ssim_win_size, ssim_sigma=cfg.ssim_sigma,
                              normalise_scale=cfg.normalise_scale)

    def evaluate(self, images: Any, n_frames: int | None = None, resolution: int | None = None) -> LossTerms:
        """The self-supervised loss at the current parameters (no grad, no update).

        :param images: paths or a (F,3,H,W) tensor, as for :meth:`adapt`.
        """
        model = self.model
        if model is None:
            raise RuntimeError("the model has been deleted")
        cfg = self.config
        device = self._device(model)
        frames = prepare_frames(images, n_frames or cfg.n_frames, resolution or self.resolution(),
                                cfg.frame_selection, cfg.frame_stride, device, no_upscale=True)
        modes = [(m, m.training) for m in model.modules()]
        try:
            model.eval()
            with torch.no_grad():
                return self._loss(model, frames, device)
        finally:
            for m, mode in modes:
                m.training = mode

    # ------------------------------------------------------------------ adapt
    def resolution(self) -> int:
        """The adaptation width: ``min(config.resolution, host_resolution)``.  Frames are
        never resized above their own width either (see :func:`prepare_frames`)."""
        res = self.config.resolution
        return min(res, int(self.host_resolution)) if self.host_resolution else res

    def ladder(self) -> list[tuple[int, int]]:
        """(n_frames, width) rungs tried in order: fewer frames, then lower resolution."""
        cfg = self.config
        top = self.resolution()
        rungs = [(n, top) for n in range(cfg.n_frames, cfg.oom_min_frames - 1, -1)]
        rungs += [(cfg.oom_min_frames, r) for r in cfg.oom_resolutions if r < top]
        return rungs

    def adapt(self, images: Any, chunk_index: int = 0, frame_indices: Any = None,
              source_chunk: int | None = None) -> ChunkStats:
        """Adapt on ``images`` (paths or a (F,3,H,W) tensor); never raises.

        :param chunk_index: the chunk about to be inferred (for the record and warm-up).
        :param frame_indices: global frame numbers of ``images`` (for the record).
        :param source_chunk: the chunk ``images`` belong to (default ``chunk_index``).
        :return: this chunk's :class:`ChunkStats` (also appended to ``self.stats``).
        """
        st = ChunkStats(chunk=int(chunk_index), source_chunk=chunk_index if source_chunk is None else source_chunk)
        t0 = time.perf_counter()
        self._last_good: ParameterSnapshot | None = None
        try:
            self._adapt(images, frame_indices, st)
        except Exception as exc:  # noqa: BLE001 - never raise into the host
            st.note(f"error: {type(exc).__name__}: {exc}")
            log.warning("TTA: adaptation before chunk %s failed (%s: %s); continuing with the last good "
                        "parameters", chunk_index, type(exc).__name__, exc)
            with contextlib.suppress(Exception):
                if self._last_good is not None:
                    self._restore_values(self._last_good)
                for p in self.norm.params:
                    p.grad = None
                if self.optimizer is not None:
                    self.optimizer.zero_grad(set_to_none=True)
        finally:
            st.seconds = time.perf_counter() - t0
            self.stats.append(st)
        log.info("TTA chunk %s: %d steps, loss %s -> %s, %.2fs%s", st.chunk, st.steps, _fmt(st.loss_before),
                 _fmt(st.loss_after), st.seconds, f" ({st.skip_reason})" if st.skip_reason else "")
        return st

    def _adapt(self, images: Any, frame_indices: Any, st: ChunkStats) -> None:
        cfg = self.config
        model = self.model
        if model is None:
            st.note("no model (it was deleted)")
            return
        if st.chunk < cfg.warmup_chunks:
            st.note("warmup")
            return
        if self.optimizer is None:
            st.note("no normalisation parameters")
            return
        if cfg.steps == 0:
            st.note("steps=0")
            return
        if not cfg.accumulate:
            self.reset()
        device = self._device(model)
        dtype = self.model_dtype(model)
        st.model_dtype = str(dtype).replace("torch.", "")
        ac = autocast_in_use(self.config.mixed_precision, device, dtype)
        st.autocast = None if ac is None else str(ac).replace("torch.", "")
        self.masters.sync()            # the host (or the user) may have changed the parameters
        self._last_good = start = self.norm.snapshot()
        self._health_before = None
        with frozen_except(model, self.norm.params), \
                gradient_checkpointing(model, use_checkpointing(self.config.gradient_checkpointing, device)):
            for n, width in self.ladder():
                try:
                    frames = prepare_frames(images, n, width, cfg.frame_selection, cfg.frame_stride, device,
                                            no_upscale=True)
                    if frames.images.shape[0] < 2:
                        st.note(f"fewer than 2 frames ({frames.images.shape[0]})")
                        return
                    st.n_frames = int(frames.images.shape[0])
                    st.image_hw = frames.image_hw
                    st.frame_indices = _global_indices(frame_indices, frames.positions)
                    self._run_steps(model, frames, device, st)
                    if (cfg.measure_after or cfg.revert_on_divergence) and st.steps > 0:
                        with torch.no_grad():
                            after = self._loss(model, frames, device)
                        st.loss_after = float(after.total.detach())
                        st.terms_after = after.as_floats()
                        why = self._divergence(after) if cfg.revert_on_divergence else None
                        if why is not None:
                            self._revert(start, st, why)
                    elif st.steps == 0 and st.loss_before is not None:
                        st.loss_after = st.loss_before
                    return
                except Exception as exc:  # noqa: BLE001
                    if not is_out_of_memory(exc):
                        raise
                    st.oom_retries += 1
                    self._free_after_oom(device)
                    log.info("TTA chunk %s: out of memory with %d frames at width %d; trying the next rung",
                             st.chunk, n, width)
        st.note("out of memory at every rung of the ladder (skipped)")

    def _divergence(self, after: LossTerms) -> str | None:
        """Why the adaptation diverged (comparing the forward after the steps with the first
        forward of the chunk), or None."""
        if not after.is_finite():
            return "loss after adaptation is not finite"
        if self._health_before is None:
            return None
        fin_b, poses_b, scale_b, vf_b = self._health_before
        fin_a, poses_a, scale_a = self._health
        if fin_a < fin_b - 0.01:
            return f"finite depth/point outputs fell from {fin_b:.1%} to {fin_a:.1%}"
        if poses_b and not poses_a:
            return "camera poses became non-finite"
        for key, b in scale_b.items():
            a = scale_a.get(key)
            if a is None:
                return f"no finite {key} left"
            ratio = a / b
            if not (1.0 / MAX_SCALE_CHANGE <= ratio <= MAX_SCALE_CHANGE):
                return f"median |{key}| changed by a factor {ratio:.3g} (limit {MAX_SCALE_CHANGE:g})"
        vf_a = float(after.valid_fraction)
        if vf_b > 0 and vf_a < 0.5 * vf_b:
            return f"valid photometric projections fell from {vf_b:.1%} to {vf_a:.1%}"
        return None

    def _revert(self, start: ParameterSnapshot, st: ChunkStats, why: str) -> None:
        """Undo this chunk's steps: parameters as before the chunk, a fresh optimiser."""
        self._restore_values(start)
        self._last_good = start
        self.optimizer = self._make_optimizer()
        st.reverted = True
        st.note(f"diverged ({why}); reverted to the parameters before this chunk")
        log.warning("TTA chunk %s: adaptation diverged (%s); parameters reverted to their values before the chunk, "
                    "optimiser state reset", st.chunk, why)

    def _free_after_oom(self, device: torch.device) -> None:
        if self.optimizer is not None:
            self.optimizer.zero_grad(set_to_none=True)
        if self._last_good is not None:
            self._restore_values(self._last_good)
        if device.type == "cuda":
            torch.cuda.empty_cache()

    def _run_steps(self, model: nn.Module, frames: PreparedFrames, device: torch.device, st: ChunkStats) -> None:
        """Take the remaining steps of ``config.steps``; ``self._last_good`` follows each good step.

        A step is skipped only when the total loss (or the updated parameters) is not
        finite.  A finite loss always gives a step: float16 scaler overflows are retried at
        a lower scale (up to :data:`MAX_SCALER_RETRIES` times per step); any non-finite
        gradient entry left after that is zeroed (``grad_repairs``) and logged.
        """
        cfg = self.config
        opt = self.optimizer
        assert opt is not None
        dtype = self.model_dtype(model)
        use_scaler = device.type == "cuda" and (dtype == torch.float16 or (
            use_autocast(self.config.mixed_precision, device) and autocast_dtype(device, dtype) == torch.float16))
        scaler = torch.amp.GradScaler("cuda") if use_scaler else None
        retries = 0
        while st.steps + st.skipped_steps < cfg.steps:
            opt.zero_grad(set_to_none=True)
            for p in self.norm.params:
                p.grad = None
            terms = self._loss(model, frames, device)
            if st.loss_before is None and st.steps == 0:
                st.loss_before = float(terms.total.detach())
                st.terms_before = terms.as_floats()
                self._health_before = (*self._health, float(terms.valid_fraction))
            if not terms.is_finite():
                self._skip(st, "non-finite loss")
                continue
            if scaler is not None:
                scaler.scale(terms.total).backward()
            else:
                terms.total.backward()
            grads = self.masters.grads_to_masters()
            if scaler is not None:
                scaler.unscale_(opt)
            norms = torch.stack([g.detach().float().norm() for g in grads])
            total_norm = float(norms.norm())
            if not math.isfinite(total_norm):
                if scaler is not None and retries < MAX_SCALER_RETRIES:
                    retries += 1
                    st.scaler_retries += 1
                    scaler.update()                   # lower the scale and redo this step
                    continue
                bad = [n for n, g in zip(self.norm.names, grads) if not bool(torch.isfinite(g).all())]
                for g in grads:
                    torch.nan_to_num_(g, nan=0.0, posinf=0.0, neginf=0.0)
                st.grad_repairs += 1
                log.warning("TTA chunk %s: the loss is finite but %d gradient(s) held non-finite entries (%s); "
                            "those entries were zeroed and the step taken", st.chunk, len(bad),
                            ", ".join(bad[:3]) + (" ..." if len(bad) > 3 else ""))
                norms = torch.stack([g.detach().float().norm() for g in grads])
                total_norm = float(norms.norm())
            retries = 0
            self.last_grad_norms = dict(zip(self.norm.names, norms.tolist()))
            if cfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(self._opt_params, cfg.grad_clip)
            if scaler is not None:
                scaler.step(opt)
                scaler.update()
            else:
                opt.step()
            self.masters.write_back()
            if not self.norm.all_finite():
                self._skip(st, "non-finite parameters after the step")
                continue
            st.steps += 1
            st.grad_norm = total_norm
            self._last_good = self.norm.snapshot()
        opt.zero_grad(set_to_none=True)
        for p in self.norm.params:
            p.grad = None

    def _skip(self, st: ChunkStats, reason: str) -> None:
        st.skipped_steps += 1
        st.note(reason)
        if self.optimizer is not None:
            self.optimizer.zero_grad(set_to_none=True)
        if self._last_good is not None:
            self._restore_values(self._last_good)
        log.warning("TTA chunk %s: %s; step skipped, last good parameters kept", st.chunk, reason)


#: the divergence guard reverts an adaptation that changed the median |depth| or the median
#: |world point| on the chunk's frames by more than this factor (the losses are
#: scale-invariant, so nothing else stops a prediction's scale from running away)
MAX_SCALE_CHANGE = 10.0

#: float16 gradient-scaler overflows retried (each at half the scale) before a step's
#: remaining non-finite gradient entries are zeroed
MAX_SCALER_RETRIES = 8


def _output_health(decoded: Any) -> tuple[float, bool, dict[str, float]]:
    """Of one forward: (fraction of finite depth and world-point values, all camera poses
    finite, {'depth': median |depth|, 'world_points': median |coordinate|} over the finite
    values, where defined and > 0)."""
    try:
        with torch.no_grad():
            named = [(k, getattr(decoded, k, None)) for k in ("depth", "world_points")]
            named = [(k, t) for k, t in named if isinstance(t, torch.Tensor)]
            n = sum(t.numel() for _, t in named)
            fin = 0
            scales: dict[str, float] = {}
            for k, t in named:
                ok = torch.isfinite(t)
                fin += int(ok.sum())
                vals = t.detach()[ok].float().abs()
                if vals.numel():
                    m = float(vals.median())
                    if math.isfinite(m) and m > 0:
                        scales[k] = m
            poses = getattr(decoded, "world_from_cam", None)
            poses_ok = bool(torch.isfinite(poses).all()) if isinstance(poses, torch.Tensor) else True
        return (fin / n if n else 1.0), poses_ok, scales
    except Exception:  # noqa: BLE001 - a foreign output format: no opinion
        return 1.0, True, {}


def _global_indices(frame_indices: Any, positions: list[int]) -> list[int]:
    if frame_indices is None:
        return list(positions)
    try:
        seq = list(frame_indices)
        return [int(seq[p]) for p in positions]
    except Exception:  # noqa: BLE001
        return list(positions)


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4g}"
