"""``vggt-align view``: the runs in a browser (viser).

* **Point cloud** of the first run: a confidence-percentile slider, a point budget (the most
  points sent to the browser; the pool behind it holds up to ``pool`` points, so a 10M-point run
  stays responsive) and a point size.
* **Cameras**: frustums coloured per chunk, with thumbnails of the cached images; a chunk
  selector; a click on a frustum flies the view to that camera.
* **Runs**: each run's trajectory in its own colour (e.g. the host's and SGIA's), the ground
  truth in black when given.
* **Seams**: a marker between neighbouring chunks, green to red by the seam's median distance
  (realign's ``diagnostics.json``).
* **Numbers**: each run's ATE and the selected chunk's scale ratio, ATE, seam distance and own
  scale (run units per chunk unit).

The data are computed by :mod:`vggt_align.view.data`; this module only draws them.
"""

from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from vggt_align.export.glb import chunk_colours, frustum_depth
from vggt_align.view.data import GT_COLOUR, RUN_COLOURS, ViewRun, frame_step, visible_points

log = logging.getLogger(__name__)

__all__ = ["ViewerApp", "serve"]

ALL = "all chunks"


def _wxyz(R: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(R).as_quat()       # x y z w
    return np.r_[q[3], q[:3]]


def _polyline(points: np.ndarray) -> np.ndarray:
    """(N-1,2,3) segments of a polyline through (N,3) points."""
    return np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)


def _seam_colour(d: float | None, worst: float) -> tuple[int, int, int]:
    if d is None:
        return (150, 150, 150)
    x = min(1.0, d / worst) if worst > 0 else 0.0
    return (int(40 + 200 * x), int(200 - 160 * x), 40)


