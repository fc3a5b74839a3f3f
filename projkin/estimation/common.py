"""Small pieces every part of the fit shares (docs/method.md §7): the observations in the bundle's
layout, the RMS of the used observations, dehomogenisation, a chain problem moved onto other
observations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from projkin.estimation.bundle import ChainProblem
from projkin.trials import TrialData


def dehomogenise(X: np.ndarray) -> np.ndarray:
    return X / X[..., 3:]


def rms(err: np.ndarray, used: np.ndarray) -> float:
    e = err[used]
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def observations(trials: TrialData) -> np.ndarray:
    """(S, 2, M, 2) observations in the bundle's layout."""
    return np.stack([trials.left, trials.right], axis=1)


def on_observations(chain: ChainProblem, obs: np.ndarray, free_camera: bool | None = None) -> ChainProblem:
    """The same chain (cameras, operators, markers, quadric, lens) against other observations."""
    return replace(
        chain,
        obs=obs,
        weights=None,  # type: ignore[arg-type]  # None: recomputed from obs (ChainProblem.__post_init__)
        free_joints=list(chain.free_joints),
        free_camera=chain.free_camera if free_camera is None else free_camera,
    )
