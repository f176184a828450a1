"""nerfstudio's transforms.json (checked against nerfstudio's documented schema, reloaded by the
project's reader to the same poses) and the GLB scene (points, frustums per chunk, trajectory in
glTF axes)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from export_fixtures import kitti_run, small_run  # noqa: F401 - fixtures

from chunk_adapters.io.pose_io import read_poses
from vggt_align.export import PointConfig, export_run
from vggt_align.export.nerfstudio import APPLIED_TRANSFORM, read_transforms

#: nerfstudio's documented transforms.json (docs/quickstart/data_conventions.md, nerfstudio_dataparser.py)
CAMERA_MODELS = {"OPENCV", "OPENCV_FISHEYE", "EQUIRECTANGULAR", "PINHOLE", "SIMPLE_PINHOLE"}
INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


def check_schema(meta: dict, root) -> None:
    """The fields nerfstudio's dataparser reads, with their types; intrinsics at the top or in
    every frame (never partly); every file it names exists."""
    assert meta["camera_model"] in CAMERA_MODELS
    top = [k for k in INTRINSICS if k in meta]
    assert top in ([], list(INTRINSICS))
    for key in ("k1", "k2", "p1", "p2"):
        assert isinstance(meta.get(key, 0.0), float)
    assert isinstance(meta["frames"], list) and meta["frames"]
    for fr in meta["frames"]:
        assert (root / fr["file_path"]).is_file()
        T = np.asarray(fr["transform_matrix"], dtype=float)
        assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
        R = T[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)
        if not top:
            assert all(isinstance(fr[k], (int, float)) for k in INTRINSICS)
        assert isinstance(fr["w"] if not top else meta["w"], int)
    A = np.asarray(meta["applied_transform"], dtype=float)
    assert A.shape == (3, 4)
    assert (root / meta["ply_file_path"]).is_file()


def test_transforms_json_follows_the_schema_and_reloads_to_the_same_poses(kitti_run, tmp_path):  # noqa: F811
    res = export_run(kitti_run.run, "nerfstudio", out=tmp_path / "ns", images=kitti_run.images,
                     config=PointConfig(max_points=5000))
    root = res.out_dir
    meta = json.loads((root / "transforms.json").read_text())
    check_schema(meta, root)
    assert (meta["w"], meta["h"]) == (1241, 376)
    names, poses, _ = read_transforms(root / "transforms.json")
    want = read_poses(kitti_run.run / "camera_poses.txt")
    assert names == [f"images/{i:06d}.png" for i in range(20)]
    assert np.abs(poses - want).max() < 1e-12
    # nerfstudio's camera looks down its -z; in its world (+z up) the cameras look horizontally
    fwd = -np.asarray([fr["transform_matrix"] for fr in meta["frames"]])[:, :3, 2]
    assert np.abs(fwd[:, 2]).max() < 0.1
    assert np.allclose(APPLIED_TRANSFORM, meta["applied_transform"])
    import trimesh

    ply = trimesh.load(root / "sparse_pc.ply")
    assert len(ply.vertices) == res.info["points"] == 5000
    cams_z = (want[:, :3, 3] @ APPLIED_TRANSFORM[:, :3].T)[:, 2]
    assert np.median(ply.vertices[:, 2]) < np.median(cams_z)     # +z up: the cloud (mostly road) below the cameras


def test_per_frame_intrinsics_when_the_cameras_differ(kitti_run, tmp_path):  # noqa: F811
    """Images of two sizes: one camera each (nerfstudio then wants intrinsics in every frame)."""
    from PIL import Image

    src = tmp_path / "imgs"
    src.mkdir()
    for p in sorted(kitti_run.images.glob("*.png")):
        im = Image.open(p)
        if int(p.stem) >= 12:       # the last two chunks' frames (12.. are owned by chunks 2 and 3)
            im = im.resize((1242, 375), Image.BICUBIC)
        im.save(src / p.name)
    res = export_run(kitti_run.run, "nerfstudio", out=tmp_path / "ns", images=src, config=PointConfig(max_points=500))
    meta = json.loads((res.out_dir / "transforms.json").read_text())
    check_schema(meta, res.out_dir)
    assert "fl_x" not in meta and res.info["cameras"] == 2
    assert {(fr["w"], fr["h"]) for fr in meta["frames"]} == {(1241, 376), (1242, 375)}


def glb_attribute(path, mesh: str, attribute: str) -> np.ndarray:
    """One attribute of one mesh of a .glb, read from its JSON and binary chunks (glTF 2.0)."""
    import struct

    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    gltf = json.loads(data[20:20 + n])
    binary = data[20 + n + 8:]
    m = next(m for m in gltf["meshes"] if m.get("name") == mesh)
    acc = gltf["accessors"][m["primitives"][0]["attributes"][attribute]]
    view = gltf["bufferViews"][acc["bufferView"]]
    dtype = {5121: np.uint8, 5126: np.float32}[acc["componentType"]]
    width = {"VEC3": 3, "VEC4": 4}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return np.frombuffer(binary, dtype=dtype, count=acc["count"] * width, offset=start).reshape(-1, width)


def test_glb_holds_points_frustums_per_chunk_and_the_trajectory_in_gltf_axes(small_run, tmp_path):  # noqa: F811
    trimesh = pytest.importorskip("trimesh")
    res = export_run(small_run.run, "glb", out=tmp_path / "g", config=PointConfig(max_points=20000), frustum_every=2)
    scene = trimesh.load(res.out_dir / "scene.glb")
    geo = scene.geometry
    poses = read_poses(small_run.run / "camera_poses.txt")
    n_chunks = res.info["n_chunks"]
    assert len(geo["points"].vertices) == 20000
    frustums = [geo[f"frustums_chunk_{k}"] for k in range(n_chunks)]
    colours = [np.unique(glb_attribute(res.out_dir / "scene.glb", f"frustums_chunk_{k}", "COLOR_0")[:, :3], axis=0)
               for k in range(n_chunks)]
    assert all(len(c) == 1 for c in colours)                         # one colour per chunk ...
    assert len({tuple(c[0]) for c in colours}) == n_chunks           # ... a different one each
    traj = np.asarray(geo["trajectory"].vertices)
    want = poses[:, :3, 3] * np.array([1.0, -1.0, -1.0])              # glTF: y up, camera looks down -z
    segs = traj.reshape(-1, 2, 3)                                    # glTF LINES: one segment per step
    tol = 1e-5 * np.abs(want).max()
    assert len(segs) == len(poses) - 1
    assert np.abs(segs[:, 0] - want[:-1]).max() < tol and np.abs(segs[:, 1] - want[1:]).max() < tol
    # each frustum's apex is its camera centre (in glTF axes)
    apexes = np.concatenate([np.asarray(f.vertices) for f in frustums])
    d = np.linalg.norm(apexes[:, None, :] - want[None, ::2, :], axis=2).min(axis=0)
    assert d.max() < 1e-5 * np.abs(want).max()
