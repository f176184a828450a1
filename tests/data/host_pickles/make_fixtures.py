"""Writes the real-format fixtures of this folder (see README.md); not part of the test suite.

Usage: ``python make_fixtures.py OUT vggt|da3`` with the numpy (and, for da3, the real
``depth_anything_3.specs`` and ``addict``) to write with on ``PYTHONPATH``.
"""

import base64
import io
import sys
from pathlib import Path

import numpy as np

out = Path(sys.argv[1])
out.mkdir(parents=True, exist_ok=True)
F, H, W = 2, 3, 4


def vggt_long_dict():
    """A 2-frame VGGT-Long chunk dict, values from np.arange / np.linspace (deterministic)."""
    n = F * H * W
    c2w = np.tile(np.eye(4), (F, 1, 1))
    c2w[1, 0, 3] = 0.5
    K = np.tile(np.array([[2.0, 0, 2.0], [0, 2.0, 1.5], [0, 0, 1]]), (F, 1, 1))
    return {"world_points": (np.arange(n * 3, dtype=np.float32).reshape(F, H, W, 3) / 10 + np.float32(1)),
            "world_points_conf": np.linspace(1, 3, n, dtype=np.float32).reshape(F, H, W),
            "extrinsic": c2w.astype(np.float32), "intrinsic": K.astype(np.float32),
            "depth": np.squeeze(np.linspace(1, 2, n, dtype=np.float32).reshape(F, H, W, 1)),
            "depth_conf": np.full((F, H, W), 2.0, np.float32),
            "images": np.linspace(0, 1, F * 3 * H * W, dtype=np.float32).reshape(F, 3, H, W), "mask": None}


def save(name: str, obj) -> None:
    buf = io.BytesIO()
    np.save(buf, obj)                                  # the hosts' own call
    path = out / f"{name}_numpy{np.__version__.split('.')[0]}.npy.b64"
    path.write_text(base64.encodebytes(buf.getvalue()).decode())


if sys.argv[2] == "vggt":
    save("vggt_long_chunk", vggt_long_dict())
else:
    from addict import Dict as AddictDict
    from depth_anything_3.specs import Prediction

    d = vggt_long_dict()
    images = (d["images"].transpose(0, 2, 3, 1) * 255).astype(np.uint8)
    save("da3_prediction", Prediction(depth=d["depth"], is_metric=0, sky=None, conf=d["world_points_conf"] - 1.0,
                                      extrinsics=np.linalg.inv(d["extrinsic"])[:, :3, :].astype(np.float32),
                                      intrinsics=d["intrinsic"], processed_images=images, gaussians=None,
                                      aux=AddictDict(), scale_factor=None))
print(np.__version__)
