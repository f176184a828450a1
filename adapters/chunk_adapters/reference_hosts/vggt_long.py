"""A minimal in-tree VGGT-Long-style loop with the host's names, call order and files.

``run()`` -> ``process_long_sequence()``: per chunk ``process_single_chunk(range, chunk_idx)``
(``self.model.infer_chunk(paths)``, saved as ``_tmp_results_unaligned/chunk_{i}.npy`` with the
host's keys, camera-to-world ``extrinsic``); ``del self.model``; each pair aligned by the
module-global :func:`weighted_align_point_maps` on the last/first ``overlap`` frames with the
host's threshold rule and appended to ``self.sim3_list``; loop closure when ``loop_enable``
(:mod:`chunk_adapters.reference_hosts.vggt_long_loop_closure`); the loop optimiser;
``accumulate_sim3_transforms``; ``save_camera_poses()``.  It reproduces VGGT-Long's own
``camera_poses.txt`` (tests/test_host_reference.py).

On purpose unlike the host: the model may be a zero-argument factory; with ``model=None`` the
cached chunk files are reused (how realign runs); ``align_fallback=True`` aligns a pair whose
point maps cannot be aligned on its overlap frames' camera poses instead of raising
(``align_fallbacks`` lists them).  docs/hosts.md and docs/reliability.md have the details.
"""

from __future__ import annotations

import copy
import logging
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from chunk_adapters.align.irls import IRLS_DEFAULTS, conf_threshold_rule, irls_config_from_host
from chunk_adapters.align.posegraph import Sim3LoopOptimizer
from chunk_adapters.core.chunking import DEFAULT_CHUNK_SIZE, DEFAULT_OVERLAP, chunk_windows
from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction, finite_ratio
from chunk_adapters.core.sim3 import Sim3, accumulate_sim3_transforms, sim3_from_poses
from chunk_adapters.io.atomic import atomic_save_npy
from chunk_adapters.io.chunk_io import chunk_path, load_chunk_file
from chunk_adapters.io.pose_io import write_intrinsics, write_poses
from chunk_adapters.reference_hosts.vggt_long_loop_closure import LoopClosureMixin

log = logging.getLogger(__name__)

__all__ = ["VGGT_Long", "default_config", "weighted_align_point_maps", "accumulate_sim3_transforms"]

# The module-global the host calls; a user (or a wrapper) may rebind it, as in VGGT-Long.
from chunk_adapters.align.irls import weighted_align_point_maps  # noqa: E402


def default_config(chunk_size: int = 60, overlap: int = 30, using_sim3: bool = True, **model: Any) -> dict:
    """A VGGT-Long-shaped config dict with the host's keys and defaults (``configs/base_config.yaml``:
    ``align_method: numba``, ``using_sim3``, ``IRLS``), loop closure off; ``model`` entries
    override or add ``config['Model']`` keys (e.g. ``align_method='numpy'``).

    ``save_aligned`` is the in-tree loop's own key (write ``_tmp_results_aligned``)."""
    irls = IRLS_DEFAULTS
    cfg = {
        "Model": {
            "chunk_size": int(chunk_size),
            "overlap": int(overlap),
            "loop_chunk_size": 20,
            "loop_enable": False,
            "useDBoW": False,
            "delete_temp_files": False,
            "align_method": irls["align_method"],
            "using_sim3": bool(using_sim3),
            "reference_frame_mid": False,
            "IRLS": {"delta": irls["delta"], "max_iters": irls["max_iters"],
                     "tol": np.format_float_scientific(irls["tol"], trim="-", exp_digits=1)},  # YAML's '1e-9'
            "Pointcloud_Save": {"sample_ratio": 0.015, "conf_threshold_coef": 0.75},
            "save_aligned": False,
        }
    }
    cfg["Model"].update(model)
    return cfg


def _config_int(model: dict, key: str) -> int:
    """``config['Model'][key]`` as an int (an int, or an integral float/str such as 60.0 or '60')."""
    v = model[key]
    if isinstance(v, bool):
        raise ValueError(f"config['Model']['{key}'] must be an integer, got {v!r}")
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"config['Model']['{key}'] must be an integer, got {v!r}") from None
    if not np.isfinite(f) or f != int(f):
        raise ValueError(f"config['Model']['{key}'] must be an integer, got {v!r}")
    return int(f)


