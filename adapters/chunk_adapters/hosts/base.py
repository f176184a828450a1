"""What every host adapter shares: firing the pair hooks with guards and recording them."""

from __future__ import annotations

import logging
from typing import Any, Sequence

from chunk_adapters.core.guards import Attachment, sim3_list_problem, sim3_problem, valid_sim3, validator
from chunk_adapters.core.loop_edges import LoopEdge, host_from_hook, is_reject, parse_host_loop_entry
from chunk_adapters.core.prediction import ChunkPrediction, Overlap
from chunk_adapters.core.sim3 import Sim3

log = logging.getLogger(__name__)

__all__ = ["PairHookAdapter", "ABSENT", "resolve_torch_model", "valid_loop_answer", "valid_sequential_answer"]


def _loop_problem(value: Any) -> str | None:
    return None if is_reject(value) else sim3_problem(value)


#: Validator for ``post_loop_alignment``: a valid Sim3 or ``REJECT_LOOP``.
valid_loop_answer = validator(_loop_problem)


def valid_sequential_answer(n_pairs: int, n_loops: int):
    """Validator for ``post_sequential_alignment``: ``n_pairs`` Sim3, optionally followed by
    ``n_loops`` loop answers (Sim3 or ``REJECT_LOOP``)."""

    def _problem(value: Any) -> str | None:
        lengths = (n_pairs, n_pairs + n_loops) if n_loops else (n_pairs,)
        if not isinstance(value, (list, tuple)) or len(value) not in lengths:
            return sim3_list_problem(value, lengths)
        why = sim3_list_problem(list(value[:n_pairs]), (n_pairs,))
        if why:
            return why
        for j, v in enumerate(value[n_pairs:]):
            why = _loop_problem(v)
            if why:
                return f"loop entry {j}: {why}"
        return None

    return validator(_problem)


class _Absent:
    def __repr__(self) -> str:
        return "<absent>"


ABSENT = _Absent()  # marks an instance attribute that did not exist before install()


def resolve_torch_model(obj: Any, depth: int = 3) -> Any:
    """The torch module behind a host's model attribute (``obj`` itself, or ``obj.model``...)."""
    for _ in range(depth + 1):
        if obj is None:
            return None
        if callable(getattr(obj, "parameters", None)) and callable(getattr(obj, "named_modules", None)):
            return obj
        obj = getattr(obj, "model", None)
    return None


