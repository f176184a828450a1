"""What every host adapter shares: firing the pair hooks with guards, writing each pair's record."""

from __future__ import annotations

import logging
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Sequence

from chunk_adapters.core.guards import Attachment, sim3_list_problem, sim3_problem, valid_sim3, validator
from chunk_adapters.core.loop_edges import LoopEdge, host_from_hook, is_reject, parse_host_loop_entry
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from chunk_adapters.core.records import Ledger, PairRecord, Source
from chunk_adapters.core.sim3 import Sim3

log = logging.getLogger(__name__)

__all__ = ["PairHookAdapter", "PairStore", "HookedSim3List", "first_missing_attribute", "hooked_list", "set_wrapper",
           "ABSENT", "resolve_torch_model", "restore_saved",
           "valid_loop_answer", "valid_sequential_answer"]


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


def restore_saved(pipeline: Any, saved: dict[str, Any]) -> None:
    """Put the instance attributes saved at install back (remove those that were :data:`ABSENT`)
    and give a ``sim3_list`` left hooked (uninstall during a run) back as a plain list."""
    for name, value in saved.items():
        if value is ABSENT:
            vars(pipeline).pop(name, None)
        else:
            setattr(pipeline, name, value)
    if isinstance(getattr(pipeline, "sim3_list", None), HookedSim3List):
        pipeline.sim3_list = list(pipeline.sim3_list)
    saved.clear()


def first_missing_attribute(obj: Any, required: Sequence[str], callables: Sequence[str] = ()) -> str | None:
    """None when ``obj`` has every attribute in ``required`` and those in ``callables`` are
    callable; else a text naming the first one missing (or not callable)."""
    for name in required:
        if not hasattr(obj, name):
            return f"missing attribute '{name}'"
    for name in callables:
        if not callable(getattr(obj, name)):
            return f"'{name}' is not callable"
    return None


class HookedSim3List(list):
    """A host's ``sim3_list`` stand-in: each ``append`` of pair i's ``(s, R, t)`` goes through the
    adapter's ``on_pair_aligned`` (``post_irls_alignment``) and then ``maybe_finish_sequential``.
    A subclass names another hook and the adapter's two methods (``HOOK``, ``ON_ITEM``, ``FINISH``)."""

    HOOK = "post_irls_alignment"
    ON_ITEM = "on_pair_aligned"
    FINISH = "maybe_finish_sequential"

    def __init__(self, adapter: Any, items=()):
        super().__init__(items)
        self._adapter = adapter

    def append(self, item):  # noqa: D401 - list API
        index = len(self)
        ad = self._adapter
        super().append(ad.shielded(self.HOOK, index, getattr(ad, self.ON_ITEM), index, item, default=item))
        ad.shielded("post_sequential_alignment", None, getattr(ad, self.FINISH), self)


@contextmanager
def hooked_list(adapter: Any, attr: str, cls: type = HookedSim3List, only_lists: bool = False) -> Iterator[Any]:
    """For the ``with`` block, the pipeline's list ``attr`` is ``cls(adapter, items)`` (the hooked
    list, yielded; None, and nothing replaced, when ``only_lists`` and ``attr`` is no list).  If the
    host has not replaced the list by the end (it failed before), the original list object takes
    the hooked list's items and is put back."""
    p = adapter.pipeline
    original = getattr(p, attr, None)
    if only_lists and not isinstance(original, list):
        yield None
        return
    hooked = cls(adapter, original)
    setattr(p, attr, hooked)
    try:
        yield hooked
    finally:
        if getattr(p, attr, None) is hooked:
            original[:] = list(hooked)
            setattr(p, attr, original)


def set_wrapper(pipeline: Any, name: str, wrapper: Callable, original: Callable) -> None:
    """Install ``wrapper`` as the pipeline's ``name`` (an instance attribute), with ``__wrapped__``
    naming the host's ``original``."""
    wrapper.__wrapped__ = original  # type: ignore[attr-defined]
    setattr(pipeline, name, wrapper)


def resolve_torch_model(obj: Any, depth: int = 3) -> Any:
    """The torch module behind a host's model attribute (``obj`` itself, or ``obj.model``...)."""
    for _ in range(depth + 1):
        if obj is None:
            return None
        if callable(getattr(obj, "parameters", None)) and callable(getattr(obj, "named_modules", None)):
            return obj
        obj = getattr(obj, "model", None)
    return None


class PairStore:
    """What ``post_sequential_alignment`` reads chunks from: ``get(i)`` (a
    :class:`~chunk_adapters.core.prediction.ChunkPrediction`) and ``overlap(i)``, pair i's
    :class:`~chunk_adapters.core.overlap.Overlap` cut by the host's own rule."""

    def __init__(self, chunks: Any, make_overlap: Any):
        self._chunks = chunks
        self._make_overlap = make_overlap

    def __len__(self) -> int:
        return len(self._chunks)

    def get(self, index: int) -> ChunkPrediction:
        return self._chunks.get(index)

    __getitem__ = get

    def overlap(self, pair_index: int) -> Overlap:
        """The overlap of chunks ``pair_index`` and ``pair_index + 1`` as the host aligned it."""
        return self._make_overlap(self.get(pair_index), self.get(pair_index + 1))