class ViewerApp:
    """The viewer of ``runs`` (the first one's points) and the ground truth ``gt`` (reference frame).

    :param budget: the most points shown at once (a GUI number changes it).
    :param frustum_every: a frustum for every n-th frame (None: :func:`~vggt_align.view.data.frame_step`, at most
        300 in all, where the thumbnails are).
    """

    def __init__(self, runs: Sequence[ViewRun], gt: np.ndarray | None = None, host: str = "127.0.0.1",
                 port: int = 8080, budget: int = 1_000_000, percentile: float = 0.0,
                 frustum_every: int | None = None):
        import viser

        if not runs:
            raise ValueError("view: no run to show")
        self.runs = list(runs)
        self.gt = gt
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        main = self.runs[0]
        n = len(main.centres)
        self.frustum_every = frustum_every or frame_step(n)
        steps = np.linalg.norm(np.diff(main.centres, axis=0), axis=1)
        self.scale = frustum_depth(main.centres)
        self.point_size = max(float(np.median(steps)) * 0.05 if steps.size else 0.01, 1e-4)
        self._frustums: dict[int, list] = {}
        self._build(budget, percentile)

    # ------------------------------------------------------------------ scene
    def _build(self, budget: int, percentile: float) -> None:
        server = self.server
        server.scene.set_up_direction("-y")        # the runs' frames: OpenCV camera axes, y down
        main = self.runs[0]
        gui = server.gui
        self.percentile = gui.add_slider("confidence percentile", 0.0, 99.0, 1.0, float(percentile))
        self.budget = gui.add_number("point budget", int(budget), min=1000, max=20_000_000, step=1000)
        self.size = gui.add_slider("point size", 0.1 * self.point_size, 10 * self.point_size, 0.1 * self.point_size,
                                   self.point_size)
        self.chunk = gui.add_dropdown("chunk", [ALL] + [f"chunk {k}" for k in range(main.n_chunks)], initial_value=ALL)
        self.only_chunk = gui.add_checkbox("points of the chunk only", False)
        self.numbers = gui.add_markdown(self._numbers_text(None))
        for h in (self.percentile, self.budget, self.size, self.only_chunk):
            h.on_update(lambda _: self.update_points())
        self.chunk.on_update(lambda _: self._on_chunk())
        self.update_points()
        self._draw_cameras(main)
        for i, run in enumerate(self.runs):
            server.scene.add_line_segments(f"/runs/{i}", _polyline(run.centres), RUN_COLOURS[i % len(RUN_COLOURS)],
                                           thickness=3.0, thickness_units="screen")
        if self.gt is not None:
            server.scene.add_line_segments("/gt", _polyline(self.gt[:, :3, 3]), GT_COLOUR, thickness=2.0,
                                           thickness_units="screen")
        self._draw_seams(main)
        server.on_client_connect(self.overview)

    def overview(self, client) -> None:
        """Put ``client``'s view above the middle of the drive, looking down at all of it."""
        c = self.runs[0].centres
        mid = np.median(c, axis=0)
        extent = max(float(np.ptp(c, axis=0).max()), self.scale)
        up = -np.median(self.runs[0].cam_to_world[:, :3, 1], axis=0)
        fwd = np.median(self.runs[0].cam_to_world[:, :3, 2], axis=0)
        client.camera.position = mid + up * 0.8 * extent - fwd * 0.3 * extent
        client.camera.look_at = mid
        client.camera.up_direction = up

    def _draw_cameras(self, run: ViewRun) -> None:
        colours = chunk_colours(run.n_chunks)
        for f in range(0, len(run.centres), self.frustum_every):
            k = int(run.chunk_of[f])
            thumb = run.thumbnails.get(f)
            h = self.server.scene.add_camera_frustum(
                f"/cameras/{f:06d}", fov=float(run.fov[f]), aspect=float(run.aspect[f]), scale=self.scale,
                color=tuple(int(c) for c in colours[k]), image=thumb, wxyz=_wxyz(run.cam_to_world[f, :3, :3]),
                position=run.centres[f])
            h.on_click(lambda event, f=f: self.fly_to(event.client, f))
            self._frustums.setdefault(k, []).append(h)

    def _draw_seams(self, run: ViewRun) -> None:
        if not run.seams:
            return
        ds = [d for _, d in run.seams if d is not None]
        worst = max(ds) if ds else 0.0
        pos = np.stack([p for p, _ in run.seams]).astype(np.float32)
        col = np.array([_seam_colour(d, worst) for _, d in run.seams], dtype=np.uint8)
        self.server.scene.add_point_cloud("/seams", pos, col, point_size=self.scale * 0.6, point_shape="circle")

    # ------------------------------------------------------------------ interaction
    def selected_chunk(self) -> int | None:
        v = self.chunk.value
        return None if v == ALL else int(str(v).split()[-1])

    def update_points(self) -> int:
        """Send the points the sliders select; their number."""
        pool = self.runs[0].points
        if pool is None or len(pool) == 0:
            return 0
        k = self.selected_chunk() if self.only_chunk.value else None
        idx = visible_points(pool, float(self.percentile.value), int(self.budget.value), k)
        self.server.scene.add_point_cloud("/points", pool.xyz[idx], pool.rgb[idx], point_size=float(self.size.value),
                                          point_shape="square")
        return int(idx.size)

    def _on_chunk(self) -> None:
        k = self.selected_chunk()
        for kk, handles in self._frustums.items():
            for h in handles:
                h.visible = k is None or kk == k
        self.numbers.content = self._numbers_text(k)
        if self.only_chunk.value:
            self.update_points()

    def fly_to(self, client, frame: int) -> None:
        """Put ``client``'s view at frame ``frame``'s camera, looking where it looks."""
        run = self.runs[0]
        T = run.cam_to_world[frame]
        client.camera.position = T[:3, 3]
        client.camera.look_at = T[:3, 3] + T[:3, 2] * self.scale * 10
        client.camera.up_direction = -T[:3, 1]

    def _numbers_text(self, k: int | None) -> str:
        lines = ["| run | ATE | chunk scale ratio | chunk ATE | seam | chunk scale |", "|---|---|---|---|---|---|"]
        for run in self.runs:
            unit = run.unit
            ate = "n/a" if run.ate is None else f"{run.ate:.3f} {unit}"
            if k is None or k >= run.n_chunks:
                lines.append(f"| {run.label} | {ate} | | | | |")
                continue
            num = run.numbers[k]
            ratio = "n/a" if num.scale_ratio is None else f"{num.scale_ratio:.4f}"
            cate = "n/a" if num.ate is None else f"{num.ate:.3f} {unit}"
            seam = run.seams[k][1] if k < len(run.seams) else None
            lines.append(f"| {run.label} | {ate} | {ratio} | {cate} | "
                         f"{'n/a' if seam is None else f'{seam:.3f} {unit}'} | {num.chunk_scale:.4g} |")
        return "\n".join(lines)

    def stop(self) -> None:
        self.server.stop()


def serve(app: ViewerApp) -> None:  # pragma: no cover - blocks until interrupted
    """Keep the viewer running until Ctrl-C."""
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
