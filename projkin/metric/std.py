"""Standard deviations of the metric upgrade's results from the projective fit's uncertainty
(docs/method.md §6, §11): Monte Carlo over models drawn from the fit's covariance.

Not imported by `projkin.metric` itself: it needs `projkin.estimation.uncertainty` (which draws
the models), and estimation must not depend on the metric package."""

from __future__ import annotations

import numpy as np

from projkin.estimation.uncertainty import sample_models
from projkin.metric.self_calibration import self_calibrate


def metric_std(model, n: int = 30, rng: np.random.Generator | None = None, refine: bool = False) -> dict:
    """Standard deviations of the self-calibration's results from the fit's uncertainty.

    Monte Carlo: ``n`` models from `sample_models`, each upgraded (`self_calibrate`; the linear
    upgrade unless ``refine``). Returns ``{"axis_angles_deg": (n-1,), "link_lengths": (n-1,),
    "K_left": (3, 3), "K_right": (3, 3), "n_samples": k}`` (k: upgrades that succeeded).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    keys = ("axis_angles_deg", "link_lengths", "K_left", "K_right")
    got: dict[str, list] = {k: [] for k in keys}
    for m in sample_models(model, n, rng):
        try:
            r = self_calibrate(m, refine=refine)
        except (ValueError, np.linalg.LinAlgError):
            continue
        for k in keys:
            got[k].append(np.asarray(getattr(r, k), dtype=float))
    k_ok = len(got["K_left"])
    if k_ok < 2:
        raise ValueError(f"metric_std: only {k_ok} of {n} sampled models could be upgraded")
    return {k: np.std(np.stack(v), axis=0, ddof=1) for k, v in got.items()} | {"n_samples": k_ok}


def safe_metric_std(model, n: int = 30, rng: np.random.Generator | None = None) -> tuple[dict | None, str | None]:
    """(`metric_std`, None), or (None, why) when the model has no uncertainty or the upgrade fails:
    a report keeps going without the standard deviations."""
    if getattr(model, "uncertainty", None) is None:
        return None, "the model has no uncertainty block (calibrate again)"
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return metric_std(model, n=n, rng=rng), None
        except (ValueError, np.linalg.LinAlgError) as e:
            return None, str(e)


def robot_frame_std(model, frame, n: int = 30, rng: np.random.Generator | None = None) -> dict:
    """Standard deviations of the cameras' poses in the robot frame (`projkin.metric.robot_frame`)
    from the fit's uncertainty: ``n`` models from `sample_models`, their predictions carried
    through the refinement linearised at its solution (`pose_spread`)."""
    from projkin.metric.robot_frame import model_pinhole, pose_spread

    if frame.q is None:
        raise ValueError("frame: not fitted to a model's predictions")
    rng = np.random.default_rng(0) if rng is None else rng
    return pose_spread(frame, [model_pinhole(m, frame.q) for m in sample_models(model, n, rng)])
