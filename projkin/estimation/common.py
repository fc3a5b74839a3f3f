"""Small pieces every part of the fit shares (docs/method.md §7): the observations in the bundle's
layout, the RMS of the used observations, dehomogenisation, a chain problem moved onto other
observations, an evenly spread subset of the samples."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

from projkin.estimation.bundle import ChainProblem
from projkin.trials import TrialData

#: The passes of the fit and the lens test use at most about this many samples of four markers
#: (`spread_samples`, `fit_sample_limit`): 2,000 samples already fix every parameter far below the
#: noise; every sample joins the final polish.
FIT_SAMPLES = 2000
#: Markers a sample of `FIT_SAMPLES` counts on: a sample with more weighs more (`fit_sample_limit`).
FIT_MARKERS = 4
#: The passes keep at least this many samples, however many markers each has.
MIN_FIT_SAMPLES = 200


def fit_sample_limit(limit: int, n_markers: int) -> int:
    """Samples the passes use at most (`spread_samples`'s ``limit``) when each has ``n_markers``
    markers: ``limit`` samples of `FIT_MARKERS` markers' worth of marker images (a fit's cost
    grows with the marker images, not the samples), never fewer than `MIN_FIT_SAMPLES`."""
    if n_markers < 1:
        raise ValueError(f"n_markers: must be a positive count, got {n_markers!r}")
    return max(min(limit, MIN_FIT_SAMPLES), limit * FIT_MARKERS // max(n_markers, FIT_MARKERS))


def dehomogenise(X: np.ndarray) -> np.ndarray:
    return X / X[..., 3:]


def rms(err: np.ndarray, used: np.ndarray) -> float:
    e = err[used]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def observations(trials: TrialData) -> np.ndarray:
    """(S, 2, M, 2) observations in the bundle's layout."""
    return np.stack([trials.left, trials.right], axis=1)


def on_observations(
    chain: ChainProblem, obs: np.ndarray, free_camera: bool | None = None, t: np.ndarray | None = None
) -> ChainProblem:
    """The same chain (cameras, operators, markers, quadric, lens) against other observations
    (``t``: their joint angles relative to the reference, when they are other samples)."""
    return replace(
        chain,
        t=chain.t if t is None else t,
        obs=obs,
        weights=None,  # type: ignore[arg-type]  # None: recomputed from obs (ChainProblem.__post_init__)
        free_joints=list(chain.free_joints),
        free_camera=chain.free_camera if free_camera is None else free_camera,
    )


def spread_samples(trials: TrialData, limit: int) -> tuple[TrialData, np.ndarray | None]:
    """At most about ``limit`` samples, evenly spread along each trial motion (and the extra
    samples, ``joint`` -1), each group keeping its share: (the subset, its rows in ``trials``),
    or (``trials``, None) when it has no more than ``limit`` samples.

    The early passes of the fit run on such a subset, so that their cost stays bounded whatever
    the number of samples; the final polish, outlier check and lens test use every sample."""
    if limit < 1:
        raise ValueError(f"limit: must be a positive number of samples, got {limit!r}")
    S = trials.n_samples
    if S <= limit:
        return trials, None
    keep = []
    for j in np.unique(trials.joint):
        group = np.flatnonzero(trials.joint == j)
        m = max(min(len(group), int(np.ceil(limit * len(group) / S))), 1)
        keep.append(group[np.unique(np.round(np.linspace(0, len(group) - 1, m)).astype(int))])
    rows = np.sort(np.concatenate(keep))
    sub = copy.copy(trials)
    sub.reference_q = trials.infer_reference_q()  # the whole data's (the median over a subset differs)
    sub.q, sub.joint, sub.left, sub.right = trials.q[rows], trials.joint[rows], trials.left[rows], trials.right[rows]
    sub.more = {name: pts[rows] for name, pts in trials.more.items()}
    return sub, rows
