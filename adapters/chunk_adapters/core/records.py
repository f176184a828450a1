"""One record per aligned pair and per loop edge, and the ledger that holds a run's records.

Every layer writes into the same :class:`PairRecord`: the host adapter (the host's transform,
the one it finally stores), the guards (a plugin that failed: :class:`Event`), the plugins
(their own diagnostics under ``details[<plugin key>]``) and the user tools (how the host
aligned the pair).  Readers (realign's ``diagnostics.json``, the fallback counts) read the
records; nothing is merged by position.

Transforms in a record map chunk b into chunk a's frame (the hooks' convention).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from chunk_adapters.core.sim3 import Sim3

__all__ = ["Source", "Event", "PairRecord", "Ledger"]


class Source(str, Enum):
    """Where a record's final transform comes from."""

    __str__ = str.__str__            # str() and f-strings give the value

    HOST = "host"                #: no plugin answered: the host's own transform
    PLUGIN = "plugin"            #: a per-pair / per-edge hook answer (post_irls_alignment, post_loop_alignment)
    SOLVE = "solve"              #: the answer of post_sequential_alignment (a joint solve)
    FALLBACK = "fallback"        #: a plugin or the adapter failed: the host's own transform is kept
    REJECTED = "rejected"        #: a loop edge a plugin asked to drop


@dataclass(frozen=True)
class Event:
    """A fallback: ``hook`` failed for ``plugin`` (None: the adapter itself) because of ``reason``."""

    hook: str
    reason: str
    plugin: str | None = None
    index: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"hook": self.hook, "index": self.index, "plugin": self.plugin, "reason": self.reason}


def _scale(T: Sim3 | None) -> float | None:
    if T is None:
        return None
    s = float(T.s)
    return s if math.isfinite(s) else None


@dataclass
class PairRecord:
    """One sequential pair (``kind='pair'``, chunks ``index``, ``index + 1``) or one loop edge
    (``kind='loop'``, position ``index`` in the host's loop list, chunks ``chunk_a``, ``chunk_b``).

    Attributes:
        host: the host's own transform (b into a), None when it could not be read.
        host_method: how the host aligned it ('irls', 'umeyama', 'camera poses', ...), set by
            whoever knows (a reference host's runner).
        host_note: why the host aligned it otherwise, or None.
        host_fit: what the host's fit estimates, set by the host adapter: 'sim3' (its scale is
            a measurement), 'se3' (unit scale, not measured) or 'scale+se3' (DA3-Streaming:
            the scale measured from depth first, then a rigid fit); None when unknown.
        answer: the hook answer applied (None: none), and ``answered_by`` the plugin's name.
        final: the transform the host stores in the end.
        source: :class:`Source` of ``final``.
        reasons: why a plugin declined or failed (short texts, in order).
        events: the guards' fallbacks for this record.
        details: each plugin's own diagnostics, by plugin key (e.g. ``details['sgia']``).
    """

    index: int
    chunk_a: int
    chunk_b: int
    kind: str = "pair"
    host: Sim3 | None = None
    host_method: str | None = None
    host_note: str | None = None
    host_fit: str | None = None
    answer: Sim3 | None = None
    answered_by: str | None = None
    final: Sim3 | None = None
    source: Source = Source.HOST
    reasons: list[str] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    details: dict[str, dict[str, Any]] = field(default_factory=dict)

    def set_host(self, host: Sim3) -> None:
        """The host's transform arrived; until a plugin answers it is also the final one."""
        self.host = self.final = host
        self.source = Source.HOST

    def apply(self, answer: Sim3, source: Source, by: str | None = None) -> None:
        """A plugin's answer replaces the final transform."""
        self.answer = self.final = answer
        self.answered_by = by
        self.source = source

    def reject(self, by: str | None = None, reason: str | None = None) -> None:
        """A plugin asked to drop this loop edge."""
        self.source = Source.REJECTED
        self.answered_by = by
        if reason:
            self.reasons.append(reason)

    def fail(self, event: Event) -> None:
        """A plugin (or the adapter) failed: its answer is dropped; the host's stays unless a
        later answer replaces it."""
        self.events.append(event)
        if self.source is Source.HOST:
            self.source = Source.FALLBACK

    def plugin_details(self, key: str) -> dict[str, Any]:
        """The mutable diagnostics dict of plugin ``key`` (created empty)."""
        return self.details.setdefault(key, {})

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: scales of the host, the answer and the final transform, the source, the
        reasons and events, and every plugin's details under its key."""
        d: dict[str, Any] = {"pair" if self.kind == "pair" else "loop": self.index}
        if self.kind == "loop":
            d.update(a=self.chunk_a, b=self.chunk_b)
        d.update(s_host=_scale(self.host), s_answer=_scale(self.answer), s_final=_scale(self.final),
                 source=self.source.value, answered_by=self.answered_by, reasons=list(self.reasons),
                 host_method=self.host_method, host_note=self.host_note, host_fit=self.host_fit,
                 events=[e.to_dict() for e in self.events])
        for key, value in self.details.items():
            d[key] = dict(value)
        return d


