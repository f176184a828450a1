"""SGIA configuration: one dataclass, paper defaults, validated on construction.

Units: every length threshold is a *ratio* (unitless) because each chunk has its own
unknown scale; the one absolute length is ``camera_height`` (metres), used only for the
optional metric output.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Mapping

from sgia_plugin.solve.attitude_settings import AttitudeSettings
from sgia_plugin.solve.settings import GlobalSettings
from sgia_plugin.validation import field_checker, is_number, plain_scalars

__all__ = ["SGIAConfig", "AttitudeSettings", "KITTI_CAMERA_HEIGHT_M"]

#: Height of the KITTI odometry camera above the road, metres.
KITTI_CAMERA_HEIGHT_M = 1.65


@dataclass(frozen=True)
class SGIAConfig:
    """Every knob of SGIA.  Defaults are the paper's where it gives one.

    Candidates
        rho: fraction of image rows, counted from the bottom, searched for ground (0.3).
        tau: confidence percentile; candidates need confidence >= this percentile (40).
        candidate_budget: candidates kept per chunk after filtering (10 000).
        sample_run_length: candidates are drawn as runs of this many horizontally
            adjacent pixels (cache-friendly gathers; 1 = independent pixels).
        draw_factor: over-draw factor before the confidence filter (>= 1).

    Plane (RANSAC)
        ransac_iterations: hypotheses, all scored in one vectorised batch (256).
        ransac_threshold_ratio: inlier band half-width as a fraction of the rough
            camera-to-ground distance (0.05: 8 cm for a 1.65 m camera).
        ransac_score_points: hypotheses are first scored on this many candidates (a
            random subset), None scores on all of them.
        ransac_verify_top: the best-scoring ground-like hypotheses re-scored on all
            candidates before the winner is chosen.
        refit_iterations: SVD refits on the inliers (each re-selects the inliers).
        refit_shrink: after refit k the inlier band is ``threshold * refit_shrink**(k+1)``
            (coarse to fine; 1.0 keeps the RANSAC band).
        max_normal_angle_deg: largest angle between the plane normal and the cameras'
            up axis for a plane to count as ground (rejects walls, the back of a truck).
        camera_down: the camera's "down" axis in camera coordinates; (0, 1, 0) for
            OpenCV / KITTI / VGGT cameras (x right, y down, z forward).
        max_height_mismatch: the plane's inliers must lie, in the median, g (1 +- this)
            below their own cameras along the up axis; otherwise -> 'plane not ground-like'.
        min_candidates: fewer candidates than this -> 'too few candidates'.
        min_ground_points: fewer plane inliers than this -> 'no plane'.
        min_inlier_ratio: smaller inlier ratio than this -> 'no plane'.

    Ground height g
        local_refine: measure each camera's height above its own local ground plane
            (fitted to the frame's ground candidates, seeded by the chunk plane) instead of
            above the one chunk plane; robust to slope changes within a chunk (True).
        local_hypotheses: RANSAC hypotheses per frame for the local planes (all frames
            scored in one batch); the local planes then refit like the chunk plane.
        local_sample_band: the triples of a frame's hypotheses are drawn from its
            candidates within this fraction of the rough camera-to-ground distance of the
            chunk plane (all of the frame's candidates when fewer than 3 are).
        local_score_points: each frame's hypotheses are scored on up to this many of its
            candidates (evenly strided).
        local_refit_iterations: least-squares refits of the local planes.
        local_window: a frame's plane passes through its own ground inliers with the
            mean normal of frames f - local_window .. f + local_window (0: own normal).
        min_local_points: ground candidates a frame needs for a local plane.
        max_local_tilt_deg: largest angle between a local plane and the chunk plane.
        min_frame_ratio: fraction of frames that must see ground (>= min_points_per_frame
            inliers) above the plane; fewer -> 'ground seen in too few frames'.
        min_points_per_frame: inliers a frame needs to count as seeing the ground.
        max_height_spread: largest robust relative spread (1.4826 MAD / median) of the
            per-frame camera heights; larger -> 'inconsistent camera heights'.
        full_inlier_ratio: inlier ratio that earns full confidence.
        precision_scale: relative standard error of an invariant's per-frame median at
            which its confidence halves (confidence ~ 1 / (1 + (rel_se / precision_scale)^2)).
        min_confidence: a g or w with confidence below this is not used.

    Road width w
        use_width: estimate w and fuse it into the scale (True).
        width_percentile: the lateral extent is taken between this percentile and its
            complement, per frame, and divided by (1 - 2 p / 100) (exact for a uniformly
            covered strip).
        min_width_points_per_frame: ground inliers a frame needs for its own width.
        max_width_spread: largest relative spread of the per-frame widths.
        width_ratio_tolerance: the width ratio is dropped (ground only) when it differs
            from the ground ratio by more than this relative amount; None never drops it.

    Scale
        lambda_g, lambda_w: fusion weights of the ground and width ratios (0.7 / 0.3),
            each further multiplied by the pair's confidence of that invariant.
        alpha: blend s = alpha s_sgia + (1 - alpha) s_host (1.0: pure SGIA, SE(3)-like).
        adaptive_alpha: alpha = min_alpha + (max_alpha - min_alpha) * pair confidence.
        min_alpha, max_alpha: bounds of the adaptive alpha.
        pivot: the point whose image under the host's transform is kept when the scale
            is replaced: 'overlap_points' (the confidence-weighted centroid of the
            overlap's points in chunk b, ``Overlap.centroid_b()``; the design's rule) or
            'overlap_cameras' (the centroid of chunk b's overlap camera centres: the
            trajectory is what is evaluated, and the points' centroid lies tens of metres
            ahead of the cameras, so with a scale bias inside chunks it moves them more).
        max_bridge_chunks: when chunk a of a pair has no ground but chunk b has, the
            scale is anchored on the nearest earlier chunk with a ground, at most this many
            chunks back (source 'bridge'), so that chunks without a ground do not pass the
            host's scale error on to the rest of the sequence; 0 disables.
        max_host_deviation: SGIA's scale is rejected ('disagrees with the host') when
            |log(s_sgia / s_host)| > log(1 + max_host_deviation); None disables.

    Mode (how the pair scales are decided)
        mode: 'sequential' (the paper's pairwise rule, decided per pair in
            ``post_irls_alignment``), 'global' (every chunk's scale from one robust
            least-squares over all invariants and all host scales, in
            ``post_sequential_alignment``; no per-pair answer is written, a failed solve
            leaves the host's transforms) or
            'online' (the same model over a fixed-lag window of the last ``online_window``
            chunks, decided as each pair arrives, for hosts that use every pair at once).
            See :mod:`sgia_plugin.solve.chain`.
        solve: the knobs of the global and online solves, a
            :class:`~sgia_plugin.solve.settings.GlobalSettings` (robust loss, bias prior,
            noise levels, iterations; its defaults are the benchmarked ones).  Given as a
            ``GlobalSettings`` or a mapping of its fields (``solve={"loss": "huber"}``; in
            ``with_`` a mapping changes only those fields of the current settings).
        global_use_width: add the road width as a second invariant (its own offset and noise
            level) to the global and online solves.
        online_window: chunks per window solve in ``mode = 'online'``.

    Attitude (pitch anchoring, ``mode = 'global'`` only)
        attitude: an :class:`~sgia_plugin.solve.attitude_settings.AttitudeSettings`, a mapping
            of its fields (``attitude={"enabled": True}``) or a bare choice (``attitude=True``,
            ``False``, ``'auto'``): the global answer also takes out the pitch each chunk turns
            by inside itself, measured from its cameras' path over its own road (docs/sgia.md,
            "Attitude anchoring").  'auto' (default): only when the run's own evidence says
            the chunks turn; True: always; False: never.

    Loop closure (``post_loop_alignment`` and the loop edges of ``post_sequential_alignment``)
        loop_edges: answer the hosts' loop edges (True); False leaves them to the host.
        loop_gate: reject a loop edge whose rotation or translation disagrees with the
            SGIA-fixed chain by more than the bounds below; a rejected edge is dropped from
            the host's pose graph (``REJECT_LOOP``).
        loop_lock: once SGIA has fixed the chunk scales (every pair answered, or the global
            solve ran), the host's loop pose graph runs with the scales held (SE(3)) instead of
            its Sim(3) graph, which re-opens them (hook ``loop_optimizer_locks``).  'auto'
            (default): hold them when the run's loop edges agree with SGIA's chain in scale
            (the edges' scale residuals within their uncertainty, a chi-square test), keep
            the host's graph when they disagree (the loops see a scale error the chain has);
            True: always hold; False: never (docs/sgia.md, "Loop closure").
        loop_max_rotation_deg: largest rotation between a loop edge and the chain.
        loop_max_translation_ratio: largest distance between the pivot mapped by the loop
            edge and by the chain, as a fraction of the path length between the two chunks.
        loop_check_z: in the global solve, a loop edge whose scale or tilt (roll and pitch)
            differs from the chain's by more than this many standard deviations is dropped
            (the standard deviations from this run: the host pairs' and loops' noise levels,
            the chunks' measured pitch turns); needs ``loop_gate``.
        loop_tilt_floor_deg: the smallest tilt standard deviation of that check (degrees).

    SE(3) runs (the host's fit has unit scale: VGGT-Long ``using_sim3: False`` as for MapAnything,
    DA3-Streaming ``align_method: 'se3'``; the adapter says so in ``PairRecord.host_fit``)
        se3_runs: 'correct' (default): each pair's scale is the invariant ratio g_a / g_b, the
            host's unit scale is no measurement (no joint solve with it, no host-agreement
            guard); a pair without invariants keeps scale 1.  This removes a metric model's
            per-chunk scale error (and puts a non-metric model's chunks at one scale).
            'report': SGIA measures and records the same scales but leaves the host's SE(3)
            transforms (``s_final`` = 1; with ``camera_height`` each chunk's metric scale error
            g_k / camera_height - 1 is in the diagnostics).

    Metric option
        camera_height: the camera's real height above the ground in metres (KITTI: 1.65);
            with it the plugin exposes ``metric_scale()``.  None: no metric output.

    seed: seed of every random draw; same input + seed -> bit-identical output.
    """

    # candidates
    rho: float = 0.3
    tau: float = 40.0
    candidate_budget: int = 10_000
    sample_run_length: int = 4
    draw_factor: float = 1.15
    # plane
    ransac_iterations: int = 256
    ransac_threshold_ratio: float = 0.05
    ransac_score_points: int | None = 1024
    ransac_verify_top: int = 8
    refit_iterations: int = 3
    refit_shrink: float = 0.7
    max_normal_angle_deg: float = 30.0
    camera_down: tuple[float, float, float] = (0.0, 1.0, 0.0)
    max_height_mismatch: float = 0.5
    min_candidates: int = 100
    min_ground_points: int = 100
    min_inlier_ratio: float = 0.15
    # ground height
    local_refine: bool = True
    local_hypotheses: int = 32
    local_sample_band: float = 0.3
    local_score_points: int = 96
    local_refit_iterations: int = 3
    local_window: int = 2
    min_local_points: int = 10
    max_local_tilt_deg: float = 15.0
    min_frame_ratio: float = 0.5
    min_points_per_frame: int = 3
    max_height_spread: float = 0.15
    full_inlier_ratio: float = 0.5
    precision_scale: float = 0.01
    min_confidence: float = 0.2
    # road width
    use_width: bool = True
    width_percentile: float = 1.0
    min_width_points_per_frame: int = 30
    max_width_spread: float = 0.25
    width_ratio_tolerance: float | None = 0.1
    # scale
    lambda_g: float = 0.7
    lambda_w: float = 0.3
    alpha: float = 1.0
    adaptive_alpha: bool = False
    min_alpha: float = 0.5
    max_alpha: float = 1.0
    pivot: str = "overlap_points"
    max_bridge_chunks: int = 10
    max_host_deviation: float | None = 0.3
    # mode: the global solve (default, from benchmarks/bench_sgia_global.py) or the paper's pairwise rule
    mode: str = "global"
    solve: GlobalSettings = field(default_factory=GlobalSettings)
    global_use_width: bool = False
    online_window: int = 20
    # attitude (pitch) anchoring: 'auto' by default (on where the run's evidence says the chunks turn)
    attitude: AttitudeSettings = field(default_factory=AttitudeSettings)
    # loop closure
    loop_edges: bool = True
    loop_gate: bool = True
    loop_lock: bool | str = "auto"
    loop_max_rotation_deg: float = 10.0
    loop_max_translation_ratio: float = 0.05
    loop_check_z: float = 4.0
    loop_tilt_floor_deg: float = 0.5
    # SE(3) runs
    se3_runs: str = "correct"
    # metric
    camera_height: float | None = None
    # determinism
    seed: int = 0

    def __post_init__(self) -> None:
        plain_scalars(self)
        if isinstance(self.solve, Mapping):
            object.__setattr__(self, "solve", GlobalSettings.from_mapping(self.solve, owner="SGIAConfig.solve"))
        if not isinstance(self.solve, GlobalSettings):
            raise TypeError(f"SGIAConfig.solve={self.solve!r}: must be a GlobalSettings or a mapping of its fields")
        object.__setattr__(self, "attitude", AttitudeSettings.coerce(self.attitude, owner="SGIAConfig.attitude"))
        check = field_checker(self, "SGIAConfig")
        check(is_number(self.rho) and 0.0 < self.rho <= 1.0, "rho", "in (0, 1]")
        check(is_number(self.tau) and 0.0 <= self.tau < 100.0, "tau", "in [0, 100)")
        for name in ("candidate_budget", "ransac_iterations", "sample_run_length", "ransac_verify_top",
                     "min_candidates", "min_ground_points", "min_points_per_frame",
                     "min_width_points_per_frame", "local_hypotheses", "min_local_points", "local_score_points",
                     "local_refit_iterations"):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, "an integer >= 1")
        check(self.candidate_budget >= 3, "candidate_budget", ">= 3")
        check(isinstance(self.refit_iterations, int) and self.refit_iterations >= 0, "refit_iterations",
              "an integer >= 0")
        check(isinstance(self.max_bridge_chunks, int) and not isinstance(self.max_bridge_chunks, bool)
              and self.max_bridge_chunks >= 0, "max_bridge_chunks", "an integer >= 0")
        check(isinstance(self.local_window, int) and not isinstance(self.local_window, bool)
              and self.local_window >= 0, "local_window", "an integer >= 0")
        check(self.ransac_score_points is None
              or (isinstance(self.ransac_score_points, int) and self.ransac_score_points >= 3),
              "ransac_score_points", "None or an integer >= 3")
        check(is_number(self.refit_shrink) and 0.0 < self.refit_shrink <= 1.0, "refit_shrink", "in (0, 1]")
        check(is_number(self.draw_factor) and self.draw_factor >= 1.0, "draw_factor", ">= 1")
        check(is_number(self.ransac_threshold_ratio) and self.ransac_threshold_ratio > 0, "ransac_threshold_ratio",
              "> 0")
        check(is_number(self.max_normal_angle_deg) and 0 < self.max_normal_angle_deg <= 90, "max_normal_angle_deg",
              "in (0, 90]")
        check(is_number(self.max_local_tilt_deg) and 0 < self.max_local_tilt_deg <= 90, "max_local_tilt_deg",
              "in (0, 90]")
        for name in ("use_width", "adaptive_alpha", "local_refine"):
            check(isinstance(getattr(self, name), bool), name, "True or False")
        try:
            down = tuple(float(x) for x in self.camera_down)
        except (TypeError, ValueError):
            down = ()
        check(len(down) == 3 and all(is_number(x) for x in down) and math.hypot(*down) > 0, "camera_down",
              "a non-zero 3-vector of numbers")
        object.__setattr__(self, "camera_down", tuple(float(x) for x in down))
        for name in ("min_inlier_ratio", "min_frame_ratio", "min_confidence"):
            check(is_number(getattr(self, name)) and 0.0 <= getattr(self, name) <= 1.0, name, "in [0, 1]")
        check(is_number(self.full_inlier_ratio) and 0.0 < self.full_inlier_ratio <= 1.0, "full_inlier_ratio",
              "in (0, 1]")
        for name in ("max_height_spread", "max_width_spread", "precision_scale", "max_height_mismatch",
                     "local_sample_band"):
            check(is_number(getattr(self, name)) and getattr(self, name) > 0, name, "> 0")
        check(is_number(self.width_percentile) and 0.0 <= self.width_percentile < 50.0, "width_percentile",
              "in [0, 50)")
        check(self.width_ratio_tolerance is None or (is_number(self.width_ratio_tolerance)
                                                     and self.width_ratio_tolerance > 0),
              "width_ratio_tolerance", "None or > 0")
        for name in ("lambda_g", "lambda_w"):
            check(is_number(getattr(self, name)) and getattr(self, name) >= 0, name, ">= 0")
        check(self.lambda_g > 0, "lambda_g", "> 0 (the ground ratio is the primary invariant)")
        check(is_number(self.alpha) and 0.0 <= self.alpha <= 1.0, "alpha", "in [0, 1]")
        check(is_number(self.min_alpha) and 0.0 <= self.min_alpha <= 1.0, "min_alpha", "in [0, 1]")
        check(is_number(self.max_alpha) and self.min_alpha <= self.max_alpha <= 1.0, "max_alpha",
              "in [min_alpha, 1]")
        check(self.pivot in ("overlap_points", "overlap_cameras"), "pivot", "'overlap_points' or 'overlap_cameras'")
        check(self.max_host_deviation is None or (is_number(self.max_host_deviation) and self.max_host_deviation > 0),
              "max_host_deviation", "None or > 0")
        check(self.mode in ("sequential", "global", "online"), "mode", "'sequential', 'global' or 'online'")
        if self.attitude.enabled is True and self.mode != "global":
            raise ValueError(f"SGIAConfig.attitude: attitude anchoring runs in the global solve; it needs "
                             f"mode='global', got mode={self.mode!r}")
        check(self.se3_runs in ("correct", "report"), "se3_runs", "'correct' or 'report'")
        check(isinstance(self.global_use_width, bool), "global_use_width", "True or False")
        for name in ("loop_edges", "loop_gate"):
            check(isinstance(getattr(self, name), bool), name, "True or False")
        check(self.loop_lock is True or self.loop_lock is False or self.loop_lock == "auto", "loop_lock",
              "True, False or 'auto'")
        check(is_number(self.loop_max_rotation_deg) and 0 < self.loop_max_rotation_deg <= 180, "loop_max_rotation_deg",
              "in (0, 180]")
        check(is_number(self.loop_max_translation_ratio) and self.loop_max_translation_ratio > 0,
              "loop_max_translation_ratio", "> 0")
        for name in ("loop_check_z", "loop_tilt_floor_deg"):
            check(is_number(getattr(self, name)) and getattr(self, name) > 0, name, "> 0")
        check(isinstance(self.online_window, int) and not isinstance(self.online_window, bool)
              and self.online_window >= 2, "online_window", "an integer >= 2")
        check(self.camera_height is None or (is_number(self.camera_height) and self.camera_height > 0),
              "camera_height", "None or a positive height in metres")
        check(isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0, "seed",
              "an integer >= 0")

    # ------------------------------------------------------------------ helpers
    @classmethod
    def from_mapping(cls, values: Mapping[str, Any] | None = None, **overrides: Any) -> "SGIAConfig":
        """Build from a mapping and keyword overrides; unknown names raise ``TypeError`` naming them."""
        merged = dict(values or {})
        merged.update(overrides)
        _check_names(merged)
        return cls(**merged)

    def with_(self, **overrides: Any) -> "SGIAConfig":
        """A copy with some fields changed (validated); ``solve`` as a mapping changes those
        fields of the current :class:`GlobalSettings`, as a ``GlobalSettings`` replaces it."""
        _check_names(overrides)
        if isinstance(overrides.get("solve"), Mapping):
            overrides["solve"] = GlobalSettings.from_mapping({**asdict(self.solve), **overrides["solve"]},
                                                             owner="SGIAConfig.solve")
        if overrides.get("attitude") is True or overrides.get("attitude") is False or overrides.get("attitude") == "auto":
            overrides["attitude"] = {"enabled": overrides["attitude"]}
        if isinstance(overrides.get("attitude"), Mapping):
            overrides["attitude"] = AttitudeSettings.from_mapping({**asdict(self.attitude), **overrides["attitude"]},
                                                                  owner="SGIAConfig.attitude")
        return replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``camera_down`` a list, ``solve`` and ``attitude`` dicts of their fields."""
        d = asdict(self)
        d["camera_down"] = list(self.camera_down)
        return d


def _check_names(names: Mapping[str, Any]) -> None:
    """``TypeError`` naming the keys of ``names`` that are not :class:`SGIAConfig` fields."""
    known = sorted(f.name for f in fields(SGIAConfig))
    unknown = sorted(set(names) - set(known))
    if not unknown:
        return
    solve_knobs = {f.name for f in fields(GlobalSettings)}
    moved = [name for name in unknown if name.startswith("global_") and name[len("global_"):] in solve_knobs]
    hint = ""
    if moved:
        hint = ("; the global solve's knobs are fields of SGIAConfig.solve: solve={"
                + ", ".join(f"{name[len('global_'):]!r}: ..." for name in moved) + "}")
    raise TypeError(f"SGIAConfig: unknown field(s) {unknown}; known fields are {known}{hint}")
