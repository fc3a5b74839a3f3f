"""σ on rendered images: the noise of the *detected* marker centres, in pixels per coordinate.

A renderer's images carry noise of their own once a detector reads them (sensor noise, blur,
the plate's aliasing: a few hundredths of a pixel on the realistic images), and gray-level sensor
noise alone could never reach σ = 0.5 px (the disc centroids move ~0.002 px per gray level of
noise: 0.5 px would need ~300 levels on a 0–255 image). So σ is honoured as the flat renderer
does it: each marker's image is displaced by ``jitter`` per coordinate (``jitter_px`` of
:class:`~projkin.sim.render.FlatRenderer` and
:class:`~projkin.sim.render.realistic.RealisticRenderer`), with
``jitter² + floor² = σ²``, the ``floor`` measured here against the detector that will read the
images (:func:`calibrate_marker_noise`). A σ below the floor cannot be honoured: the detected
centres then carry the floor (:meth:`MarkerNoise.notice` says so).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["MarkerNoise", "calibrate_marker_noise"]


@dataclass(frozen=True)
class MarkerNoise:
    """The detector's own noise on one renderer's images, and the jitter that makes σ.

    Attributes:
        floor_px: RMS per coordinate of the detected centres against the true images, the
            markers not displaced (the detector's noise, bias included, on these images).
        renderer: the renderer's name, for messages.
    """

    floor_px: float
    renderer: str = "realistic"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.floor_px) and self.floor_px >= 0):
            raise ValueError(f"MarkerNoise.floor_px: expected a finite number >= 0, got {self.floor_px!r}")

    def jitter_px(self, sigma_px: float) -> float:
        """The displacement σ per coordinate that gives detected centres of noise ``sigma_px``."""
        _check_sigma(sigma_px)
        return float(np.sqrt(max(sigma_px**2 - self.floor_px**2, 0.0)))

    def effective_px(self, sigma_px: float) -> float:
        """The detected centres' noise at ``sigma_px``: σ itself, or the floor when σ is below it."""
        _check_sigma(sigma_px)
        return float(max(sigma_px, self.floor_px))

    def honours(self, sigma_px: float) -> bool:
        """Whether the detected centres can carry ``sigma_px`` (σ at or above the floor)."""
        return self.effective_px(sigma_px) <= sigma_px

    def notice(self, sigma_px: float) -> str:
        """One line when σ cannot be honoured ("" when it is)."""
        if self.honours(sigma_px):
            return ""
        return (
            f"σ = {sigma_px:g} px is below the noise the detector finds on the {self.renderer} images "
            f"({self.floor_px:.3f} px): the markers' image noise is {self.floor_px:.3f} px"
        )


def _check_sigma(sigma_px: float) -> None:
    if not (np.isfinite(sigma_px) and sigma_px >= 0):
        raise ValueError(f"sigma_px: expected a finite number >= 0, got {sigma_px!r}")


def calibrate_marker_noise(
    renderer,
    views: Sequence,
    qs: np.ndarray,
    truth: Callable[[np.ndarray], np.ndarray],
    detect: Callable[[np.ndarray, int, np.ndarray], np.ndarray],
) -> MarkerNoise:
    """Measure the detector's own noise on ``renderer``'s images.

    Args:
        renderer: with ``render(q, view, with_depth=False)`` and a ``jitter_px`` attribute (held
            at 0 while measuring, then restored).
        views: the cameras (``CameraView``), C of them.
        qs: (S, n) configurations to render (a few, markers in view).
        truth: ``q (n,) → (C, M, 2)`` the true marker images (NaN where unseen).
        detect: ``(image (H, W), camera index, true images (M, 2)) → (M, 2)`` detected centres
            (NaN where not found), the detector that will read the images.

    Returns:
        The :class:`MarkerNoise` (floor 0 when nothing was detected at all).
    """
    qs = np.atleast_2d(np.asarray(qs, float))
    if qs.ndim != 2 or not len(qs):
        raise ValueError(f"qs: expected (S, n) configurations, S >= 1, got shape {qs.shape}")
    saved = renderer.jitter_px
    renderer.jitter_px = 0.0
    errors = []
    try:
        for q in qs:
            true = np.asarray(truth(q), float)
            for c, view in enumerate(views):
                image = renderer.render(q, view, with_depth=False)[0]
                errors.append(np.asarray(detect(image, c, true[c]), float) - true[c])
    finally:
        renderer.jitter_px = saved
    e = np.concatenate(errors)
    e = e[np.isfinite(e).all(axis=1)]
    return MarkerNoise(float(np.sqrt(np.mean(e**2))) if len(e) else 0.0, renderer.name)
