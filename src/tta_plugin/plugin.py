"""The ``pre_chunk_inference`` hook implementation (:class:`TTAPlugin`) and :func:`install`.

The plugin adapts the torch model the host adapter passes to the hook (or the one given to
it), under the 'previous' (paper) or 'current' protocol, and never raises into the host:
a failure becomes a ``skip_reason`` in ``stats``.  docs/tta.md describes the protocol.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Sequence

import torch
from torch import nn

from chunk_adapters.core.hookspecs import hookimpl

from .adapter import ChunkStats, ModelForward, TestTimeAdapter
from .config import TTAConfig
from .decoding import OutputAdapter
from .frames import prepare_frames

log = logging.getLogger(__name__)

__all__ = ["TTAPlugin", "install", "host_resolution"]


def host_resolution(pipeline: Any) -> int | None:
    """The width (px) the host infers at, where the host says: ``pipeline.model.resolution``
    (the in-tree ``TorchChunkModel``), ``pipeline.model.img_size`` or ``pipeline.img_size``
    (an int).  None otherwise: then only the frames' own width caps adaptation (a
    SwiftVGGT-style host hands over its model-input tensor, already at its width)."""
    host_model = getattr(pipeline, "model", None)
    for obj, name in ((host_model, "resolution"), (host_model, "img_size"), (pipeline, "img_size")):
        v = getattr(obj, name, None) if obj is not None else None
        if isinstance(v, int) and not isinstance(v, bool) and v >= 14:
            return v
    return None


@dataclass
class _HeldChunk:
    """What the plugin keeps of the last chunk for the 'previous' protocol."""

    chunk_index: int
    images: Any                  # list of paths, or prepared (n,3,H,W) frames
    frame_indices: list[int]


class TTAPlugin:
    """Test-time adaptation as a ``vggt_align`` plugin.

    :param config: :class:`TTAConfig`; keyword ``overrides`` replace its fields.
    :param model: the torch model to adapt; None adapts the ``model`` each hook call passes
        (the host adapter finds it at that call, so a model the host loads inside ``run()``
        is found), held through a weak reference.
    :param output_adapter: decoder for a non-VGGT output format.
    :param forward: ``forward(model, images (1,S,3,H,W)) -> outputs`` for a model that is
        not called as ``model(images)``.
    :param host_resolution_override: the width the host infers at; None finds it at the
        first hook call (:func:`host_resolution`).  Adaptation runs at
        ``min(config.resolution, host width, the frames' own width)``.

    Attributes:
        stats: one :class:`~tta_plugin.adapter.ChunkStats` per hook call, in order.
        pipeline: the host the plugin is installed on (None when used directly).
    """

    def __init__(self, config: TTAConfig | None = None, model: nn.Module | None = None,
                 output_adapter: OutputAdapter | None = None, forward: ModelForward | None = None,
                 host_resolution_override: int | None = None, **overrides: Any) -> None:
        cfg = config or TTAConfig()
        self.config = cfg.replace(**overrides) if overrides else cfg
        self.model = model
        self.output_adapter = output_adapter
        self.forward = forward
        self.pipeline: Any = None
        self.host_resolution: int | None = host_resolution_override
        self.stats: list[ChunkStats] = []
        self._adapters: list[TestTimeAdapter] = []
        self._held: _HeldChunk | None = None

    # -------------------------------------------------------------- adapters
    @property
    def adapter(self) -> TestTimeAdapter | None:
        """The adapter of the most recently seen model (None before the first hook call)."""
        for ad in reversed(self._adapters):
            if ad.model is not None:
                return ad
        return None

    def adapter_for(self, model: nn.Module) -> TestTimeAdapter:
        """The adapter of ``model``, created (and its originals snapshotted) on first sight."""
        for ad in self._adapters:
            if ad.model is model:
                return ad
        ad = TestTimeAdapter(model, self.config, output_adapter=self.output_adapter, forward=self.forward,
                             weak=self.model is None, host_resolution=self.host_resolution)
        self._adapters.append(ad)
        return ad

    def resolve_model(self, hook_model: Any = None) -> nn.Module | None:
        """The model to adapt: the one given to the plugin, else the hook's ``model`` when it
        is an ``nn.Module``, else None."""
        if self.model is not None:
            return self.model
        return hook_model if isinstance(hook_model, nn.Module) else None

    # ------------------------------------------------------------------ hook
    @hookimpl
    def pre_chunk_inference(self, pipeline: Any, chunk_index: int, frame_indices: Sequence[int], images: Any,
                            model: Any) -> None:
        """Adapt the model before the host infers chunk ``chunk_index``; never raises."""
        t0 = time.perf_counter()
        try:
            self._on_chunk(pipeline, int(chunk_index), frame_indices, images, model)
        except Exception as exc:  # noqa: BLE001 - a plugin must never break the host
            st = ChunkStats(chunk=int(chunk_index), skip_reason=f"error: {type(exc).__name__}: {exc}",
                            seconds=time.perf_counter() - t0)
            self.stats.append(st)
            log.warning("TTA: pre_chunk_inference failed at chunk %s (%s: %s); the host continues unadapted",
                        chunk_index, type(exc).__name__, exc)
        return None

    def _on_chunk(self, pipeline: Any, chunk_index: int, frame_indices: Sequence[int], images: Any,
                  hook_model: Any) -> None:
        cfg = self.config
        indices = [int(i) for i in frame_indices] if frame_indices is not None else []
        if self._held is not None and chunk_index <= self._held.chunk_index:
            self._held = None  # a new run (or a re-run) of the host
        model = self.resolve_model(hook_model)
        try:
            if model is None:
                self.stats.append(ChunkStats(chunk=chunk_index, skip_reason="no model found"))
                return
            if self.host_resolution is None:
                self.host_resolution = host_resolution(pipeline)
            adapter = self.adapter_for(model)
            adapter.host_resolution = self.host_resolution
            if cfg.source == "current":
                self.stats.append(adapter.adapt(images, chunk_index, indices, source_chunk=chunk_index))
            elif self._held is None:
                self.stats.append(ChunkStats(chunk=chunk_index, skip_reason="no previous chunk"))
            else:
                held = self._held
                self.stats.append(adapter.adapt(held.images, chunk_index, held.frame_indices,
                                                source_chunk=held.chunk_index))
        finally:
            if cfg.source == "previous":
                try:
                    self._held = self._keep(chunk_index, images, indices)
                except Exception as exc:  # noqa: BLE001
                    self._held = None
                    log.warning("TTA: cannot keep chunk %s's frames for the next chunk (%s: %s)",
                                chunk_index, type(exc).__name__, exc)

    def _keep(self, chunk_index: int, images: Any, indices: list[int]) -> _HeldChunk:
        """Paths are kept as a list; a tensor is reduced now to the frames adaptation uses
        (so the host's full-resolution chunk is not held alive)."""
        if isinstance(images, torch.Tensor):
            cfg = self.config
            res = cfg.resolution if not self.host_resolution else min(cfg.resolution, self.host_resolution)
            frames = prepare_frames(images, cfg.n_frames, res, cfg.frame_selection, cfg.frame_stride,
                                    no_upscale=True)
            kept = [indices[p] for p in frames.positions] if len(indices) == images.shape[-4] else []
            return _HeldChunk(chunk_index, frames.images.detach().clone(), kept)
        return _HeldChunk(chunk_index, list(images), indices)

    # ------------------------------------------------------------- lifecycle
    def restore(self) -> None:
        """Put every adapted model back to its original values and requires_grad flags."""
        for ad in self._adapters:
            ad.restore()

    def uninstall(self) -> None:
        """Detach from the host (if installed) and restore the model(s) bit-exactly."""
        if self.pipeline is not None:
            from chunk_adapters import detach
            try:
                detach(self.pipeline, self)
            finally:
                self.pipeline = None
        self.restore()
        self._held = None

    def summary(self) -> dict[str, Any]:
        """Counts over ``stats``: chunks adapted, steps, skips by reason, total seconds."""
        reasons: dict[str, int] = {}
        for st in self.stats:
            if st.skip_reason:
                reasons[st.skip_reason] = reasons.get(st.skip_reason, 0) + 1
        return {"chunks": len(self.stats), "adapted": sum(st.adapted for st in self.stats),
                "steps": sum(st.steps for st in self.stats), "seconds": sum(st.seconds for st in self.stats),
                "skips": reasons}


#: backbones TTA refuses at install, and why
_UNSUPPORTED_BACKBONES = {
    "mapanything": "VGGT-Long's MapAnything backbone (Weights.model 'Mapanything'): the mapanything package is not "
                   "on PyPI, so its model cannot be built or tested here and no decoder of its outputs is included",
    "da3": "DA3-Streaming's DepthAnything3 model: no decoder of its outputs is included (its weights cannot be "
           "fetched to test one)",
}


def _backbone_output_adapter(pipeline: Any, output_adapter: OutputAdapter | None) -> OutputAdapter | None:
    """The decoder for the host's backbone (Pi3: :func:`tta_plugin.pi3_decoding.decode_pi3_outputs`),
    ``output_adapter`` when given; a backbone TTA does not support is refused by name."""
    from chunk_adapters import UnsupportedBackboneError, backbone_of

    backbone = backbone_of(pipeline)
    if backbone in _UNSUPPORTED_BACKBONES:
        raise UnsupportedBackboneError(f"tta_plugin does not support {_UNSUPPORTED_BACKBONES[backbone]}; "
                                       f"sgia_plugin supports this host")
    if output_adapter is None and backbone == "pi3":
        from tta_plugin.pi3_decoding import decode_pi3_outputs

        return decode_pi3_outputs
    return output_adapter


def install(pipeline: Any, model: nn.Module | None = None, *, config: TTAConfig | None = None,
            output_adapter: OutputAdapter | None = None, forward: ModelForward | None = None,
            **config_fields: Any) -> TTAPlugin:
    """Attach test-time adaptation to a host pipeline (VGGT-Long / SwiftVGGT, real or in-tree).

    :param model: the torch model; None adapts the model the host adapter passes to the hook.
    :param config_fields: :class:`TTAConfig` fields, e.g. ``steps=3, lr=1e-4``.
    :return: the plugin; ``plugin.uninstall()`` detaches it and restores the model.

    Raises:
        TypeError: when ``pipeline`` is not a supported host, or a field name is unknown;
            ``UnsupportedBackboneError`` (a TypeError) naming a backbone TTA does not support
            (MapAnything, DA3-Streaming's DepthAnything3).  Pi3 gets its own decoder.
        ValueError: for an invalid config value.
    """
    from chunk_adapters import attach

    output_adapter = _backbone_output_adapter(pipeline, output_adapter)
    plugin = TTAPlugin(config, model=model, output_adapter=output_adapter, forward=forward, **config_fields)
    attach(pipeline, plugin)
    plugin.pipeline = pipeline
    return plugin
