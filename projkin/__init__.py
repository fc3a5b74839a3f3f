"""projkin: visual servoing of robot arms with projective kinematics and two uncalibrated cameras.

The library is pure numpy/scipy; only ``projkin.sim`` imports Pinocchio and nothing here imports
Viser (the lab in ``app/`` does). Everything is imported on demand: ``import projkin`` loads no
numpy, so the console script (``projkin.cli.entry``) can install its signal handlers first.

The folders follow the pipeline of docs/method.md, each ``__init__`` naming the equations it holds:

- ``geometry``: the model's maths: the projective frame (eq 5), projective rotations and
  translations (eq 11–15, §9), the forward kinematics (eq 10, 16), the motor–image Jacobian
  (eq 19–24), the lens (§10).
- ``estimation``: the model from trial motions (eq 26–29, §7), the lens test (§10), the model's
  uncertainty and trial motions planned from it (§11).
- ``metric``: the metric self-calibration (§6).
- ``control``: the visual servo (eq 25, §5), image IK and targets (§4–5).
- ``vision``: markers in images (§7.1) and recorded images.
- ``io``: the files of docs/interface.md; ``cli``: the ``projkin`` command.
- ``sim``: the simulator (Pinocchio); ``baselines``: the controllers projkin is compared with.

The names most programs need are here (``__all__``); ``model``, ``trials`` and ``threads`` are the
shared core.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

# projkin's matrices are small (tens of columns): multi-threaded BLAS only adds overhead, and
# with a fit running beside a server or render loop its spinning threads slowed fits tenfold
# here. These variables only act if set before numpy loads (an explicit setting wins); the hot
# paths also limit the threads at run time (``projkin.threads``), whatever the import order.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# The public API (docs/api/index.md), each name resolved from its module on first use.
_LAZY = {
    # the model and the trial data
    "FORMAT_MODEL": "projkin.model",
    "JointReport": "projkin.model",
    "ProjectiveModel": "projkin.model",
    "FORMAT_TRIALS": "projkin.trials",
    "TrialData": "projkin.trials",
    # calibration from trial motions (eq 26-29)
    "calibrate": "projkin.estimation.calibration",
    "calibrate_pinhole": "projkin.estimation.calibration",
    # predictions (eq 10, 16) and the motor-image Jacobian (eq 19-24)
    "predict": "projkin.geometry.kinematics",
    "predict_images": "projkin.geometry.kinematics",
    "image_jacobian": "projkin.geometry.jacobian",
    # the servo (eq 25)
    "Servo": "projkin.control.servo",
    "ServoConfig": "projkin.control.config",
    "ServoCommand": "projkin.control.config",
    "safe_command": "projkin.control.safety",
    "check_target": "projkin.control.targets",
    # trial motions planned from a model's uncertainty
    "plan_trials": "projkin.estimation.plan",
    "PlanConfig": "projkin.estimation.plan",
    # metric self-calibration
    "self_calibrate": "projkin.metric",
    "MetricResult": "projkin.metric",
    # markers in images
    "DetectorConfig": "projkin.vision",
    "detect_markers": "projkin.vision",
    "detect_discs": "projkin.vision",
    "detect_tags": "projkin.vision",
    "MarkerTracker": "projkin.vision",
    "trials_from_images": "projkin.vision.images",
    # the files of docs/interface.md
    "load_trials": "projkin.io",
    "save_trials": "projkin.io",
    "trials_from_json": "projkin.io",
    "trials_to_json": "projkin.io",
    "load_model": "projkin.io",
    "save_model": "projkin.io",
    "model_from_json": "projkin.io",
    "model_to_json": "projkin.io",
    "write_output": "projkin.io",
}

__all__ = [
    "FORMAT_MODEL",
    "JointReport",
    "ProjectiveModel",
    "FORMAT_TRIALS",
    "TrialData",
    "calibrate",
    "calibrate_pinhole",
    "predict",
    "predict_images",
    "image_jacobian",
    "Servo",
    "ServoConfig",
    "ServoCommand",
    "safe_command",
    "check_target",
    "plan_trials",
    "PlanConfig",
    "self_calibrate",
    "MetricResult",
    "DetectorConfig",
    "detect_markers",
    "detect_discs",
    "detect_tags",
    "MarkerTracker",
    "trials_from_images",
    "load_trials",
    "save_trials",
    "trials_from_json",
    "trials_to_json",
    "load_model",
    "save_model",
    "model_from_json",
    "model_to_json",
    "write_output",
    "__version__",
]

if TYPE_CHECKING:  # the same names for type checkers (py.typed), which do not run __getattr__
    from projkin.control.config import ServoCommand, ServoConfig
    from projkin.control.safety import safe_command
    from projkin.control.servo import Servo
    from projkin.control.targets import check_target
    from projkin.estimation.calibration import calibrate, calibrate_pinhole
    from projkin.estimation.plan import PlanConfig, plan_trials
    from projkin.geometry.jacobian import image_jacobian
    from projkin.geometry.kinematics import predict, predict_images
    from projkin.io import (
        load_model,
        load_trials,
        model_from_json,
        model_to_json,
        save_model,
        save_trials,
        trials_from_json,
        trials_to_json,
        write_output,
    )
    from projkin.metric import MetricResult, self_calibrate
    from projkin.model import FORMAT_MODEL, JointReport, ProjectiveModel
    from projkin.trials import FORMAT_TRIALS, TrialData
    from projkin.vision import DetectorConfig, MarkerTracker, detect_discs, detect_markers, detect_tags
    from projkin.vision.images import trials_from_images


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("projkin")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0.1.0"


def __getattr__(name: str):
    if name == "__version__":
        value = _version()
    elif name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
    else:
        raise AttributeError(f"module 'projkin' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
