"""A plant with dynamics: the arm's rigid-body dynamics under per-joint velocity loops.

What a real arm does with a joint-velocity command, as far as a visual servo sees it:

- the command reaches the drives ``latency_periods`` control periods late (bus, trajectory
  generator), and is held for one period;
- each joint's drive runs a PI velocity loop on torque at ``physics_rate_hz`` (with gravity
  feed-forward, as industrial drives have), its torque clipped at the joint's effort limit, its
  velocity reference at ``max_joint_speed``;
- the arm responds with Pinocchio's forward dynamics (ABA, rotor inertias as armature), and stops
  hard at its joint limits;
- encoders are quantised (``encoder_step`` rad), and the cameras expose
  ``capture_offset_s`` before the joint reading is taken.

``DynamicPlant`` has the interface of ``projkin.baselines.ScenePlant`` (``read``, ``command``,
``true_images``, ``q``), so ``projkin.baselines.run_loop`` drives any controller on it. Links
without inertial data (the RX90-like asset, the random arms) get a slender-rod inertia along
the segment to the next joint, so every arm the simulator offers has dynamics.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

if TYPE_CHECKING:
    from projkin.sim.scene import SimScene

# Mass per metre of link and the smallest link mass given to links that have no inertial data.
_ROD_KG_PER_M = 8.0
_MIN_LINK_KG = 0.5


def model_with_inertias(robot, plate_mass: float = 0.3) -> pin.Model:
    """A copy of the robot's Pinocchio model in which every link has a mass.

    Links of zero mass get a rod from their joint to the next joint (to the flange for the last):
    mass ``max(0.5, 8 kg/m · length)``, centre of mass mid-way, isotropic inertia
    ``m (L²/12 + r²/4)`` with r = 4 cm. The marker plate adds ``plate_mass`` kg at the flange.

    Args:
        robot: the simulator's SimRobot (``model``, ``flange_frame_id``).
        plate_mass: kg.

    Returns:
        The new model (the robot's own is not changed).
    """
    model = robot.model.copy()
    data = model.createData()
    q0 = pin.neutral(model)
    pin.framesForwardKinematics(model, data, q0)
    flange = data.oMf[robot.flange_frame_id]
    n = model.njoints - 1
    for j in range(1, model.njoints):
        if model.inertias[j].mass > 1e-9:
            continue
        end = data.oMi[j + 1].translation if j < n else flange.translation
        lever = data.oMi[j].actInv(pin.SE3(np.eye(3), end)).translation  # in joint j's frame
        length = float(np.linalg.norm(lever))
        mass = max(_MIN_LINK_KG, _ROD_KG_PER_M * length)
        inertia = mass * (length**2 / 12.0 + 0.04**2 / 4.0) * np.eye(3)
        model.inertias[j] = pin.Inertia(mass, 0.5 * lever, inertia)
    # The plate, a point mass at the flange origin.
    frame = model.frames[robot.flange_frame_id]
    plate = pin.Inertia(plate_mass, frame.placement.translation, 1e-4 * np.eye(3))
    model.inertias[frame.parentJoint] = model.inertias[frame.parentJoint] + plate
    return model


@dataclass
class DynamicPlant:
    """A ``Plant`` whose arm has dynamics, drive loops, latency and quantised encoders.

    Args:
        scene: the simulator's SimScene (``robot``, ``observe(q, sigma, rng)``).
        q: (n,) start configuration (at rest).
        dt: control period (s).
        sigma: image noise (px per coordinate) of every read.
        max_joint_speed: velocity reference limit of each drive (rad/s).
        latency_periods: control periods between a command and its application (0, 1, 2, ...).
        physics_rate_hz: rate of the drive loops and of the integration.
        bandwidth_hz: velocity-loop bandwidth (default 20 Hz); the PI gains per joint are scaled by that joint's
            inertia at the start configuration (kp = I ω, ki = kp ω / 4).
        armature: rotor inertia of every joint seen through its gears (kg m²).
        gravity_feedforward: drives add the gravity torque g(q), as industrial drives do.
        encoder_step: joint reading resolution (rad); 0 reads exactly.
        capture_offset_s: the images are exposed this long before the joint reading.
        rng: noise generator.
    """

    scene: SimScene
    q: np.ndarray
    dt: float = 0.1
    sigma: float = 0.1
    max_joint_speed: float = 1.0
    latency_periods: int = 1
    physics_rate_hz: float = 1000.0
    bandwidth_hz: float = 20.0
    armature: float = 0.05
    gravity_feedforward: bool = True
    encoder_step: float = 2 * np.pi / 2**17
    capture_offset_s: float = 0.0
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    def __post_init__(self):
        robot = self.scene.robot
        self.q = np.array(robot.check_q(self.q), dtype=float)
        for name in ("dt", "max_joint_speed", "physics_rate_hz", "bandwidth_hz"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.number)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a positive number, got {v!r}")
        for name in ("sigma", "armature", "encoder_step", "capture_offset_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.number)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a non-negative number, got {v!r}")
        if int(self.latency_periods) != self.latency_periods or self.latency_periods < 0:
            raise ValueError(f"latency_periods: must be a non-negative integer, got {self.latency_periods!r}")
        self.latency_periods = int(self.latency_periods)
        if self.capture_offset_s > self.dt:
            raise ValueError(f"capture_offset_s: must not exceed dt = {self.dt}, got {self.capture_offset_s}")
        self.model = model_with_inertias(robot)
        self.model.armature = np.full(self.model.nv, float(self.armature))
        self.data = self.model.createData()
        n = self.q.size
        self.v = np.zeros(n)
        self._lo = np.asarray(robot.q_lower, dtype=float)
        self._hi = np.asarray(robot.q_upper, dtype=float)
        self._effort = np.where(
            np.isfinite(self.model.effortLimit) & (self.model.effortLimit > 0), self.model.effortLimit, 100.0
        ).astype(float)
        inertia = np.diag(pin.crba(self.model, self.data, self.q)).copy()
        w = 2 * np.pi * self.bandwidth_hz
        self._kp = inertia * w
        self._ki = self._kp * w / 4.0
        self._integral = np.zeros(n)
        self._pending: deque[np.ndarray] = deque(np.zeros(n) for _ in range(self.latency_periods))
        self._substeps = max(1, int(round(self.dt * self.physics_rate_hz)))
        self._h = self.dt / self._substeps
        self._history: deque[tuple[float, np.ndarray]] = deque(maxlen=self._substeps + 2)
        self.t = 0.0
        self._history.append((self.t, self.q.copy()))
        self.max_torque_fraction = 0.0  # largest |τ| / effort limit seen (saturation monitor)

    def _q_at(self, t: float) -> np.ndarray:
        """Configuration at time t within the last period (linear between physics steps)."""
        times = np.array([h[0] for h in self._history])
        if t <= times[0]:
            return self._history[0][1].copy()
        k = int(np.searchsorted(times, t))
        if k >= len(times):
            return self._history[-1][1].copy()
        (t0, q0), (t1, q1) = self._history[k - 1], self._history[k]
        a = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        return (1 - a) * q0 + a * q1

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Quantised joint reading and noisy images exposed ``capture_offset_s`` earlier."""
        q_seen = self._q_at(self.t - self.capture_offset_s) if self.capture_offset_s else self.q
        left, right = self.scene.observe(q_seen, self.sigma, self.rng)
        q = self.q if self.encoder_step == 0 else np.round(self.q / self.encoder_step) * self.encoder_step
        return q.copy(), left, right

    def true_images(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free marker images at the current configuration (for scoring)."""
        return self.scene.observe(self.q)

    def command(self, qdot) -> None:
        """Queue the command; run one control period of drive loops and dynamics."""
        qdot = np.asarray(qdot, dtype=float)
        if qdot.shape != self.q.shape or not np.isfinite(qdot).all():
            raise ValueError(f"qdot: expected {self.q.size} finite numbers, got shape {qdot.shape}")
        self._pending.append(qdot.copy())
        v_ref = np.clip(self._pending.popleft(), -self.max_joint_speed, self.max_joint_speed)
        model, data, h = self.model, self.data, self._h
        self._history.clear()
        self._history.append((self.t, self.q.copy()))
        for _ in range(self._substeps):
            err = v_ref - self.v
            tau = self._kp * err + self._ki * self._integral
            if self.gravity_feedforward:
                tau = tau + pin.computeGeneralizedGravity(model, data, self.q)
            clipped = np.clip(tau, -self._effort, self._effort)
            # Anti-windup: integrate only while the drive is not saturated.
            self._integral += np.where(clipped == tau, err * h, 0.0)
            self.max_torque_fraction = max(self.max_torque_fraction, float(np.max(np.abs(clipped) / self._effort)))
            a = pin.aba(model, data, self.q, self.v, clipped)
            self.v = self.v + h * a  # semi-implicit Euler
            q_new = self.q + h * self.v
            hit = (q_new < self._lo) | (q_new > self._hi)  # hard stops
            self.q = np.clip(q_new, self._lo, self._hi)
            self.v[hit] = 0.0
            self._integral[hit] = 0.0
            self.t += h
            self._history.append((self.t, self.q.copy()))
