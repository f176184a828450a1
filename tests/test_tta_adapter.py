"""TestTimeAdapter: exact steps, gradients only where allowed, guards, accumulate/reset."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tta_fixtures import CHUNK, RES, fitted_model, norm_and_other_params, random_model, sequence, tensor

from tta_plugin.adapter import TestTimeAdapter
from tta_plugin.config import TTAConfig
from tta_plugin.testing.synthetic import brightness_contrast, write_images

pytestmark = pytest.mark.usefixtures("torch_one_thread")


# The tiny model needs a larger step than VGGT-1B's 1e-4 for a visible effect in 3 steps.
LR = 3e-3


def cfg(**kw) -> TTAConfig:
    base = dict(resolution=RES, lr=LR)
    base.update(kw)
    return TTAConfig(**base)


def chunk_frames(k: int, shift: bool = False) -> torch.Tensor:
    imgs = sequence().images[k * CHUNK:(k + 1) * CHUNK]
    return tensor(brightness_contrast(imgs) if shift else imgs)


def test_adapt_takes_exactly_T_steps_and_changes_only_norm_parameters():
    model = random_model(5)
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    buffers = {n: b.clone() for n, b in model.named_buffers()}
    ad = TestTimeAdapter(model, cfg(steps=3))
    norm0, other0 = norm_and_other_params(model, ad.norm.names)
    st = ad.adapt(chunk_frames(0), chunk_index=1, frame_indices=range(0, CHUNK))

    assert st.skip_reason is None
    assert st.steps == 3 and st.skipped_steps == 0
    assert ad.optimizer_steps() == 3                         # Adam's own step counter
    assert st.n_frames == 3 and st.image_hw == (28, 56) and st.frame_indices == [1, 2, 3]
    assert math.isfinite(st.loss_before) and math.isfinite(st.loss_after)
    assert set(st.terms_before) >= {"photo", "geo", "smooth"}
    assert all(st.terms_before[k] > 0 for k in ("photo", "geo", "smooth"))
    # gradients reached every normalisation parameter ...
    assert set(ad.last_grad_norms) == set(ad.norm.names)
    assert min(ad.last_grad_norms.values()) > 0
    norm1, other1 = norm_and_other_params(model, ad.norm.names)
    changed = [n for n in norm0 if not torch.equal(norm0[n], norm1[n])]
    assert len(changed) == len(norm0)                        # ... and each one moved
    # ... and nothing else changed, bit for bit
    assert len(other0) > len(norm0)
    assert all(torch.equal(other0[n], other1[n]) for n in other0)
    assert all(torch.equal(buffers[n], b) for n, b in model.named_buffers())
    assert all(p.grad is None for n, p in model.named_parameters() if n not in ad.norm.names)
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags
    assert not model.training


def test_adapt_from_image_paths(tmp_path):
    paths = write_images(sequence().images[:CHUNK], str(tmp_path))
    model = random_model(6)
    st = TestTimeAdapter(model, cfg(steps=2)).adapt(paths, chunk_index=1, frame_indices=list(range(10, 16)))
    assert st.steps == 2 and st.image_hw == (28, 56) and st.frame_indices == [11, 12, 13]


def test_loss_decreases_over_chunks_of_a_shifted_sequence():
    """A model fitted on the clean drive, then run on a brightness/contrast-shifted drive.

    Protocol 'previous': before chunk k the model adapts on chunk k-1.  The loss measured on
    each chunk before its own inference falls chunk after chunk, and ends well below the
    unadapted model's loss on the same chunks; the depth error (never seen by TTA) falls too.
    """
    seq = sequence()
    n_chunks = 6
    chunks = [chunk_frames(k, shift=True) for k in range(n_chunks)]

    def abs_rel(model, k):  # depth error on the 3 frames the losses use
        with torch.no_grad():
            d = model(chunks[k][1:4][None])["depth"][0, ..., 0]
        gt = tensor(seq.depth[k * CHUNK + 1:k * CHUNK + 4])
        return float(((d - gt).abs() / gt).mean())

    clean = TestTimeAdapter(fitted_model(), cfg()).evaluate(chunk_frames(0))
    frozen = TestTimeAdapter(fitted_model(), cfg())
    base = np.array([float(frozen.evaluate(c).total) for c in chunks])
    base_err = np.array([abs_rel(frozen.model, k) for k in range(n_chunks)])
    assert float(clean.total) < 0.5 * base[0]                  # the shift really hurts the fitted model

    ad = TestTimeAdapter(fitted_model(), cfg(lr=LR))
    seen, err, stats = [], [], []
    for k, c in enumerate(chunks):
        if k > 0:
            st = ad.adapt(chunks[k - 1], chunk_index=k, source_chunk=k - 1)
            assert st.steps == 3 and st.skip_reason is None
            stats.append(st)
        seen.append(float(ad.evaluate(c).total))
        err.append(abs_rel(ad.model, k))
    ratio = np.array(seen) / base
    # measured (1 thread): loss ratio 1.00 0.84 0.65 0.57 0.52 0.52; depth AbsRel 0.80 -> 0.73
    # (the exact values move with the float reduction order, e.g. the torch thread count)
    assert ratio[0] == pytest.approx(1.0)
    assert np.all(np.diff(ratio) < 0.03)                        # (near-)monotone improvement
    assert ratio[-1] < 0.7                                      # > 30 % lower than without TTA
    assert seen[-1] < seen[0]
    assert err[-1] < 0.95 * base_err[-1]
    # within a chunk the 3 steps lower that chunk's loss on average (Adam may overshoot once)
    assert np.mean([s.loss_after for s in stats]) < np.mean([s.loss_before for s in stats])
    assert sum(s.loss_after < s.loss_before for s in stats) >= len(stats) - 1


def test_accumulate_false_resets_to_the_original_parameters_before_each_chunk():
    c1, c2 = chunk_frames(1), chunk_frames(2)
    reset = TestTimeAdapter(random_model(7), cfg(accumulate=False))
    reset.adapt(c1, chunk_index=1)
    reset.adapt(c2, chunk_index=2)
    fresh = TestTimeAdapter(random_model(7), cfg(accumulate=False))
    fresh.adapt(c2, chunk_index=2)
    carried = TestTimeAdapter(random_model(7), cfg(accumulate=True))
    carried.adapt(c1, chunk_index=1)
    carried.adapt(c2, chunk_index=2)
    assert reset.optimizer_steps() == 3 and carried.optimizer_steps() == 6
    assert all(torch.equal(a, b) for a, b in zip(reset.norm.params, fresh.norm.params))     # bit-identical
    assert not all(torch.equal(a, b) for a, b in zip(carried.norm.params, fresh.norm.params))


def test_warmup_chunks_are_not_adapted():
    ad = TestTimeAdapter(random_model(8), cfg(warmup_chunks=2))
    assert ad.adapt(chunk_frames(0), chunk_index=1).skip_reason == "warmup"
    assert ad.adapt(chunk_frames(1), chunk_index=2).steps == 3
    assert ad.original.params[0] is ad.norm.params[0]


class NaNOutputs:
    """forward(model, x) that replaces pose_enc with NaN on the chosen calls."""

    def __init__(self, bad_calls: set[int] | None = None, key: str = "pose_enc") -> None:
        self.bad = bad_calls
        self.key = key
        self.calls = 0

    def __call__(self, model, x):
        out = model(x)
        self.calls += 1
        if self.bad is None or self.calls in self.bad:
            out = dict(out)
            out[self.key] = out[self.key] * float("nan")
        return out


def test_nan_in_model_output_skips_the_step_and_keeps_parameters():
    model = random_model(9)
    ad = TestTimeAdapter(model, cfg(), forward=NaNOutputs())
    st = ad.adapt(chunk_frames(0), chunk_index=1)                 # must not raise
    assert st.steps == 0 and st.skipped_steps == 3
    assert "non-finite loss" in st.skip_reason
    assert ad.norm.all_finite() and ad.original.equals_current()
    assert ad.optimizer_steps() == 0


def test_nan_depth_on_one_step_still_steps_with_the_gradient_repaired():
    """A NaN depth map on the 2nd forward: the losses mask it, so the total stays finite and
    the step is taken (the contract: T steps whenever the loss is finite).  The NaN enters
    the gradient through the forward's own ``depth * nan`` (outside the losses), so its
    entries are zeroed and counted, and the parameters stay finite."""
    model = random_model(9)
    ad = TestTimeAdapter(model, cfg(revert_on_divergence=False), forward=NaNOutputs({2}, key="depth"))
    st = ad.adapt(chunk_frames(0), chunk_index=1)
    assert st.steps == 3 and st.skipped_steps == 0 and st.grad_repairs == 1
    assert st.skip_reason is None
    assert ad.norm.all_finite() and ad.optimizer_steps() == 3


def test_model_exception_is_recorded_not_raised():
    def broken(model, x):
        raise RuntimeError("kaboom")

    ad = TestTimeAdapter(random_model(10), cfg(), forward=broken)
    st = ad.adapt(chunk_frames(0), chunk_index=1)
    assert st.steps == 0 and st.skip_reason == "error: RuntimeError: kaboom"
    assert ad.original.equals_current()
    assert ad.adapt(["/no/such/image.png"] * 3, chunk_index=2).skip_reason.startswith("error: FileNotFoundError")


class OOMWhen:
    """forward(model, x) raising torch.OutOfMemoryError while ``predicate(x)`` holds."""

    def __init__(self, predicate) -> None:
        self.predicate = predicate
        self.shapes: list[tuple[int, ...]] = []

    def __call__(self, model, x):
        self.shapes.append(tuple(x.shape))
        if self.predicate(x):
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return model(x)


def test_oom_ladder_drops_frames_then_resolution_then_skips():
    c = chunk_frames(0)
    few = OOMWhen(lambda x: x.shape[1] > 2)
    st = TestTimeAdapter(random_model(11), cfg(), forward=few).adapt(c, chunk_index=1)
    assert (st.steps, st.n_frames, st.image_hw, st.oom_retries) == (3, 2, (28, 56), 1)

    small = OOMWhen(lambda x: x.shape[-1] > 28)
    st = TestTimeAdapter(random_model(11), cfg(n_frames=3, oom_resolutions=(42, 28)), forward=small).adapt(c, 1)
    assert (st.steps, st.n_frames, st.image_hw, st.oom_retries) == (3, 2, (14, 28), 3)
    assert [s[1:] for s in small.shapes[:4]] == [(3, 3, 28, 56), (2, 3, 28, 56), (2, 3, 28, 42), (2, 3, 14, 28)]

    always = OOMWhen(lambda x: True)
    ad = TestTimeAdapter(random_model(11), cfg(), forward=always)
    st = ad.adapt(c, chunk_index=1)
    assert st.steps == 0 and "out of memory" in st.skip_reason and st.oom_retries == len(ad.ladder())
    assert ad.original.equals_current()


def test_mixed_precision_and_checkpointing_can_be_forced_on_cpu():
    ad = TestTimeAdapter(random_model(12), cfg(mixed_precision=True, gradient_checkpointing=True))
    st = ad.adapt(chunk_frames(0), chunk_index=1)
    assert st.steps == 3 and math.isfinite(st.loss_before) and ad.norm.all_finite()
    assert all(p.dtype == torch.float32 for p in ad.norm.params)
