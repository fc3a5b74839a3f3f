"""A metric frame from a dual absolute quadric (docs/method.md §6 and §7 step 1).

The operators of a rigid arm share one dual absolute quadric Q*; ``Q* ≃ T diag(1, 1, 1, 0) Tᵀ``
gives a frame ``X = T X_m`` that is metric up to a similarity. Calibration (step 1's metric seed)
and the metric upgrade both use it."""

from __future__ import annotations

import numpy as np

from projkin.geometry.checks import as_array


def frame_from_quadric(Q: np.ndarray, min_ratio: float = 1e-6) -> np.ndarray:
    """(4, 4) T with Q ≃ T diag(1, 1, 1, 0) Tᵀ: a frame X = T X_metric of a dual absolute
    quadric (4, 4), metric up to a similarity (its null vector is the plane at infinity).

    Raises ValueError when Q is not (nearly) positive semi-definite of rank 3 (up to sign), i.e.
    the operators it came from do not agree on a metric frame.
    """
    Q = as_array(Q, (4, 4), "Q")
    s, V = np.linalg.eigh(0.5 * (Q + Q.T))
    order = np.argsort(np.abs(s))[::-1]
    s, V = s[order], V[:, order]
    s = s if s[0] > 0 else -s
    if s[2] <= min_ratio * s[0] or abs(s[3]) > 0.5 * s[2]:
        raise ValueError(f"Q: not a dual absolute quadric (eigenvalues {np.round(s / s[0], 6).tolist()})")
    return np.c_[V[:, :3] * np.sqrt(s[:3]), V[:, 3]]
