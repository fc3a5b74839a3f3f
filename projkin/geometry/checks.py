"""Argument checks shared by the geometry's users: joint vectors, arrays of a fixed shape and a
trial motion's points and joint positions."""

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


def check_motion(
    points: np.ndarray, positions: np.ndarray, name: str, min_distinct: int, what: str, decimals: int
) -> tuple[np.ndarray, np.ndarray]:
    """A trial motion's (K, M, 4) points and (K,) joint positions (``name`` in messages), with at
    least ``min_distinct`` positions distinct to ``decimals`` digits (``what``: the joint's kind
    in the message, "trial motion" or "slide's trial motion")."""
    points = np.asarray(points, dtype=float)
    positions = np.asarray(positions, dtype=float)
    if points.ndim != 3 or points.shape[2] != 4:
        raise ValueError(f"points: expected shape (K, M, 4), got {points.shape}")
    if positions.shape != (points.shape[0],):
        raise ValueError(f"{name}: expected shape ({points.shape[0]},), got {positions.shape}")
    if len(np.unique(np.round(positions, decimals))) < min_distinct:
        raise ValueError(f"a {what} needs at least {min_distinct} distinct joint positions")
    return points, positions
