"""projkin: visual servoing of robot arms with projective kinematics and two uncalibrated cameras.

The library is pure numpy/scipy; only ``projkin.sim`` imports Pinocchio and nothing here imports
Viser (the lab in ``app/`` does). Everything is imported on demand: ``import projkin`` loads no
numpy, so the console script (``projkin.cli.entry``) can install its signal handlers first.
"""

from __future__ import annotations

import os

# projkin's matrices are small (tens of columns): multi-threaded BLAS only adds overhead, and
# with a fit running beside a server or render loop its spinning threads slowed fits tenfold
# here. These variables only act if set before numpy loads (an explicit setting wins); the hot
# paths also limit the threads at run time (``projkin.threads``), whatever the import order.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

_LAZY = {
    "FORMAT_MODEL": "projkin.model",
    "JointReport": "projkin.model",
    "ProjectiveModel": "projkin.model",
    "FORMAT_TRIALS": "projkin.trials",
    "TrialData": "projkin.trials",
}

__all__ = ["FORMAT_MODEL", "FORMAT_TRIALS", "JointReport", "ProjectiveModel", "TrialData", "__version__"]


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