class PairHookAdapter:
    """Base of the host adapters: ``post_irls_alignment`` per pair, ``post_loop_alignment``
    per loop edge and ``post_sequential_alignment`` once, all guarded; every pair and loop
    edge gets one :class:`~chunk_adapters.core.records.PairRecord` in the attachment's
    :class:`~chunk_adapters.core.records.Ledger`, written by this adapter (host transform,
    answer, final, source), the guards (fallbacks) and the plugins (their details).

    Subclasses provide :meth:`chunk_store` (chunk i as a ChunkPrediction, ``get(i)``) and
    :meth:`make_overlap` (the overlap the host aligned, by the host's rule).
    """

    host_name = "host"

    def __init__(self, pipeline: Any, attachment: Attachment):
        self.pipeline = pipeline
        self.att = attachment
        self._dropped: set[int] = set()
        self._saved: Any = {}          # the pipeline's instance attributes replaced at install
        self._installed = False

    def uninstall(self) -> None:
        """Put the attributes saved at install back (:func:`restore_saved`), then
        :meth:`after_uninstall`; a no-op when not installed."""
        if not self._installed:
            return
        restore_saved(self.pipeline, self._saved)
        self.after_uninstall()
        self._installed = False

    def after_uninstall(self) -> None:
        """What an adapter undoes beyond its saved attributes (nothing by default)."""

    def announce_chunk(self, chunk_idx: int, start: int, end: int) -> None:
        """``pre_chunk_inference`` for sequential chunk ``chunk_idx`` (frames ``[start, end)`` of the
        host's ``img_list``), with the torch model behind the host's ``model``."""
        p = self.pipeline
        img_list = getattr(p, "img_list", None) or []
        self.att.guarded("pre_chunk_inference", chunk_idx, pipeline=p, chunk_index=int(chunk_idx),
                         frame_indices=list(range(start, end)), images=list(img_list[start:end]),
                         model=resolve_torch_model(getattr(p, "model", None)))

    @property
    def ledger(self) -> Ledger:
        return self.att.ledger

    # ------------------------------------------------------------ to provide
    def chunk_store(self) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def make_overlap(self, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction) -> Overlap:  # pragma: no cover
        raise NotImplementedError

    def host_fit(self) -> str | None:
        """What the host's pair fit estimates ('sim3', 'se3', 'scale+se3'; see
        :attr:`~chunk_adapters.core.records.PairRecord.host_fit`), or None when unknown."""
        return None

    # --------------------------------------------------------------- shared
    def pair_store(self) -> PairStore:
        """The run's chunks and overlaps for ``post_sequential_alignment``."""
        return PairStore(self.chunk_store(), self.make_overlap)

    def shielded(self, hook: str, index: Any, fn, *args, default: Any = None) -> Any:
        """``fn(*args)``, or ``default`` when the adapter's own code fails: a warning naming
        ``hook`` and ``index``, and a fallback on the record.  The host never sees it."""
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - the adapter must never break the host
            log.warning("%s at index %s: adapter error (%s: %s); the host's own result is kept", hook, index,
                        type(exc).__name__, exc)
            self.ledger.record_fallback(hook, index, f"adapter: {exc}")
            return default

    def start_run(self) -> None:
        """A host run starts: a fresh ledger of records."""
        self.ledger.new_run()
        self._dropped = set()

    def on_pair_aligned(self, pair_index: int, item: Any) -> Any:
        """The host's ``(s, R, t)`` of pair ``pair_index`` -> what the host should store.

        Returns ``item`` itself when no plugin answers, when the chunk data cannot be read
        or when the plugin fails; otherwise the plugin's transform as an ``(s, R, t)`` tuple.
        """
        record = self.ledger.pair(pair_index)
        record.host_fit = self.host_fit()
        try:
            host = Sim3.from_tuple(item)
        except Exception as exc:  # noqa: BLE001 - the host's own value is kept as is
            log.warning("pair %d: cannot read the host's transform (%s); left unchanged", pair_index, exc)
            record.reasons.append(f"unreadable host transform: {exc}")
            return item
        record.set_host(host)
        if not self.att.pm.hook.post_irls_alignment.get_hookimpls():
            return item
        try:
            store = self.chunk_store()
            chunk_a = store.get(pair_index)
            chunk_b = store.get(pair_index + 1)
            overlap = self.make_overlap(chunk_a, chunk_b)
        except Exception as exc:  # noqa: BLE001 - a missing or bad chunk must not stop the host
            log.warning("pair %d: chunk data unavailable (%s); keeping the host's transform", pair_index, exc)
            self.ledger.record_fallback("post_irls_alignment", pair_index, f"chunk data: {exc}")
            return item
        result, by = self.att.answer("post_irls_alignment", pair_index, validate=valid_sim3, pipeline=self.pipeline,
                                     pair_index=pair_index, alignment=host, chunk_a=chunk_a, chunk_b=chunk_b,
                                     overlap=overlap, record=record)
        if result is None:
            return item
        record.apply(result, Source.PLUGIN, by)
        return result.as_tuple()

    def loop_edges(self) -> list[LoopEdge]:
        """This run's loop edges (b into a), from their records, in the host's order."""
        return [LoopEdge(index=r.index, chunk_a=r.chunk_a, chunk_b=r.chunk_b, host=r.host,
                         alignment=r.host if r.source is Source.REJECTED or r.final is None else r.final,
                         rejected=r.source is Source.REJECTED)
                for r in self.ledger.loop_list() if r.host is not None]

    def loop_record(self, loop_index: int, entry: Any) -> PairRecord:
        """The record of the host's loop entry ``(a, b, (s, R, t))`` (a into b), its host
        transform set as b into a.  Raises ValueError for an unreadable entry."""
        a, b, host = parse_host_loop_entry(entry)
        record = self.ledger.loop(loop_index, a, b)
        record.set_host(host)
        return record

    def loop_overlaps(self, entry: Any, item: Any, loop_chunk: ChunkPrediction, threshold_rule: Any
                      ) -> tuple[ChunkPrediction, ChunkPrediction, Overlap, Overlap]:
        """Chunks a and b of the host's loop edge ``entry`` and what the host aligned of each to
        the loop chunk (the first / last part), from the loop item ``(a, range_a, b, range_b)``.
        Raises ValueError when the item was made for other chunks."""
        a, b = int(entry[0]), int(entry[1])
        if (int(item[0]), int(item[2])) != (a, b):
            raise ValueError(f"the edge joins chunks {a}, {b} but its loop chunk was made for chunks "
                             f"{item[0]}, {item[2]}")
        store = self.chunk_store()
        chunk_a, chunk_b = store.get(a), store.get(b)
        ov_a = Overlap.with_loop_chunk(chunk_a, tuple(item[1]), loop_chunk, True, threshold_rule)
        ov_b = Overlap.with_loop_chunk(chunk_b, tuple(item[3]), loop_chunk, False, threshold_rule)
        return chunk_a, chunk_b, ov_a, ov_b

    def on_loop_aligned(self, loop_index: int, entry: Any, chunk_a: ChunkPrediction, chunk_b: ChunkPrediction,
                        loop_chunk: ChunkPrediction, overlap_a: Overlap, overlap_b: Overlap,
                        sequential: Sequence[Any]) -> Any:
        """The host's loop entry ``(a, b, (s, R, t))`` (a into b) -> what the host should store.

        Fires ``post_loop_alignment`` with the edge as b into a; a plugin's answer is
        converted back to the host's layout.  Returns ``entry`` itself when no plugin
        answers or anything fails.
        """
        record = self.loop_record(loop_index, entry)
        seq = [x if isinstance(x, Sim3) else Sim3.from_tuple(x) for x in sequential]
        result, by = self.att.answer("post_loop_alignment", loop_index, validate=valid_loop_answer,
                                     pipeline=self.pipeline, loop_index=int(loop_index), chunk_a_index=record.chunk_a,
                                     chunk_b_index=record.chunk_b, alignment=record.host, chunk_a=chunk_a,
                                     chunk_b=chunk_b, loop_chunk=loop_chunk, overlap_a=overlap_a,
                                     overlap_b=overlap_b, sequential=seq, record=record)
        if result is None:
            return entry
        if is_reject(result):
            record.reject(by)
            return entry
        record.apply(result, Source.PLUGIN, by)
        return (entry[0], entry[1], host_from_hook(result))

    def drop_rejected(self, loop_list: list) -> None:
        """Remove the rejected loop edges from the host's ``loop_sim3_list`` (in place),
        right before the host's loop optimisation."""
        rejected = [r.index for r in self.ledger.loop_list() if r.source is Source.REJECTED and r.index not in self._dropped]
        self._dropped.update(rejected)
        for k in sorted(rejected, reverse=True):
            if 0 <= k < len(loop_list):
                log.info("loop edge %d (chunks %s, %s) dropped at a plugin's request", k, loop_list[k][0],
                         loop_list[k][1])
                list.__delitem__(loop_list, k)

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
        host = [self._host_of(i, T) for i, T in enumerate(current)]
        loops = self.loop_edges() if with_loops else []
        result, by = self.att.answer("post_sequential_alignment", None,
                                     validate=valid_sequential_answer(len(current), len(loops)),
                                     pipeline=self.pipeline, alignments=current, host_alignments=host,
                                     chunk_store=self.pair_store(), loop_edges=loops, ledger=self.ledger)
        if result is None:
            return None
        n = len(current)
        for i, T in enumerate(result[:n]):
            self.ledger.pair(i).apply(T, Source.SOLVE, by)
        out = [T.as_tuple() for T in result[:n]]
        for edge, T in zip(loops, result[n:]):
            record = self.ledger.loop(edge.index)
            if is_reject(T):
                record.reject(by)
                out.append(None)
                continue
            record.apply(T, Source.SOLVE, by)
            out.append(host_from_hook(T))
        return out

    def _host_of(self, pair_index: int, current: Sim3) -> Sim3:
        rec = self.ledger.pairs.get(pair_index)
        return rec.host if rec is not None and rec.host is not None else current
