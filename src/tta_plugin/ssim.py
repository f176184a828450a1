"""Differentiable SSIM with scikit-image's conventions.

``ssim_map`` filters with a separable window after symmetric padding (SciPy's 'reflect'
mode: ``d c b a | a b c d | d c b a``), exactly as ``skimage.metrics.structural_similarity``
does through ``scipy.ndimage``; ``ssim`` then crops ``(win_size - 1) // 2`` pixels from
each border and averages, as scikit-image does.  Settings that correspond:

- ``window='gaussian', sigma=1.5`` <-> ``gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False`` (window side 11 = ``2 * int(3.5 * sigma + 0.5) + 1``);
- ``window='uniform', win_size=7, sample_covariance=True`` <-> scikit-image's defaults.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["gaussian_kernel1d", "symmetric_pad", "ssim_map", "ssim", "window_size"]

_TRUNCATE = 3.5


def window_size(window: str, win_size: int = 7, sigma: float = 1.5) -> int:
    """Side of the SSIM window in pixels."""
    if window == "gaussian":
        return 2 * int(_TRUNCATE * sigma + 0.5) + 1
    if window == "uniform":
        return int(win_size)
    raise ValueError(f"window: expected 'gaussian' or 'uniform', got {window!r}")


def gaussian_kernel1d(sigma: float, dtype: torch.dtype = torch.float32, device: torch.device | None = None
                      ) -> torch.Tensor:
    """Normalised 1-D Gaussian taps, truncated at 3.5 sigma (SciPy / scikit-image)."""
    radius = int(_TRUNCATE * sigma + 0.5)
    x = torch.arange(-radius, radius + 1, dtype=torch.float64, device=device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return (k / k.sum()).to(dtype)


def _reflect_index(n: int, pad: int, device: torch.device) -> torch.Tensor:
    i = torch.arange(-pad, n + pad, device=device)
    m = torch.remainder(i, 2 * n)
    return torch.where(m >= n, 2 * n - 1 - m, m)


def symmetric_pad(x: torch.Tensor, pad: int) -> torch.Tensor:
    """Pad the last two axes by ``pad`` with edge-including reflection (SciPy 'reflect')."""
    if pad == 0:
        return x
    H, W = x.shape[-2:]
    x = x.index_select(-2, _reflect_index(H, pad, x.device))
    return x.index_select(-1, _reflect_index(W, pad, x.device))


def _filter(x: torch.Tensor, k1d: torch.Tensor) -> torch.Tensor:
    """Separable filtering of (N,C,H,W) with 1-D taps ``k1d`` (odd length)."""
    C = x.shape[1]
    r = (k1d.numel() - 1) // 2
    xp = symmetric_pad(x, r)
    kh = k1d.reshape(1, 1, -1, 1).expand(C, 1, -1, 1)
    kw = k1d.reshape(1, 1, 1, -1).expand(C, 1, 1, -1)
    return F.conv2d(F.conv2d(xp, kh, groups=C), kw, groups=C)


def ssim_map(x: torch.Tensor, y: torch.Tensor, window: str = "gaussian", win_size: int = 7,
             sigma: float = 1.5, data_range: float = 1.0, sample_covariance: bool | None = None,
             k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """Per-pixel SSIM of two image batches.

    :param x, y: (N,C,H,W), same shape and dtype.
    :param window: 'gaussian' (``sigma``) or 'uniform' (``win_size`` x ``win_size`` box).
    :param sample_covariance: normalise variances by NP/(NP-1), NP = window pixel count;
        default: True for the uniform window, False for the Gaussian (scikit-image's
        recommended settings for each).
    :return: (N,C,H,W) SSIM values (1 where the images agree).
    """
    if x.shape != y.shape or x.dim() != 4:
        raise ValueError(f"ssim_map: expected two equal (N,C,H,W) tensors, got {tuple(x.shape)}, {tuple(y.shape)}")
    side = window_size(window, win_size, sigma)
    if window == "gaussian":
        k = gaussian_kernel1d(sigma, x.dtype, x.device)
    else:
        k = torch.full((side,), 1.0 / side, dtype=x.dtype, device=x.device)
    if sample_covariance is None:
        sample_covariance = window == "uniform"
    npix = side * side
    cov_norm = npix / (npix - 1.0) if sample_covariance and npix > 1 else 1.0
    # One filtering pass over the five moments.
    N, C = x.shape[:2]
    moments = _filter(torch.cat((x, y, x * x, y * y, x * y), dim=1), k.to(x.dtype)).reshape(N, 5, C, *x.shape[-2:])
    ux, uy, uxx, uyy, uxy = moments.unbind(1)
    vx = cov_norm * (uxx - ux * ux)
    vy = cov_norm * (uyy - uy * uy)
    vxy = cov_norm * (uxy - ux * uy)
    c1 = (k1 * data_range) ** 2
    c2 = (k2 * data_range) ** 2
    num = (2 * ux * uy + c1) * (2 * vxy + c2)
    den = (ux * ux + uy * uy + c1) * (vx + vy + c2)
    return num / den


def ssim(x: torch.Tensor, y: torch.Tensor, window: str = "gaussian", win_size: int = 7, sigma: float = 1.5,
         data_range: float = 1.0, sample_covariance: bool | None = None) -> torch.Tensor:
    """Mean SSIM per image, scikit-image style (borders of half a window excluded).

    :param x, y: (N,C,H,W).
    :return: (N,) mean over channels and the cropped map.
    """
    m = ssim_map(x, y, window, win_size, sigma, data_range, sample_covariance)
    pad = (window_size(window, win_size, sigma) - 1) // 2
    if pad:
        m = m[..., pad:-pad, pad:-pad]
    return m.mean(dim=(1, 2, 3))
