"""Every hook implementation runs inside a guard: each plugin on its own, invalid answers
rejected with a reason, the adapter's own preparation guarded, SGIA's and TTA's internal
guards, and the fallback counts in the stats, diagnostics.json, the log and stdout.

Runs: 70 frames in 5 chunks of 20 (overlap 5) at 12 x 40 px (test_hooks.py covers one
failing plugin on its own; not repeated here)."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import numpy as np
import pytest

from chunk_adapters import hookimpl
from chunk_adapters.core.guards import call_guarded, make_plugin_manager, sim3_problem, valid_sim3, valid_sim3_list
from chunk_adapters.core.records import Ledger
from chunk_adapters.core.sim3 import Sim3
from chunk_adapters.hosts.registry import attach, detach
from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config
from chunk_adapters.sim.model import SimConfig, SimulatedModel
from chunk_adapters.sim.run import simulate_chunks
from vggt_align.cli import main
from vggt_align.realign import realign

N_FRAMES, CHUNK, OVERLAP = 70, 20, 5
SIM = SimConfig(height=12, width=40)


@pytest.fixture
def pipeline(tmp_path, kitti07_gt):
    model = SimulatedModel(kitti07_gt[:N_FRAMES], SIM)
    return VGGT_Long(None, tmp_path / "run", default_config(CHUNK, OVERLAP), model=model, img_list=model.image_paths())


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("guards") / "chunks"
    simulate_chunks(d, None, CHUNK, OVERLAP, SIM, max_frames=N_FRAMES)
    return d


class Recorder:
    def __init__(self):
        self.chunks, self.pairs = [], []

    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        self.chunks.append(chunk_index)

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        self.pairs.append(pair_index)
        return Sim3(alignment.s * 0.5, alignment.R, alignment.t)


class Broken:
    """Fails in every hook, each in a different way."""

    def __init__(self, answer=None):
        self.answer = answer

    @hookimpl
    def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
        raise OSError("disk full")

    @hookimpl
    def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
        if self.answer is None:
            raise ValueError("bad pair")
        return self.answer(alignment)


# ----------------------------------------------------------------------------- isolation
def test_a_broken_plugin_never_stops_another_one(pipeline):
    """Broken is registered last, so pluggy calls it first: before, its exception ended the
    whole hook call (the Recorder never ran, no replacement).  Each plugin now runs in its
    own guard: the Recorder sees all 5 chunks and its 4 answers are used."""
    rec, broken = Recorder(), Broken()
    attach(pipeline, rec)
    att = attach(pipeline, broken)
    try:
        pipeline.run()
    finally:
        detach(pipeline, broken)
        detach(pipeline, rec)
    assert rec.chunks == [0, 1, 2, 3, 4] and rec.pairs == [0, 1, 2, 3]
    assert att.ledger.fallbacks == {"pre_chunk_inference": 5, "post_irls_alignment": 4}
    assert all(e.plugin.startswith("Broken@") for e in att.ledger.events)
    assert all(r.source.value == "plugin" for r in att.ledger.pair_list())
    assert [round(r.final.s / r.host.s, 12) for r in att.ledger.pair_list()] == [0.5] * 4


@pytest.mark.parametrize("answer,reason", [
    (lambda a: a.as_tuple(), "invalid result: expected a Sim3, got tuple"),
    (lambda a: Sim3(1.0, 2.0 * np.eye(3), a.t), "invalid result: R is not a rotation (det=8)"),
    (lambda a: Sim3(1.0, -np.eye(3), a.t), "invalid result: R is not a rotation (det=-1)"),
    (lambda a: "yes", "invalid result: expected a Sim3, got str"),
])
def test_invalid_answers_are_rejected_with_a_reason_and_the_next_plugin_answers(pipeline, answer, reason, caplog):
    """A non-Sim3 or non-rigid answer is discarded (named in the log and the stats) and the
    next plugin's answer is used instead."""
    rec, broken = Recorder(), Broken(answer)
    attach(pipeline, rec)
    att = attach(pipeline, broken)
    try:
        with caplog.at_level(logging.WARNING):
            pipeline.run()
    finally:
        detach(pipeline, broken)
        detach(pipeline, rec)
    assert [e.reason for e in att.ledger.events if e.hook == "post_irls_alignment"] == [reason] * 4
    assert f"post_irls_alignment returned an {reason} at index 0 in plugin 'Broken@" in caplog.text
    assert rec.pairs == [0, 1, 2, 3] and all(r.source.value == "plugin" for r in att.ledger.pair_list())


def test_validators_explain_what_is_wrong():
    assert sim3_problem(Sim3(2.0)) is None and valid_sim3(Sim3(2.0))
    assert sim3_problem(object()) == "expected a Sim3, got object"
    check = valid_sim3_list(3)
    assert check([Sim3()] * 3) and not check([Sim3()] * 2)
    assert check.explain([Sim3()] * 2) == "expected 3 transforms, got 2"
    assert check.explain([Sim3(), Sim3(1.0, np.zeros((3, 3))), Sim3()]).startswith("entry 1: R is not a rotation")


def test_keyboard_interrupt_is_not_swallowed(pipeline):
    """Only Exceptions fall back; Ctrl-C still stops the run."""
    class Interrupt:
        @hookimpl
        def pre_chunk_inference(self, pipeline, chunk_index, frame_indices, images, model):
            raise KeyboardInterrupt

    plugin = Interrupt()
    attach(pipeline, plugin)
    try:
        with pytest.raises(KeyboardInterrupt):
            pipeline.run()
    finally:
        detach(pipeline, plugin)


