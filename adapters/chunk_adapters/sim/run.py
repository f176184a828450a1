"""Write a simulated run to disk: chunk files (in a backbone's layout), ground truth and the simulator's truth."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from chunk_adapters.core.chunking import DEFAULT_CHUNK_SIZE, DEFAULT_OVERLAP, chunk_windows
from chunk_adapters.io.atomic import atomic_save_npy, atomic_write_json
from chunk_adapters.io.chunk_io import chunk_path
from chunk_adapters.io.da3_cache import save_da3_chunk_file
from chunk_adapters.io.pose_io import write_poses
from chunk_adapters.sim.formats import cached, sim_config_for
from chunk_adapters.sim.lidar import LidarConfig, write_gt_cloud
from chunk_adapters.sim.model import SimConfig, SimulatedModel, load_trajectory

log = logging.getLogger(__name__)

__all__ = ["simulate_chunks", "GT_CLOUD_FILE"]

GT_CLOUD_FILE = "gt_cloud.ply"


def simulate_chunks(out_dir: str | os.PathLike, gt_path: str | os.PathLike | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE,
                    overlap: int = DEFAULT_OVERLAP, config: SimConfig | None = None, max_frames: int | None = None,
                    fmt: str = "vggt", lidar: LidarConfig | None = None) -> dict:
    """Predict every chunk of a sequence with the simulated model and save the host's chunk files.

    ``fmt`` picks the layout (:mod:`chunk_adapters.sim.formats`): 'vggt' (VGGT-Long with VGGT),
    'pi3' / 'mapanything' (VGGT-Long with those backbones; mapanything is simulated as a metric
    model, :data:`~chunk_adapters.sim.formats.FORMAT_SIM_SETTINGS`) or 'da3' (DA3-Streaming's
    pickled ``Prediction``).

    Writes ``chunk_{i}.npy`` for each chunk, ``gt_poses_kitti.txt`` (the ground truth used,
    camera-to-world, metres) and ``sim_truth.json`` (windows, true chunk scales and biases;
    written first with ``complete: false``, so an interrupted simulation can be rerun in place);
    with ``lidar``, also ``gt_cloud.ply``: the scene's true surfaces seen by a simulated 64-beam
    LiDAR along the path (:mod:`chunk_adapters.sim.lidar`; metres, the GT pose file's frame).

    A folder that already holds chunk files is only reused when it is an earlier simulation
    (it has ``sim_truth.json``); its chunk files beyond the new chunk count are removed, so
    no stale chunk survives.  Real chunk files (a host's cache) are never overwritten.

    :return: the contents of ``sim_truth.json``.
    :raises ValueError: a bad setting, or ``out_dir`` holds chunk files of a real run.
    """
    config = sim_config_for(fmt, config).validate()
    gt = load_trajectory(gt_path, max_frames=max_frames)
    windows = chunk_windows(len(gt), chunk_size, overlap)
    model = SimulatedModel(gt, config)
    out = Path(out_dir)
    existing = sorted(out.glob("chunk_*.npy")) if out.is_dir() else []
    if existing and not (out / "sim_truth.json").is_file():
        raise ValueError(f"{out} already holds {len(existing)} chunk files that are not a simulation (no "
                         f"sim_truth.json): refusing to overwrite them (a real run's cache?); choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    info = {"gt_path": str(gt_path) if gt_path else "kitti_07 (shipped)", "n_frames": len(gt),
            "chunk_size": chunk_size, "overlap": overlap, "format": fmt, "windows": windows}
    # written first, so a simulation interrupted half-way is still known as one and can be rerun in place
    atomic_write_json(out / "sim_truth.json", {**info, "complete": False})
    for p in existing:  # stale chunks of an earlier, longer simulation
        m = p.stem.split("_")[-1]
        if m.isdigit() and int(m) >= len(windows):
            p.unlink()
    truth = []
    for i, (a, b) in enumerate(windows):
        d = model.predict_chunk(range(a, b))
        truth.append(d["sim_meta"])
        data = cached(d, fmt)
        if fmt == "da3":
            save_da3_chunk_file(chunk_path(out, i), data)
        else:
            atomic_save_npy(chunk_path(out, i), data)
        if (i + 1) % 10 == 0 or i + 1 == len(windows):
            log.info("simulated chunk %d/%d", i + 1, len(windows))
    write_poses(out / "gt_poses_kitti.txt", gt, fmt="kitti")
    cloud = None
    if lidar is not None:
        cloud = write_gt_cloud(out / GT_CLOUD_FILE, model, lidar)
        cloud["path"] = GT_CLOUD_FILE
    info.update(chunks=truth, config=model.describe(), gt_cloud=cloud, complete=True)
    atomic_write_json(out / "sim_truth.json", info)
    return info
