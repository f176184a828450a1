"""The dense recorder's seams: sampled on a background thread while the host aligns the next
pair, the same samples as in the hook; a sample that fails is left out with a warning."""

from __future__ import annotations

import logging

import numpy as np

from chunk_adapters.core.overlap import Overlap
from chunk_adapters.core.prediction import ChunkPrediction
from vggt_align.dense import recorder as rec


def _chunks(n_chunks: int = 4, frames: int = 6, overlap: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_chunks):
        pts = rng.normal(size=(frames, 20, 30, 3)).astype(np.float32)
        conf = (1 + rng.exponential(size=(frames, 20, 30))).astype(np.float32)
        idx = np.arange(frames) + k * (frames - overlap)
        out.append(ChunkPrediction(world_points=pts, conf=conf, cam_to_world=np.tile(np.eye(4), (frames, 1, 1)),
                                   frame_indices=idx))
    return out


def _run(recorder: rec.DenseRecorder, chunks, overlap: int = 3) -> dict:
    for i in range(len(chunks) - 1):
        ov = Overlap.between(chunks[i], chunks[i + 1], overlap, lambda a, b: 1.2)
        recorder.post_irls_alignment(pair_index=i, chunk_a=chunks[i], chunk_b=chunks[i + 1], overlap=ov)
    return recorder.seams


def test_background_seams_are_the_hooks_own():
    chunks = _chunks()
    background = _run(rec.DenseRecorder(seam_samples=500, background=True), chunks)
    inline = _run(rec.DenseRecorder(seam_samples=500, background=False), chunks)
    assert sorted(background) == sorted(inline) == [0, 1, 2]
    for i in inline:
        a, b = background[i], inline[i]
        assert a.frames == b.frames and a.n_pixels == b.n_pixels > 500
        assert a.points_a.tobytes() == b.points_a.tobytes() and a.points_b.tobytes() == b.points_b.tobytes()
        assert a.points_a.shape == (500, 3)


def test_a_failing_background_seam_is_left_out_with_a_warning(monkeypatch, caplog):
    chunks = _chunks()
    recorder = rec.DenseRecorder(seam_samples=500, background=True)
    real = recorder._sample_seam

    def failing(pair, *args):
        if pair == 1:
            raise ValueError("conf unreadable")
        return real(pair, *args)

    monkeypatch.setattr(recorder, "_sample_seam", failing)
    with caplog.at_level(logging.WARNING, logger=rec.__name__):
        seams = _run(recorder, chunks)
    assert sorted(seams) == [0, 2]
    assert "seam 1 not sampled (ValueError: conf unreadable)" in caplog.text
    assert recorder._pool is None and not recorder._pending      # the thread is stopped once they are in