class PairHookAdapter:
    """Base of the host adapters: ``post_irls_alignment`` per pair,
    ``post_loop_alignment`` per loop edge and ``post_sequential_alignment`` once, all
    guarded, with one record per pair (``pair``, ``s_host``, ``s_final``, ``replaced``) in
    :attr:`pair_records` and one per loop edge (``loop``, ``a``, ``b``, ``s_host``,
    ``s_final``, ``replaced``; scales of b into a) in :attr:`loop_records`.

    The host's own sequential transforms are kept in :attr:`host_transforms` (pair ->
    ``Sim3``) and handed to ``post_sequential_alignment`` as ``host_alignments``, so no
    plugin has to shadow them.

    Subclasses provide :meth:`chunk_store` (chunk i as a ChunkPrediction) and
    :meth:`make_overlap` (the overlap the host aligned).
    """

    host_name = "host"

    def __init__(self, pipeline: Any, attachment: Attachment):
        self.pipeline = pipeline
        self.att = attachment
        self.pair_records: list[dict] = []
        self.loop_records: list[dict] = []
        self.host_transforms: dict[int, Sim3] = {}
        self.loop_edges: list[LoopEdge] = []
        self.rejected_loops: set[int] = set()

    # ------------------------------------------------------------ to provide
    def chunk_store(self) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def make_overlap(self, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction) -> Overlap:  # pragma: no cover
        raise NotImplementedError

    # --------------------------------------------------------------- shared
    def shielded(self, hook: str, index: Any, fn, *args, default: Any = None) -> Any:
        """``fn(*args)``, or ``default`` when the adapter's own code fails: a warning naming
        ``hook`` and ``index``, and a fallback counted in the stats.  The host never sees it."""
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - the adapter must never break the host
            log.warning("%s at index %s: adapter error (%s: %s); the host's own result is kept", hook, index,
                        type(exc).__name__, exc)
            self.att.stats.record_fallback(hook, index, f"adapter: {exc}")
            return default

    def on_pair_aligned(self, pair_index: int, item: Any) -> Any:
        """The host's ``(s, R, t)`` of pair ``pair_index`` -> what the host should store.

        Returns ``item`` itself when no plugin answers, when the chunk data cannot be read
        or when the plugin fails; otherwise the plugin's transform as an ``(s, R, t)`` tuple.
        """
        record = {"pair": pair_index, "s_host": None, "s_final": None, "replaced": False}
        self.pair_records.append(record)
        try:
            host = Sim3.from_tuple(item)
            record["s_host"] = record["s_final"] = host.s
            self.host_transforms[int(pair_index)] = host
        except Exception as exc:  # noqa: BLE001 - the host's own value is kept as is
            log.warning("pair %d: cannot read the host's transform (%s); left unchanged", pair_index, exc)
            return item
        if not self.att.pm.hook.post_irls_alignment.get_hookimpls():
            return item
        try:
            store = self.chunk_store()
            chunk_a = store.get(pair_index)
            chunk_b = store.get(pair_index + 1)
            overlap = self.make_overlap(chunk_a, chunk_b)
        except Exception as exc:  # noqa: BLE001 - a missing or bad chunk must not stop the host
            log.warning("pair %d: chunk data unavailable (%s); keeping the host's transform", pair_index, exc)
            self.att.stats.record_fallback("post_irls_alignment", pair_index, f"chunk data: {exc}")
            return item
        result = self.att.guarded("post_irls_alignment", pair_index, validate=valid_sim3, pipeline=self.pipeline,
                                  pair_index=pair_index, alignment=host, chunk_a=chunk_a, chunk_b=chunk_b,
                                  overlap=overlap)
        if result is None:
            return item
        record["s_final"] = result.s
        record["replaced"] = True
        return result.as_tuple()

    def start_loops(self) -> None:
        """A run starts: forget the previous run's host transforms and loop edges."""
        self.host_transforms = {}
        self.loop_records = []
        self.loop_edges = []
        self.rejected_loops = set()

    def on_loop_aligned(self, loop_index: int, entry: Any, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction,
                        loop_chunk: ChunkPrediction, overlap_a: Overlap, overlap_b: Overlap,
                        sequential: Sequence[Any], fire: bool = True) -> Any:
        """The host's loop entry ``(a, b, (s, R, t))`` (a into b) -> what the host should store.

        Fires ``post_loop_alignment`` with the edge as b into a; a plugin's answer is
        converted back to the host's layout.  Returns ``entry`` itself when no plugin
        answers or anything fails (``fire=False``: only record the edge).
        """
        a, b, host = parse_host_loop_entry(entry)
        record = {"loop": int(loop_index), "a": a, "b": b, "s_host": host.s, "s_final": host.s, "replaced": False}
        self.loop_records.append(record)
        edge = LoopEdge(index=int(loop_index), chunk_a=a, chunk_b=b, host=host, alignment=host)
        self.loop_edges.append(edge)
        if not fire or not self.att.pm.hook.post_loop_alignment.get_hookimpls():
            return entry
        seq = [x if isinstance(x, Sim3) else Sim3.from_tuple(x) for x in sequential]
        result = self.att.guarded("post_loop_alignment", loop_index, validate=valid_loop_answer, pipeline=self.pipeline,
                                  loop_index=int(loop_index), chunk_a_index=a, chunk_b_index=b, alignment=host,
                                  chunk_a=chunk_a, chunk_b=chunk_b, loop_chunk=loop_chunk, overlap_a=overlap_a,
                                  overlap_b=overlap_b, sequential=seq)
        if result is None:
            return entry
        if is_reject(result):
            record.update(rejected=True)
            self.rejected_loops.add(int(loop_index))
            self.loop_edges[-1] = LoopEdge(index=edge.index, chunk_a=a, chunk_b=b, host=host, alignment=host,
                                           rejected=True)
            return entry
        record.update(s_final=result.s, replaced=True)
        self.loop_edges[-1] = LoopEdge(index=edge.index, chunk_a=a, chunk_b=b, host=host, alignment=result)
        return (entry[0], entry[1], host_from_hook(result))

    def drop_rejected(self, loop_list: list) -> None:
        """Remove the rejected loop edges from the host's ``loop_sim3_list`` (in place),
        right before the host's loop optimisation."""
        for k in sorted(self.rejected_loops, reverse=True):
            if 0 <= k < len(loop_list):
                log.info("loop edge %d (chunks %s, %s) dropped at a plugin's request", k, loop_list[k][0],
                         loop_list[k][1])
                list.__delitem__(loop_list, k)
        self.rejected_loops = set()

    def sequential_replacements(self, items: Sequence[Any], with_loops: bool = False) -> list[tuple] | None:
        """Fire ``post_sequential_alignment`` on the host's sequential transforms (and, with
        ``with_loops``, the loop edges recorded in this run).

        :return: None to keep ``items``; or replacement ``(s, R, t)`` tuples: one per pair,
            followed, when the plugin also answered the loop edges, by one per loop edge in
            the *host's* layout (a into b), None for an edge to drop (see :meth:`drop_rejected`).
        """
        if not items or not self.att.pm.hook.post_sequential_alignment.get_hookimpls():
            return None
        try:
            current = [Sim3.from_tuple(x) for x in items]
        except Exception as exc:  # noqa: BLE001
            log.warning("post_sequential_alignment skipped: unreadable transforms (%s)", exc)
            return None
        host = [self.host_transforms.get(i, T) for i, T in enumerate(current)]
        loops = list(self.loop_edges) if with_loops else []
        result = self.att.guarded("post_sequential_alignment", None,
                                  validate=valid_sequential_answer(len(current), len(loops)),
                                  pipeline=self.pipeline, alignments=current, host_alignments=host,
                                  chunk_store=self.chunk_store(), loop_edges=loops)
        if result is None:
            return None
        n = len(current)
        for i, T in enumerate(result[:n]):
            for rec in self.pair_records:
                if rec["pair"] == i:
                    rec["s_final"] = T.s
                    rec["replaced"] = True
        out = [T.as_tuple() for T in result[:n]]
        for j, T in enumerate(result[n:]):
            k = loops[j].index
            rec = next((r for r in self.loop_records if r["loop"] == k), {})
            if is_reject(T):
                self.rejected_loops.add(k)
                rec.update(rejected=True)
                out.append(None)
                continue
            self.rejected_loops.discard(k)
            rec.update(s_final=T.s, replaced=True, rejected=False)
            out.append(host_from_hook(T))
        return out
