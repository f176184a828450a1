"""realign at any cache size reads each chunk file once: the chunk file index, the streamed
run (same poses as in memory, three chunks held, values checked when read, a bad chunk still
refuses the run), the remembered overlap medians and the progress bar."""

from __future__ import annotations

import io
import logging
import threading

import numpy as np
import pytest

from chunk_adapters.align import irls
from chunk_adapters.io.chunk_io import ChunkFileError
from chunk_adapters.io.chunk_run import scan_chunk_run
from chunk_adapters.io.npy_index import ArrayRef, index_chunk_file
from vggt_align.cli import main
from vggt_align.realign import realign
from vggt_align.realign_hosts import ProgressPlugin

SIM = ["--max-frames", "130", "--chunk-size", "30", "--overlap", "10", "--height", "16", "--width", "52"]
STREAM = 1          # max_cache_bytes: any folder is above it, so the run is streamed


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim") / "chunks"
    assert main(["-q", "simulate", "--out", str(d), *SIM]) == 0
    return d


def _rewrite(src, dst, index, edit):
    dst.mkdir(parents=True)
    for p in sorted(src.glob("chunk_*.npy")):
        d = np.load(p, allow_pickle=True).item()
        if int(p.stem.split("_")[1]) == index:
            edit(d)
        np.save(dst / p.name, d, allow_pickle=True)
    return dst


def test_index_finds_every_array_without_reading_the_point_maps(cache):
    path = cache / "chunk_2.npy"
    full = np.load(path, allow_pickle=True).item()
    idx = index_chunk_file(path)
    assert set(idx) == set(full)
    wp = idx["world_points"]
    assert isinstance(wp, ArrayRef) and wp.shape == (30, 16, 52, 3) and wp.dtype == np.float32
    assert np.array_equal(wp.read(), full["world_points"])
    assert np.array_equal(wp.read(slice(20, 30)), full["world_points"][20:])     # the overlap frames only
    assert np.array_equal(np.asarray(idx["images"].memmap()), full["images"])
    assert np.array_equal(idx["extrinsic"], full["extrinsic"])                   # small arrays are read
    assert wp.read().flags.aligned and wp.read().flags.c_contiguous


