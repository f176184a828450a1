"""Host side of the plug-in layer: hook specs, plugin managers, host adapters, the
in-tree VGGT-Long-style and SwiftVGGT-style loops, the simulated model, evaluation and
the ``vggt-align`` command line."""

from .hookspecs import ENTRY_POINT_GROUP, PROJECT_NAME, hookimpl, hookspec
from .manager import attach, detach, get_attachment, load_entry_point_plugins, make_plugin_manager
from .prediction import ChunkPrediction, ChunkValidationError, Overlap
from .sim3 import Sim3, accumulate, umeyama

__all__ = [
    "ENTRY_POINT_GROUP", "PROJECT_NAME", "hookimpl", "hookspec",
    "attach", "detach", "get_attachment", "load_entry_point_plugins", "make_plugin_manager",
    "ChunkPrediction", "ChunkValidationError", "Overlap",
    "Sim3", "accumulate", "umeyama",
]

__version__ = "0.1.0"
