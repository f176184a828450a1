"""The demo's scene.glb and its view command, and the two new commands' CLI."""

from __future__ import annotations

import json
import shlex

import pytest

from vggt_align import cli


def test_the_demo_writes_scene_glb_and_prints_a_view_command_that_runs(tmp_path, capsys, monkeypatch):
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("viser")
    out = tmp_path / "demo"
    assert cli.main(["-q", "demo", "--out", str(out), "--max-frames", "120", "--chunk-size", "30", "--overlap", "10",
                     "--no-plots"]) == 0
    printed = capsys.readouterr().out
    scene = trimesh.load(out / "scene.glb")
    assert len(scene.geometry["points"].vertices) > 10000 and "trajectory" in scene.geometry
    line = next(l for l in printed.splitlines() if "vggt-align view" in l)
    argv = shlex.split(line.split("look at it in a browser: ", 1)[1])
    assert argv[:2] == ["vggt-align", "view"]
    import vggt_align.view.app as app

    served = []
    monkeypatch.setattr(app, "serve", lambda a: (served.append(a), a.stop()))
    assert cli.main(["-q", *argv[1:], "--port", "0", "--pool", "20000"]) == 0
    assert len(served) == 1 and len(served[0].runs) == 2 and served[0].gt is not None
    assert "viewer: http://127.0.0.1:" in capsys.readouterr().out
    res = json.loads((out / "demo_results.json").read_text())
    assert res["glb"] == str(out / "scene.glb")


def test_export_prints_what_it_wrote(tmp_path, capsys):
    from export_fixtures import simulate_and_realign

    sim = simulate_and_realign(tmp_path, 40, 20, 10, sgia=True)
    assert cli.main(["-q", "export", str(sim.run), "--to", "colmap", "--max-points", "2000"]) == 0
    out = capsys.readouterr().out
    assert "colmap: 40 images (1 camera)" in out and "unit: m" in out and str(sim.run / "colmap") in out
    assert (sim.run / "colmap" / "sparse" / "0" / "points3D.bin").is_file()


def test_the_cli_choices_are_the_enums():
    """The CLI spells the formats and rules once more (to start without importing the exporter): the same."""
    from vggt_align.export import ExportFormat
    from vggt_align.export.preprocess import HOST_RULES, PreprocessRule

    ap = cli.build_parser()
    sub = next(a for a in ap._actions if a.dest == "command").choices["export"]
    opts = {a.dest: a for a in sub._actions}
    assert list(opts["to"].choices) == [f.value for f in ExportFormat]
    assert list(opts["preprocess"].choices) == [r.value for r in PreprocessRule]
    assert set(HOST_RULES) == set(opts["host"].choices)