def test_index_of_a_cut_or_foreign_file_is_none(cache, tmp_path):
    data = (cache / "chunk_1.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[: len(data) // 2])
    np.save(tmp_path / "array.npy", np.zeros((3, 4)))
    assert index_chunk_file(tmp_path / "cut.npy") is None
    assert index_chunk_file(tmp_path / "array.npy") is None


@pytest.mark.parametrize("host,sgia", [("vggt-long", False), ("vggt-long", True), ("swiftvggt", False)])
def test_streamed_run_reads_each_file_once_and_equals_the_in_memory_run(cache, tmp_path, host, sgia):
    kept = realign(cache, tmp_path / "kept", host=host, sgia=sgia)
    streamed = realign(cache, tmp_path / "streamed", host=host, sgia=sgia, max_cache_bytes=STREAM)
    assert kept.chunk_reads == [1] * 6 and streamed.chunk_reads == [1] * 6
    assert np.array_equal(kept.poses, streamed.poses)
    assert [p["s_final"] for p in kept.pairs] == [p["s_final"] for p in streamed.pairs]


def test_streamed_run_holds_three_chunks(cache):
    run = scan_chunk_run(cache, max_cache_bytes=STREAM)
    try:
        assert run.streamed and not run.cached
        for i in range(run.n_chunks):
            run.storage[f"chunk_{i}"]["world_points"]
            assert len(run._reader.lru) <= 2 and len(run._reader.lru) + len(run._reader._pending) <= 3
        assert run.reads == [1] * 6
    finally:
        run.release()


def test_a_streamed_chunk_with_bad_values_refuses_the_run_naming_it(cache, tmp_path):
    def negative(d):
        d["world_points_conf"][0, 0, 0] = -1.0
    bad = _rewrite(cache, tmp_path / "bad", 4, negative)
    scan_chunk_run(bad, max_cache_bytes=STREAM).release()          # the values are checked when read
    with pytest.raises(ChunkFileError, match=r"chunk_4\.npy: conf: 1 of .* values are negative"):
        realign(bad, tmp_path / "out", max_cache_bytes=STREAM)
    assert not (tmp_path / "out" / "camera_poses.txt").exists()
    assert not [t for t in threading.enumerate() if t.name.startswith("dense-seams")]   # no seam thread left
    with pytest.raises(ChunkFileError, match=r"chunk_4\.npy: conf: 1 of"):      # in memory: refused up front
        scan_chunk_run(bad)


def test_a_streamed_chunk_of_another_overlap_refuses_the_run(cache, tmp_path):
    def shifted(d):
        d["images"] = d["images"][::-1].copy()
    bad = _rewrite(cache, tmp_path / "mixed", 3, shifted)
    with pytest.raises(ChunkFileError, match=r"chunk_3\.npy: its first 10 frames are not the last 10 of chunk_2"):
        realign(bad, tmp_path / "out", max_cache_bytes=STREAM)


def test_truncated_file_is_refused_up_front_when_streamed(cache, tmp_path):
    d = tmp_path / "cut"
    d.mkdir()
    for p in cache.glob("chunk_*.npy"):
        data = p.read_bytes()
        (d / p.name).write_bytes(data if p.name != "chunk_5.npy" else data[:1000])
    with pytest.raises(ChunkFileError, match=r"chunk_5\.npy is truncated|chunk_5\.npy cannot be read"):
        scan_chunk_run(d, max_cache_bytes=STREAM)


def test_overlap_medians_are_remembered_only_for_read_only_arrays():
    rng = np.random.default_rng(0)
    a = rng.random((40, 8, 8)).astype(np.float32)
    expect = min(np.median(a[-10:]), np.median(a[:10])) * 0.1
    assert irls.conf_threshold_rule(a[-10:], a[:10]) == expect            # writeable: computed
    a[-10:] = 5.0
    assert irls.conf_threshold_rule(a[-10:], a[:10]) == min(np.float32(5.0), np.median(a[:10])) * 0.1
    a.flags.writeable = False
    first = irls.conf_threshold_rule(a[-10:], a[:10])
    before = len(irls._MEDIANS)
    assert irls.conf_threshold_rule(a[-10:], a[:10]) == first and len(irls._MEDIANS) == before


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_on_a_terminal_only(monkeypatch):
    class Alignment:
        s = 1.0
    for stream, shown in ((_Tty(), True), (io.StringIO(), False)):
        monkeypatch.setattr("sys.stderr", stream)
        plugin = ProgressPlugin(4, every=2)
        assert (plugin.bar is not None) is shown
        for i in range(4):
            gen = plugin.post_irls_alignment(None, i, Alignment())
            next(gen)
            with pytest.raises(StopIteration):
                gen.send(None)
        if shown:
            assert plugin.bar.n == 4
        plugin.close()
        text = stream.getvalue()
        assert ("aligning" in text and "/4" in text and "pair/s" in text) if shown else text == ""


def test_progress_logs_each_pair_once_when_its_wrapper_runs_per_plugin(monkeypatch, caplog):
    """The guards call hook wrappers around each plugin's answer (SGIA and the dense recorder:
    twice per pair); the log line comes once per pair all the same."""
    class Alignment:
        s = 1.0
    monkeypatch.setattr("sys.stderr", io.StringIO())
    plugin = ProgressPlugin(4, every=2)
    with caplog.at_level(logging.INFO, logger="vggt_align.realign_hosts"):
        for i in range(4):
            for _ in range(2):                       # two plugins answered this pair
                gen = plugin.post_irls_alignment(None, i, Alignment())
                next(gen)
                with pytest.raises(StopIteration):
                    gen.send(None)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("aligned pair")]
    assert [ln.split(" (")[0] for ln in lines] == ["aligned pair 2/4", "aligned pair 4/4"]
