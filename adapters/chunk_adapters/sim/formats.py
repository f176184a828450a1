"""The simulator's chunk predictions in each backbone's layout (VGGT, Pi3, MapAnything, DA3).

:class:`~chunk_adapters.sim.model.SimulatedModel` predicts VGGT-style chunk dicts.  This module
re-expresses one of them the way each other model hands it to its host (``model_output``)
and the way the host caches it (``cached``), following the hosts' code:

* ``pi3``: VGGT-Long's ``Pi3Adapter`` (``base_models/base_model.py``): ``world_points`` =
  Pi3's ``points``, ``world_points_conf`` = ``sigmoid(conf)`` (in (0, 1); here ``1 - 1/c`` of
  the VGGT confidence c >= 1, the same order), ``extrinsic`` = ``camera_poses`` (camera-to-world
  4x4, float32 as the real host caches Pi3's tensor), ``intrinsic``, ``depth``, ``depth_conf``,
  ``mask`` None; VGGT-Long caches ``np.squeeze(None)`` (a 0-d object array) as ``depth``.  Pi3
  does not put the first camera at the origin: each chunk's frame is moved by a seeded rigid
  transform.
* ``mapanything``: ``MapAnythingAdapter``: metric points, poses (camera-to-world), intrinsics,
  ``depth`` (``depth_z``), ``mask`` (F,H,W,1) bool, ``depth_conf`` None.  A metric model has no
  per-chunk scale to speak of: :data:`FORMAT_SIM_SETTINGS` gives the simulator settings the
  ``mapanything`` format is simulated with (scale 1, 3 % per-chunk scale error, no bias).
* ``da3``: DA3-Streaming's ``Prediction`` (:class:`~chunk_adapters.io.da3_cache.Da3Prediction`):
  ``depth``, ``conf`` (the model's >= 1; the host caches it minus 1), world-to-camera (N,3,4)
  ``extrinsics``, ``intrinsics`` with the principal point moved by half a pixel (DA3's
  unprojection puts pixel (u, v) at its corner, the simulator at its centre, so the host's
  unprojection gives back the simulated points), ``processed_images`` (N,H,W,3) uint8.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from chunk_adapters.io.da3_cache import Da3Prediction
from chunk_adapters.sim.model import SimConfig, SimulatedModel, frame_number

__all__ = ["FORMATS", "FORMAT_SIM_SETTINGS", "sim_config_for", "model_output", "cached", "FormatModel",
           "Da3SimModel"]

FORMATS = ("vggt", "pi3", "mapanything", "da3")
#: simulator settings each format is simulated with (on top of the caller's): a metric model
#: (MapAnything) predicts metres with a few per-cent error per chunk and no scale drift inside one
FORMAT_SIM_SETTINGS: dict[str, dict[str, float]] = {
    "mapanything": {"base_scale": 1.0, "scale_jitter": 0.03, "scale_bias_mean": 0.0, "scale_bias_std": 0.01},
}


def sim_config_for(fmt: str, config: SimConfig | None = None) -> SimConfig:
    """``config`` (default: the simulator's) with the settings of ``fmt`` applied."""
    _check(fmt)
    return replace(config or SimConfig(), **FORMAT_SIM_SETTINGS.get(fmt, {}))


def _check(fmt: str) -> None:
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: supported are {', '.join(FORMATS)}")


def _pi3_frame(d: dict) -> np.ndarray:
    """(4,4) the seeded rigid move of a chunk's frame (Pi3 has no canonical first camera)."""
    first = int(d["sim_meta"]["first_frame"]) if "sim_meta" in d else 0
    rng = np.random.default_rng([first, len(d["world_points"]), 31337])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, 0.3, 3)).as_matrix()
    T[:3, 3] = rng.normal(0.0, 1.0, 3)
    return T


