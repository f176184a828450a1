"""TTA on our Pi3-architecture model: decoding, steps in fp32 and bf16, gradients, restore, and
inside a VGGT-Long run whose model adapter is shaped like its ``Pi3Adapter``."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from chunk_adapters.reference_hosts.vggt_long import VGGT_Long, default_config  # noqa: E402
from tta_plugin import TestTimeAdapter, TTAConfig  # noqa: E402
from tta_plugin.pi3_decoding import decode_pi3_outputs, pinhole_from_local_points  # noqa: E402
from tta_plugin.testing.pi3_arch import Pi3Arch, small_pi3_config  # noqa: E402

H, W = 28, 70


def _model(seed: int = 0) -> Pi3Arch:
    torch.manual_seed(seed)
    return Pi3Arch(small_pi3_config()).eval()


def _frames(n: int = 3, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, H, W, generator=g)


def test_outputs_have_pi3s_layout_and_decode():
    out = _model()(_frames()[None])
    assert out["points"].shape == (1, 3, H, W, 3) and out["conf"].shape == (1, 3, H, W, 1)
    R = out["camera_poses"][0, :, :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand(3, 3, 3), atol=1e-5)   # SVD-orthogonal
    assert torch.allclose(torch.det(R), torch.ones(3), atol=1e-5)
    homog = torch.cat((out["local_points"], torch.ones_like(out["local_points"][..., :1])), -1)
    again = torch.einsum("bnij,bnhwj->bnhwi", out["camera_poses"], homog)[..., :3]
    assert torch.allclose(again, out["points"], atol=1e-5)         # points = camera_poses @ local_points
    d = decode_pi3_outputs(out, (H, W))
    assert torch.allclose(d.world_from_cam @ d.cam_from_world, torch.eye(4).expand(1, 3, 4, 4), atol=1e-5)
    assert d.depth.shape == (1, 3, H, W) and torch.all(d.depth > 0)
    assert float(d.depth_conf.min()) > 0 and float(d.depth_conf.max()) < 1           # the sigmoid


def test_intrinsics_are_recovered_from_camera_frame_points():
    K = torch.tensor([[50.0, 0, 36.0], [0, 48.0, 13.5], [0, 0, 1]])
    u = torch.arange(W) + 0.5
    v = (torch.arange(H) + 0.5)[:, None]
    z = 2.0 + torch.rand(H, W)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    fit = pinhole_from_local_points(torch.stack((x, y, z), -1)[None])
    assert torch.allclose(fit[0], K, atol=1e-3)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_steps_reach_only_the_norm_parameters_and_restore_bit_exactly(precision):
    model = _model()
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    cfg = TTAConfig(steps=3, n_frames=3, resolution=W, lr=1e-3, mixed_precision=precision == "bf16",
                    revert_on_divergence=False)
    ad = TestTimeAdapter(model, cfg, output_adapter=decode_pi3_outputs)
    if precision == "bf16":   # VGGT-Long's Pi3Adapter: fp32 weights under bf16 autocast
        with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
            st = ad.adapt(_frames(), chunk_index=1)
    else:
        st = ad.adapt(_frames(), chunk_index=1)
    assert st.steps == 3 and st.skip_reason is None and np.isfinite(st.loss_before) and st.grad_repairs == 0
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    norm_names = {n for n, m in model.named_modules() if isinstance(m, torch.nn.LayerNorm)}
    assert changed and all(n.rsplit(".", 1)[0] in norm_names for n in changed)
    assert any(n.startswith("decoder.") for n in changed) and any(n.startswith("encoder.") for n in changed)
    ad.restore()
    assert all(torch.equal(p, before[n]) for n, p in model.named_parameters())
    assert {n: p.requires_grad for n, p in model.named_parameters()} == flags


class _Pi3AdapterLike:
    """VGGT-Long's ``Pi3Adapter`` shape: ``.model`` is Pi3, ``infer_chunk(paths)`` runs it on
    ``images[None]`` and returns its dict (sigmoid confidence, no intrinsics or depth)."""

    def __init__(self, model: Pi3Arch):
        self.model = model
        self.resolution = W

    def infer_chunk(self, image_paths):
        from PIL import Image

        imgs = torch.stack([torch.from_numpy(np.asarray(Image.open(p).convert("RGB"), dtype=np.float32) / 255.0)
                            .permute(2, 0, 1) for p in image_paths])
        with torch.no_grad():
            out = self.model(imgs[None])
        return {"world_points": out["points"][0].numpy(), "world_points_conf": torch.sigmoid(out["conf"])[0, ..., 0].numpy(),
                "extrinsic": out["camera_poses"][0].double().numpy(), "intrinsic": None, "depth": None,
                "depth_conf": None, "images": imgs.numpy(), "mask": None}


def test_tta_steps_inside_a_vggt_long_run_with_a_pi3_adapter(tmp_path):
    tta_plugin = pytest.importorskip("tta_plugin")
    from PIL import Image

    rng = np.random.default_rng(0)
    paths = []
    for i in range(8):
        p = tmp_path / f"{i:06d}.png"
        Image.fromarray((rng.random((H, W, 3)) * 255).astype(np.uint8)).save(p)
        paths.append(str(p))
    model = _model()
    before = [q.detach().clone() for q in model.parameters()]
    cfg = default_config(4, 2)
    cfg["Weights"] = {"model": "Pi3"}
    pipeline = VGGT_Long(None, tmp_path / "out", cfg, model=_Pi3AdapterLike(model), img_list=paths)
    plugin = tta_plugin.install(pipeline, steps=2, n_frames=3, resolution=W, revert_on_divergence=False)
    pipeline.run()          # aligns the random model's chunks too (the poses are nonsense, but finite)
    plugin.uninstall()
    adapted = [s for s in plugin.stats if s.steps]
    assert len(plugin.stats) == 3 and len(adapted) == 2          # chunk 0 has no previous chunk
    assert all(s.steps == 2 and s.skip_reason is None for s in adapted)
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))
