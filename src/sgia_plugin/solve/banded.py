"""Banded linear algebra of the chain solve: the two central bands of a tridiagonal inverse."""

from __future__ import annotations

import numpy as np

__all__ = ["tridiagonal_inverse_bands", "upper_band"]


def tridiagonal_inverse_bands(d: np.ndarray, e: np.ndarray, chol_upper: np.ndarray | None = None
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Main and first off-diagonal of the inverse of a symmetric positive-definite
    tridiagonal matrix (diagonal ``d`` (m,), off-diagonal ``e`` (m-1,)), in O(m).

    With the forward pivots alpha (``alpha_0 = d_0``, ``alpha_i = d_i - e_{i-1}^2 /
    alpha_{i-1}``, the squared diagonal of the upper Cholesky factor) and the backward
    pivots beta (the same from the other end): ``inv_ii = 1 / (alpha_i + beta_i - d_i)``
    and ``inv_{i,i+1} = -e_i inv_{i+1,i+1} / alpha_i``.
    """
    from scipy.linalg import cholesky_banded  # on first use (sgia_plugin.solve.preload)

    m = d.shape[0]
    if chol_upper is None:
        chol_upper = cholesky_banded(upper_band(d, e), lower=False, check_finite=False)
    alpha = chol_upper[1] ** 2
    if m == 1:
        return 1.0 / d, np.empty(0)
    rev = cholesky_banded(upper_band(d[::-1], e[::-1]), lower=False, check_finite=False)
    beta = (rev[1] ** 2)[::-1]
    diag = 1.0 / (alpha + beta - d)
    off = -e * diag[1:] / alpha[:-1]
    return diag, off


def upper_band(d: np.ndarray, e: np.ndarray) -> np.ndarray:
    """(2, m) upper banded storage (``scipy.linalg.cholesky_banded``'s) of the symmetric
    tridiagonal matrix with diagonal ``d`` (m,) and off-diagonal ``e`` (m-1,)."""
    ab = np.zeros((2, d.shape[0]))
    ab[0, 1:] = e
    ab[1] = d
    return ab
