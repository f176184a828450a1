"""Hook specifications: what the host side calls, and what plugins may answer.

The host side (the adapters in this package) defines and calls these hooks; plugins
(``sgia_plugin``, ``tta_plugin``, or a third party's) only implement them with
``@hookimpl``.  Plugins are also discovered through the ``vggt_align.plugins``
entry-point group, see :mod:`chunk_adapters.hosts.registry`.

Frames: every transform passed to or returned from a hook maps chunk b (the later
chunk, ``pair_index + 1``) into chunk a's frame (``pair_index``): ``x_a = s R x_b + t``.

Guards: the adapters call every hook through :func:`chunk_adapters.hosts.registry.call_guarded`,
each plugin on its own, so a plugin that raises or answers nonsense never stops the host
or another plugin; see docs/reliability.md.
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
                        overlap: Any) -> Any:
    """Called after the host estimated the transform of sequential pair ``pair_index``.

    :param pipeline: the host object.
    :param pair_index: i for the pair (chunk i, chunk i+1).
    :param alignment: the host's :class:`~chunk_adapters.core.sim3.Sim3`, mapping chunk b into
        chunk a's frame.
    :param chunk_a: :class:`~chunk_adapters.core.prediction.ChunkPrediction` of chunk i.
    :param chunk_b: :class:`~chunk_adapters.core.prediction.ChunkPrediction` of chunk i+1.
    :param overlap: :class:`~chunk_adapters.core.prediction.Overlap` the host aligned.
    :return: a replacement ``Sim3``, or None to keep the host's.  The first non-None
        answer wins (``firstresult``).  Each plugin is called inside its own guard: an
        answer that raises, or is not a finite ``Sim3`` with s > 0 and a rotation ``R``,
        is discarded with a warning and counted; the next plugin is asked, and when none
        answers the adapter keeps the host's transform.
    """


@hookspec(firstresult=True)
def post_sequential_alignment(pipeline: Any, alignments: Sequence[Any], chunk_store: Any) -> Any:
    """Called once all sequential pairs are aligned, before the host uses them.

    VGGT-Long: before loop optimisation and accumulation.  SwiftVGGT: after the last
    temporal chunk, before loop optimisation.

    :param pipeline: the host object.
    :param alignments: list of ``Sim3``, entry i maps chunk i+1 into chunk i; these are
        the values after ``post_irls_alignment``.
    :param chunk_store: a :class:`~chunk_adapters.io.chunk_io.ChunkStore` that loads any
        chunk's :class:`~chunk_adapters.core.prediction.ChunkPrediction` on demand.
    :return: a list of the same length with replacement ``Sim3`` values (a global solve),
        or None to keep ``alignments``.  First non-None answer wins.
    """
