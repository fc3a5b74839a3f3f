"""Trial data: joint readings and stereo marker images of trial motions (`projkin-trials/1`).

Missing markers are NaN in the arrays (``null`` in the file).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMAT_TRIALS = "projkin-trials/1"


@dataclass
class TrialData:
    """Samples of a robot's joint readings and the marker images of two cameras.

    Attributes:
        image_size: (width, height) in pixels.
        q: (n_samples, n_joints) joint readings (radians, or metres for prismatic joints).
        joint: (n_samples,) index of the joint moving in that sample's trial motion, -1 for
            samples taken elsewhere (``null`` in the file).
        left, right: (n_samples, n_markers, 2) pixel coordinates, NaN where a marker is missing.
        reference_q: (n_joints,) configuration shared by the trial motions, or None to infer it.
        joint_types: "revolute" (radians) or "prismatic" (metres) per joint; None: all revolute.
        camera_names: the cameras' names (``left`` and ``right`` hold the first two's points,
            whatever their names); default ``["left", "right"]``.
        more: (n_samples, n_markers, 2) points of the cameras after the first two, by name.
    """

    image_size: tuple[int, int]
    q: np.ndarray
    joint: np.ndarray
    left: np.ndarray
    right: np.ndarray
    reference_q: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    joint_types: list[str] | None = None
    camera_names: list[str] = field(default_factory=lambda: ["left", "right"])
    more: dict[str, np.ndarray] = field(default_factory=dict)

    def points(self, name: str) -> np.ndarray:
        """(n_samples, n_markers, 2) points of the camera ``name``."""
        if name not in self.camera_names:
            raise ValueError(f"no camera {name!r} in the trial data (it has {', '.join(self.camera_names)})")
        i = self.camera_names.index(name)
        return self.left if i == 0 else self.right if i == 1 else self.more[name]

    def types(self) -> list[str]:
        """The joint types, all revolute unless given."""
        return list(self.joint_types) if self.joint_types is not None else ["revolute"] * self.n_joints

    @property
    def n_samples(self) -> int:
        return int(self.q.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.q.shape[1])

    @property
    def n_markers(self) -> int:
        return int(self.left.shape[1])

    def visible(self) -> np.ndarray:
        """(n_samples, n_markers) bool: marker seen in both images."""
        return np.isfinite(self.left).all(-1) & np.isfinite(self.right).all(-1)

    def infer_reference_q(self) -> np.ndarray:
        """(n_joints,) reference configuration: given, or the median of the trial samples.

        In a trial motion of joint i, every joint but i sits at the reference, so the per-joint
        median over the trial samples of other joints recovers it.
        """
        if self.reference_q is not None:
            return np.asarray(self.reference_q, dtype=float)
        ref = np.zeros(self.n_joints)
        for j in range(self.n_joints):
            others = (self.joint >= 0) & (self.joint != j)
            rows = self.q[others, j] if others.any() else self.q[:, j]
            ref[j] = np.median(rows)
        return ref
