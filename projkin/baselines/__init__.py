"""Classical alternatives to projkin's servo, for side-by-side comparison on the same plant.

- ``CalibratedIBVS`` (``ibvs.py``): calibrated stereo IBVS as in ViSP / Corke — known intrinsics,
  camera poses and metric kinematics, point-feature interaction matrices with triangulated depth,
  ViSP's adaptive gain; ``Miscalibration`` perturbs what it believes in.
- ``CalibratedIK`` (``calibrated_ik.py``): projkin's own servo law on the metric model a calibrated
  system knows (true or miscalibrated cameras and kinematics), so that a comparison with projkin
  measures the cost of not calibrating alone.
- ``BroydenUVS`` (``broyden.py``): uncalibrated servoing with a Jacobian measured by probe motions
  and corrected by rank-one Broyden updates.

Every controller here, like ``projkin.control.servo.Servo``, has ``step(q, left, right) -> ServoCommand``,
so one loop (``plant.run_loop``) drives any of them. Pure numpy: the simulator's objects are only
read through their attributes (no Pinocchio import here).
"""

from projkin.baselines.broyden import BroydenConfig, BroydenUVS
from projkin.baselines.calibrated_ik import CalibratedIK, metric_projective_model
from projkin.baselines.ibvs import CalibratedIBVS, IBVSConfig, Miscalibration, StereoCalibration, interaction_matrix
from projkin.baselines.kinematics import MetricKinematics
from projkin.baselines.plant import LoopLog, Plant, ScenePlant, rms_error, run_loop

__all__ = [
    "BroydenConfig",
    "BroydenUVS",
    "CalibratedIBVS",
    "CalibratedIK",
    "IBVSConfig",
    "LoopLog",
    "MetricKinematics",
    "Miscalibration",
    "Plant",
    "ScenePlant",
    "StereoCalibration",
    "interaction_matrix",
    "metric_projective_model",
    "rms_error",
    "run_loop",
]
