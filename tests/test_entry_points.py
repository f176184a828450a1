"""Entry-point plugins: a real third-party distribution, installed with pip, is loaded by the
first ``attach()``, runs on the in-tree VGGT-Long loop, and goes with the last detach; the
opt-outs (argument, ``VGGT_ALIGN_NO_ENTRY_POINTS``); broken entry points only warn."""

from __future__ import annotations

import importlib
import logging
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from chunk_adapters import hookimpl
from chunk_adapters.core.guards import NO_ENTRY_POINTS_ENV
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.hosts.registry import attach, detach, get_attachment
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel

N_FRAMES, CHUNK, OVERLAP = 70, 20, 5   # 5 chunks, 4 pairs
PACKAGE = "vggt_ep_thirdparty"

PYPROJECT = f"""
[build-system]
requires = ["setuptools>=64"]
build-backend = "setuptools.build_meta"

[project]
name = "vggt-ep-thirdparty"
version = "1.0"

[project.entry-points."vggt_align.plugins"]
pair_recorder = "{PACKAGE}.recorder:PairRecorder"
chunk_counter = "{PACKAGE}.counter"
broken = "{PACKAGE}.broken"
unregistrable = "{PACKAGE}.recorder:WrongSignature"

[tool.setuptools]
packages = ["{PACKAGE}"]
"""
MODULES = {
    "__init__.py": "",
    "recorder.py": """
        from chunk_adapters import hookimpl


        class PairRecorder:
            def __init__(self):
                self.pairs = []

            @hookimpl
            def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
                self.pairs.append((int(pair_index), float(alignment.s)))
                return None


        class WrongSignature:
            @hookimpl
            def post_irls_alignment(self, pipeline, pair_index, no_such_argument):
                return None
        """,
    "counter.py": """
        from chunk_adapters import hookimpl

        CHUNKS = []


        @hookimpl
        def pre_chunk_inference(pipeline, chunk_index, frame_indices, images, model):
            CHUNKS.append(int(chunk_index))
        """,
    "broken.py": """
        raise RuntimeError("broken on purpose")
        """,
}


@pytest.fixture(scope="module")
def thirdparty(tmp_path_factory):
    """The third-party distribution built and installed by pip into a folder put on sys.path
    (restored, with the imported modules dropped, afterwards)."""
    root = tmp_path_factory.mktemp("thirdparty")
    pkg = root / "src"
    (pkg / PACKAGE).mkdir(parents=True)
    (pkg / "pyproject.toml").write_text(PYPROJECT)
    for name, text in MODULES.items():
        (pkg / PACKAGE / name).write_text(textwrap.dedent(text))
    site = root / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--disable-pip-version-check", "-q", "--no-deps",
                    "--no-build-isolation", "--no-index", "--target", str(site), str(pkg)],
                   check=True, capture_output=True, text=True, timeout=120)
    assert (site / "vggt_ep_thirdparty-1.0.dist-info" / "entry_points.txt").is_file()
    saved = list(sys.path)
    sys.path.insert(0, str(site))
    importlib.invalidate_caches()
    try:
        yield site
    finally:
        sys.path[:] = saved
        for mod in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
            del sys.modules[mod]
        importlib.invalidate_caches()


@pytest.fixture
def counter(thirdparty, monkeypatch):
    """The module-level plugin's record, emptied; the opt-out variable unset."""
    monkeypatch.delenv(NO_ENTRY_POINTS_ENV, raising=False)
    mod = importlib.import_module(f"{PACKAGE}.counter")
    mod.CHUNKS.clear()
    return mod


def make_pipeline(tmp_path, gt, name: str = "run") -> VGGT_Long:
    model = SimulatedModel(gt[:N_FRAMES], SimConfig(height=12, width=40))
    return VGGT_Long(None, tmp_path / name, default_config(CHUNK, OVERLAP), model=model, img_list=model.image_paths())


class Mine:
    """The plugin a user attaches explicitly; answers with ``scale`` when given."""

    def __init__(self, scale: float | None = None) -> None:
        self.scale = scale
        self.pairs: list[int] = []

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        self.pairs.append(int(pair_index))
        return None if self.scale is None else Sim3(self.scale, alignment.R, alignment.t)


