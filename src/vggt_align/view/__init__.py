"""``vggt-align view``: runs in a browser (viser).  :mod:`~vggt_align.view.data` computes what
is shown (testable without a browser), :mod:`~vggt_align.view.app` draws it."""

from vggt_align.view.data import PointPool, ViewRun, load_view_runs, visible_points

__all__ = ["PointPool", "ViewRun", "load_view_runs", "visible_points"]