class Ledger:
    """A run's records and the hook counts: calls per hook, and every fallback (an
    :class:`Event` on the record it concerns, or on the chunk / the run).

    Counts are read from the records: :attr:`fallbacks` is what the guards reported.
    """

    def __init__(self) -> None:
        self.pairs: dict[int, PairRecord] = {}
        self.loops: dict[int, PairRecord] = {}
        self.chunk_events: dict[int, list[Event]] = {}
        self.run_events: list[Event] = []
        self.calls: Counter = Counter()
        #: the loop pose graph's choice this run (``record_loop_graph``), None before it ran
        self.loop_graph: dict[str, Any] | None = None

    def new_run(self) -> None:
        """A host run starts: forget the previous run's records (the call counts stay)."""
        self.pairs.clear()
        self.loops.clear()
        self.chunk_events.clear()
        self.run_events.clear()
        self.loop_graph = None

    def record_loop_graph(self, optimizer: str, held: list[str], by: str | None = None, reason: str | None = None,
                          **numbers: Any) -> None:
        """Which loop optimiser ran: ``optimizer`` 'host' (the host's own, Sim(3)), 'locked' (the
        scale-locked graph, ``held`` naming what it held, ``by`` the plugin that asked) or
        'fallback' (the locked solve failed: the host's ran, ``reason`` says why); ``numbers``
        (edges, costs, residuals, ms) as given."""
        self.loop_graph = {"optimizer": optimizer, "held": list(held), "by": by, "reason": reason, **numbers}

    # ------------------------------------------------------------------ records
    def pair(self, index: int) -> PairRecord:
        """The record of sequential pair ``index`` (chunk index+1 into chunk index), created on first use."""
        i = int(index)
        rec = self.pairs.get(i)
        if rec is None:
            rec = self.pairs[i] = PairRecord(index=i, chunk_a=i, chunk_b=i + 1)
        return rec

    def loop(self, index: int, chunk_a: int | None = None, chunk_b: int | None = None) -> PairRecord:
        """The record of loop edge ``index`` (joining ``chunk_a``, ``chunk_b``), created on first use."""
        k = int(index)
        rec = self.loops.get(k)
        if rec is None:
            if chunk_a is None or chunk_b is None:
                raise KeyError(f"loop edge {k} has no record yet (give its chunks)")
            rec = self.loops[k] = PairRecord(index=k, chunk_a=int(chunk_a), chunk_b=int(chunk_b), kind="loop")
        return rec

    def pair_list(self) -> list[PairRecord]:
        return [self.pairs[i] for i in sorted(self.pairs)]

    def loop_list(self) -> list[PairRecord]:
        return [self.loops[k] for k in sorted(self.loops)]

    # ------------------------------------------------------------------ counts
    def record_call(self, hook: str) -> None:
        self.calls[hook] += 1

    def record_fallback(self, hook: str, index: int | None, reason: str, plugin: str | None = None) -> None:
        """A fallback of ``hook`` at ``index``: on the pair's or loop edge's record, on the chunk
        (``pre_chunk_inference``), else (index None, or a loop edge without a record) on the run."""
        event = Event(hook=hook, reason=str(reason), plugin=plugin, index=None if index is None else int(index))
        if index is not None and hook == "post_irls_alignment":
            self.pair(int(index)).fail(event)
        elif index is not None and hook == "post_loop_alignment" and int(index) in self.loops:
            self.loops[int(index)].fail(event)
        elif index is not None and hook == "pre_chunk_inference":
            self.chunk_events.setdefault(int(index), []).append(event)
        else:
            self.run_events.append(event)

    @property
    def events(self) -> list[Event]:
        """Every fallback of the run: pairs, loop edges, chunks, then the run's own."""
        out = [e for rec in self.pair_list() for e in rec.events]
        out += [e for rec in self.loop_list() for e in rec.events]
        out += [e for i in sorted(self.chunk_events) for e in self.chunk_events[i]]
        return out + list(self.run_events)

    @property
    def fallbacks(self) -> dict[str, int]:
        """Fallbacks per hook."""
        return dict(Counter(e.hook for e in self.events))

    @property
    def total_fallbacks(self) -> int:
        return len(self.events)

    def summary(self) -> str:
        fb = self.fallbacks
        hooks = sorted(set(self.calls) | set(fb))
        parts = [f"{h}: {self.calls.get(h, 0)} calls, {fb.get(h, 0)} fallbacks" for h in hooks]
        return "; ".join(parts) if parts else "no hook calls"

    def stats_dict(self) -> dict[str, Any]:
        """JSON-ready hook counts: ``calls``, ``fallbacks`` (per hook) and ``events``."""
        return {"calls": dict(self.calls), "fallbacks": self.fallbacks, "events": [e.to_dict() for e in self.events]}