def test_installed_entry_point_plugins_run_and_broken_ones_only_warn(tmp_path, kitti07_gt, counter, caplog):
    p = make_pipeline(tmp_path, kitti07_gt)
    mine = Mine()
    with caplog.at_level(logging.WARNING, logger="chunk_adapters.core.guards"):
        att = attach(p, mine)
    assert sorted(att.entry_point_plugins) == ["chunk_counter", "pair_recorder"]
    recorder = att.entry_point_plugins["pair_recorder"]
    assert type(recorder).__name__ == "PairRecorder" and att.entry_point_plugins["chunk_counter"] is counter
    assert att.plugins == [mine]
    broken = [r.getMessage() for r in caplog.records if "'broken'" in r.getMessage()]
    assert len(broken) == 1 and "RuntimeError: broken on purpose" in broken[0] and "vggt-ep-thirdparty" in broken[0]
    wrong = [r.getMessage() for r in caplog.records if "'unregistrable'" in r.getMessage()]
    assert len(wrong) == 1 and "PluginValidationError" in wrong[0]
    assert att.pm.get_plugin("unregistrable") is None and att.pm.get_plugin("broken") is None
    p.run()
    assert counter.CHUNKS == [0, 1, 2, 3, 4]
    assert [i for i, _ in recorder.pairs] == [0, 1, 2, 3] and mine.pairs == [0, 1, 2, 3]
    records = att.ledger.pair_list()
    assert [s for _, s in recorder.pairs] == [r.host.s for r in records]
    assert all(r.source.value == "host" for r in records)           # no plugin answered: the host's own, kept
    poses = p.camera_poses()
    assert poses.shape == (N_FRAMES, 4, 4) and np.isfinite(poses).all()
    detach(p, mine)
    assert get_attachment(p) is None and att.entry_point_plugins == {}
    assert not att.pm.is_registered(recorder) and not att.pm.is_registered(counter)
    assert "process_single_chunk" not in vars(p)


def test_plugins_attached_explicitly_answer_first(tmp_path, kitti07_gt, counter):
    p = make_pipeline(tmp_path, kitti07_gt)
    mine = Mine(scale=1.5)
    att = attach(p, mine)
    recorder = att.entry_point_plugins["pair_recorder"]
    p.run()
    records = att.ledger.pair_list()
    detach(p, mine)
    assert mine.pairs == [0, 1, 2, 3] and recorder.pairs == []      # firstresult: the explicit plugin answered
    assert [r.final.s for r in records] == [1.5] * 4 and {r.answered_by for r in records} == {"Mine"}
    assert counter.CHUNKS == [0, 1, 2, 3, 4]                        # a plain hook reaches every plugin


def test_opt_out_by_argument_and_by_environment(tmp_path, kitti07_gt, counter, monkeypatch, caplog):
    with caplog.at_level(logging.WARNING, logger="chunk_adapters.core.guards"):
        p = make_pipeline(tmp_path, kitti07_gt, "argument")
        mine = Mine()
        att = attach(p, mine, entry_points=False)
        p.run()
        detach(p, mine)
        assert att.entry_point_plugins == {} and att.pm.get_plugin("pair_recorder") is None
        monkeypatch.setenv(NO_ENTRY_POINTS_ENV, "1")
        p = make_pipeline(tmp_path, kitti07_gt, "environment")
        mine = Mine()
        att = attach(p, mine)
        p.run()
        detach(p, mine)
        assert att.entry_point_plugins == {} and att.pm.get_plugin("chunk_counter") is None
    assert counter.CHUNKS == [] and mine.pairs == [0, 1, 2, 3]
    assert not [r for r in caplog.records if "entry point" in r.getMessage()]
    # the argument wins over the environment; an unreadable value is named
    p = make_pipeline(tmp_path, kitti07_gt, "forced")
    att = attach(p, mine, entry_points=True)
    assert "pair_recorder" in att.entry_point_plugins
    detach(p, mine)
    monkeypatch.setenv(NO_ENTRY_POINTS_ENV, "perhaps")
    with pytest.raises(ValueError, match="VGGT_ALIGN_NO_ENTRY_POINTS='perhaps': expected 1/0"):
        attach(make_pipeline(tmp_path, kitti07_gt, "bad"), mine)


def test_a_later_attach_does_not_load_them_again(tmp_path, kitti07_gt, counter):
    p = make_pipeline(tmp_path, kitti07_gt)
    first, second = Mine(), type("Other", (Mine,), {})()
    att = attach(p, first)
    loaded = dict(att.entry_point_plugins)
    assert attach(p, second) is att and att.entry_point_plugins == loaded
    p.run()
    assert counter.CHUNKS == [0, 1, 2, 3, 4]                        # registered once, called once per chunk
    detach(p, first)
    assert att.entry_point_plugins == loaded                        # still attached: second remains
    detach(p, second)
    assert att.entry_point_plugins == {} and get_attachment(p) is None
