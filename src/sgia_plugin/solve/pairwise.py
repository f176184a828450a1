"""Scale fusion and injection: from two chunks' invariants to a corrected transform.

Direction: the host's alignment maps chunk b (pair_index + 1) into chunk a's frame,
``x_a = s R x_b + t``.  A length L_b measured in chunk b's units is ``s L_b`` in chunk a's,
so the scale that makes chunk b's camera height equal chunk a's is ``g_a / g_b``.

Injection keeps the host's rotation and moves the translation so that the overlap
centroid ``c2`` (chunk b's frame) lands exactly where the host put it:
``t' = t + (s_host - s) R c2``, hence ``s R c2 + t' = s_host R c2 + t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.invariants import Invariants
from sgia_plugin.status import Decision

__all__ = ["ScaleDecision", "fuse_scale", "blend_alpha", "inject_scale", "decide_scale", "bridge_scale"]


@dataclass(frozen=True)
class ScaleDecision:
    """What SGIA decided for one pair.

    Attributes:
        s_sgia: fused invariant ratio, or None when falling back.
        alpha: blend weight of s_sgia (0 on fallback).
        s_final: the scale of the transform handed back (s_host on fallback).
        source: :class:`~sgia_plugin.status.Decision` GROUND, GROUND_WIDTH, BRIDGE or FALLBACK.
        reason: why it fell back (None otherwise).
        ratio_g, ratio_w: g_a/g_b and w_a/w_b (None when unavailable).
        weight_g, weight_w: normalised fusion weights (sum 1 when fused).
        note: extra information (e.g. why the width was not fused).
    """

    s_sgia: float | None
    alpha: float
    s_final: float
    source: Decision
    reason: str | None = None
    ratio_g: float | None = None
    ratio_w: float | None = None
    weight_g: float = 0.0
    weight_w: float = 0.0
    note: str | None = None

    @property
    def fallback(self) -> bool:
        return self.source is Decision.FALLBACK


def fuse_scale(inv_a: Invariants, inv_b: Invariants, config: SGIAConfig
               ) -> tuple[float, Decision, float | None, float | None, float, float, str | None]:
    """Fused invariant ratio for a pair whose ground heights are both usable.

    ``s_sgia = (W_g g_a/g_b + W_w w_a/w_b) / (W_g + W_w)`` with
    ``W_g = lambda_g min(conf_g_a, conf_g_b)`` and ``W_w = lambda_w min(conf_w_a, conf_w_b)``;
    ground only when the width is disabled, unusable in either chunk, has zero weight,
    or disagrees with the ground ratio by more than ``width_ratio_tolerance``.

    Returns:
        (s_sgia, source, ratio_g, ratio_w, weight_g, weight_w, note).
    """
    r_g = inv_a.g / inv_b.g
    if not config.use_width:
        return r_g, Decision.GROUND, r_g, None, 1.0, 0.0, "width disabled"
    if not (inv_a.width_ok and inv_b.width_ok):
        why = inv_a.width_reason if not inv_a.width_ok else inv_b.width_reason
        side = "a" if not inv_a.width_ok else "b"
        return r_g, Decision.GROUND, r_g, None, 1.0, 0.0, f"width of chunk {side}: {why}"
    r_w = inv_a.w / inv_b.w
    if not (math.isfinite(r_w) and r_w > 0):
        return r_g, Decision.GROUND, r_g, None, 1.0, 0.0, "non-finite width ratio"
    if config.width_ratio_tolerance is not None and abs(math.log(r_w / r_g)) > math.log1p(
            config.width_ratio_tolerance):
        return r_g, Decision.GROUND, r_g, r_w, 1.0, 0.0, f"width ratio {r_w:.4g} disagrees with ground ratio {r_g:.4g}"
    wg = config.lambda_g * min(inv_a.conf_g, inv_b.conf_g)
    ww = config.lambda_w * min(inv_a.conf_w, inv_b.conf_w)
    if not (wg + ww > 0):
        return r_g, Decision.GROUND, r_g, r_w, 1.0, 0.0, "zero fusion weights"
    s = (wg * r_g + ww * r_w) / (wg + ww)
    return s, Decision.GROUND_WIDTH, r_g, r_w, wg / (wg + ww), ww / (wg + ww), None


def blend_alpha(inv_a: Invariants, inv_b: Invariants, config: SGIAConfig) -> float:
    """The blend weight of s_sgia: fixed ``alpha``, or adaptive from the pair's g confidences."""
    if not config.adaptive_alpha:
        return float(config.alpha)
    c = float(np.clip(min(inv_a.conf_g, inv_b.conf_g), 0.0, 1.0))
    return float(config.min_alpha + (config.max_alpha - config.min_alpha) * c)


