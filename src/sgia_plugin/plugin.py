"""The SGIA pluggy plugin: ``post_irls_alignment``, ``post_sequential_alignment``,
per-chunk caching, diagnostics, install().

Modes (``SGIAConfig.mode``):

* ``sequential``: the paper's pairwise rule, decided in ``post_irls_alignment``.
* ``global``: ``post_irls_alignment`` writes no answer (it measures the chunks' invariants
  and the pair's pivot while the chunks are at hand, and records what the pairwise rule
  would say); ``post_sequential_alignment`` solves every chunk's scale at once from the
  host's own transforms (``host_alignments``, handed over by the hook), the invariants
  (read from ``chunk_store`` for any chunk not seen yet) and the loop edges, if any
  (:mod:`sgia_plugin.solve.chain`, :mod:`sgia_plugin.solve.with_loops`), and returns every
  pair (and loop edge) with the solved scale, the host's rotation and the
  pivot-preserving translation.  When the solve fails the host keeps its own transforms.
* ``online``: ``post_irls_alignment`` answers each pair from a fixed-lag window solve
  over the last ``online_window`` chunks (for hosts that use a pair as soon as it is
  aligned); ``post_sequential_alignment`` changes nothing.

Loop edges (``post_loop_alignment``, all modes, ``loop_edges=True``): the scale g_a / g_b
(sequential), the committed chain's (online), or left to the global solve (global); then
the gate against the chain (:mod:`sgia_plugin.solve.loop_gate`).

The plugin never raises into the host: any failure returns None (the host's transform,
or the per-pair result, is kept) and is logged and recorded in
:attr:`SGIAPlugin.diagnostics` / :attr:`SGIAPlugin.global_diagnostics`.
"""

from __future__ import annotations

import logging
import math
import time
import zlib
from typing import Any, Hashable

import numpy as np

from chunk_adapters.core.hookspecs import hookimpl
from chunk_adapters.core.sim3 import Sim3
from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.invariants import Invariants, estimate_invariants
from sgia_plugin.modes import ModeHooks
from sgia_plugin.modes import num_or_none as _num
from sgia_plugin.solve.chain import GlobalSolution
from sgia_plugin.solve.online import FixedLagSolver
from sgia_plugin.solve.pairwise import ScaleDecision, bridge_scale, decide_scale, inject_scale, scale_poses

log = logging.getLogger(__name__)

__all__ = ["SGIAPlugin", "install"]


