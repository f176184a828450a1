"""What every host adapter shares: firing the pair hooks with guards and recording them."""

from __future__ import annotations

import logging
from typing import Any, Sequence

from chunk_adapters.core.guards import Attachment, valid_sim3, valid_sim3_list
from chunk_adapters.core.prediction import ChunkPrediction, Overlap
from chunk_adapters.core.sim3 import Sim3

log = logging.getLogger(__name__)

__all__ = ["PairHookAdapter", "ABSENT", "resolve_torch_model"]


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
    """Base of the host adapters: ``post_irls_alignment`` per pair and
    ``post_sequential_alignment`` once, both guarded, with one record per pair
    (``pair``, ``s_host``, ``s_final``, ``replaced``) in :attr:`pair_records`.

    Subclasses provide :meth:`chunk_store` (chunk i as a ChunkPrediction) and
    :meth:`make_overlap` (the overlap the host aligned).
    """

    host_name = "host"

    def __init__(self, pipeline: Any, attachment: Attachment):
        self.pipeline = pipeline
        self.att = attachment
        self.pair_records: list[dict] = []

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

    def sequential_replacements(self, items: Sequence[Any]) -> list[tuple] | None:
        """Fire ``post_sequential_alignment`` on the host's sequential transforms.

        :return: replacement ``(s, R, t)`` tuples, one per pair, or None to keep ``items``.
        """
        if not items or not self.att.pm.hook.post_sequential_alignment.get_hookimpls():
            return None
        try:
            current = [Sim3.from_tuple(x) for x in items]
        except Exception as exc:  # noqa: BLE001
            log.warning("post_sequential_alignment skipped: unreadable transforms (%s)", exc)
            return None
        result = self.att.guarded("post_sequential_alignment", None, validate=valid_sim3_list(len(current)),
                                  pipeline=self.pipeline, alignments=current, chunk_store=self.chunk_store())
        if result is None:
            return None
        for i, T in enumerate(result):
            for rec in self.pair_records:
                if rec["pair"] == i:
                    rec["s_final"] = T.s
                    rec["replaced"] = True
        return [T.as_tuple() for T in result]