def _with_pair(exc: Exception, chunk_idx: int) -> Exception:
    """``exc`` of the same type with the pair named in front of its message (or ``exc`` itself)."""
    try:
        return type(exc)(f"aligning chunk {chunk_idx + 1} to chunk {chunk_idx} failed: {exc}")
    except Exception:  # noqa: BLE001 - an exception type with another constructor
        return exc


def _warn_nonfinite(chunk: ChunkPrediction, chunk_idx: int) -> None:
    bad_pts = 1.0 - finite_ratio(chunk.world_points)
    bad_conf = 1.0 - finite_ratio(chunk.conf)
    bad_pose = not np.all(np.isfinite(chunk.cam_to_world))
    if bad_pts > 0.5 or bad_conf > 0.5 or bad_pose:
        log.warning("chunk %d: the model returned %.1f%% NaN/inf world_points, %.1f%% NaN/inf conf%s; saved as "
                    "returned (the alignment of its pairs may fail)", chunk_idx, 100 * bad_pts, 100 * bad_conf,
                    ", NaN/inf camera poses" if bad_pose else "")


class VGGT_Long(LoopClosureMixin):  # noqa: N801 - the host's class name
    """In-tree VGGT-Long-style pipeline.

    :param image_dir: folder with the sequence's images (``*.png``/``*.jpg``), or None
        when ``img_list`` is given.
    :param save_dir: output folder (``camera_poses.txt``, ``_tmp_results_*``).
    :param config: VGGT-Long config dict, see :func:`default_config`.
    :param model: an object with ``infer_chunk(image_paths) -> dict`` (VGGT-Long's model
        adapter; ``.model`` may hold the torch module), a zero-argument factory returning
        one, or None to reuse cached chunk files.
    :param img_list: image paths to use instead of listing ``image_dir``.
    :param unaligned_dir: where chunk files live (default ``save_dir/_tmp_results_unaligned``).
    :param align_fallback: when a pair's alignment fails, align it on the overlap frames'
        camera poses instead of raising (not the host's behaviour; ``vggt-align realign``
        uses it); each such pair is logged and listed in ``align_fallbacks``.
    """

    def __init__(self, image_dir: str | os.PathLike | None, save_dir: str | os.PathLike, config: dict,
                 model: Any = None, img_list: Sequence[str] | None = None,
                 unaligned_dir: str | os.PathLike | None = None, align_fallback: bool = False):
        if not isinstance(config, dict):
            raise ValueError(f"config: expected a VGGT-Long config dict, got {type(config).__name__}")
        self.config = copy.deepcopy(config)
        m = self.config.get("Model")
        if not isinstance(m, dict):
            raise ValueError("config: missing the 'Model' section")
        for key in ("chunk_size", "overlap"):
            if key not in m:
                raise ValueError(f"config['Model']: missing '{key}'")
        self.chunk_size = _config_int(m, "chunk_size")
        self.overlap = _config_int(m, "overlap")
        if self.chunk_size < 2:
            raise ValueError(f"config['Model']['chunk_size'] must be >= 2, got {self.chunk_size}")
        if self.overlap < 1:
            raise ValueError(f"config['Model']['overlap'] must be >= 1 (pairs are aligned on it), got {self.overlap}")
        if self.overlap >= self.chunk_size:
            raise ValueError(f"[SETTING ERROR] Overlap ({self.overlap}) must be less than chunk size ({self.chunk_size})")
        irls_config_from_host(self.config)  # validates the alignment settings early
        self.loop_enable = bool(m.get("loop_enable", False))
        self.loop_chunk_size = _config_int(m, "loop_chunk_size") if "loop_chunk_size" in m else 20
        if self.loop_chunk_size < 2:
            raise ValueError(f"config['Model']['loop_chunk_size'] must be >= 2, got {self.loop_chunk_size}")
        self.loop_optimizer = Sim3LoopOptimizer(self.config)
        if bool(m.get("reference_frame_mid", False)):
            raise ValueError("config['Model']['reference_frame_mid']: the in-tree loop keeps the first frame as "
                             "each chunk's reference; set it False")
        self.seed = 42
        self.img_dir = None if image_dir is None else str(image_dir)
        self.img_list = None if img_list is None else list(img_list)
        self.output_dir = str(save_dir)
        self.result_unaligned_dir = str(unaligned_dir) if unaligned_dir else os.path.join(self.output_dir, "_tmp_results_unaligned")
        self.result_aligned_dir = os.path.join(self.output_dir, "_tmp_results_aligned")
        self.result_loop_dir = os.path.join(self.output_dir, "_tmp_results_loop")
        self.pcd_dir = os.path.join(self.output_dir, "pcd")
        os.makedirs(self.output_dir, exist_ok=True)
        self.all_camera_poses: list = []
        self.all_camera_intrinsics: list = []
        self.delete_temp_files = bool(m.get("delete_temp_files", False))
        # VGGT-Long's ``temp_files_location``: 'disk' (chunk files) or 'cpu_memory' (chunk dicts
        # kept in ``self.temp_storage['chunk_{i}']``; realign pre-fills it to read each file once)
        self.temp_files_location = str(m.get("temp_files_location", "disk"))
        if self.temp_files_location not in ("disk", "cpu_memory"):
            raise ValueError(f"config['Model']['temp_files_location'] must be 'disk' or 'cpu_memory', "
                             f"got {self.temp_files_location!r}")
        self.temp_storage: dict | None = {} if self.temp_files_location == "cpu_memory" else None
        self._model_source = model
        self.model: Any = None
        self.chunk_indices: list[tuple[int, int]] | None = None
        self.loop_list: list = []
        self.sim3_list: list = []
        self.loop_sim3_list: list = []
        self.loop_predict_list: list = []
        self.align_fallback = bool(align_fallback)
        self.align_fallbacks: list[dict] = []

    # ------------------------------------------------------------------ the host's steps
    def run(self) -> None:
        if self.img_list is None:
            if self.img_dir is None:
                raise ValueError("VGGT_Long: give image_dir or img_list")
            if not os.path.isdir(self.img_dir):
                raise FileNotFoundError(f"image folder not found: {self.img_dir}")
            self.img_list = sorted(str(p) for p in Path(self.img_dir).iterdir()
                                   if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if len(self.img_list) == 0:
            raise ValueError(f"[DIR EMPTY] No images found in {self.img_dir}!")
        src = self._model_source
        self.model = src() if callable(src) and not hasattr(src, "infer_chunk") else src
        if self.loop_enable:
            self.get_loop_pairs()
        self.process_long_sequence()

    def process_single_chunk(self, range_1, chunk_idx=None, range_2=None, is_loop=False):
        start_idx, end_idx = range_1
        chunk_image_paths = self.img_list[start_idx:end_idx]
        if range_2 is not None or is_loop:
            return self._process_loop_chunk(range_1, range_2)
        if chunk_idx is None:
            raise ValueError("chunk_idx must be provided when is_loop is False")
        save_path = chunk_path(self.result_unaligned_dir, chunk_idx)
        if self.model is None:
            if self.temp_files_location == "disk" and not save_path.is_file():
                raise FileNotFoundError(f"no model and no cached chunk file {save_path}")
            predictions = self._load_chunk(chunk_idx)
        else:
            predictions = dict(self.model.infer_chunk(chunk_image_paths))
            for key, val in predictions.items():
                if isinstance(val, np.ndarray) and key != "sim_meta" and val.ndim >= 1 and val.shape[0] == 1 \
                        and len(chunk_image_paths) != 1:
                    predictions[key] = val[0]  # squeeze a batch axis, as the host does
            if "depth" in predictions:
                predictions["depth"] = np.squeeze(predictions["depth"])  # as the host: np.squeeze(None) for Pi3
            chunk = ChunkPrediction.from_vggt_long(predictions, range(start_idx, end_idx), validate=False)
            chunk.validate_structure()  # shapes and dtypes: a malformed output is a bug of the model adapter
            _warn_nonfinite(chunk, chunk_idx)  # NaN/inf values are saved, as the host saves them
            if self.temp_files_location == "cpu_memory":
                self.temp_storage[f"chunk_{chunk_idx}"] = predictions
            else:
                atomic_save_npy(save_path, predictions)
        chunk_range = self.chunk_indices[chunk_idx]
        self.all_camera_poses.append((chunk_range, np.asarray(predictions["extrinsic"], dtype=np.float64)))
        self.all_camera_intrinsics.append((chunk_range, predictions.get("intrinsic")))
        return None

    def process_long_sequence(self) -> None:
        if self.overlap >= self.chunk_size:
            raise ValueError(f"[SETTING ERROR] Overlap ({self.overlap}) must be less than chunk size ({self.chunk_size})")
        self.chunk_indices = chunk_windows(len(self.img_list), self.chunk_size, self.overlap)
        log.info("Processing %d images in %d chunks of size %d with %d overlap", len(self.img_list),
                 len(self.chunk_indices), self.chunk_size, self.overlap)
        if self.loop_enable:
            self._infer_loop_chunks()
        for chunk_idx in range(len(self.chunk_indices)):
            log.debug("[Progress]: %d/%d", chunk_idx, len(self.chunk_indices))
            self.process_single_chunk(self.chunk_indices[chunk_idx], chunk_idx=chunk_idx)

        del self.model  # as the host: the model is gone before alignment

        self.align_fallbacks = []
        for chunk_idx in range(len(self.chunk_indices) - 1):
            try:
                s, R, t = self._align_pair(chunk_idx)
            except Exception as exc:  # noqa: BLE001 - re-raised unless align_fallback
                if not self.align_fallback:
                    named = _with_pair(exc, chunk_idx)
                    if named is exc:
                        raise
                    raise named from exc
                s, R, t = self._fallback_pair(chunk_idx, exc)
            self.sim3_list.append((s, R, t))

        if self.align_fallbacks:
            log.warning("%d of %d pairs were aligned on camera poses instead of point maps: pairs %s",
                        len(self.align_fallbacks), len(self.chunk_indices) - 1,
                        [f["pair"] for f in self.align_fallbacks])
        if self.loop_enable:
            self._align_loops()
            self.sim3_list = self.loop_optimizer.optimize(self.sim3_list, self.loop_sim3_list)
        self.sim3_list = accumulate_sim3_transforms(self.sim3_list)
        if self.config["Model"].get("save_aligned", False):
            self._save_aligned_chunks()
        self.save_camera_poses()

    def _align_pair(self, chunk_idx: int) -> tuple:
        """The host's alignment of chunk ``chunk_idx + 1`` into chunk ``chunk_idx`` (point maps, IRLS)."""
        ov = Overlap.between(self._chunk(chunk_idx), self._chunk(chunk_idx + 1), self.overlap, conf_threshold_rule)
        # Looked up in this module's globals at call time, as the host does.
        s, R, t = globals()["weighted_align_point_maps"](ov.points_a, ov.conf_a, ov.points_b, ov.conf_b, ov.mask,
                                                         conf_threshold=ov.conf_threshold, config=self.config)
        Sim3.from_tuple((s, R, t))  # raises on a non-finite or non-positive result
        return s, R, t

    def _chunk(self, chunk_idx: int) -> ChunkPrediction:
        """Chunk ``chunk_idx`` as a :class:`ChunkPrediction` (not validated: the host aligns what it saved)."""
        return ChunkPrediction.from_vggt_long(self._load_chunk(chunk_idx), range(*self.chunk_indices[chunk_idx]),
                                              validate=False)

    def _load_chunk(self, chunk_idx: int):
        """Chunk ``chunk_idx``'s dict: ``temp_storage['chunk_{i}']`` in 'cpu_memory' mode, else its file."""
        if self.temp_files_location == "cpu_memory":
            try:
                return self.temp_storage[f"chunk_{chunk_idx}"]
            except KeyError:
                raise FileNotFoundError(f"chunk {chunk_idx} not in temp_storage (temp_files_location "
                                        f"'cpu_memory')") from None
        return load_chunk_file(chunk_path(self.result_unaligned_dir, chunk_idx))

    def _fallback_pair(self, chunk_idx: int, exc: Exception) -> tuple:
        """Align pair ``chunk_idx`` on the overlap frames' camera poses (kept in memory);
        identity when even those are unusable.  Logged and recorded in ``align_fallbacks``."""
        reason = f"{type(exc).__name__}: {exc}"
        note = None
        try:
            (_, c2w_a), (_, c2w_b) = self.all_camera_poses[chunk_idx], self.all_camera_poses[chunk_idx + 1]
            ov = self.overlap
            T, note = sim3_from_poses(np.asarray(c2w_b)[:ov], np.asarray(c2w_a)[-ov:],
                                  with_scale=irls_config_from_host(self.config).with_scale)
            method = "camera poses"
        except Exception as exc2:  # noqa: BLE001
            T, method, note = Sim3(), "identity", f"camera poses unusable ({type(exc2).__name__}: {exc2})"
        log.warning("pair %d (chunk %d -> chunk %d): host alignment failed (%s); aligned on %s instead "
                    "(s=%.6g)%s", chunk_idx, chunk_idx + 1, chunk_idx, reason, method, T.s,
                    f"; {note}" if note else "")
        self.align_fallbacks.append({"pair": chunk_idx, "method": method, "reason": reason, "note": note,
                                     "s": T.s})
        return T.as_tuple()

    def _save_aligned_chunks(self) -> None:
        os.makedirs(self.result_aligned_dir, exist_ok=True)
        for chunk_idx in range(len(self.chunk_indices)):
            try:
                data = dict(self._load_chunk(chunk_idx))
            except Exception as exc:  # noqa: BLE001
                if not self.align_fallback:
                    raise
                log.warning("aligned chunk %d not saved: %s", chunk_idx, exc)
                continue
            if chunk_idx > 0:
                S = Sim3.from_tuple(self.sim3_list[chunk_idx - 1])
                data["world_points"] = S.apply(data["world_points"])
            atomic_save_npy(chunk_path(self.result_aligned_dir, chunk_idx), data)

    def camera_poses(self) -> np.ndarray:
        """(N,4,4) rigid camera-to-world poses of every frame in chunk 0's frame (chunk 0 units);
        a frame in two chunks takes the later chunk's pose, as the host writes it."""
        n = len(self.img_list)
        poses = np.full((n, 4, 4), np.nan)
        for chunk_idx, (rng_, c2w) in enumerate(self.all_camera_poses):
            S = Sim3() if chunk_idx == 0 else Sim3.from_tuple(self.sim3_list[chunk_idx - 1])
            poses[rng_[0]:rng_[1]] = S.apply_to_poses(c2w)
        return poses

    def frame_intrinsics(self) -> np.ndarray | None:
        """(N,3,3) intrinsics per frame in pixels of the point maps (a frame in two chunks takes
        the later chunk's), or None when the model gives none."""
        if not self.all_camera_intrinsics or self.all_camera_intrinsics[0][1] is None:
            return None
        first = np.asarray(self.all_camera_intrinsics[0][1])
        K = np.full((len(self.img_list), 3, 3), np.nan, dtype=np.result_type(first.dtype, np.float32))
        for rng_, Ks in self.all_camera_intrinsics:
            if Ks is not None:
                K[rng_[0]:rng_[1]] = np.asarray(Ks)
        return K

    def save_camera_poses(self) -> Path:
        """``camera_poses.txt`` (a 4x4 camera-to-world a line, 16 numbers) and ``intrinsic.txt``
        (``fx fy cx cy`` a line), as the host writes them."""
        poses = self.camera_poses()
        if not np.all(np.isfinite(poses)):
            missing = np.where(~np.isfinite(poses).all(axis=(1, 2)))[0]
            raise RuntimeError(f"{len(missing)} frames have no finite pose (first: frame {missing[0]}); the model "
                               f"returned NaN/inf camera poses for them, or a chunk was not processed")
        path = write_poses(os.path.join(self.output_dir, "camera_poses.txt"), poses, fmt="vggt_long")
        K = self.frame_intrinsics()
        if K is not None:
            write_intrinsics(os.path.join(self.output_dir, "intrinsic.txt"), K)
        return path

    def close(self) -> None:
        """Delete temporary chunk files when ``delete_temp_files`` is set (never cached inputs
        given through ``unaligned_dir``)."""
        if not self.delete_temp_files:
            return
        for d in (self.result_aligned_dir, self.result_loop_dir):
            if os.path.isdir(d):
                for name in os.listdir(d):
                    os.remove(os.path.join(d, name))
