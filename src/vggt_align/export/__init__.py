"""Exports of a finished run to the tools users take it to next: COLMAP (3DGS trainers, COLMAP's
own tools), nerfstudio's ``transforms.json``, and a GLB scene (``vggt-align export``).

Modules, one job each: :mod:`~vggt_align.export.run_folder` reads a run folder into one typed
object (also used by the viewer), :mod:`~vggt_align.export.preprocess` maps prediction pixels to
the original images, :mod:`~vggt_align.export.images` lists and checks the images,
:mod:`~vggt_align.export.points` picks the points and their tracks,
:mod:`~vggt_align.export.scene` holds what every format writes, one module per format
(:mod:`~vggt_align.export.colmap`, :mod:`~vggt_align.export.nerfstudio`,
:mod:`~vggt_align.export.glb`), :mod:`~vggt_align.export.staging` writes the output folder
whole or not at all, and :mod:`~vggt_align.export.exporter` puts them together.
"""

from vggt_align.export.exporter import ExportFormat, ExportResult, export_run
from vggt_align.export.points import PointConfig
from vggt_align.export.run_folder import RunFolder, RunFolderError, read_run_folder

__all__ = ["ExportFormat", "ExportResult", "export_run", "PointConfig", "RunFolder", "RunFolderError",
           "read_run_folder"]