def inject_scale(alignment: Sim3, s: float, centroid_b: np.ndarray) -> Sim3:
    """Replace the scale of ``alignment`` by ``s``, keeping R and the image of ``centroid_b``.

    Args:
        alignment: the host's transform, chunk b -> chunk a.
        s: the new scale (> 0).
        centroid_b: (3,) overlap centroid in chunk b's frame (chunk b units).
    """
    c2 = np.asarray(centroid_b, dtype=np.float64).reshape(3)
    t = alignment.t + (alignment.s - s) * (alignment.R @ c2)
    return Sim3(s, alignment.R, t)


def _fallback(alignment: Sim3, reason: str, **kw) -> ScaleDecision:
    return ScaleDecision(s_sgia=None, alpha=0.0, s_final=float(alignment.s), source=Decision.FALLBACK, reason=reason,
                         **kw)


def decide_scale(alignment: Sim3, inv_a: Invariants, inv_b: Invariants, config: SGIAConfig
                 ) -> ScaleDecision:
    """Decide the pair's scale from both chunks' invariants (pure; no side effects)."""
    if not inv_a.ok:
        return _fallback(alignment, f"chunk a: {inv_a.reason or 'no ground height'}")
    if not inv_b.ok:
        return _fallback(alignment, f"chunk b: {inv_b.reason or 'no ground height'}")
    s_sgia, source, r_g, r_w, wg, ww, note = fuse_scale(inv_a, inv_b, config)
    if not (math.isfinite(s_sgia) and s_sgia > 0):
        return _fallback(alignment, "non-finite invariant ratio", ratio_g=r_g, ratio_w=r_w)
    s_host = float(alignment.s)
    if config.max_host_deviation is not None and abs(math.log(s_sgia / s_host)) > math.log1p(
            config.max_host_deviation):
        return _fallback(alignment, "disagrees with the host", ratio_g=r_g, ratio_w=r_w,
                         note=f"s_sgia={s_sgia:.6g} vs s_host={s_host:.6g}")
    alpha = blend_alpha(inv_a, inv_b, config)
    s_final = s_sgia if alpha == 1.0 else alpha * s_sgia + (1.0 - alpha) * s_host
    return ScaleDecision(s_sgia=float(s_sgia), alpha=alpha, s_final=float(s_final), source=source, ratio_g=r_g,
                         ratio_w=r_w, weight_g=wg, weight_w=ww, note=note)


def bridge_scale(alignment: Sim3, g_anchor: float, inv_b: Invariants, scale_between: float, anchor: int,
                 pair_index: int, config: SGIAConfig) -> ScaleDecision | None:
    """The scale of pair (a, b) when chunk a has no ground but an earlier chunk k does.

    ``scale_between`` is the product of the scales already given to pairs k .. a-1, so
    ``s = (g_k / g_b) / scale_between`` makes chunk b's cumulative scale that of chunk k
    times ``g_k / g_b``: the telescoping resumes after the chunks without a ground and the
    host's errors on them do not carry on.  None when the bridge is not plausible (no
    ground in b, or the result disagrees with the host).
    """
    if not inv_b.ok or not (g_anchor > 0 and scale_between > 0):
        return None
    s_bridge = (g_anchor / inv_b.g) / scale_between
    s_host = float(alignment.s)
    if not (math.isfinite(s_bridge) and s_bridge > 0):
        return None
    if config.max_host_deviation is not None and abs(math.log(s_bridge / s_host)) > math.log1p(
            config.max_host_deviation):
        return None
    alpha = float(config.alpha) if not config.adaptive_alpha else float(
        config.min_alpha + (config.max_alpha - config.min_alpha) * float(np.clip(inv_b.conf_g, 0.0, 1.0)))
    s_final = s_bridge if alpha == 1.0 else alpha * s_bridge + (1.0 - alpha) * s_host
    chunks = f"{anchor + 1}" if anchor + 1 == pair_index else f"{anchor + 1}..{pair_index}"
    return ScaleDecision(s_sgia=float(s_bridge), alpha=alpha, s_final=float(s_final), source=Decision.BRIDGE,
                         ratio_g=float(g_anchor / inv_b.g), weight_g=1.0,
                         note=f"anchored on chunk {anchor}'s ground over chunk(s) {chunks} without one")
