"""The SGIA pluggy plugin (:class:`SGIAPlugin`) and :func:`install`.

The hooks: ``post_irls_alignment`` (every mode: the pairwise rule, or only measurements in
global mode), ``post_loop_alignment`` and, registered in global mode only,
``post_sequential_alignment``; the per-mode work is delegated to
:mod:`sgia_plugin.global_mode`, :mod:`sgia_plugin.online_mode` and
:mod:`sgia_plugin.loop_answers`.  Never raises into the host: a failure keeps the host's
transform (an exception goes to the hook's guard, which records it on the pair's record).
Modes and diagnostics: docs/sgia.md.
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
from chunk_adapters.core.trajectory import Trajectory
from sgia_plugin.config import SGIAConfig
from sgia_plugin.geometry.invariants import Invariants, estimate_invariants
from sgia_plugin.global_mode import GlobalMode
from sgia_plugin.loop_answers import LoopEdgeAnswerer
from sgia_plugin.loop_lock import decide_locks
from sgia_plugin.online_mode import OnlineMode
from sgia_plugin.pivots import pair_pivot
from sgia_plugin.run_state import RunState
from sgia_plugin.solve.loop_gate import loop_pivot
from sgia_plugin.solve.pairwise import ScaleDecision, bridge_scale, decide_scale, inject_scale
from sgia_plugin.solve.preload import preload_solver_modules
from sgia_plugin.solve.solution import GlobalSolution
from sgia_plugin.solve.solution import num_or_none as _num
from sgia_plugin.status import Decision, SolveStatus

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


class SGIAPlugin:
    """Scale anchoring from scene invariants, as a ``vggt_align`` plugin.

    The hook methods delegate: :class:`~sgia_plugin.global_mode.GlobalMode` (the global
    solve), :class:`~sgia_plugin.online_mode.OnlineMode` (the fixed-lag solve of a run),
    :class:`~sgia_plugin.loop_answers.LoopEdgeAnswerer` (loop edges); what a run measured
    is in :attr:`run_state`.

    Attributes:
        config: the :class:`SGIAConfig`.
        diagnostics: one dict per sequential pair, in call order: pair, s_host, s_sgia,
            s_final, alpha, source, reason, g_a, g_b, w_a, w_b, conf_g_a, conf_g_b,
            conf_w_a, conf_w_b, ratio_g, ratio_w, weight_g, weight_w, note, ms,
            metric_scale (all JSON-friendly; None where undefined).
        chunk_invariants: chunk index -> :class:`Invariants`.
        run_state: the :class:`~sgia_plugin.run_state.RunState` of the current run (pivots,
            the scales handed back).
        global_solution: the last :class:`~sgia_plugin.solve.solution.GlobalSolution`
            (``mode = 'global'``), None before the solve or when it fell back.
        global_diagnostics: JSON-ready ``{"mode", "status", "summary", "chunks"}`` of the
            last global (or online) solve: per chunk the solved scale, its standard error,
            the residuals of both sources, the final weight of its invariant; the estimated
            bias and noise levels in ``summary``.  None before a solve.
        loop_diagnostics: one dict per loop edge of this run.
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
        self._global = GlobalMode(self.config)
        self._loops = LoopEdgeAnswerer(self.config)
        self._new_run()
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
        self.run_state = RunState()
        self.loop_diagnostics: list[dict[str, Any]] = []
        self._online = OnlineMode(self.config) if self.config.mode == "online" else None
        self.global_solution: GlobalSolution | None = None
        self.global_diagnostics: dict[str, Any] | None = None
        #: SGIA's answer to ``loop_optimizer_locks`` this run: ``{"locks", "reason"}``, None before
        self.loop_lock_diagnostics: dict[str, Any] | None = None
        if self.config.mode in ("global", "online"):
            preload_solver_modules(self.config.mode == "global" and self.config.attitude.measures)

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

    def _chunk_invariants(self, k: int, chunk_store: Any) -> Invariants | None:
        """Chunk k's invariants: measured by a hook this run, else read from ``chunk_store``."""
        inv = self.chunk_invariants.get(k)
        if inv is None and chunk_store is not None:
            inv = self.invariants_for(chunk_store.get(k), k)
        return inv

    # ------------------------------------------------------------------ hooks
    @hookimpl
    def post_irls_alignment(self, pipeline: Any, pair_index: int, alignment: Any, chunk_a: Any, chunk_b: Any,
                            overlap: Any, record: Any) -> Sim3 | None:
        """Replace the host's overlap scale by the invariant ratio (see :mod:`sgia_plugin.solve.pairwise`);
        global mode only measures and records (the solve answers later), online mode answers
        from the window solve.  SGIA's diagnostics of the pair go to ``record`` (the pair's
        :class:`~chunk_adapters.core.records.PairRecord`, or None when called directly) under
        ``details['sgia']``, and to :attr:`diagnostics`.  A failure is recorded there and
        re-raised: the hook's guard keeps the host's transform and counts it."""
        t0 = time.perf_counter()
        i = int(pair_index)
        diag: dict[str, Any] = {"pair": i, "s_host": None, "s_sgia": None, "s_final": None, "alpha": 0.0,
                                "source": Decision.ERROR, "reason": None}
        self.diagnostics.append(diag)
        if record is not None:
            record.details[self.plugin_key] = diag
        result: Sim3 | None = None
        se3 = _se3_run(record)
        mode = "sequential" if se3 else self.config.mode   # an SE(3) run has no host scale to fuse
        try:
            host = alignment if isinstance(alignment, Sim3) else Sim3.from_tuple(alignment)
            diag["s_host"] = diag["s_final"] = float(host.s)
            if pair_index == 0:
                self._new_run()
            c2 = self._measure_pivot(i, chunk_b, overlap) if mode != "sequential" else None
            inv_a = self.invariants_for(chunk_a, pair_index)
            inv_b = self.invariants_for(chunk_b, pair_index + 1)
            decision = decide_scale(host, inv_a, inv_b, self.config.with_(max_host_deviation=None) if se3
                                    else self.config)
            if decision.fallback and not inv_a.ok and inv_b.ok and self.config.max_bridge_chunks > 0:
                decision = self._bridge(host, inv_b, pair_index) or decision
            _fill_pair_record(diag, decision, inv_a, inv_b)
            if se3:
                diag["se3_run"] = self.config.se3_runs
                self._record_metric_errors(diag, inv_a, inv_b)
            if se3 and self.config.se3_runs == "report":
                diag.update(s_reported=diag["s_final"], s_final=float(host.s))
            elif mode == "global":
                # no answer: the global solve writes every pair; the pairwise rule is recorded only
                diag.update(s_pairwise=diag["s_final"], s_final=float(host.s))
                self.run_state.scales[i] = float(decision.s_final or host.s)
            elif not decision.fallback:
                result = self._inject(host, decision.s_final, chunk_b, overlap, c2)
            else:
                log.info("SGIA pair %d: keeping the host transform (%s)", pair_index, decision.reason)
                if record is not None:
                    record.reasons.append(f"sgia: {decision.reason}")
            if mode == "online":
                result, solved = self._online.answer(host, i, inv_a, inv_b, self.run_state.pivots.get(i), diag,
                                                     result)
                if solved is not None:
                    self.global_diagnostics = solved
        except Exception as exc:
            diag.update(source=Decision.ERROR, reason=f"{type(exc).__name__}: {exc}", s_sgia=None, alpha=0.0,
                        s_final=diag["s_host"])
            raise
        finally:
            diag["ms"] = (time.perf_counter() - t0) * 1e3
            if mode != "global" or i not in self.run_state.scales:
                self.run_state.scales[i] = float(result.s) if result is not None else float(diag["s_host"] or 0.0)
            try:
                diag["metric_scale"] = self.metric_scale()
            except Exception:  # noqa: BLE001 - a diagnostic only
                diag["metric_scale"] = None
        return result

    def _record_metric_errors(self, diag: dict[str, Any], inv_a: Invariants, inv_b: Invariants) -> None:
        """With ``camera_height``: each chunk's scale error ``g / camera_height - 1`` (a metric
        model's chunks should show their camera at the real height)."""
        h = self.config.camera_height
        if h is not None:
            diag["metric_error_a"] = _num(inv_a.g / h - 1.0) if inv_a.ok else None
            diag["metric_error_b"] = _num(inv_b.g / h - 1.0) if inv_b.ok else None

    def _measure_pivot(self, i: int, chunk_b: Any, overlap: Any) -> np.ndarray | None:
        """Pair i's pivot for the global / online solve, kept in :attr:`run_state` when finite
        (None, with a warning, when it cannot be measured: the solve falls back later)."""
        try:
            c2 = pair_pivot(chunk_b, overlap, self.config.pivot)
        except Exception as exc:  # noqa: BLE001 - the global solve will fall back
            log.warning("SGIA pair %d: no pivot for the global solve (%s)", i, exc)
            return None
        if np.all(np.isfinite(c2)):
            self.run_state.pivots[i] = c2
        n = getattr(overlap, "num_frames", None)
        if isinstance(n, (int, np.integer)) and n > 0:
            self.run_state.overlaps[i] = int(n)
        return c2

    def _inject(self, host: Sim3, s: float, chunk_b: Any, overlap: Any, c2: np.ndarray | None) -> Sim3:
        """The host's transform with scale ``s`` and its pivot kept in place."""
        c2 = pair_pivot(chunk_b, overlap, self.config.pivot) if c2 is None else c2
        if not np.all(np.isfinite(c2)):
            raise ValueError("non-finite overlap centroid")
        result = inject_scale(host, s, c2)
        if not result.is_finite():
            raise ValueError("non-finite corrected transform")
        return result

    def post_sequential_alignment(self, pipeline: Any, alignments: Any, host_alignments: Any, chunk_store: Any,
                                  loop_edges: Any, ledger: Any) -> list[Sim3] | None:
        """``mode = 'global'``: every pair's scale (and every loop edge's) from one robust solve.

        Starts from ``host_alignments`` (the host's own transforms, handed over by the hook;
        ``alignments`` are not used: in global mode this plugin wrote no per-pair answer);
        invariants and pivots measured in ``post_irls_alignment`` / ``post_loop_alignment``,
        or read from ``chunk_store`` (``get(i)``, ``overlap(i)``) for a chunk or pair those
        hooks did not see.  The solve's numbers go to each pair's and loop edge's SGIA details
        (``ledger``, None when called directly).  A failure is recorded in
        :attr:`global_diagnostics` and re-raised: the hook's guard keeps the host's transforms.

        Registered as a hook implementation only when the plugin is built with
        ``mode = 'global'`` (see ``__init__``): in the other modes SGIA leaves the hook to
        other plugins.  A direct call in another mode returns None.
        """
        if self.config.mode != "global":
            return None
        if ledger is not None and any(_se3_run(r) for r in ledger.pair_list()):
            log.info("SGIA: SE(3) run (the host's scales are 1, not measured): the pairs keep the invariant "
                     "ratios of post_irls_alignment; no joint solve")
            return None
        t0 = time.perf_counter()
        try:
            if host_alignments is None:
                raise ValueError("the host's own transforms (host_alignments) were not handed over")
            answer = self._global.solve(list(host_alignments), self.run_state,
                                        lambda k: self._chunk_invariants(k, chunk_store), chunk_store,
                                        list(loop_edges or ()))
        except Exception as exc:
            self.global_solution = None
            self.global_diagnostics = {"mode": "global", "status": Decision.ERROR,
                                       "reason": f"{type(exc).__name__}: {exc}", "summary": None, "chunks": None,
                                       "hook_ms": (time.perf_counter() - t0) * 1e3}
            raise
        if answer is None:
            return None
        self.global_solution, self.global_diagnostics = answer.solution, answer.diagnostics
        self.loop_diagnostics = answer.loop_records
        answer.annotate(self.diagnostics)
        if ledger is not None:
            for rec in answer.loop_records:
                if rec["loop"] in ledger.loops:
                    ledger.loops[rec["loop"]].details[self.plugin_key] = rec
        ms = (time.perf_counter() - t0) * 1e3
        self.global_diagnostics["hook_ms"] = ms
        log.info("SGIA global solve: %d pairs, %d loop edges, bias %.4g, %.1f ms", len(host_alignments),
                 len(loop_edges or ()), self.global_solution.bias, ms)
        return answer.transforms

    @hookimpl
    def post_loop_alignment(self, pipeline: Any, loop_index: int, chunk_a_index: int, chunk_b_index: int,
                            alignment: Any, chunk_a: Any, chunk_b: Any, loop_chunk: Any, overlap_a: Any,
                            overlap_b: Any, sequential: Any, record: Any) -> Any:
        """A loop edge (b into a): SGIA's scale, then the gate against the chain (see
        :mod:`sgia_plugin.loop_answers`); a rejected edge is answered ``REJECT_LOOP`` (dropped).
        Global mode only measures here (the solve answers).  Diagnostics go to ``record``
        (``details['sgia']``) and :attr:`loop_diagnostics`; a failure is recorded and re-raised."""
        if not self.config.loop_edges:
            return None
        t0 = time.perf_counter()
        a, b = int(chunk_a_index), int(chunk_b_index)
        rec: dict[str, Any] = {"loop": int(loop_index), "a": a, "b": b, "s_host": None, "s_sgia": None,
                               "s_final": None, "source": Decision.ERROR, "reason": None}
        self.loop_diagnostics.append(rec)
        if record is not None:
            record.details[self.plugin_key] = rec
        try:
            host = alignment if isinstance(alignment, Sim3) else Sim3.from_tuple(alignment)
            rec["s_host"] = rec["s_final"] = float(host.s)
            pivot = loop_pivot(overlap_b, chunk_b, self.config.pivot)
            if not np.all(np.isfinite(pivot)):
                raise ValueError("non-finite loop pivot")
            self.run_state.loop_pivots[int(loop_index)] = pivot
            inv_a = self.chunk_invariants.get(a) or self.invariants_for(chunk_a, a)
            inv_b = self.chunk_invariants.get(b) or self.invariants_for(chunk_b, b)
            rec.update(g_a=_num(inv_a.g), g_b=_num(inv_b.g))
            if self.config.mode == "global":
                rec.update(source=Decision.PENDING)
                return None
            return self._loops.answer(host, a, b, pivot, inv_a, inv_b, sequential, rec)
        except Exception as exc:
            rec.update(source=Decision.ERROR, reason=f"{type(exc).__name__}: {exc}", s_final=rec["s_host"])
            raise
        finally:
            rec["ms"] = (time.perf_counter() - t0) * 1e3

    @hookimpl
    def loop_optimizer_locks(self, pipeline: Any, sequential: Any, loop_edges: Any, ledger: Any) -> Any:
        """Hold the chunk scales in the host's loop pose graph once SGIA has fixed them (with
        ``loop_lock='auto'`` only when the loop edges agree with them; roll and pitch too with
        ``loop_lock=True`` and the attitude corrected); None keeps the host's Sim(3) graph
        (``loop_lock`` off, a pair whose scale SGIA did not fix, edges that disagree).  See
        :mod:`sgia_plugin.loop_lock`; the verdict is in :attr:`loop_lock_diagnostics`."""
        locks, why, evidence = decide_locks(self.config, sequential, self.diagnostics, self.global_solution,
                                            self.chunk_invariants, self.loop_diagnostics, self.run_state.attitude_on)
        self.loop_lock_diagnostics = {"setting": self.config.loop_lock,
                                      "chosen": "off" if locks is None else "+".join(locks.held),
                                      "locks": None if locks is None else locks.held, "reason": why,
                                      "evidence": evidence}
        if locks is None:
            log.info("SGIA: the host's loop optimiser keeps its Sim(3) graph (%s)", why)
        else:
            log.info("SGIA: the loop pose graph holds %s (%s)", "+".join(locks.held), why)
        return locks

    def _bridge(self, host: Sim3, inv_b: Invariants, pair_index: int) -> ScaleDecision | None:
        """Bridge decision for pair ``pair_index`` whose chunk a has no ground (see
        :func:`sgia_plugin.solve.pairwise.bridge_scale`), anchored on the nearest earlier chunk
        of this run that has one, at most ``max_bridge_chunks`` chunks back."""
        for k in range(pair_index - 1, max(pair_index - 1 - self.config.max_bridge_chunks, -1), -1):
            if any(j not in self.run_state.scales for j in range(k, pair_index)):
                return None
            inv_k = self.chunk_invariants.get(k)
            if inv_k is not None and inv_k.ok:
                between = math.prod(self.run_state.scales[j] for j in range(k, pair_index))
                return bridge_scale(host, inv_k.g, inv_b, between, k, pair_index, self.config)
        return None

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
        if sol is not None and sol.status is SolveStatus.GLOBAL:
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
        return Trajectory(cam_to_world).to_metric(m).poses

    # ------------------------------------------------------------------ reporting
    def summary(self) -> dict[str, Any]:
        """Counts of pairs by decision, the reasons SGIA kept the host's scale, the mean
        extraction time."""
        sources: dict[str, int] = {}
        for rec in self.diagnostics:
            key = Decision(rec["source"]).value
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


def _fill_pair_record(record: dict[str, Any], d: ScaleDecision, inv_a: Invariants, inv_b: Invariants) -> None:
    """The pairwise rule's decision and both chunks' invariants, JSON-ready, into ``record``."""
    record.update(
        s_sgia=_num(d.s_sgia), s_final=_num(d.s_final), alpha=float(d.alpha), source=d.source, reason=d.reason,
        g_a=_num(inv_a.g), g_b=_num(inv_b.g), w_a=_num(inv_a.w), w_b=_num(inv_b.w),
        conf_g_a=_num(inv_a.conf_g), conf_g_b=_num(inv_b.conf_g), conf_w_a=_num(inv_a.conf_w),
        conf_w_b=_num(inv_b.conf_w), ratio_g=_num(d.ratio_g), ratio_w=_num(d.ratio_w),
        weight_g=float(d.weight_g), weight_w=float(d.weight_w), note=d.note,
    )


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
