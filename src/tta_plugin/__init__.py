"""TTA: test-time adaptation of normalisation layers before chunk inference.

Two lines in an existing VGGT-Long script::

    import tta_plugin
    plugin = tta_plugin.install(pipeline)      # paper defaults; TTAConfig fields as keywords
    pipeline.run()
    plugin.uninstall()                         # detaches and restores the model bit-exactly

Modules: ``config`` (TTAConfig), ``params`` (which parameters adapt), ``decoding`` (VGGT
outputs -> depth, poses, intrinsics), ``ssim`` and ``losses`` (self-supervised losses),
``frames`` (frame selection and resizing), ``checkpointing``, ``adapter``
(TestTimeAdapter), ``plugin`` (the hook, install).  Test models and scenes (a
VGGT-architecture model, a tiny VGGT-format model, a rendered driving scene, host model
wrappers) live in the subpackage ``tta_plugin.testing``, which the library never imports.

Precision: models held in float32, bfloat16 or float16, with or without autocast.
"""

from .adapter import ChunkStats, TestTimeAdapter
from .config import TTAConfig
from .decoding import DecodedOutputs, decode_vggt_outputs, matrix_output_adapter
from .losses import LossTerms, compute_losses
from .params import NormParameters, select_norm_parameters
from .plugin import TTAPlugin, host_resolution, install

__all__ = [
    "TTAConfig",
    "TTAPlugin",
    "TestTimeAdapter",
    "ChunkStats",
    "install",
    "host_resolution",
    "DecodedOutputs",
    "decode_vggt_outputs",
    "matrix_output_adapter",
    "LossTerms",
    "compute_losses",
    "NormParameters",
    "select_norm_parameters",
]
