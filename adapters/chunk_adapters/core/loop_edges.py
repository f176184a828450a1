"""Loop-closure edges as the hooks see them, and the conversions from the hosts' layout.

Both hosts store a loop edge as ``(chunk_idx_a, chunk_idx_b, (s, R, t))`` in
``loop_sim3_list`` where ``(s, R, t) = compute_sim3_ab(S_a, S_b) = S_b o S_a^-1`` with
``S_a``: loop chunk -> chunk a and ``S_b``: loop chunk -> chunk b, i.e. the stored
transform maps chunk **a into chunk b**.  The hooks speak one convention (see
:mod:`chunk_adapters.core.hookspecs`): every transform maps chunk b into chunk a's frame.
:func:`hook_from_host` and :func:`host_from_hook` convert (an inversion).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

from chunk_adapters.core.sim3 import Sim3

__all__ = ["LoopEdge", "hook_from_host", "host_from_hook", "chain_between", "parse_host_loop_entry",
           "REJECT_LOOP", "is_reject"]


class _RejectLoop:
    """The answer that asks the adapter to drop a loop edge (a false loop): the host's
    pose graph has no weights, so an edge it keeps always pulls."""

    _instance = None

    def __new__(cls):
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "REJECT_LOOP"

    def __reduce__(self):
        return (_RejectLoop, ())


#: Returned by ``post_loop_alignment`` (or as a loop entry of ``post_sequential_alignment``'s
#: answer): the adapter removes the edge from the host's ``loop_sim3_list`` right before the
#: host's loop optimisation.
REJECT_LOOP = _RejectLoop()


def is_reject(value: Any) -> bool:
    """True for :data:`REJECT_LOOP`."""
    return isinstance(value, _RejectLoop)


@dataclass(frozen=True)
class LoopEdge:
    """One loop-closure edge.

    Attributes:
        index: position in the host's ``loop_sim3_list``.
        chunk_a, chunk_b: the sequential chunks it joins (either may be the later one).
        host: the host's own transform, chunk b into chunk a's frame.
        alignment: the current transform (after ``post_loop_alignment``), same frames.
        rejected: a plugin asked to drop the edge (``REJECT_LOOP``); ``alignment`` is then
            the host's.
    """

    index: int
    chunk_a: int
    chunk_b: int
    host: Sim3
    alignment: Sim3
    rejected: bool = False


def hook_from_host(srt_a_into_b: Any) -> Sim3:
    """The host's stored loop transform (a into b) as the hooks' b into a."""
    return Sim3.from_tuple(srt_a_into_b).inverse()


def host_from_hook(T_b_into_a: Sim3) -> tuple:
    """A hook answer (b into a) in the host's layout (a into b), as ``(s, R, t)``."""
    return T_b_into_a.inverse().as_tuple()


def parse_host_loop_entry(entry: Any) -> tuple[int, int, Sim3]:
    """``(a, b, (s, R, t))`` of a host's ``loop_sim3_list`` -> ``(a, b, Sim3 b into a)``.

    Raises:
        ValueError: the entry is not ``(int, int, (s, R, t))``.
    """
    try:
        a, b, srt = entry
        return int(a), int(b), hook_from_host(srt)
    except Exception as exc:  # noqa: BLE001 - named for the caller's warning
        raise ValueError(f"loop entry is not (chunk_a, chunk_b, (s, R, t)): {exc}") from None


def chain_between(sequential: Sequence[Sim3], a: int, b: int) -> Sim3:
    """The transform b into a implied by the sequential chain (entry i maps i+1 into i).

    ``T_a^-1 o T_b`` with ``T_k`` = chunk k into chunk 0 (composition of entries 0..k-1).
    """
    lo, hi = (a, b) if a <= b else (b, a)
    if lo < 0 or hi > len(sequential):
        raise ValueError(f"chunks {a}, {b} outside a chain of {len(sequential) + 1} chunks")
    T = Sim3()
    for i in range(lo, hi):
        T = T.compose(sequential[i])          # hi into lo
    return T if a <= b else T.inverse()
