"""Faults of a real marker tracker, injected into simulated images: gross outliers, lost markers.

Pure numpy; every random draw comes from the generator passed in, so a fault pattern is
repeatable from its seed. The definitions are those of the robustness tests and of
``benchmarks/robustness.py``:

- a **gross outlier** moves one marker image (one marker in one camera at one sample) by
  15–50 px (uniform length) in a uniformly random direction — a mislabelled or merged blob;
- a **missing marker** is one marker image set to NaN — occluded or not detected.

Each marker image is hit independently, with the given probability; a marker image that is
made missing is not counted as an outlier (its displacement is lost with it), and marker images
that are already NaN are neither.
"""

from __future__ import annotations

import numpy as np

OUTLIER_PX = (15.0, 50.0)


def _fraction(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a fraction in [0, 1], got {value!r}") from None
    if not (np.isfinite(v) and 0.0 <= v <= 1.0):
        raise ValueError(f"{name}: expected a fraction in [0, 1], got {value!r}")
    return v


def corrupt_images(
    images: np.ndarray,
    rng: np.random.Generator,
    outliers: float = 0.05,
    missing: float = 0.05,
    magnitude_px: tuple[float, float] = OUTLIER_PX,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gross outliers and missing markers in one camera's images.

    Args:
        images: (..., M, 2) pixel coordinates of M markers, NaN where not seen — e.g. (S, M, 2)
            for S samples or (M, 2) for one image. Not modified.
        rng: the generator of every draw (outlier mask, directions, lengths, missing mask, in
            that order).
        outliers: probability that a marker image becomes a gross outlier.
        missing: probability that a marker image is lost (set to NaN).
        magnitude_px: (low, high) pixel length of the outlier displacement, uniform.

    Returns:
        ``(corrupted (..., M, 2), outlier (..., M) bool, lost (..., M) bool)``: a new array, the
        marker images displaced (and still seen) and those made missing.

    Raises:
        ValueError: a fraction outside [0, 1] (or not a number), a bad magnitude range, or
            images whose last axis is not 2.
    """
    outliers = _fraction("outliers", outliers)
    missing = _fraction("missing", missing)
    low, high = (float(v) for v in magnitude_px)
    if not (np.isfinite(low) and np.isfinite(high) and 0.0 <= low <= high):
        raise ValueError(f"magnitude_px: expected 0 <= low <= high, got {magnitude_px!r}")
    images = np.array(images, dtype=float)  # a copy
    if images.ndim < 2 or images.shape[-1] != 2:
        raise ValueError(f"images: expected shape (..., M, 2), got {images.shape}")
    shape = images.shape[:-1]
    seen = np.isfinite(images).all(-1)
    out = rng.random(shape) < outliers
    d = rng.normal(size=shape + (2,))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    images[out] += d[out] * rng.uniform(low, high, size=(int(out.sum()), 1))
    lost = rng.random(shape) < missing
    images[lost] = np.nan
    return images, out & ~lost & seen, lost & seen


def corrupt(
    trials,
    rng: np.random.Generator,
    outliers: float = 0.05,
    missing: float = 0.05,
    magnitude_px: tuple[float, float] = OUTLIER_PX,
) -> np.ndarray:
    """Gross outliers and missing markers, per image, in trial data (in place).

    Args:
        trials: anything with ``left`` and ``right`` (S, M, 2) float arrays (a
            :class:`projkin.trials.TrialData`); both are replaced by corrupted copies.
        rng: the generator of every draw (left camera first, then right; see `corrupt_images`).
        outliers, missing, magnitude_px: see `corrupt_images`.

    Returns:
        (S, 2, M) bool: the injected outliers that are still seen, indexed [sample, camera,
        marker] (camera 0 left, 1 right) — compare with the model's ``outliers`` rows
        ``[sample, marker, camera]``.
    """
    S, M = np.shape(trials.left)[:2]
    injected = np.zeros((S, 2, M), dtype=bool)
    corrupted = []
    for c, images in enumerate((trials.left, trials.right)):
        img, out, _ = corrupt_images(images, rng, outliers, missing, magnitude_px)
        corrupted.append(img)
        injected[:, c] = out
    trials.left, trials.right = corrupted
    return injected
