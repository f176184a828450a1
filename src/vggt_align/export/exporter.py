"""``vggt-align export``: a run folder to COLMAP, nerfstudio or GLB.

One pass over the chunk cache (each file read once, streamed above the memory budget): per
chunk, its frames' points (and, for COLMAP, their tracks; :mod:`vggt_align.export.points`) and,
without ``--images``, its frames' cached images as PNGs.  Everything is written into a temp
folder beside ``--out`` and renamed into place at the end (:mod:`vggt_align.export.staging`),
with ``export.json``: what was exported, from where, in which unit.

Layouts (``OUT`` = ``--out``):

* ``colmap``: ``OUT/sparse/0/`` (pycolmap's binary model, ``--text`` for its text files) and
  ``OUT/images/`` -- what gsplat's and graphdeco's 3DGS and nerfstudio's colmap dataparser read;
* ``nerfstudio``: ``OUT/transforms.json``, ``OUT/sparse_pc.ply``, ``OUT/images/``;
* ``glb``: ``OUT/scene.glb``.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

import vggt_align.export.colmap as colmap_io
from chunk_adapters.io.atomic import atomic_write_json
from vggt_align.dense.host_rules import point_rule
from vggt_align.export.glb import GLB_FILE, build_scene, write_glb
from vggt_align.export.images import (cached_name, check_order, copy_images, host_image_files, image_sizes,
                                      pixel_maps, write_png)
from vggt_align.export.nerfstudio import write_transforms
from vggt_align.export.points import ExportPoints, PointConfig, chunk_points, concatenate, frame_quotas
from vggt_align.export.preprocess import HOST_RULES, PixelMap, PreprocessRule
from vggt_align.export.run_folder import RunFolder, read_run_folder
from vggt_align.export.scene import ExportScene, export_intrinsics, shared_cameras
from vggt_align.export.staging import check_output, staged_folder

log = logging.getLogger(__name__)

__all__ = ["ExportFormat", "ExportResult", "export_run", "build_points", "write_run_glb", "EXPORT_INFO_FILE"]

EXPORT_INFO_FILE = "export.json"


class ExportFormat(str, Enum):
    """Where the run goes next."""

    __str__ = str.__str__

    COLMAP = "colmap"
    NERFSTUDIO = "nerfstudio"
    GLB = "glb"


@dataclass
class ExportResult:
    """What :func:`export_run` wrote (``info`` is ``export.json``)."""

    out_dir: Path
    format: ExportFormat
    info: dict = field(default_factory=dict)
    scene: ExportScene | None = field(default=None, repr=False)

    @property
    def seconds(self) -> float:
        return float(self.info.get("seconds", 0.0))


def _plan_images(run: RunFolder, images: str | os.PathLike | None, rule: PreprocessRule) -> tuple:
    """(names, sources or None, (N,2) sizes, maps, info) of the export's images."""
    H, W = run.pred_size
    if images is None:
        names = [cached_name(i) for i in range(run.n_frames)]
        return names, None, np.tile([W, H], (run.n_frames, 1)), [PixelMap.identity(W, H)] * run.n_frames, {
            "source": "cache", "size": [W, H]}
    from vggt_align.export.images import ImageOrderError

    files = host_image_files(images, run.host)
    if len(files) != run.n_frames:
        raise ImageOrderError(f"--images {images} holds {len(files)} images that {run.host} reads, but the run has "
                              f"{run.n_frames} poses")
    sizes = image_sizes(files)
    distinct = {tuple(s) for s in sizes.tolist()}
    if len(distinct) > 1:
        log.warning("--images holds images of %d sizes (%s): one camera per image", len(distinct),
                    ", ".join(f"{w}x{h}" for w, h in sorted(distinct)[:4]))
    maps = pixel_maps(sizes, rule, (H, W), run.windows, files)

    def cached_image(i: int):
        k = int(run.owner[i])
        d = run.chunks.storage[f"chunk_{k}"]
        if "images" not in d or d["images"] is None:
            return None
        return np.asarray(d["images"][i - run.windows[k][0]], dtype=np.float32)

    order = check_order(files, maps, rule, cached_image)
    return [p.name for p in files], files, sizes, maps, {"source": str(images), "sizes": sorted(map(list, distinct)),
                                                          "order_check": order}


