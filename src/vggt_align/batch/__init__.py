"""Many sequences at once: realign + eval of every (sequence, method) of a manifest as Ray tasks.

:mod:`.manifest` reads the manifest (TOML or CSV), :mod:`.task` runs one (sequence, method)
(pure Python, no Ray), :mod:`.table` collects the results into CSV and markdown, and
:mod:`.runner` schedules the tasks on Ray (local or an existing cluster; ``ray`` is the
optional extra ``[batch]``).  See docs/batch.md.
"""

from vggt_align.batch.manifest import METHODS, Manifest, ManifestError, SequenceJob, read_manifest
from vggt_align.batch.runner import run_batch
from vggt_align.batch.task import run_task

__all__ = ["METHODS", "Manifest", "ManifestError", "SequenceJob", "read_manifest", "run_batch", "run_task"]
