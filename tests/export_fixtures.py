"""Small simulated runs for the export and viewer tests (imported by those test modules).

``kitti_run``: 20 frames of the shipped KITTI 07 trajectory simulated at VGGT-Long's prediction
size for KITTI (154 x 518), chunks of 8 with overlap 4, realigned with SGIA and the camera
height (metres), plus "original" images at KITTI's 1241 x 376: each frame's cached image
upsampled (bicubic), so that VGGT's crop rule brings it back to the cached one.
``small_run``: 60 frames at the simulator's default 56 x 182, realigned by the host alone
(chunk units), for the checks that need no original images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

KITTI_SIZE = (1241, 376)


@dataclass
class SimRun:
    root: Path
    chunks: Path
    run: Path
    gt: Path
    images: Path | None = None


def simulate_and_realign(root: Path, n_frames: int, chunk: int, overlap: int, height: int | None = None,
                         width: int | None = None, sgia: bool = True) -> SimRun:
    from chunk_adapters.sim.model import SimConfig
    from chunk_adapters.sim.run import simulate_chunks
    from vggt_align.realign import realign

    cfg = SimConfig(seed=3)
    if height:
        cfg = SimConfig(seed=3, height=height, width=width)
    chunks = root / "chunks"
    simulate_chunks(chunks, None, chunk, overlap, cfg, max_frames=n_frames)
    run = root / "run"
    kw = {"sgia": True, "camera_height": 1.65} if sgia else {}
    realign(chunks, run, pcd=False, **kw)
    return SimRun(root=root, chunks=chunks, run=run, gt=chunks / "gt_poses_kitti.txt")


def write_originals(run_dir: Path, out: Path, size=KITTI_SIZE) -> Path:
    """Each frame's cached image (from the chunk whose pose the frame has), upsampled to ``size``."""
    from PIL import Image

    from vggt_align.export.run_folder import read_run_folder

    out.mkdir(parents=True, exist_ok=True)
    run = read_run_folder(run_dir)
    try:
        for k in range(run.n_chunks):
            chunk = run.chunk(k)
            first = run.windows[k][0]
            for f in run.owned_frames(k):
                a = np.clip(np.rint(np.asarray(chunk.images[f - first]) * 255), 0, 255).astype(np.uint8)
                Image.fromarray(a.transpose(1, 2, 0)).resize(size, Image.BICUBIC).save(out / f"{f:06d}.png")
    finally:
        run.release()
    return out


@pytest.fixture(scope="session")
def kitti_run(tmp_path_factory) -> SimRun:
    root = tmp_path_factory.mktemp("kitti_run")
    sim = simulate_and_realign(root, 20, 8, 4, height=154, width=518)
    sim.images = write_originals(sim.run, root / "images")
    return sim


@pytest.fixture(scope="session")
def small_run(tmp_path_factory) -> SimRun:
    root = tmp_path_factory.mktemp("small_run")
    return simulate_and_realign(root, 60, 20, 10, sgia=False)
