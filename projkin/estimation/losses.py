"""scipy's robust losses with their derivatives, for solvers that form the normal equations
themselves (`bundle`'s chunked Levenberg–Marquardt) and for least_squares on a chain with a prior."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def loss_terms(loss: str, z: np.ndarray) -> np.ndarray:
    """(3, m) value, first and second derivative of scipy's robust losses at z = (r / f_scale)²."""
    if loss == "linear":
        return np.stack([z, np.ones_like(z), np.zeros_like(z)])
    if loss == "huber":
        big = z > 1.0
        sz = np.sqrt(np.where(big, z, 1.0))
        return np.stack(
            [np.where(big, 2.0 * sz - 1.0, z), np.where(big, 1.0 / sz, 1.0), np.where(big, -0.5 / sz**3, 0.0)]
        )
    if loss == "soft_l1":
        t = 1.0 + z
        return np.stack([2.0 * (np.sqrt(t) - 1.0), 1.0 / np.sqrt(t), -0.5 / t**1.5])
    if loss == "cauchy":
        t = 1.0 + z
        return np.stack([np.log1p(z), 1.0 / t, -1.0 / t**2])
    if loss == "arctan":
        t = 1.0 + z**2
        return np.stack([np.arctan(z), 1.0 / t, -2.0 * z / t**2])
    raise ValueError(f"loss: unknown robust loss {loss!r}")


def data_only_loss(loss: str, n_data: int) -> Callable[[np.ndarray], np.ndarray]:
    """The robust loss on the first n_data residuals (pixels), plain squares on the rest (the
    rigidity prior: it is not an observation that can be an outlier)."""

    def rho(z):
        return np.concatenate([loss_terms(loss, z[:n_data]), loss_terms("linear", z[n_data:])], axis=1)

    return rho