def _fingerprint(chunk: Any) -> Hashable:
    """Cheap content key of a chunk: frame numbers, shape and a CRC of a strided sample."""
    wp = np.asarray(chunk.world_points)
    idx = np.asarray(getattr(chunk, "frame_indices", np.arange(wp.shape[0])))
    sample = wp[:: max(1, wp.shape[0] // 4), :: max(1, wp.shape[1] // 7), :: max(1, wp.shape[2] // 11)]
    crc = zlib.crc32(np.ascontiguousarray(sample).tobytes())
    crc = zlib.crc32(np.ascontiguousarray(np.asarray(chunk.cam_to_world, dtype=np.float64)).tobytes(), crc)
    return (tuple(int(v) for v in idx.reshape(-1)), tuple(wp.shape), str(wp.dtype), crc)


class SGIAPlugin(ModeHooks):
    """Scale anchoring from scene invariants, as a ``vggt_align`` plugin.

    Attributes:
        config: the :class:`SGIAConfig`.
        diagnostics: one dict per sequential pair, in call order: pair, s_host, s_sgia,
            s_final, alpha, source, reason, g_a, g_b, w_a, w_b, conf_g_a, conf_g_b,
            conf_w_a, conf_w_b, ratio_g, ratio_w, weight_g, weight_w, note, ms,
            metric_scale (all JSON-friendly; None where undefined).
        chunk_invariants: chunk index -> :class:`Invariants`.
        global_solution: the last :class:`~sgia_plugin.solve.chain.GlobalSolution`
            (``mode = 'global'``), None before the solve or when it fell back.
        global_diagnostics: JSON-ready ``{"mode", "status", "summary", "chunks"}`` of the
            last global (or online) solve: per chunk the solved scale, its standard error,
            the residuals of both sources, the final weight of its invariant; the estimated
            bias and noise levels in ``summary``.  None before a solve.
    """

    #: The key of SGIA's diagnostics in every pair record (``record.details['sgia']``).
    plugin_key = "sgia"

    def __init__(self, config: SGIAConfig | None = None, **overrides: Any) -> None:
        base = config if config is not None else SGIAConfig()
        self.config: SGIAConfig = base.with_(**overrides) if overrides else base
        self.diagnostics: list[dict[str, Any]] = []
        self.chunk_invariants: dict[int, Invariants] = {}
        self._cache: dict[Hashable, Invariants] = {}
        self._pipeline: Any = None
        self._run_scales: dict[int, float] = {}     # pair -> scale handed back, this run (pair 0 starts one)
        # global / online modes: the pairs' and loop edges' pivots (measured on the chunks), this run
        self._pivots: dict[int, np.ndarray] = {}
        self._loop_pivots: dict[int, np.ndarray] = {}
        self.loop_diagnostics: list[dict[str, Any]] = []
        self._online: FixedLagSolver | None = None
        self._online_failed = False
        self.global_solution: GlobalSolution | None = None
        self.global_diagnostics: dict[str, Any] | None = None
        if self.config.mode == "global":
            # the second hook is implemented by this instance only in global mode: pluggy
            # finds hook implementations by attribute, so a marked function on the instance
            # registers it (the class method stays callable, unmarked, in every mode)
            method = SGIAPlugin.post_sequential_alignment

            def post_sequential_alignment(pipeline, alignments, host_alignments, chunk_store, loop_edges, ledger):
                return method(self, pipeline, alignments, host_alignments, chunk_store, loop_edges, ledger)

            self.post_sequential_alignment = hookimpl(post_sequential_alignment)

    # ------------------------------------------------------------------ lifecycle
    def install(self, pipeline: Any) -> "SGIAPlugin":
        """Attach to ``pipeline`` (installs the host adapter on first use)."""
        from chunk_adapters import attach

        attach(pipeline, self, name=f"sgia-{id(self):x}")
        self._pipeline = pipeline
        return self

    def uninstall(self) -> None:
        """Detach; the last plugin to detach restores the pipeline exactly."""
        if self._pipeline is None:
            return
        from chunk_adapters import detach

        try:
            detach(self._pipeline, self)
        finally:
            self._pipeline = None

    @property
    def installed(self) -> bool:
        return self._pipeline is not None

    def reset(self) -> None:
        """Forget cached invariants and diagnostics (e.g. before re-running a sequence)."""
        self.diagnostics.clear()
        self.chunk_invariants.clear()
        self._cache.clear()
        self._new_run()

    def _new_run(self) -> None:
        self._run_scales.clear()
        self._pivots.clear()
        self._loop_pivots.clear()
        self.loop_diagnostics = []
        self._online = None
        self._online_failed = False
        self.global_solution = None
        self.global_diagnostics = None

    # ------------------------------------------------------------------ invariants
    def invariants_for(self, chunk: Any, index: int) -> Invariants:
        """The chunk's invariants, extracted once per chunk content and cached."""
        try:
            key: Hashable = (int(index),) + _fingerprint(chunk)
        except Exception:  # noqa: BLE001 - an odd chunk object: do not cache
            key = None
        if key is not None and key in self._cache:
            inv = self._cache[key]
        else:
            inv = estimate_invariants(chunk.world_points, chunk.conf, chunk.cam_to_world, self.config)
            if key is not None:
                self._cache[key] = inv
            if not inv.ok:
                log.info("SGIA: chunk %d has no reliable ground height (%s)", index, inv.reason)
        self.chunk_invariants[int(index)] = inv
        return inv

    # ------------------------------------------------------------------ hook
    @hookimpl
    def post_irls_alignment(self, pipeline: Any, pair_index: int, alignment: Any, chunk_a: Any, chunk_b: Any,
                            overlap: Any, record: Any = None) -> Sim3 | None:
        """Replace the host's overlap scale by the invariant ratio (see :mod:`sgia_plugin.solve.pairwise`);
        SGIA's diagnostics of the pair go to ``record.details['sgia']`` (and :attr:`diagnostics`)."""
        t0 = time.perf_counter()
        pair_record = record
        record: dict[str, Any] = {"pair": int(pair_index), "s_host": None, "s_sgia": None, "s_final": None,
                                  "alpha": 0.0, "source": "fallback:error", "reason": None}
        if pair_record is not None:
            pair_record.details[self.plugin_key] = record
        result: Sim3 | None = None
        se3 = _se3_run(pair_record)
        mode = "sequential" if se3 else self.config.mode   # an SE(3) run has no host scale to fuse
        cfg = self.config.with_(max_host_deviation=None) if se3 else self.config
        try:
            host = alignment if isinstance(alignment, Sim3) else Sim3.from_tuple(alignment)
            record["s_host"] = record["s_final"] = float(host.s)
            if pair_index == 0:
                self._new_run()
            c2 = None
            if mode != "sequential":         # what the global / online solve needs
                try:
                    c2 = self._pivot(chunk_b, overlap)
                    if np.all(np.isfinite(c2)):
                        self._pivots[int(pair_index)] = c2
                except Exception as exc:  # noqa: BLE001 - the global solve will fall back
                    log.warning("SGIA pair %d: no pivot for the global solve (%s)", pair_index, exc)
            inv_a = self.invariants_for(chunk_a, pair_index)
            inv_b = self.invariants_for(chunk_b, pair_index + 1)
            decision = decide_scale(host, inv_a, inv_b, cfg)
            if decision.fallback and not inv_a.ok and inv_b.ok and self.config.max_bridge_chunks > 0:
                decision = self._bridge(host, inv_b, pair_index) or decision
            self._fill(record, decision, inv_a, inv_b)
            if se3:
                record["se3_run"] = self.config.se3_runs
                self._record_metric_errors(record, inv_a, inv_b)
            if se3 and self.config.se3_runs == "report":
                record.update(s_reported=record["s_final"], s_final=float(host.s))
            elif mode == "global":
                # no answer: the global solve writes every pair; the pairwise rule is recorded only
                record.update(s_pairwise=record["s_final"], s_final=float(host.s))
                self._run_scales[int(pair_index)] = float(decision.s_final or host.s)
            elif not decision.fallback:
                c2 = self._pivot(chunk_b, overlap) if c2 is None else c2
                if not np.all(np.isfinite(c2)):
                    raise ValueError("non-finite overlap centroid")
                result = inject_scale(host, decision.s_final, c2)
                if not result.is_finite():
                    raise ValueError("non-finite corrected transform")
            else:
                log.info("SGIA pair %d: keeping the host transform (%s)", pair_index, decision.reason)
            if mode == "online":
                result = self._online_pair(host, int(pair_index), inv_a, inv_b, record, result)
        except Exception as exc:  # noqa: BLE001 - never raise into the host
            log.warning("SGIA pair %s failed (%s: %s); keeping the host's transform", pair_index,
                        type(exc).__name__, exc)
            result = None
            record["source"] = f"fallback:error: {type(exc).__name__}: {exc}"
            record["reason"] = record["source"].split(":", 1)[1]
            record["s_sgia"] = None
            record["alpha"] = 0.0
            record["s_final"] = record["s_host"]
        record["ms"] = (time.perf_counter() - t0) * 1e3
        if mode != "global" or int(pair_index) not in self._run_scales:
            self._run_scales[int(pair_index)] = (float(result.s) if result is not None
                                                 else float(record["s_host"] or 0.0))
        self.diagnostics.append(record)
        try:
            record["metric_scale"] = self.metric_scale()
        except Exception:  # noqa: BLE001
            record["metric_scale"] = None
        return result

    def _record_metric_errors(self, record: dict[str, Any], inv_a: Invariants, inv_b: Invariants) -> None:
        """With ``camera_height``: each chunk's scale error ``g / camera_height - 1`` (a metric
        model's chunks should show their camera at the real height)."""
        h = self.config.camera_height
        if h is not None:
            record["metric_error_a"] = _num(inv_a.g / h - 1.0) if inv_a.ok else None
            record["metric_error_b"] = _num(inv_b.g / h - 1.0) if inv_b.ok else None

    def _bridge(self, host: Sim3, inv_b: Invariants, pair_index: int) -> ScaleDecision | None:
        """Bridge decision for pair ``pair_index`` whose chunk a has no ground (see
        :func:`sgia_plugin.solve.pairwise.bridge_scale`), anchored on the nearest earlier chunk
        of this run that has one, at most ``max_bridge_chunks`` chunks back."""
        for k in range(pair_index - 1, max(pair_index - 1 - self.config.max_bridge_chunks, -1), -1):
            if any(j not in self._run_scales for j in range(k, pair_index)):
                return None
            inv_k = self.chunk_invariants.get(k)
            if inv_k is not None and inv_k.ok:
                between = math.prod(self._run_scales[j] for j in range(k, pair_index))
                return bridge_scale(host, inv_k.g, inv_b, between, k, pair_index, self.config)
        return None

    def _pivot(self, chunk_b: Any, overlap: Any) -> np.ndarray:
        """(3,) the point of chunk b whose image the corrected transform keeps (``config.pivot``)."""
        if self.config.pivot == "overlap_cameras":
            n = int(getattr(overlap, "num_frames", 0) or np.asarray(overlap.points_b).shape[0])
            return np.asarray(chunk_b.cam_to_world, dtype=np.float64)[:max(n, 1), :3, 3].mean(axis=0)
        return np.asarray(overlap.centroid_b(), dtype=np.float64)

    @staticmethod
    def _fill(record: dict[str, Any], d: ScaleDecision, inv_a: Invariants, inv_b: Invariants) -> None:
        record.update(
            s_sgia=_num(d.s_sgia), s_final=_num(d.s_final), alpha=float(d.alpha), source=d.source, reason=d.reason,
            g_a=_num(inv_a.g), g_b=_num(inv_b.g), w_a=_num(inv_a.w), w_b=_num(inv_b.w),
            conf_g_a=_num(inv_a.conf_g), conf_g_b=_num(inv_b.conf_g), conf_w_a=_num(inv_a.conf_w),
            conf_w_b=_num(inv_b.conf_w), ratio_g=_num(d.ratio_g), ratio_w=_num(d.ratio_w),
            weight_g=float(d.weight_g), weight_w=float(d.weight_w), note=d.note,
        )

    # ------------------------------------------------------------------ metric output
    def metric_scale(self) -> float | None:
        """Factor that puts chunk 0's frame (the accumulated trajectory) in metres.

        In ``mode = 'global'`` after the solve: ``camera_height / exp(c)``, c the solved
        offset of the ground heights (an average over every chunk's invariant).  Otherwise
        ``camera_height / g_0`` with g_0 chunk 0's camera height.  When chunk 0 has no
        reliable g, the first chunk k that has one is used with the cumulative scale of
        the recorded pairs 0..k-1: ``camera_height / (g_k * prod s_final)``.  None when
        ``camera_height`` is not set or no chunk has a usable g.
        """
        h = self.config.camera_height
        if h is None:
            return None
        sol = self.global_solution
        if sol is not None and sol.status == "global":
            # the solved offset c = log(sigma_0 * height) averages every chunk's invariant
            value = sol.metric_scale(h)
            if value is not None:
                return value
        finals = {}
        for rec in self.diagnostics:
            if rec.get("s_final") is not None:
                finals[rec["pair"]] = rec["s_final"]
        cum = 1.0
        for k in sorted(self.chunk_invariants):
            inv = self.chunk_invariants[k]
            if k > 0:
                if any(j not in finals for j in range(k)):
                    return None
                cum = math.prod(finals[j] for j in range(k))
            if inv.ok:
                value = h / (inv.g * cum)
                return value if math.isfinite(value) and value > 0 else None
        return None

    def to_metric(self, cam_to_world: np.ndarray) -> np.ndarray:
        """Poses (...,4,4) in chunk 0's frame, translations scaled to metres.

        Raises:
            ValueError: when no metric scale is available (``camera_height`` unset or no
                usable ground height).
        """
        m = self.metric_scale()
        if m is None:
            raise ValueError("SGIA metric scale unavailable (set camera_height; needs a chunk with a ground height)")
        return scale_poses(cam_to_world, m)

    # ------------------------------------------------------------------ reporting
    def summary(self) -> dict[str, Any]:
        """Counts of pairs by source and the mean extraction time."""
        sources: dict[str, int] = {}
        for rec in self.diagnostics:
            key = "fallback" if str(rec["source"]).startswith("fallback") else rec["source"]
            sources[key] = sources.get(key, 0) + 1
        ms = [inv.ms for inv in self.chunk_invariants.values()]
        gd = self.global_diagnostics
        return {"pairs": len(self.diagnostics), "sources": sources,
                "fallback_reasons": [rec["reason"] for rec in self.diagnostics if rec.get("reason")],
                "extract_ms_mean": float(np.mean(ms)) if ms else None, "metric_scale": self.metric_scale(),
                "mode": self.config.mode,
                "global": None if gd is None else {"status": gd.get("status"), **(gd.get("summary") or {})}}

    def __repr__(self) -> str:
        return f"SGIAPlugin(pairs={len(self.diagnostics)}, chunks={len(self.chunk_invariants)})"


def _se3_run(record: Any) -> bool:
    """Whether the host's pair fit has unit scale (its adapter set ``record.host_fit = 'se3'``)."""
    return getattr(record, "host_fit", None) == "se3"


def install(pipeline: Any, config: SGIAConfig | None = None, **overrides: Any) -> SGIAPlugin:
    """Install SGIA on a host pipeline (in-tree or real VGGT-Long-style loop).

    Example::

        import sgia_plugin
        sgia = sgia_plugin.install(pipeline, camera_height=1.65)
        pipeline.run()
        sgia.uninstall()

    Args:
        pipeline: the host object; the adapter is found by duck typing.
        config: an :class:`SGIAConfig`; keyword overrides are applied on top.

    Raises:
        TypeError: when ``pipeline`` is not a supported host, or a config name is unknown.
        ValueError: when a config value is out of range.
    """
    if config is None:
        config = SGIAConfig.from_mapping(overrides)
    elif overrides:
        config = config.with_(**overrides)
    return SGIAPlugin(config).install(pipeline)