def model_output(d: dict, fmt: str) -> Any:
    """What ``fmt``'s model adapter returns for the simulated VGGT chunk dict ``d`` (no batch axis):
    a dict for vggt / pi3 / mapanything, a :class:`Da3Prediction` (raw ``conf`` >= 1) for da3."""
    _check(fmt)
    if fmt == "vggt":
        return dict(d)
    pts = np.asarray(d["world_points"], dtype=np.float32)
    conf = np.asarray(d["world_points_conf"], dtype=np.float32)
    c2w = np.asarray(d["extrinsic"], dtype=np.float64)
    images = np.asarray(d["images"], dtype=np.float32)
    if fmt == "pi3":
        T = _pi3_frame(d)
        moved = (pts.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
        return {"world_points": moved, "world_points_conf": (1.0 - 1.0 / np.maximum(conf, 1.0 + 1e-6)).astype(np.float32),
                "extrinsic": np.einsum("ij,fjk->fik", T, c2w).astype(np.float32), "intrinsic": None, "depth": None,
                "depth_conf": None, "images": images, "mask": None, "sim_meta": d.get("sim_meta")}
    if fmt == "mapanything":
        sky = conf <= 1.0 + 1e-3
        return {"world_points": pts, "world_points_conf": conf, "extrinsic": c2w,
                "intrinsic": np.asarray(d["intrinsic"], dtype=np.float32), "depth": np.asarray(d["depth"])[..., None],
                "depth_conf": None, "images": images, "mask": (~sky)[..., None], "sim_meta": d.get("sim_meta")}
    K = np.asarray(d["intrinsic"], dtype=np.float64).copy()
    K[:, 0, 2] -= 0.5
    K[:, 1, 2] -= 0.5
    w2c = np.linalg.inv(c2w)[:, :3, :]
    rgb = np.clip(np.rint(images.transpose(0, 2, 3, 1) * 255.0), 0, 255).astype(np.uint8)
    return Da3Prediction(depth=np.asarray(d["depth"], dtype=np.float32), is_metric=0, conf=conf.copy(),
                         extrinsics=w2c.astype(np.float32), intrinsics=K.astype(np.float32), processed_images=rgb,
                         aux={"sim_meta": d.get("sim_meta")})


def cached(d: dict, fmt: str) -> Any:
    """What ``fmt``'s host saves as ``chunk_{i}.npy`` for the simulated chunk dict ``d``."""
    out = model_output(d, fmt)
    if fmt in ("vggt", "mapanything", "pi3"):
        out = dict(out)
        out["depth"] = np.squeeze(out["depth"])       # VGGT-Long: predictions['depth'] = np.squeeze(...)
        return out
    out.depth = np.squeeze(out.depth)                 # DA3-Streaming: np.squeeze(depth); conf -= 1.0
    out.conf = out.conf - 1.0
    return out


class FormatModel:
    """A VGGT-Long model adapter (``infer_chunk(image_paths) -> dict``) in ``fmt``'s layout
    (vggt, pi3, mapanything), serving the simulator's chunks; ``.model`` is None (no torch module)."""

    def __init__(self, sim: SimulatedModel, fmt: str):
        if fmt not in ("vggt", "pi3", "mapanything"):
            raise ValueError(f"FormatModel serves VGGT-Long backbones (vggt, pi3, mapanything), not {fmt!r}")
        self.sim = sim
        self.fmt = fmt
        self.model = None

    def infer_chunk(self, image_paths: Sequence[str]) -> dict:
        return model_output(self.sim.infer_chunk(image_paths), self.fmt)


class Da3SimModel:
    """DA3-Streaming's model object: ``inference(image_paths, ref_view_strategy=...) -> Prediction``
    (raw ``conf`` >= 1, as ``DepthAnything3.inference`` returns it), serving the simulator's chunks."""

    def __init__(self, sim: SimulatedModel):
        self.sim = sim
        self.calls: list[tuple[int, int, str]] = []

    def inference(self, image_paths: Sequence[str], ref_view_strategy: str = "saddle_balanced") -> Da3Prediction:
        frames = [frame_number(p) for p in image_paths]
        self.calls.append((frames[0], len(frames), ref_view_strategy))
        return model_output(self.sim.predict_chunk(frames), "da3")
