"""Host side of the plug-in layer.

Rooms (lower layers never import higher ones; ``tests/test_architecture.py`` checks it):

- :mod:`chunk_adapters.core`: the contract both sides import: hook specs, ``Sim3``,
  ``ChunkPrediction``/``Overlap``, the chunking rule, the guards and shared defaults;
- :mod:`chunk_adapters.io`: atomic writes, pose files, chunk files;
- :mod:`chunk_adapters.align`: the hosts' own alignment numerics (VGGT-Long's IRLS,
  SwiftVGGT's overlap mask and Umeyama);
- :mod:`chunk_adapters.hosts`: the adapters that patch real hosts at their seams, and the
  registry that picks one for a pipeline;
- :mod:`chunk_adapters.reference_hosts`: minimal in-tree VGGT-Long-style and SwiftVGGT-style loops;
- :mod:`chunk_adapters.sim`: the simulated VGGT models and their data.

The user tools (realign, evaluation, plots, the ``vggt-align`` command) live in
:mod:`vggt_align`.  This module re-exports the public names.
"""

from chunk_adapters.core.guards import load_entry_point_plugins, make_plugin_manager
from chunk_adapters.core.hookspecs import ENTRY_POINT_GROUP, PROJECT_NAME, hookimpl, hookspec
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction, ChunkValidationError
from chunk_adapters.core.sim3 import Sim3, accumulate, umeyama
from chunk_adapters.hosts.backbones import UnsupportedBackboneError, backbone_of
from chunk_adapters.hosts.registry import attach, detach, get_attachment

__all__ = [
    "ENTRY_POINT_GROUP", "PROJECT_NAME", "hookimpl", "hookspec",
    "attach", "detach", "get_attachment", "backbone_of", "UnsupportedBackboneError", "load_entry_point_plugins", "make_plugin_manager",
    "ChunkPrediction", "ChunkValidationError", "Overlap",
    "Sim3", "accumulate", "umeyama",
]

__version__ = "0.1.0"
