"""projkin: visual servoing of robot arms with projective kinematics and two uncalibrated cameras.

The library is pure numpy/scipy; only ``projkin.sim`` imports Pinocchio and nothing here imports
Viser (the lab in ``app/`` does). Submodules are imported on demand: ``import projkin`` is cheap.
"""

from __future__ import annotations

import os

# projkin's matrices are small (tens of columns): multi-threaded BLAS only adds overhead, and
# with a fit running beside a server or render loop its spinning threads slowed fits tenfold
# here. Set before numpy loads; an explicit setting in the environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from projkin.model import FORMAT_MODEL, JointReport, ProjectiveModel
from projkin.trials import FORMAT_TRIALS, TrialData

try:
    from importlib.metadata import PackageNotFoundError, version

    __version__ = version("projkin")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0"

__all__ = ["FORMAT_MODEL", "FORMAT_TRIALS", "JointReport", "ProjectiveModel", "TrialData", "__version__"]