def test_unhashable_plugins_fall_back_to_one_guard_for_the_whole_call():
    """pluggy needs hashable plugins to call them one by one; for an unhashable one (a
    dataclass with eq) the whole call is guarded at once, and still never raises."""
    @dataclass
    class Answer:
        value: float

        @hookimpl
        def post_irls_alignment(self, pipeline, pair_index, alignment, chunk_a, chunk_b, overlap):
            return Sim3(self.value)

    pm = make_plugin_manager()
    try:
        pm.register(Answer(2.0), name="a")
        pm.register(Answer(3.0), name="b")
    except TypeError:
        pytest.skip("this pluggy cannot register unhashable plugins")
    stats = Ledger()
    out = call_guarded(pm, stats, "post_irls_alignment", 0, validate=valid_sim3, pipeline=None, pair_index=0,
                       alignment=Sim3(), chunk_a=None, chunk_b=None, overlap=None, record=stats.pair(0))
    assert out is not None and out.s in (2.0, 3.0) and stats.fallbacks == {}


# ----------------------------------------------------------------------------- the adapter's own code
def test_adapter_preparation_errors_are_guarded_and_counted(pipeline, monkeypatch, caplog):
    """Errors in the adapter itself (building the hook's arguments) never reach the host:
    the host's result is used and the fallback is counted."""
    rec = Recorder()
    att = attach(pipeline, rec)

    def broken_before_chunk(*a, **k):
        raise IndexError("no such image")

    def broken_pair(*a, **k):
        raise RuntimeError("cannot build the pair")

    monkeypatch.setattr(att.adapter, "before_chunk", broken_before_chunk)
    monkeypatch.setattr(att.adapter, "on_pair_aligned", broken_pair)
    try:
        with caplog.at_level(logging.WARNING):
            pipeline.run()
    finally:
        detach(pipeline, rec)
    assert att.ledger.fallbacks == {"pre_chunk_inference": 5, "post_irls_alignment": 4}
    assert "pre_chunk_inference at index 0: adapter error (IndexError: no such image)" in caplog.text
    assert ("post_irls_alignment at index 3: adapter error (RuntimeError: cannot build the pair); "
            "the host's own result is kept") in caplog.text
    assert np.isfinite(pipeline.camera_poses()).all()


# ----------------------------------------------------------------------------- plugins' own guards


def test_sgia_internal_failure_keeps_the_host_and_is_reported_everywhere(cache, tmp_path, monkeypatch, capsys):
    """SGIA's invariant extraction raising (a bug, an odd input): SGIA records the error and
    re-raises it, the hook's guard keeps the host's transform and counts it (4 pairs and the
    global solve); the pair records say why, the CLI prints 'SGIA fell back on 4 pairs' and
    'hooks 5', and the poses equal the host's."""
    import sgia_plugin.plugin as plugin_mod

    def broken(*a, **k):
        raise FloatingPointError("injected")

    host = realign(cache, tmp_path / "host", overlap=OVERLAP)
    monkeypatch.setattr(plugin_mod, "estimate_invariants", broken)
    out = tmp_path / "sgia"
    assert main(["-q", "realign", str(cache), "--overlap", str(OVERLAP), "--out", str(out), "--sgia"]) == 0
    stdout = capsys.readouterr().out
    assert "SGIA fell back on 4 pairs" in stdout and "fallbacks: hooks 5" in stdout
    diag = json.loads((out / "diagnostics.json").read_text())
    assert all(p["sgia"]["source"] == "error" and p["sgia"]["reason"] == "FloatingPointError: injected"
               for p in diag["pairs"])
    assert all(p["source"] == "fallback" and [e["reason"] for e in p["events"]] == ["FloatingPointError: injected"]
               for p in diag["pairs"])
    assert diag["hook_stats"]["fallbacks"] == {"post_irls_alignment": 4, "post_sequential_alignment": 1}
    assert all(p["s_final"] == p["s_host"] for p in diag["pairs"])
    assert np.array_equal(np.loadtxt(out / "camera_poses.txt").reshape(-1, 4, 4), host.poses)


def test_realign_logs_every_kind_of_fallback_at_the_end(cache, tmp_path, monkeypatch, caplog):
    import sgia_plugin.plugin as plugin_mod

    monkeypatch.setattr(plugin_mod, "estimate_invariants", lambda *a, **k: 1 / 0)
    with caplog.at_level(logging.WARNING, logger="vggt_align.realign"):
        res = realign(cache, tmp_path / "o", overlap=OVERLAP, sgia=True, plugins=[Broken()],
                      sgia_options={"mode": "sequential"})
    assert res.n_sgia_fallbacks == 4 and res.n_hook_fallbacks == 13  # SGIA raised, then Broken asked, raised
    text = [r.getMessage() for r in caplog.records if r.name == "vggt_align.realign"][-1]
    assert text.startswith("realign: 13 hook fallbacks (post_irls_alignment: 4 calls, 8 fallbacks; "
                           "pre_chunk_inference: 5 calls, 5 fallbacks); host alignment fell back on 0 of 4 pairs; "
                           "SGIA kept the host's scale on 4 pairs")