def build_points(run: RunFolder, config: PointConfig, poses: np.ndarray, K_export: np.ndarray, sizes: np.ndarray,
                 maps: list[PixelMap], tracks: bool, on_chunk=None) -> ExportPoints:
    """Every chunk's points (:func:`~vggt_align.export.points.chunk_points`), one read per chunk;
    ``on_chunk(k, chunk)`` is called with each chunk while it is in memory."""
    from tqdm import tqdm

    rule = point_rule(run.host, None, config.conf_coef)
    quotas = frame_quotas(run.n_frames, config.max_points)
    parts = []
    for k in tqdm(range(run.n_chunks), desc="export", unit="chunk", disable=None, leave=False):
        a, b = run.windows[k]
        chunk = run.chunk(k)
        own = np.flatnonzero(run.owner[a:b] == k)
        K_host = np.asarray(chunk.intrinsics, dtype=np.float64)
        parts.append(chunk_points(chunk, k, own, run.transforms[k], poses, K_host, K_export, sizes, run.pixel_centre,
                                  lambda f, xy: maps[f].to_original(xy), quotas, config, rule.conf_coef, rule.colours,
                                  tracks=tracks))
        if on_chunk is not None:
            on_chunk(k, chunk)
        del chunk
    return concatenate(parts)


def _glb(run: RunFolder, points: ExportPoints, K: np.ndarray, sizes: np.ndarray, every: int):
    return build_scene(points.xyz, points.rgb, run.trajectory.poses, K, sizes, run.owner, run.n_chunks, every=every)


def write_run_glb(run_dir: str | os.PathLike, path: str | os.PathLike, max_points: int = 1_000_000,
                  frustum_every: int = 1, seed: int = 0) -> Path:
    """One run's ``scene.glb`` at ``path`` (the cached images' cameras; written atomically)."""
    run = read_run_folder(run_dir)
    try:
        H, W = run.pred_size
        sizes = np.tile([W, H], (run.n_frames, 1))
        maps = [PixelMap.identity(W, H)] * run.n_frames
        K = export_intrinsics(run.intrinsics, run.pixel_centre, maps)
        points = build_points(run, PointConfig(max_points=max_points, seed=seed).check(), run.trajectory.poses, K,
                              sizes, maps, tracks=False)
        return write_glb(path, _glb(run, points, K, sizes, frustum_every))
    finally:
        run.release()


def _summary(points: ExportPoints, n_frames: int, tracks: bool) -> dict:
    out = {"points": len(points), "candidates_drawn": points.candidates}
    if tracks:
        lengths = points.track_lengths
        per_image = np.bincount(points.obs_frame, minlength=n_frames) if points.n_observations else np.zeros(n_frames)
        out.update(observations=points.n_observations, mean_track_length=float(lengths.mean()) if len(lengths) else 0.0,
                   min_track_length=int(lengths.min()) if len(lengths) else 0,
                   dropped_short_tracks=points.dropped_short, min_observations_per_image=int(per_image.min()),
                   images_without_observations=int((per_image == 0).sum()),
                   mean_reprojection_error_px=float(points.error.mean()) if len(points) else 0.0)
    return out


