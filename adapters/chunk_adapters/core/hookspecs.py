"""Hook specifications: what the host side calls, and what plugins may answer with ``@hookimpl``.

The host side (the adapters in this package) defines and calls these hooks; plugins
(``sgia_plugin``, ``tta_plugin``, or a third party's) only implement them with
``@hookimpl``, and may leave out any argument they do not use.  Plugins are attached
explicitly or published under the ``vggt_align.plugins`` entry-point group, which the first
``attach()`` on a pipeline loads (:func:`chunk_adapters.core.guards.register_entry_point_plugins`).

Frames: every transform passed to or returned from a hook maps chunk b (the later
chunk, ``pair_index + 1``) into chunk a's frame (``pair_index``): ``x_a = s R x_b + t``.

Guards: the adapters call every hook through :func:`chunk_adapters.core.guards.call_guarded`,
each plugin on its own, so a plugin that raises or answers nonsense never stops the host
or another plugin; the failure is written on the pair's :class:`~chunk_adapters.core.records.PairRecord`.
"""

from __future__ import annotations

from typing import Any, Sequence

import pluggy

PROJECT_NAME = "vggt_align"
ENTRY_POINT_GROUP = "vggt_align.plugins"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def pre_chunk_inference(pipeline: Any, chunk_index: int, frame_indices: Sequence[int], images: Any,
                        model: Any) -> None:
    """Called just before the host runs its model on sequential chunk ``chunk_index``.

    :param pipeline: the host object (a ``VGGT_Long`` or ``SwiftVGGT``, real or in-tree).
    :param chunk_index: 0-based index of the chunk about to be inferred.
    :param frame_indices: global frame numbers of the chunk, in order.
    :param images: what the host will feed its model: a list of image paths (VGGT-Long)
        or a (F,3,H,W) tensor (SwiftVGGT).
    :param model: the torch module the host will call, or None when none could be found.

    The return value is ignored.  An implementation may adapt ``model`` in place
    (test-time adaptation); it must not change ``images``.  Loop-closure inferences do
    not call this hook.
    """


@hookspec(firstresult=True)
def post_irls_alignment(pipeline: Any, pair_index: int, alignment: Any, chunk_a: Any, chunk_b: Any,
                        overlap: Any, record: Any) -> Any:
    """Called after the host estimated the transform of sequential pair ``pair_index``.

    :param pipeline: the host object.
    :param pair_index: i for the pair (chunk i, chunk i+1).
    :param alignment: the host's :class:`~chunk_adapters.core.sim3.Sim3`, mapping chunk b into
        chunk a's frame.
    :param chunk_a: :class:`~chunk_adapters.core.prediction.ChunkPrediction` of chunk i.
    :param chunk_b: :class:`~chunk_adapters.core.prediction.ChunkPrediction` of chunk i+1.
    :param overlap: :class:`~chunk_adapters.core.overlap.Overlap` the host aligned (built once
        by the adapter with the host's rule; plugins read it, never rebuild it).
    :param record: the pair's :class:`~chunk_adapters.core.records.PairRecord`; a plugin writes
        its diagnostics into ``record.plugin_details(<its key>)`` and, when it declines,
        its reason into ``record.reasons``.
    :return: a replacement ``Sim3``, or None to keep the host's.  The first non-None
        answer wins (``firstresult``).  Each plugin is called inside its own guard: an
        answer that raises, or is not a finite ``Sim3`` with s > 0 and a rotation ``R``,
        is discarded with a warning and counted; the next plugin is asked, and when none
        answers the adapter keeps the host's transform.
    """


