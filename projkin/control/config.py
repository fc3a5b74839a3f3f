"""The servo's settings (`ServoConfig`) and its answer per period (`ServoCommand`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAIN_MODES = ("adaptive", "constant")
# "planned": the model law goes straight to its verified goal at the robot's limits (below).
SERVO_GAIN_MODES = ("planned",) + GAIN_MODES
# Near the target — below this RMS image error, or 3× the error no motion removes (the noise) —
# the planned gain is λ₀ again and steps are line-searched: the goal there is mostly noise.
PLANNED_NEAR_PX = 1.0
LAWS = ("model", "jacobian")


@dataclass
class ServoConfig:
    """Control-law settings.

    Attributes:
        gain: "planned" (default) — the model law moves straight (in joint space) to the
            configuration its image-space IK verified for the measured error, as fast as
            ``max_qdot`` and ``max_qddot`` allow: the dominant joint at the speed limit, every
            joint arriving together, the last period landing on the goal (λ = 1/dt within the
            limits), no line search that could drop a verified goal; eq 25 and fallback steps
            use the adaptive gain. "adaptive" — λ(x) = (λ₀ - λ∞) exp(-λ'₀ x / (λ₀ - λ∞)) + λ∞
            with x the RMS pixel error (large gain near the target, gentler far away; the
            paper's Fig 6); "constant" — λ = lam.
        lam: constant gain (1/s).
        lam_0, lam_inf, lam_slope: adaptive gain at zero error (1/s), at large error (1/s), and
            its slope at zero (1/s per px). λ₀ is also the planned gain's once near the target:
            4 (λ·dt = 0.4) averages the image noise over a few periods — 0.043 px final error
            at σ = 0.1 px against 0.070 with 8, at the same speed to 0.2 px.
        dt: control period (s); lam·dt near 1 is deadbeat, above 2 unstable.
        max_qdot: joint-speed limit (rad/s), enforced by scaling the whole command.
        max_qddot: joint-acceleration limit (rad/s²) of the planned motion, or None: the
            command changes by at most ``max_qddot · dt`` per joint and period, and slows down
            in time to stop on the goal.
        tol_px: convergence threshold on the RMS pixel error.
        damping_threshold: relative singular value below which damping starts.
        min_markers: fewest markers that must be seen in each camera to move.
        jump_px: a marker image *jumps* when it is more than this (px) off what the model
            expects both ways: its measured motion since the last accepted step against the
            motion the model predicts for the joint readings, and its position against the
            model's prediction at q (before the first step, the latter alone): a mislabelled,
            swapped or gross-outlier blob, not a move of the arm. A clean image after a
            corrupted one agrees with the absolute prediction, so a bad reference cannot latch
            the servo. Jumping images are left out of that period.
        max_ignored: at most this many jumping images per camera are left out while the servo
            goes on with the rest (if ≥ min_markers remain); with more, or too few left, it
            stops with zero velocity and says why, until the images agree with the model again
            (or `Servo.accept_images()` is called). 0: stop on any jump.
        q_lower, q_upper: optional (n,) joint limits; the command never leaves them in one step.
        line_search: shrink a step that the model predicts would increase the image error.
        law: "model" — each period, move towards the configuration that the projective model
            predicts for the measured error (image-space inverse kinematics, warm-started);
            "jacobian" — the paper's linear law q̇ = -λ J⁺ (s - s*) (eq 25). Both close the loop
            on the measured images; "model" falls back to "jacobian" when its solve fails.
        ik_iterations: iteration cap of the inverse-kinematics solve of the "model" law.
        ik_accept_px: a cold solve ending above this error counts as a local minimum and is
            retried from random starts (a cold solve also explores a few random starts when it
            is below, and keeps the lowest-error solution: a look-alike configuration can sit
            below this threshold); a warm solve falls back to the linear law when it ends
            above this, 3× the part of the measured error no motion removes to first order
            (noise, model error) and half the current error.
        seed: seed of those random starts (the servo is deterministic for given inputs).
        latency_periods: the robot's command latency in periods when known; None (default)
            measures how the arm responds to the commands from the joint readings
            (`projkin.control.latency.MotionResponse`). Either way each step is planned from where the
            arm will be once the commands already sent have acted.
        posture: optional (n,) preferred configuration: a redundant arm's goal is the solution
            nearest it (a secondary task in the null space); None: the solution nearest the
            current reading (least joint motion).
        image_margin_px: a step must keep every seen marker this far inside both images
            (predicted by the model); steps that would not
            are replaced by a constrained least-squares step (SLSQP) that keeps them inside.
        keep_in_view: apply that check (False: the step alone decides, as before).
        recover: when too few markers are seen, move back along the path to the last
            configuration where all were seen (instead of holding still).
        exposure_s: the cameras' exposure time (s), when known: a line without ``t_image`` was
            exposed over the ``exposure_s`` before its reading, so its images show the arm at
            ``t - exposure_s / 2`` (mid-exposure), and the servo plans from the configuration
            there (`projkin.control.image_speed.ReadingHistory`) instead of from the later reading.
        max_image_speed_px: the fastest any marker's image may move per period (px, predicted
            by the model for the command), or None (default): learned from the images — markers
            lost while moving fast lower it (`projkin.control.image_speed.ImageSpeedLimit`), so a servo
            whose images blur past detection at full speed slows down to what they survive. On
            sharp images nothing is lost and the plant's own bound (``max_qdot``) rules.
        learn_image_speed: learn that limit when none is told (False: never limit).
        learn_image_lag: when a line gives no ``t_image`` and no ``exposure_s`` is set, learn
            how far behind its reading an image shows the arm (a blurred image shows the plate
            mid-exposure; `projkin.control.image_speed.ImageLag`) and plan from there.
        bridge_periods, bridge_px: a marker lost at speed for at most ``bridge_periods`` periods
            plus the command latency (measured or told: a slowed-down command shows in the images
            that much later), whose model image moved at most ``bridge_px`` since its last
            detection, is predicted from the joint reading by the model
            (`projkin.control.image_speed.LostMarkers`) instead of ending the motion (0: no bridging).
        settle_periods, settle_px: the settle after the measured error first falls below
            ``tol_px`` (`Servo._settle_step`): up to ``settle_periods`` more periods that servo
            on the running mean of the measured errors (each moved by the model to the current
            reading) instead of the last noisy one, so the pose becomes the average of k
            measurements (noise σ/√k). Converged once the part of that mean that motion can
            remove and its predicted noise are both below ``settle_px`` (px RMS), or after
            ``settle_periods``. A noise-free image converges at once, as without the settle; at
            σ = 0.1 px it takes about 8 periods and leaves about a third of the error (docs/servo.md, "The settle";
            benchmarks/settle.py). ``settle_periods = 0``: converged at the first measurement
            below ``tol_px``. Once settled, the servo holds still and stays converged while the
            measured error stays below 2 × ``tol_px``.
    """

    gain: str = "planned"
    lam: float = 1.0
    lam_0: float = 4.0
    lam_inf: float = 2.5
    lam_slope: float = 0.5
    dt: float = 0.1
    max_qdot: float = 1.0
    max_qddot: float | None = None
    tol_px: float = 0.25
    damping_threshold: float = 1e-3
    min_markers: int = 3
    jump_px: float = 20.0
    max_ignored: int = 1
    q_lower: np.ndarray | None = None
    q_upper: np.ndarray | None = None
    line_search: bool = True
    law: str = "model"
    ik_iterations: int = 30
    ik_accept_px: float = 2.0
    seed: int = 0
    latency_periods: int | None = None
    posture: np.ndarray | None = None
    image_margin_px: float = 2.0
    keep_in_view: bool = True
    recover: bool = True
    settle_periods: int = 20
    settle_px: float = 0.03
    exposure_s: float | None = None
    max_image_speed_px: float | None = None
    learn_image_speed: bool = True
    learn_image_lag: bool = True
    bridge_periods: int = 4
    bridge_px: float = 300.0

    def __post_init__(self):
        if self.latency_periods is not None and (
            int(self.latency_periods) != self.latency_periods or not 0 <= self.latency_periods <= 10
        ):
            raise ValueError(f"latency_periods: must be an integer from 0 to 10, got {self.latency_periods!r}")
        if self.law not in LAWS:
            raise ValueError(f"law: expected one of {LAWS}, got {self.law!r}")
        if self.gain not in SERVO_GAIN_MODES:
            raise ValueError(f"gain: expected one of {SERVO_GAIN_MODES}, got {self.gain!r}")
        if self.max_qddot is not None and not (np.isfinite(self.max_qddot) and self.max_qddot > 0):
            raise ValueError(f"max_qddot: must be a positive number or None, got {self.max_qddot!r}")
        for name in ("lam", "lam_0", "lam_inf", "dt", "max_qdot", "tol_px"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a positive number, got {v}")
        if self.lam_slope < 0 or self.lam_0 < self.lam_inf:
            raise ValueError("adaptive gain needs lam_0 ≥ lam_inf and lam_slope ≥ 0")
        if not (np.isfinite(self.jump_px) and self.jump_px > 0):
            raise ValueError(f"jump_px: must be a positive number, got {self.jump_px}")
        if int(self.max_ignored) != self.max_ignored or self.max_ignored < 0:
            raise ValueError(f"max_ignored: must be a non-negative integer, got {self.max_ignored}")
        if self.posture is not None:
            self.posture = np.asarray(self.posture, dtype=float)
            if self.posture.ndim != 1 or not np.isfinite(self.posture).all():
                raise ValueError("posture: expected a vector of finite joint readings")
        if not (np.isfinite(self.image_margin_px) and self.image_margin_px >= 0):
            raise ValueError(f"image_margin_px: must be a non-negative number, got {self.image_margin_px}")
        if int(self.settle_periods) != self.settle_periods or not 0 <= self.settle_periods <= 1000:
            raise ValueError(f"settle_periods: must be an integer from 0 to 1000, got {self.settle_periods!r}")
        if not (np.isfinite(self.settle_px) and self.settle_px > 0):
            raise ValueError(f"settle_px: must be a positive number, got {self.settle_px}")
        if self.exposure_s is not None and not (np.isfinite(self.exposure_s) and 0 <= self.exposure_s <= 1.0):
            raise ValueError(f"exposure_s: must be a number of seconds from 0 to 1, got {self.exposure_s!r}")
        if self.max_image_speed_px is not None and not (
            np.isfinite(self.max_image_speed_px) and self.max_image_speed_px > 0
        ):
            raise ValueError(f"max_image_speed_px: must be a positive number, got {self.max_image_speed_px!r}")
        if int(self.bridge_periods) != self.bridge_periods or not 0 <= self.bridge_periods <= 10:
            raise ValueError(f"bridge_periods: must be an integer from 0 to 10, got {self.bridge_periods!r}")
        if not (np.isfinite(self.bridge_px) and self.bridge_px >= 0):
            raise ValueError(f"bridge_px: must be a non-negative number, got {self.bridge_px!r}")

    def gain_at(self, error_px: float) -> float:
        """λ for an RMS image error in pixels."""
        if self.gain == "constant":
            return self.lam
        span = self.lam_0 - self.lam_inf
        if span <= 0:
            return self.lam_inf
        return span * float(np.exp(-self.lam_slope * error_px / span)) + self.lam_inf


@dataclass
class ServoCommand:
    """One servo step's output: joint velocity (n,), RMS pixel error, status."""

    qdot: np.ndarray
    error_px: float
    converged: bool
    cond: float = float("nan")
    reason: str = ""
    gain: float = 0.0
    n_visible: tuple[int, int] = (0, 0)
    bridged: int = 0  # marker images predicted by the model over a short loss (counted in n_visible)
    image_speed_px: float = float("inf")  # the image-speed limit in force (px per period)
