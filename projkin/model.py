"""The projective kinematic model (`projkin-model/1`): operators at zero, markers and cameras."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

FORMAT_MODEL = "projkin-model/1"


@dataclass
class JointReport:
    """Fit quality of one joint's trial motion (the paper's Table 1 row)."""

    joint: int
    n_positions: int
    rms_fixed_px: float  # step 1: markers fixed (triangulations carried to the reference, median)
    rms_free_px: float  # final model (step 3), over this joint's trial samples
    rank_deficient: bool = False


@dataclass
class ProjectiveModel:
    """A projective kinematic model of an arm seen by a stereo pair.

    Attributes:
        operators: (n_joints, 4, 4) projective rotation operators at q = 0 (eq 14, 16).
        markers: (n_markers, 4) homogeneous marker points at q = 0, in the projective frame.
        P_left, P_right: (3, 4) projection matrices of the two cameras in the same frame.
        image_size: (width, height) in pixels.
        residual_rms_px: RMS of the Euclidean pixel distance over all used observations.
        per_joint_rms_px: (n_joints,) final RMS over each joint's trial samples.
        n_outliers: observations rejected by the robust fit.
        outliers: list of [sample, marker, camera] rejected (camera 0 = left, 1 = right).
        joints: per-joint fit report.
        warnings: human-readable warnings (degeneracy, rank deficiency, ...).
        uncertainty: the fit's covariance (`projkin.estimation.uncertainty.ModelUncertainty`), or None
            (a model file written without it).
        joint_types: one of "revolute" / "prismatic" per joint (default all revolute); a
            prismatic joint's operator is a projective translation (docs/method.md §9).
        distortion: the lens model fitted per camera, or None for pinhole cameras.
        camera_names: the cameras' names, the first two fixing the frame (``P_left``, ``P_right``
            hold their matrices whatever their names); default ``["left", "right"]``.
        more_cameras: (3, 4) matrices of the cameras after the first two, by name
            (docs/interface.md, "More than two cameras").
    """

    operators: np.ndarray
    markers: np.ndarray
    P_left: np.ndarray
    P_right: np.ndarray
    image_size: tuple[int, int] = (1024, 768)
    residual_rms_px: float = float("nan")
    per_joint_rms_px: list[float] = field(default_factory=list)
    n_outliers: int = 0
    outliers: list[list[int]] = field(default_factory=list)
    joints: list[JointReport] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    reference_q: np.ndarray | None = None
    n_observations: int = 0
    uncertainty: Any = None
    joint_types: list[str] = None  # type: ignore[assignment]  # None: all revolute (__post_init__)
    distortion: dict | None = None
    camera_names: list[str] = field(default_factory=lambda: ["left", "right"])
    more_cameras: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.camera_names = list(self.camera_names)
        if len(self.camera_names) != 2 + len(self.more_cameras) or set(self.camera_names[2:]) != set(self.more_cameras):
            raise ValueError(
                f"camera_names {self.camera_names}: expected the first two cameras and then those of "
                f"more_cameras {sorted(self.more_cameras)}"
            )
        if self.joint_types is None:
            self.joint_types = ["revolute"] * int(np.shape(self.operators)[0])
        else:
            self.joint_types = list(self.joint_types)

    @property
    def n_joints(self) -> int:
        return int(self.operators.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.markers.shape[0])

    @property
    def cameras(self) -> np.ndarray:
        """(2, 3, 4) stacked projection matrices, left then right."""
        return np.stack([self.P_left, self.P_right])

    def camera(self, name: str) -> np.ndarray:
        """(3, 4) matrix of the camera ``name``."""
        if name not in self.camera_names:
            raise ValueError(f"no camera {name!r} in the model (it has {', '.join(self.camera_names)})")
        i = self.camera_names.index(name)
        return self.P_left if i == 0 else self.P_right if i == 1 else self.more_cameras[name]

    def all_cameras(self) -> np.ndarray:
        """(C, 3, 4) matrices of every camera, in ``camera_names`` order."""
        return np.stack([self.camera(n) for n in self.camera_names])