@hookspec(firstresult=True)
def post_loop_alignment(pipeline: Any, loop_index: int, chunk_a_index: int, chunk_b_index: int, alignment: Any,
                        chunk_a: Any, chunk_b: Any, loop_chunk: Any, overlap_a: Any, overlap_b: Any,
                        sequential: Sequence[Any], record: Any) -> Any:
    """Called after the host estimated the transform of loop-closure edge ``loop_index``.

    The host aligned a loop chunk (inferred from frames of both places) to chunk a and to
    chunk b and composed the two; this hook sees that edge *as b into a's frame*
    (``x_a = s R x_b + t``), whatever order the host stores it in (both hosts store a into b).

    :param pipeline: the host object.
    :param loop_index: 0-based index of the edge in the host's ``loop_sim3_list``.
    :param chunk_a_index, chunk_b_index: the two sequential chunks the edge joins (either
        may be the later one).
    :param alignment: the host's :class:`~chunk_adapters.core.sim3.Sim3`, chunk b into chunk a.
    :param chunk_a, chunk_b: :class:`~chunk_adapters.core.prediction.ChunkPrediction` of the
        two sequential chunks.
    :param loop_chunk: ``ChunkPrediction`` of the loop chunk (its own frame and units).
    :param overlap_a, overlap_b: :class:`~chunk_adapters.core.overlap.Overlap` the host
        aligned: ``points_a`` in chunk a (resp. b), ``points_b`` the loop chunk's.
    :param sequential: the sequential transforms as the host holds them now (``Sim3``,
        entry i maps chunk i+1 into chunk i, after ``post_irls_alignment``).
    :param record: the edge's :class:`~chunk_adapters.core.records.PairRecord` (``kind='loop'``).
    :return: a replacement ``Sim3`` (chunk b into chunk a), None to keep the host's, or
        :data:`~chunk_adapters.core.loop_edges.REJECT_LOOP` to have the adapter drop the edge
        from ``loop_sim3_list`` before the host's loop optimisation (a false loop: the
        host's pose graph has no weights, so any edge it keeps pulls on the trajectory).
        First non-None answer wins; guarded and validated like ``post_irls_alignment``.
    """


@hookspec(firstresult=True)
def post_sequential_alignment(pipeline: Any, alignments: Sequence[Any], host_alignments: Sequence[Any],
                              chunk_store: Any, loop_edges: Sequence[Any], ledger: Any) -> Any:
    """Called once all sequential pairs (and loop edges, when the host closes loops) are in,
    before the host uses them.

    VGGT-Long: before loop optimisation and accumulation (after the loop edges when
    ``loop_enable``).  SwiftVGGT: after the last temporal chunk, or after
    ``get_sim3_for_loops`` when the run detected loops; before loop optimisation.

    :param pipeline: the host object.
    :param alignments: list of ``Sim3``, entry i maps chunk i+1 into chunk i; these are
        the values after ``post_irls_alignment``.
    :param host_alignments: the host's *own* transforms of the same pairs, before any
        plugin answered (a global solve starts from these).
    :param chunk_store: loads any chunk's :class:`~chunk_adapters.core.prediction.ChunkPrediction`
        on demand (``get(i)``) and gives the :class:`~chunk_adapters.core.overlap.Overlap` the
        host aligned for pair i (``overlap(i)``, built with the host's rule).
    :param loop_edges: list of :class:`~chunk_adapters.core.loop_edges.LoopEdge` (chunk
        indices a, b; the host's transform and the current one, b into a's frame); empty
        when the host closes no loop.
    :param ledger: the run's :class:`~chunk_adapters.core.records.Ledger` (``ledger.pair(i)``,
        ``ledger.loop(k)``), for the plugin's per-pair diagnostics.
    :return: None to keep everything; or a list of ``Sim3``: ``len(alignments)`` entries
        replace the sequential transforms, ``len(alignments) + len(loop_edges)`` entries
        replace the loop edges too (b into a's frame, in ``loop_edges`` order; an entry may
        be ``REJECT_LOOP`` to drop that edge).  First non-None answer wins.
    """


@hookspec(firstresult=True)
def loop_optimizer_locks(pipeline: Any, sequential: Sequence[Any], loop_edges: Sequence[Any], ledger: Any) -> Any:
    """Called once per run, right before the host's loop optimiser (``loop_optimizer.optimize``).

    :param pipeline: the host object.
    :param sequential: the sequential transforms the host hands its optimiser (``Sim3``, entry i
        maps chunk i+1 into chunk i), after every other hook.
    :param loop_edges: the loop edges it hands over, as :class:`~chunk_adapters.core.loop_edges.LoopEdge`
        (b into a's frame; rejected edges already dropped).
    :param ledger: the run's :class:`~chunk_adapters.core.records.Ledger`.
    :return: a :class:`~chunk_adapters.core.loop_locks.LoopLocks` (which degrees of freedom the
        pose graph holds: the scales, and roll / pitch with ``attitude``), or None to run the
        host's own optimiser unchanged.  First non-None answer wins; guarded and validated
        like the other hooks.  A locked solve that fails on the data falls back to the host's
        optimiser with a warning; the choice is in ``ledger.loop_graph``.
    """
