"""Argument checks shared by the geometry's users: joint vectors and arrays of a fixed shape."""

from __future__ import annotations

from typing import Any

import numpy as np


def check_q(q: np.ndarray, n_joints: int) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (n_joints,):
        raise ValueError(f"q: expected last dimension {n_joints}, got shape {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError("q: contains NaN or inf")
    return q


def as_array(x: Any, shape: tuple, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return a
