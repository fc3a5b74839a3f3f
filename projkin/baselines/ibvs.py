"""Calibrated stereo IBVS, as in ViSP / Corke's toolbox (the classical alternative to projkin).

Everything metric is known: each camera's intrinsics K, its pose in the robot base frame, and
the arm's kinematics (URDF/DH). Features are the marker centres in normalised image coordinates
x = K⁻¹ (u, v, 1); their depth Z in each camera comes from triangulating the current stereo
measurement with the calibrated cameras. Per point and camera the interaction matrix

    L(x, y, Z) = [[-1/Z, 0, x/Z, x y, -(1 + x²), y], [0, -1/Z, y/Z, 1 + y², -x y, -x]]

maps the camera's twist to ẋ. The camera is fixed and the markers ride on the flange (eye-to-hand),
so the camera's motion relative to the markers is minus the flange twist taken to the camera:
ẋ = -L · W_c · J_robot(q) q̇, with W_c the twist transform from the flange (base-aligned, from the
metric forward kinematics) to the camera frame. Both cameras' rows are stacked and the control
law is ViSP's q̇ = -λ (L̂ J)⁺ e with the adaptive gain of ``vpAdaptiveGain``. Two variants of
the gain's input x are offered, labelled for what they are: ``gain_input="error"`` takes
x = ‖e‖∞ of the feature error in normalised units (this module's original variant), and
``gain_input="visp"`` takes x = ‖(L̂ J)⁺ e‖∞, as ``vpServo::computeControlLaw`` does
(``e = -lambda(e1) * e1`` with ``e1 = J⁺ e``). The gains λ₀ = 4, λ∞ = 0.4, λ'₀ = 30 are the values
of ViSP's IBVS tutorials, not ``vpAdaptiveGain``'s own defaults (1.666, 0.1666, 1.666).

``Miscalibration`` perturbs the calibration the controller believes in (focal lengths, camera
poses, joint axes), since real calibrations are never exact; the plant stays exact.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from projkin.baselines.common import (
    adaptive_gain,
    check_gains,
    check_limits,
    check_measurement,
    check_targets,
    stop_or_converged,
)
from projkin.baselines.kinematics import MetricKinematics, random_unit, rotation_about, skew
from projkin.control.config import ServoCommand
from projkin.control.law import damped_pinv, image_error
from projkin.control.safety import safe_command
from projkin.geometry.stereo import triangulate

DEPTH_MODES = ("current", "desired")
GAIN_INPUTS = ("error", "visp")


@dataclass
class StereoCalibration:
    """What a calibrated stereo rig knows about its cameras.

    Attributes:
        K: (2, 3, 3) intrinsics (left, right).
        T_base_cam: (2, 4, 4) camera-to-base poses (OpenCV camera frames: z forward, y down).
    """

    K: np.ndarray
    T_base_cam: np.ndarray

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        T = np.asarray(self.T_base_cam, dtype=float)
        if K.shape != (2, 3, 3) or not np.isfinite(K).all():
            raise ValueError(f"K: expected finite (2, 3, 3) intrinsics, got shape {K.shape}")
        if np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0) or not np.allclose(K[:, 2], [0, 0, 1]):
            raise ValueError("K: needs positive focal lengths and last row [0, 0, 1]")
        if T.shape != (2, 4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_base_cam: expected finite (2, 4, 4) poses, got shape {T.shape}")
        for c in range(2):
            R = T[c, :3, :3]
            if not np.allclose(T[c, 3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
                raise ValueError(f"T_base_cam[{c}]: not a rigid transform")
        self.K, self.T_base_cam = K, T

    @classmethod
    def from_rig(cls, rig) -> StereoCalibration:
        """Exact calibration of a rig object with ``K_left, K_right, T_world_left,
        T_world_right`` (the simulator's StereoRig; the robot base is its world frame)."""
        return cls(np.stack([rig.K_left, rig.K_right]), np.stack([rig.T_world_left, rig.T_world_right]))

    @property
    def P(self) -> np.ndarray:
        """(2, 3, 4) camera matrices K [R | t] acting on base-frame points."""
        out = np.empty((2, 3, 4))
        for c in range(2):
            R, C = self.T_base_cam[c, :3, :3], self.T_base_cam[c, :3, 3]
            out[c] = self.K[c] @ np.hstack([R.T, -(R.T @ C)[:, None]])
        return out

    def perturbed(
        self, rng: np.random.Generator, focal_pct: float = 0.0, pos_mm: float = 0.0, rot_deg: float = 0.0
    ) -> StereoCalibration:
        """A miscalibrated copy: each camera's focal length off by ±``focal_pct`` %, its centre
        moved by ``pos_mm`` mm and its orientation turned by ``rot_deg`` degrees (random
        directions)."""
        for name, v in (("focal_pct", focal_pct), ("pos_mm", pos_mm), ("rot_deg", rot_deg)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a non-negative number, got {v!r}")
        K, T = self.K.copy(), self.T_base_cam.copy()
        for c in range(2):
            s = 1.0 + rng.choice([-1.0, 1.0]) * focal_pct / 100.0
            K[c, 0, :2] *= s  # fx (and skew) and fy scale together: a zoom error
            K[c, 1, 1] *= s
            T[c, :3, :3] = rotation_about(random_unit(rng), np.deg2rad(rot_deg)) @ T[c, :3, :3]
            T[c, :3, 3] += 1e-3 * pos_mm * random_unit(rng)
        return StereoCalibration(K, T)


@dataclass(frozen=True)
class Miscalibration:
    """Errors of the calibration an IBVS believes in (magnitudes; directions/signs drawn from
    ``seed``).

    Attributes:
        focal_pct: focal-length error of each camera, percent.
        cam_pos_mm, cam_rot_deg: error of each camera's pose in the robot base frame.
        dh_mm, dh_deg: kinematic (DH/URDF) error — every joint axis shifted by dh_mm and tilted
            by dh_deg, every joint zero off by dh_deg, the flange moved and turned likewise.
        seed: seed of the random directions and signs.
    """

    focal_pct: float = 0.0
    cam_pos_mm: float = 0.0
    cam_rot_deg: float = 0.0
    dh_mm: float = 0.0
    dh_deg: float = 0.0
    seed: int = 0

    def __post_init__(self):
        for name in ("focal_pct", "cam_pos_mm", "cam_rot_deg", "dh_mm", "dh_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.number)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"miscalibration {name}: must be a non-negative number, got {v!r}")
        if self.focal_pct >= 100:
            raise ValueError(f"miscalibration focal_pct: must be below 100, got {self.focal_pct!r}")

    @property
    def exact(self) -> bool:
        return not any((self.focal_pct, self.cam_pos_mm, self.cam_rot_deg, self.dh_mm, self.dh_deg))

    def apply(
        self, calibration: StereoCalibration, kinematics: MetricKinematics
    ) -> tuple[StereoCalibration, MetricKinematics]:
        """The perturbed (calibration, kinematics); unchanged objects when exact."""
        if self.exact:
            return calibration, kinematics
        rng = np.random.default_rng(self.seed)
        cal = calibration.perturbed(rng, self.focal_pct, self.cam_pos_mm, self.cam_rot_deg)
        kin = kinematics.perturbed(rng, self.dh_mm, self.dh_deg)
        return cal, kin

    def label(self) -> str:
        """Short human-readable description, e.g. "f ±1%, camera 5 mm/0.5°"."""
        parts = []
        if self.focal_pct:
            parts.append(f"f ±{self.focal_pct:g}%")
        if self.cam_pos_mm or self.cam_rot_deg:
            parts.append(f"camera {self.cam_pos_mm:g} mm/{self.cam_rot_deg:g}°")
        if self.dh_mm or self.dh_deg:
            parts.append(f"DH {self.dh_mm:g} mm/{self.dh_deg:g}°")
        return ", ".join(parts) if parts else "exact"


def scene_calibration(
    scene, miscalibration: Miscalibration | None = None
) -> tuple[StereoCalibration, MetricKinematics]:
    """What a calibrated system knows of a simulated scene: its stereo calibration and metric
    kinematics (``scene.rig``, ``scene.robot``), perturbed by ``miscalibration`` when given."""
    cal = StereoCalibration.from_rig(scene.rig)
    kin = MetricKinematics.from_robot(scene.robot)
    if miscalibration is not None:
        if not isinstance(miscalibration, Miscalibration):
            raise ValueError("miscalibration: expected a Miscalibration")
        cal, kin = miscalibration.apply(cal, kin)
    return cal, kin


@dataclass
class IBVSConfig:
    """Control-law settings of the calibrated IBVS (gains of ViSP's IBVS tutorials).

    Attributes:
        gain: "adaptive" (vpAdaptiveGain) or "constant" (λ = lam).
        gain_input: what the adaptive gain is evaluated on: "error" — ‖e‖∞ of the normalised
            feature error; "visp" — ‖J⁺e‖∞ (rad/s per unit gain), as ViSP's vpServo does.
        lam: constant gain (1/s).
        lam_0, lam_inf, lam_slope: adaptive gain at zero error, at infinity, slope at zero
            (per normalised image unit).
        dt: control period (s).
        max_qdot: joint-speed limit (rad/s), by scaling the whole command.
        tol_px: convergence threshold on the RMS pixel error (same measure as projkin's Servo).
        damping_threshold: relative singular value below which the pseudo-inverse is damped.
        min_markers: fewest markers with a usable feature that each camera must see.
        depth: "current" — Z from triangulating the current measurement (classic L(s, Z));
            "desired" — Z of the target, triangulated once (L(s*, Z*)).
        q_lower, q_upper: optional (n,) joint limits the command never leaves in one period.
    """

    gain: str = "adaptive"
    lam: float = 0.5
    lam_0: float = 4.0
    lam_inf: float = 0.4
    lam_slope: float = 30.0
    dt: float = 0.1
    max_qdot: float = 1.0
    tol_px: float = 0.25
    damping_threshold: float = 1e-3
    min_markers: int = 3
    depth: str = "current"
    gain_input: str = "error"
    q_lower: np.ndarray | None = None
    q_upper: np.ndarray | None = None

    def __post_init__(self):
        check_gains(self)
        if self.depth not in DEPTH_MODES:
            raise ValueError(f"depth: expected one of {DEPTH_MODES}, got {self.depth!r}")
        if self.gain_input not in GAIN_INPUTS:
            raise ValueError(f"gain_input: expected one of {GAIN_INPUTS}, got {self.gain_input!r}")
        self.q_lower, self.q_upper = check_limits(self.q_lower, self.q_upper)

    def gain_at(self, x: float) -> float:
        """λ for the gain's input x (see ``gain_input``)."""
        if self.gain == "constant":
            return self.lam
        return adaptive_gain(x, self.lam_0, self.lam_inf, self.lam_slope)


def interaction_matrix(x: np.ndarray, y: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """(N, 2, 6) interaction matrices of points (normalised x, y, depth Z), camera twist (v, ω)."""
    N = x.shape[0]
    L = np.zeros((N, 2, 6))
    iz = 1.0 / Z
    L[:, 0, 0] = -iz
    L[:, 0, 2] = x * iz
    L[:, 0, 3] = x * y
    L[:, 0, 4] = -(1.0 + x * x)
    L[:, 0, 5] = y
    L[:, 1, 1] = -iz
    L[:, 1, 2] = y * iz
    L[:, 1, 3] = 1.0 + y * y
    L[:, 1, 4] = -x * y
    L[:, 1, 5] = -x
    return L


@dataclass
class CalibratedIBVS:
    """Calibrated stereo IBVS towards image targets.

    Args:
        calibration: the cameras the controller believes in (intrinsics, camera-to-base poses).
        kinematics: the arm's metric kinematics it believes in.
        target_left, target_right: (M, 2) target pixels (NaN for markers without a target).
        config: control-law settings.

    ``step(q, left, right) -> ServoCommand``, as ``projkin.control.servo.Servo``.
    """

    calibration: StereoCalibration
    kinematics: MetricKinematics
    target_left: np.ndarray
    target_right: np.ndarray
    config: IBVSConfig = field(default_factory=IBVSConfig)
    iteration: int = 0
    name: str = "calibrated IBVS"

    def __post_init__(self):
        if not isinstance(self.calibration, StereoCalibration):
            raise ValueError("calibration: expected a StereoCalibration")
        if not isinstance(self.kinematics, MetricKinematics):
            raise ValueError("kinematics: expected a MetricKinematics")
        if not isinstance(self.config, IBVSConfig):
            raise ValueError("config: expected an IBVSConfig")
        self.target_left, self.target_right = check_targets(self.target_left, self.target_right)
        n = self.kinematics.n_joints
        self.config.q_lower, self.config.q_upper = check_limits(self.config.q_lower, self.config.q_upper, n)
        self._P = self.calibration.P
        self._Kinv = np.linalg.inv(self.calibration.K)
        self._x_star = self._normalise(np.stack([self.target_left, self.target_right]))
        self._Z_star = self._depths(self.target_left, self.target_right)

    @classmethod
    def from_scene(
        cls,
        scene,
        target_left,
        target_right,
        config: IBVSConfig | None = None,
        miscalibration: Miscalibration | None = None,
        **kw,
    ) -> CalibratedIBVS:
        """IBVS with the (optionally miscalibrated) calibration of a simulated scene.

        ``scene`` needs ``rig`` (K_left, K_right, T_world_left, T_world_right) and ``robot``
        (n_joints, joint_axes(q), T_world_flange(q)) — the simulator's SimScene.
        """
        cal, kin = scene_calibration(scene, miscalibration)
        return cls(cal, kin, target_left, target_right, IBVSConfig() if config is None else config, **kw)

    @property
    def n_markers(self) -> int:
        return int(self.target_left.shape[0])

    def _normalise(self, px: np.ndarray) -> np.ndarray:
        """(2, M, 2) pixels → normalised image coordinates with the calibrated K."""
        h = np.concatenate([px, np.ones(px.shape[:-1] + (1,))], axis=-1)
        x = np.einsum("cij,cmj->cmi", self._Kinv, h)
        return x[..., :2] / x[..., 2:]

    def _depths(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(2, M) depth of each marker in each camera from stereo triangulation (NaN if unseen)."""
        both = np.isfinite(left).all(-1) & np.isfinite(right).all(-1)
        Z = np.full((2, left.shape[0]), np.nan)
        if not both.any():
            return Z
        X = triangulate(self._P[0], self._P[1], left[both], right[both])
        with np.errstate(divide="ignore", invalid="ignore"):
            Xw = X[:, :3] / X[:, 3:]
        for c in range(2):
            T = self.calibration.T_base_cam[c]
            Zc = (Xw - T[:3, 3]) @ T[:3, 2]  # depth along the optical axis
            Z[c, both] = np.where(np.isfinite(Zc) & (Zc > 1e-6), Zc, np.nan)
        return Z

    def feature_jacobian(self, q: np.ndarray, x: np.ndarray, Z: np.ndarray, used: np.ndarray) -> np.ndarray:
        """(2, M, 2, n) d(normalised feature)/dq (rows outside ``used`` are zero).

        Args:
            x: (2, M, 2) normalised features; Z: (2, M) depths; used: (2, M) bool.
        """
        kin = self.kinematics
        J_robot = kin.flange_jacobian(q)  # (6, n): flange linear velocity; angular velocity
        p_f = kin.forward(q)[:3, 3]
        n = kin.n_joints
        out = np.zeros((2, self.n_markers, 2, n))
        for c in range(2):
            if not used[c].any():
                continue
            T = self.calibration.T_base_cam[c]
            R_cb = T[:3, :3].T
            # Flange twist (base-aligned, at p_f) → twist of the marker body at the camera
            # centre, in camera coordinates.
            W = np.zeros((6, 6))
            W[:3, :3] = R_cb
            W[:3, 3:] = -R_cb @ skew(T[:3, 3] - p_f)
            W[3:, 3:] = R_cb
            L = interaction_matrix(x[c, used[c], 0], x[c, used[c], 1], Z[c, used[c]])
            out[c, used[c]] = -np.einsum("mij,jk->mik", L, W @ J_robot)
        return out

    def step(self, q, left, right) -> ServoCommand:
        """One control step from the joint reading q (n,) and the measured images (M, 2) each."""
        cfg = self.config
        n, M = self.kinematics.n_joints, self.n_markers
        q, left, right = check_measurement(q, left, right, n, M)
        self.iteration += 1
        _, seen, rms = image_error(left, right, self.target_left, self.target_right)
        Z = self._depths(left, right) if cfg.depth == "current" else self._Z_star.copy()
        if cfg.depth == "current":  # a marker seen in one camera only: fall back to Z*
            Z = np.where(np.isfinite(Z), Z, self._Z_star)
        used = seen & np.isfinite(Z)
        n_vis = (int(used[0].sum()), int(used[1].sum()))
        done = stop_or_converged(n_vis, rms, n, cfg.min_markers, cfg.tol_px)
        if done is not None:
            return done
        x = self._normalise(np.stack([left, right]))
        e = (x - self._x_star)[used].reshape(-1)
        J = self.feature_jacobian(q, x, Z, used)[used].reshape(-1, n)
        J_pinv, cond = damped_pinv(J, cfg.damping_threshold)
        e1 = J_pinv @ e
        lam = cfg.gain_at(float(np.max(np.abs(e1 if cfg.gain_input == "visp" else e))))
        # Limits first, the speed cap last (projkin.control.safety.safe_command).
        qdot = safe_command(q, -lam * e1, cfg.dt, cfg.max_qdot, cfg.q_lower, cfg.q_upper)
        return ServoCommand(qdot, rms, False, cond=cond, reason="servoing", gain=lam, n_visible=n_vis)
