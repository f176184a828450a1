"""Bad input to ``vggt-align export`` gets one line naming the problem, and a failed export
leaves nothing behind."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from export_fixtures import kitti_run, small_run  # noqa: F401 - fixtures

from vggt_align import cli
from vggt_align.export import PointConfig, RunFolderError, export_run
from vggt_align.export.images import ImageOrderError

CFG = PointConfig(max_points=500)


def one_line_error(capsys, argv) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vggt-align export: error: ")
    return err[0]


def test_a_run_folder_without_poses(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    msg = one_line_error(capsys, ["-q", "export", str(tmp_path / "run"), "--to", "colmap"])
    assert "camera_poses.txt missing" in msg
    with pytest.raises(RunFolderError, match="holds no camera poses"):
        export_run(tmp_path / "run", "colmap", config=CFG)


def test_image_count_disagreement_names_both_numbers(kitti_run, tmp_path, capsys):  # noqa: F811
    imgs = tmp_path / "imgs"
    shutil.copytree(kitti_run.images, imgs)
    (imgs / "000019.png").unlink()
    msg = one_line_error(capsys, ["-q", "export", str(kitti_run.run), "--to", "colmap", "--images", str(imgs),
                                  "--out", str(tmp_path / "o")])
    assert "holds 19 images" in msg and "20 poses" in msg
    assert not (tmp_path / "o").exists()


def test_image_order_disagreement_names_the_frame_and_the_image(kitti_run, tmp_path):  # noqa: F811
    imgs = tmp_path / "imgs"
    shutil.copytree(kitti_run.images, imgs)
    a, b = imgs / "000004.png", imgs / "000015.png"
    tmp = imgs / "x.tmp"
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)
    with pytest.raises(ImageOrderError, match=r"frame 4's cached image matches image 15 \(000015.png\)"):
        export_run(kitti_run.run, "colmap", out=tmp_path / "o", images=imgs, config=CFG)


def test_images_of_another_size_and_of_several_sizes(kitti_run, tmp_path, caplog):  # noqa: F811
    from PIL import Image

    wrong = tmp_path / "wrong"
    wrong.mkdir()
    for p in sorted(kitti_run.images.glob("*.png")):
        Image.open(p).resize((640, 480)).save(wrong / p.name)
    with pytest.raises(ImageOrderError, match=r"an image of 640x480 becomes 518x392 by VGGT's crop rule, but the "
                                              r"predictions are 518x154"):
        export_run(kitti_run.run, "colmap", out=tmp_path / "o", images=wrong, config=CFG)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for p in sorted(kitti_run.images.glob("*.png")):
        im = Image.open(p)
        (im.resize((1226, 370)) if int(p.stem) % 2 else im).save(mixed / p.name)
    with caplog.at_level(logging.WARNING):
        res = export_run(kitti_run.run, "colmap", out=tmp_path / "m", images=mixed, config=CFG)
    assert "images of 2 sizes" in caplog.text
    import pycolmap

    rec = pycolmap.Reconstruction(str(res.out_dir / "sparse" / "0"))
    assert rec.num_cameras() == 2
    assert {(c.width, c.height) for c in rec.cameras.values()} == {(1241, 376), (1226, 370)}


def test_an_existing_output_is_refused_without_force(small_run, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    msg = one_line_error(capsys, ["-q", "export", str(small_run.run), "--to", "glb", "--out", str(out)])
    assert "already exists" in msg and "--force" in msg
    assert (out / "keep.txt").read_text() == "mine"
    assert cli.main(["-q", "export", str(small_run.run), "--to", "glb", "--out", str(out), "--force",
                     "--max-points", "500"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["export.json", "scene.glb"]
    with pytest.raises(ValueError, match="is \\(or holds\\) the input"):
        export_run(small_run.run, "glb", out=small_run.run, force=True, config=CFG)


@pytest.mark.parametrize("fail", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_a_failed_export_leaves_no_partial_folder(small_run, tmp_path, monkeypatch, fail):  # noqa: F811
    import vggt_align.export.exporter as exporter

    def boom(folder, scene):
        (folder / "cameras.bin").parent.mkdir(parents=True, exist_ok=True)
        (folder / "cameras.bin").write_bytes(b"half")
        raise fail

    monkeypatch.setattr(exporter.colmap_io, "write_binary", boom)
    with pytest.raises(type(fail)):
        export_run(small_run.run, "colmap", out=tmp_path / "o", config=CFG)
    assert list(tmp_path.iterdir()) == []


def test_poses_that_do_not_come_from_the_cache_are_refused(small_run, tmp_path):  # noqa: F811
    run = tmp_path / "run"
    shutil.copytree(small_run.run, run)
    lines = (run / "camera_poses.txt").read_text().splitlines()
    v = np.array(lines[5].split(), dtype=float)
    v[3] += 0.05                                                 # frame 5 moved by 5 cm (chunk units)
    lines[5] = " ".join(repr(float(x)) for x in v)
    (run / "camera_poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(RunFolderError, match="does not come from the chunk cache"):
        export_run(run, "glb", out=tmp_path / "o", config=CFG)
    (run / "camera_poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(RunFolderError, match="has 59 poses, but the chunk cache .* holds 60 frames"):
        export_run(run, "glb", out=tmp_path / "o", config=CFG)


def test_a_hosts_own_output_folder_and_a_moved_cache(small_run, tmp_path):  # noqa: F811
    host = tmp_path / "exp"
    host.mkdir()
    shutil.copy(small_run.run / "camera_poses.txt", host / "camera_poses.txt")
    with pytest.raises(RunFolderError, match="no chunk cache .*delete_temp_files: False"):
        export_run(host, "glb", out=tmp_path / "o", config=CFG)
    shutil.copytree(small_run.chunks, host / "_tmp_results_unaligned")
    res = export_run(host, "glb", out=tmp_path / "o", config=CFG)
    assert res.info["kind"] == "host" and res.info["unit"] == "chunk units" and res.info["points"] == 500
    moved = tmp_path / "run"
    shutil.copytree(small_run.run, moved)
    d = json.loads((moved / "diagnostics.json").read_text())
    d["chunk_dir"] = str(tmp_path / "gone")
    (moved / "diagnostics.json").write_text(json.dumps(d))
    with pytest.raises(RunFolderError, match="which does not exist .*--chunks"):
        export_run(moved, "glb", out=tmp_path / "o2", config=CFG)
    assert export_run(moved, "glb", out=tmp_path / "o2", chunks=small_run.chunks, config=CFG).info["points"] == 500
