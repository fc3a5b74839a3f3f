"""Calibrated IK: projkin's own servo law run on the *metric* model a calibrated system knows.

This baseline isolates the cost of not calibrating. A calibrated system knows each camera's
intrinsics and pose and the arm's kinematics (URDF/DH), and the marker plate on the flange (CAD).
Written as a projective model whose frame happens to be metric (``H_PE = I``, docs/method.md
§2–4), that knowledge runs through exactly the same control law, gains, limits and safety stops
as projkin's servo (``projkin.control.servo.Servo``); only the model differs. A comparison of projkin
against ``CalibratedIK`` therefore measures the estimated projective model against the true (or a
miscalibrated) metric one, not one control law against another.

The metric kinematics is a product of exponentials with joint zero offsets ``o``
(``MetricKinematics``): ``T(q) = Π exp(ξ_i (q_i + o_i)) T(0)``. With the operators at zero taken
at ``o`` (eq 16) and the markers carried to ``o``, the projective chain ``Π exp(q_i Ĥ_i) M₀``
reproduces it exactly.
"""

from __future__ import annotations

import numpy as np

from projkin.baselines.ibvs import Miscalibration, StereoCalibration, scene_calibration
from projkin.baselines.kinematics import MetricKinematics
from projkin.control.config import ServoConfig
from projkin.control.servo import Servo
from projkin.geometry.kinematics import forward, operators_at
from projkin.geometry.rotations import from_twist
from projkin.model import JointReport, ProjectiveModel


def metric_projective_model(
    calibration: StereoCalibration,
    kinematics: MetricKinematics,
    points_flange: np.ndarray,
    image_size: tuple[int, int],
    reference_q: np.ndarray | None = None,
) -> ProjectiveModel:
    """The calibrated cameras and kinematics as a projective model in the (metric) base frame.

    Args:
        calibration: intrinsics and camera-to-base poses.
        kinematics: metric kinematics (axes at q = 0, flange pose, joint zero offsets).
        points_flange: (M, 3) marker positions in the flange frame, metres.
        image_size: (width, height) pixels.
        reference_q: (n,) optional reference configuration stored in the model.

    Returns:
        A ProjectiveModel whose ``predict`` equals the metric camera projection of the markers
        under ``kinematics``; its residual fields are zero (it was not fitted).
    """
    if not isinstance(calibration, StereoCalibration):
        raise ValueError("calibration: expected a StereoCalibration")
    if not isinstance(kinematics, MetricKinematics):
        raise ValueError("kinematics: expected a MetricKinematics")
    p = np.asarray(points_flange, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1 or not np.isfinite(p).all():
        raise ValueError(f"points_flange: expected finite (M, 3) points, got shape {p.shape}")
    n = kinematics.n_joints
    twists = np.stack([from_twist(w, c) for w, c in zip(kinematics.axis_dirs, kinematics.axis_points, strict=True)])
    o = kinematics.joint_offsets
    markers_raw = np.c_[p, np.ones(len(p))] @ kinematics.T_flange_zero.T  # (M, 4) at q + o = 0
    operators = operators_at(twists, o)
    markers = markers_raw @ forward(twists, o).T
    P = calibration.P
    w, h = image_size
    return ProjectiveModel(
        operators,
        markers,
        P[0],
        P[1],
        image_size=(w, h),
        residual_rms_px=0.0,
        per_joint_rms_px=[0.0] * n,
        joints=[JointReport(i, 0, 0.0, 0.0) for i in range(n)],
        reference_q=None if reference_q is None else np.asarray(reference_q, float),
    )


class CalibratedIK:
    """Factory of the calibrated-IK controller: a ``projkin.control.servo.Servo`` on the metric model."""

    name = "calibrated IK"

    @staticmethod
    def from_scene(
        scene,
        target_left,
        target_right,
        config: ServoConfig | None = None,
        miscalibration: Miscalibration | None = None,
    ) -> Servo:
        """The servo law of ``config`` on the (optionally miscalibrated) metric model of a scene.

        ``scene`` needs ``rig`` (K_left, K_right, T_world_left, T_world_right, image_size),
        ``robot`` (n_joints, joint_axes(q), T_world_flange(q), q_reference) and
        ``plate.points_flange`` — the simulator's SimScene. The plate is known exactly (CAD);
        ``miscalibration`` perturbs cameras and kinematics as for ``CalibratedIBVS``.
        """
        cal, kin = scene_calibration(scene, miscalibration)
        model = metric_projective_model(
            cal, kin, scene.plate.points_flange, scene.rig.image_size, getattr(scene.robot, "q_reference", None)
        )
        return Servo(model, target_left, target_right, ServoConfig() if config is None else config)
