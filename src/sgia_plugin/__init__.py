"""SGIA: scale anchoring of chunk aligners from scene invariants.

Each chunk's camera height above the ground plane (g) and road width (w) are constant
in the world, so their ratio between two chunks is the chunks' relative scale.  SGIA
replaces the host's overlap scale by that ratio in ``post_irls_alignment``; with
``alpha = 1`` the cumulative scale of chunk k telescopes to g_0 / g_k and stops drifting.

Two-line use on a VGGT-Long-style pipeline::

    import sgia_plugin
    sgia = sgia_plugin.install(pipeline)          # ... pipeline.run(); sgia.diagnostics

See docs/sgia.md for the method, every config field and the diagnostics.
"""

from .config import KITTI_CAMERA_HEIGHT_M, SGIAConfig
from .invariants import Invariants, estimate_invariants
from .plane import PlaneFit, fit_ground_plane
from .plugin import SGIAPlugin, install
from .scale import ScaleDecision, bridge_scale, decide_scale, fuse_scale, inject_scale, scale_poses

__all__ = [
    "SGIAConfig", "KITTI_CAMERA_HEIGHT_M",
    "Invariants", "estimate_invariants",
    "PlaneFit", "fit_ground_plane",
    "ScaleDecision", "decide_scale", "bridge_scale", "fuse_scale", "inject_scale", "scale_poses",
    "SGIAPlugin", "install",
]