def export_run(run_dir: str | os.PathLike, to: ExportFormat | str, out: str | os.PathLike | None = None,
               images: str | os.PathLike | None = None, chunks: str | os.PathLike | None = None,
               host: str | None = None, preprocess: PreprocessRule | str | None = None, text: bool = False,
               force: bool = False, config: PointConfig | None = None, frustum_every: int = 1) -> ExportResult:
    """Export a run folder (see the module docstring).

    :param run_dir: realign's output folder, or a host's output folder with its chunk cache.
    :param to: 'colmap', 'nerfstudio' or 'glb'.
    :param out: the output folder (default ``run_dir/<format>``); refused when it exists, unless ``force``.
    :param images: the host's image folder (the originals, in the host's order); None writes the
        cached images (prediction size) as PNGs.
    :param chunks: the chunk cache (default: realign's record, or ``run_dir/_tmp_results_unaligned``).
    :param host: whose cache, image order and preprocessing (default: realign's record, else VGGT-Long).
    :param preprocess: the host's preprocessing rule (default: the host's, :data:`HOST_RULES`).
    :param text: COLMAP text files instead of binary.
    :param config: which points and tracks (:class:`PointConfig`).
    :param frustum_every: GLB: a frustum for every n-th frame.
    :raises ValueError: a bad argument, run folder or image folder (one line naming the problem).
    """
    t0 = time.perf_counter()
    fmt = ExportFormat(to)
    config = (config or PointConfig()).check()
    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / fmt.value
    check_output(out, force, inputs=[p for p in (run_dir, chunks, images) if p is not None])
    run = read_run_folder(run_dir, chunks=chunks, host=host)
    try:
        check_output(out, force, inputs=[run.chunks.folder], read_only=[run.chunks.folder])
        rule = PreprocessRule(preprocess) if preprocess is not None else HOST_RULES[run.host]
        names, sources, sizes, maps, image_info = _plan_images(run, images, rule)
        K_export = export_intrinsics(run.intrinsics, run.pixel_centre, maps)
        cameras, camera_of = shared_cameras(K_export, sizes)
        poses = run.trajectory.poses
        tracks = fmt is ExportFormat.COLMAP
        with staged_folder(out, force) as tmp, ThreadPoolExecutor(max_workers=2) as pool:
            image_dir = tmp / "images"
            pngs: list = []

            def write_images(k, chunk):     # encoded on two threads while the next chunks are read
                first = run.windows[k][0]
                pngs.extend(pool.submit(write_png, image_dir / names[f], chunk.images[f - first])
                            for f in run.owned_frames(k))

            cached = fmt is not ExportFormat.GLB and sources is None
            if cached:
                if run.chunks.storage["chunk_0"].get("images") is None:
                    raise ValueError(f"the chunk cache {run.chunks.folder} holds no images: pass the originals with "
                                     f"--images")
                image_dir.mkdir()
            points = build_points(run, config, poses, K_export, sizes, maps, tracks,
                                  on_chunk=write_images if cached else None)
            for fut in pngs:
                fut.result()
            scene = ExportScene(names=names, sources=sources, cam_to_world=poses, cameras=cameras, camera_of=camera_of,
                                maps=maps, points=points, unit=run.unit, chunk_of=run.owner)
            files: dict = {}
            if fmt is ExportFormat.COLMAP:
                sparse = tmp / "sparse" / "0"
                if text:
                    with tempfile.TemporaryDirectory(dir=tmp) as binary:
                        colmap_io.write_binary(binary, scene)
                        colmap_io.write_text(sparse, binary)
                else:
                    files = colmap_io.write_binary(sparse, scene)
            elif fmt is ExportFormat.NERFSTUDIO:
                write_transforms(tmp, scene)
            else:
                write_glb(tmp / GLB_FILE, _glb(run, points, K_export, sizes, frustum_every))
            if fmt is not ExportFormat.GLB and sources is not None:
                copy_images(sources, image_dir)
            info = {"format": fmt.value, "unit": run.unit.value,
                    "unit_note": ("metres: the run's scale came from the known camera height"
                                  if run.metric_scale is not None else
                                  "chunk 0's units (the run had no camera height; realign --sgia --camera-height "
                                  "gives metres)"),
                    **run.describe(), "preprocess": rule.value, "images": image_info,
                    "cameras": len(cameras), "frames": run.n_frames, "max_points": config.max_points,
                    "depth_tolerance": config.depth_tolerance, "seed": config.seed, "text": bool(text),
                    **_summary(points, run.n_frames, tracks), "file_bytes": files,
                    "first_image_map": maps[0].to_dict()}
            info["seconds"] = time.perf_counter() - t0
            atomic_write_json(tmp / EXPORT_INFO_FILE, info)
        return ExportResult(out_dir=out, format=fmt, info=info, scene=scene)
    finally:
        run.release()
