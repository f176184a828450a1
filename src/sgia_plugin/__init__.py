"""SGIA: scale anchoring of chunk aligners from scene invariants.

Each chunk's camera height above the ground plane (g) and road width (w) are constant
in the world, so their ratio between two chunks is the chunks' relative scale.  SGIA
replaces the host's overlap scale by that ratio in ``post_irls_alignment``; with
``alpha = 1`` the cumulative scale of chunk k telescopes to g_0 / g_k and stops drifting.

Two-line use on a VGGT-Long-style pipeline::

    import sgia_plugin
    sgia = sgia_plugin.install(pipeline)          # ... pipeline.run(); sgia.diagnostics

``mode="global"`` fuses every chunk's invariant with the host's relative scales in one
robust least-squares solve (``post_sequential_alignment``); ``mode="online"`` does the same
over a fixed-lag window as each pair arrives.  Loop-closure edges (``post_loop_alignment``)
get the invariant scale g_a / g_b (or enter the global solve as measurements) and a false
loop is rejected against the SGIA-fixed chain.  See docs/sgia.md for the method, every
config field and the diagnostics.
"""

from sgia_plugin.config import KITTI_CAMERA_HEIGHT_M, SGIAConfig
from sgia_plugin.geometry.invariants import Invariants, estimate_invariants
from sgia_plugin.geometry.plane import PlaneFit, fit_ground_plane
from sgia_plugin.plugin import SGIAPlugin, install
from sgia_plugin.solve.chain import solve_global_scales
from sgia_plugin.solve.online import FixedLagSolver, OnlineSolution, solve_fixed_lag
from sgia_plugin.solve.pairwise import ScaleDecision, bridge_scale, decide_scale, fuse_scale, inject_scale
from sgia_plugin.solve.settings import GlobalSettings
from sgia_plugin.solve.solution import GlobalSolution
from sgia_plugin.solve.with_loops import LoopFit, solve_with_loops
from sgia_plugin.status import Decision, SolveStatus

__all__ = [
    "SGIAConfig", "KITTI_CAMERA_HEIGHT_M",
    "Invariants", "estimate_invariants",
    "PlaneFit", "fit_ground_plane",
    "ScaleDecision", "decide_scale", "bridge_scale", "fuse_scale", "inject_scale", "Decision", "SolveStatus",
    "SGIAPlugin", "install",
    "GlobalSettings", "GlobalSolution", "OnlineSolution", "FixedLagSolver", "solve_global_scales", "solve_fixed_lag",
    "LoopFit", "solve_with_loops",
]
