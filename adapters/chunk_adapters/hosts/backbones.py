"""Which model (backbone) a host pipeline runs, read from the host object.

VGGT-Long picks its model adapter by ``config['Weights']['model']`` (``base_models/base_model.py``:
``'VGGT'`` -> ``VGGTAdapter``, ``'Pi3'`` -> ``Pi3Adapter``, ``'Mapanything'`` -> ``MapAnythingAdapter``);
the adapter object is ``pipeline.model`` until ``process_long_sequence`` deletes it, so the config is
read first and the adapter's class name second.  DA3-Streaming always runs ``DepthAnything3``;
SwiftVGGT always runs VGGT.  Plugins use the answer to refuse, at install, a backbone they do not
support (by name), and to pick the decoder of its outputs.
"""

from __future__ import annotations

from typing import Any

__all__ = ["VGGT_LONG_BACKBONES", "UnsupportedBackboneError", "backbone_of", "vggt_long_backbone"]

#: VGGT-Long's ``Weights.model`` values -> our backbone names.
VGGT_LONG_BACKBONES = {"VGGT": "vggt", "Pi3": "pi3", "Mapanything": "mapanything"}
#: VGGT-Long's model-adapter classes -> our backbone names.
_ADAPTER_CLASSES = {"VGGTAdapter": "vggt", "Pi3Adapter": "pi3", "MapAnythingAdapter": "mapanything"}


class UnsupportedBackboneError(TypeError):
    """A host runs a model this package (or a plugin) does not support; the message names it."""


def vggt_long_backbone(pipeline: Any) -> str:
    """The backbone of a VGGT-Long pipeline: 'vggt', 'pi3' or 'mapanything'.

    Reads ``pipeline.config['Weights']['model']``; without one, the class of ``pipeline.model``
    (a model adapter of a type not listed here, or none: 'vggt', VGGT-Long's first backbone and
    the only one of its older versions).

    :raises UnsupportedBackboneError: for a ``Weights.model`` VGGT-Long names but we do not know.
    """
    config = getattr(pipeline, "config", None)
    weights = config.get("Weights") if isinstance(config, dict) else None
    name = weights.get("model") if isinstance(weights, dict) else None
    if name is not None:
        try:
            return VGGT_LONG_BACKBONES[str(name)]
        except KeyError:
            raise UnsupportedBackboneError(
                f"VGGT-Long backbone Weights.model = {name!r} is not supported (supported: "
                f"{', '.join(repr(k) for k in VGGT_LONG_BACKBONES)})") from None
    cls = type(getattr(pipeline, "model", None)).__name__
    return _ADAPTER_CLASSES.get(cls, "vggt")


def backbone_of(pipeline: Any) -> str:
    """The backbone of any supported host pipeline: 'vggt', 'pi3', 'mapanything' or 'da3'.

    :raises UnsupportedBackboneError: naming an unknown VGGT-Long ``Weights.model``.
    """
    if callable(getattr(pipeline, "align_2pcds", None)):        # DA3-Streaming (built on VGGT-Long)
        return "da3"
    if callable(getattr(pipeline, "run_single_temporal_chunk", None)):   # SwiftVGGT
        return "vggt"
    return vggt_long_backbone(pipeline)
