"""Image-based visual servo on the projective motor–image Jacobian (eq 25).

q̇ = -λ J⁺ (s - s*), with J from the model at the current joint reading, a constant or
error-dependent gain, a damped pseudo-inverse near singularities, a joint-velocity limit and a
safe stop when too few markers are visible. Targets outside an image are refused; the step keeps
every seen marker inside both images (the model predicts where they go); when markers are lost
the arm moves back along its own path to where they were seen; on a redundant arm the goal
configuration is the one nearest the current reading (least joint motion) or a preferred posture.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from projkin.geometry.jacobian import image_jacobian_of
from projkin.control.image_ik import RIGID_DOF, nearest_solution, solve_image_ik, solve_image_ik_multistart
from projkin.geometry.camera import lenses_of
from projkin.control.image_speed import ImageLag, ImageSpeedLimit, LostMarkers, ReadingHistory
from projkin.control.latency import MotionResponse
from projkin.geometry.kinematics import chain_constants, predict
from projkin.model import ProjectiveModel
from projkin.threads import single_threaded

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
            σ = 0.1 px it takes about 8 periods and leaves about a third of the error (docs/api.md,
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
                int(self.latency_periods) != self.latency_periods or not 0 <= self.latency_periods <= 10):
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
                np.isfinite(self.max_image_speed_px) and self.max_image_speed_px > 0):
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


def damped_pinv(J: np.ndarray, threshold: float = 1e-3, max_rank: int | None = None) -> tuple[np.ndarray, float]:
    """Damped least-squares pseudo-inverse of J (r, n) and its condition number.

    Damping μ² = (1 - (σ_min / ε)²) (ε)² rises smoothly once σ_min falls below ε = threshold·σ_max,
    so the command stays bounded through singularities and equals J⁺ away from them. With
    ``max_rank``, directions beyond the first max_rank are left out (a redundant arm's
    self-motion, which the images do not see: no motion along it for image noise).
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    if s.size == 0 or s[0] <= 0:
        return np.zeros(J.shape[::-1]), float("inf")
    eps = threshold * s[0]
    mu2 = 0.0 if s[-1] >= eps else (1.0 - (s[-1] / eps) ** 2) * eps**2
    inv = s / (s**2 + mu2)
    if max_rank is not None:
        inv[max_rank:] = 0.0
    return (Vt.T * inv) @ U.T, float(s[0] / max(s[-1], 1e-300))


def _shrunk_pinv(J: np.ndarray, e: np.ndarray, var: float, J_pinv: np.ndarray) -> np.ndarray:
    """J_pinv (n, r) with each image direction of J (r, n) weighted by how far the error e (r,)
    along it stands above its noise variance var (px²): w = max(0, 1 - var / c²), c = uᵀe.

    Near a singularity a weakly seen direction turns noise-level pixels into long joint motions
    (a 0.18 px mean moved a wrist 0.14 rad); a direction where the mean is no larger than its
    noise is left alone, one where it clearly stands out is corrected in full.
    """
    U, _, _ = np.linalg.svd(J, full_matrices=False)
    k = min(U.shape[1], RIGID_DOF)
    U = U[:, :k]
    c = U.T @ e
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(c * c > 0, np.clip(1.0 - var / (c * c), 0.0, 1.0), 0.0)
    return J_pinv @ (U * w) @ U.T


def outside_images(points: np.ndarray, image_size, margin: float = 0.0) -> np.ndarray:
    """(2, M) bool: finite points (2, M, 2) outside their (width, height) image (pixel centres
    from (0, 0) to (w - 1, h - 1), half a pixel of border allowed), or within margin px of it."""
    w, h = image_size
    p = np.asarray(points, dtype=float)
    lo = margin - 0.5
    with np.errstate(invalid="ignore"):
        out = (p[..., 0] < lo) | (p[..., 0] > w - 1 - lo) | (p[..., 1] < lo) | (p[..., 1] > h - 1 - lo)
    return out & np.isfinite(p).all(-1)


def target_refusal(targets: np.ndarray, image_size, min_markers: int = 3, margin: float = 0.0) -> str | None:
    """Why the cameras cannot see an image target, in words; None when they can.

    The servo's own check (`Servo` refuses such targets): every target point inside its image
    (`outside_images`, ``margin`` px from the border) and ``min_markers`` targets in each image.

    Args:
        targets: (2, M, 2) target pixels in the left and right images, NaN for no target.
        image_size: (width, height).
        min_markers: targets needed in each image.
        margin: points closer than this (px) to an image border count as outside.
    """
    targets = np.asarray(targets, dtype=float)
    if targets.ndim != 3 or targets.shape[0] != 2 or targets.shape[2] != 2:
        raise ValueError(f"targets: expected shape (2, M, 2), got {targets.shape}")
    out = outside_images(targets, image_size, margin)
    if out.any():
        c, m = (int(v[0]) for v in np.nonzero(out))
        p = targets[c, m]
        w, h = image_size
        where = f"the {w}x{h} image" + (f" (or within {margin:g} px of its border)" if margin > 0 else "")
        return (f"target_{('left', 'right')[c]}: marker {m} at ({p[0]:.1f}, {p[1]:.1f}) is outside {where}: "
                f"that camera cannot see it ({int(out.sum())} target point(s) outside)")
    n_tl, n_tr = (int(np.isfinite(t).all(-1).sum()) for t in targets)
    if min(n_tl, n_tr) < min_markers:
        return (f"targets: {n_tl} left and {n_tr} right marker targets; the servo needs at least "
                f"{min_markers} in each image")
    return None


def image_error(
    left: np.ndarray, right: np.ndarray, target_left: np.ndarray, target_right: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Error vector of the markers seen in both the measurement and the target.

    Returns:
        e: (2, M, 2) s - s*, NaN rows where unusable.
        used: (2, M) bool.
        rms: RMS Euclidean pixel error over the used marker images.
    """
    s = np.stack([left, right])
    s_star = np.stack([target_left, target_right])
    e = s - s_star
    used = np.isfinite(e).all(-1)
    rms = float(np.sqrt(np.mean(np.sum(e[used] ** 2, axis=-1)))) if used.any() else float("nan")
    return e, used, rms


@dataclass
class Servo:
    """A visual servo towards image targets, on a projective kinematic model.

    Args:
        model: the fitted model.
        target_left, target_right: (M, 2) target pixels (NaN for markers without a target).
        config: control-law settings.
    """

    model: ProjectiveModel
    target_left: np.ndarray
    target_right: np.ndarray
    config: ServoConfig = field(default_factory=ServoConfig)
    iteration: int = 0
    last_error_px: float = float("nan")
    _q_goal: np.ndarray | None = field(default=None, repr=False)
    _last: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _accept_next: bool = field(default=False, repr=False)
    _response: MotionResponse | None = field(default=None, repr=False)
    _path: list = field(default_factory=list, repr=False)
    _settle: list = field(default_factory=list, repr=False)  # (q, e, ŝ(q)) of each settle period
    _settled: bool = field(default=False, repr=False)
    _goal_images: tuple | None = field(default=None, repr=False)
    _next_images: tuple | None = field(default=None, repr=False)
    _q_read: np.ndarray | None = field(default=None, repr=False)  # this period's joint reading
    _clock: float | None = field(default=None, repr=False)

    def __post_init__(self):
        cfg = self.config
        self._response = MotionResponse(cfg.dt, fixed_lag=cfg.latency_periods)
        self._history = ReadingHistory()
        self._speed = ImageSpeedLimit(fixed_px=cfg.max_image_speed_px, learn=cfg.learn_image_speed)
        self._bridge = LostMarkers(cfg.bridge_periods, cfg.bridge_px)
        self._lag = ImageLag()
        self._seen_before: np.ndarray | None = None  # (2, M) detected (or bridged) last period
        self._q_read_before: np.ndarray | None = None  # the last period's reading
        M = self.model.n_markers
        self.target_left = np.asarray(self.target_left, dtype=float)
        self.target_right = np.asarray(self.target_right, dtype=float)
        for name, t in (("target_left", self.target_left), ("target_right", self.target_right)):
            if t.shape != (M, 2):
                raise ValueError(f"{name}: expected shape ({M}, 2), got {t.shape}")
            if np.isinf(t).any():
                raise ValueError(f"{name}: contains inf")
        if (np.isfinite(self.target_left).all(-1) & np.isfinite(self.target_right).all(-1)).sum() < 1:
            raise ValueError("targets: no marker has a target in either image")
        refusal = target_refusal(np.stack([self.target_left, self.target_right]), self.model.image_size,
                                 self.config.min_markers)
        if refusal is not None:
            raise ValueError(refusal)
        if self.config.posture is not None and self.config.posture.shape != (self.model.n_joints,):
            raise ValueError(f"posture: expected {self.model.n_joints} joint readings, got {self.config.posture.shape}")
        # A model with a lens model works on pinhole points inside: targets and measurements are
        # undistorted on the way in (docs/method.md §10).
        self._lenses = lenses_of(self.model)
        if self._lenses is not None:
            self.target_left = self._lenses.left.undistort(self.target_left)
            self.target_right = self._lenses.right.undistort(self.target_right)

    @single_threaded  # BLAS threads limited at run time, whatever the import order
    def step(self, q: np.ndarray, left: np.ndarray, right: np.ndarray, t: float | None = None,
             t_image: float | None = None) -> ServoCommand:
        """One control step from the joint reading q (n,) and measured images (M, 2) each.

        Args:
            q: (n,) joint reading.
            left, right: (M, 2) measured marker images, NaN for lost markers.
            t: the reading's time (s); None: the last one plus ``dt``.
            t_image: when the images were exposed (s, mid-exposure; at most ``t``); None: ``t``,
                or ``t - exposure_s / 2`` with a known exposure. The servo plans from the
                configuration at that time (the readings interpolated), so blur lag and latency
                do not turn into overshoot.
        """
        q = np.asarray(q, dtype=float)
        t_read = self._check_times(t, t_image)
        cmd = self._step(q, left, right, t_read, t_image)
        self._response.record(q, cmd.qdot)  # how the arm follows its commands (latency)
        return cmd

    def hold(self) -> None:
        """The robot was told to stop by an answer that is not a step (a line the servo could
        not use): a zero command at the last reading, so the motion still in flight is known."""
        if self._q_read is not None:
            self._response.record(self._q_read, np.zeros_like(self._q_read))

    def _check_times(self, t, t_image) -> float:
        """The reading's time on the servo's clock (the last plus dt when not given)."""
        for name, v in (("t", t), ("t_image", t_image)):
            if v is not None and not (isinstance(v, (int, float, np.number)) and not isinstance(v, bool)
                                      and np.isfinite(v)):
                raise ValueError(f"{name}: expected a finite time in seconds, got {v!r}")
        if t is not None:
            t_read = float(t)
        else:
            t_read = 0.0 if self._clock is None else self._clock + self.config.dt
        if t_image is not None and t is not None and t_image > t_read + 1e-9:
            raise ValueError(f"t_image: {t_image!r} is after the reading's t = {t_read!r} "
                             "(images are exposed before their joint reading is served)")
        return t_read

    def _ahead(self, q: np.ndarray) -> np.ndarray:
        """Where the arm will be when the next command acts: the reading plus the motion still
        in flight (``q``: the reading, the configuration the images show, or a goal on the way)."""
        reading = q if self._q_read is None else self._q_read
        flight = self._response.in_flight(reading)
        return reading + flight if flight.shape == reading.shape else q

    def _step(self, q: np.ndarray, left: np.ndarray, right: np.ndarray, t_read: float,
              t_image: float | None) -> ServoCommand:
        n, M = self.model.n_joints, self.model.n_markers
        left = np.asarray(left, dtype=float)
        right = np.asarray(right, dtype=float)
        if q.shape != (n,) or not np.isfinite(q).all():
            raise ValueError(f"q: expected {n} finite joint readings, got shape {q.shape}")
        for name, x in (("left", left), ("right", right)):
            if x.shape != (M, 2):
                raise ValueError(f"{name}: expected shape ({M}, 2), got {x.shape}")
            if np.isinf(x).any():
                raise ValueError(f"{name}: contains inf")
        cfg = self.config
        self.iteration += 1
        zero = np.zeros(n)
        self._clock = t_read
        self._history.add(t_read, q)
        self._q_read = q.copy()
        learned = t_image is None and not cfg.exposure_s and cfg.learn_image_lag
        if t_image is None and cfg.exposure_s:
            t_image = t_read - 0.5 * cfg.exposure_s
        elif learned and self._lag.periods > 0:
            t_image = t_read - self._lag.periods * cfg.dt
        # The configuration the images show: the readings at the image's time (mid-exposure).
        q = self._history.q_at(t_image) if t_image is not None and t_image < t_read else q
        if self._lenses is not None:
            left, right = self._lenses.left.undistort(left), self._lenses.right.undistort(right)
        s_now = np.stack([left, right])
        # The model where the images were taken, once: the innovation test, the Jacobian, the
        # bridge over lost markers and the step use it.
        c = chain_constants(self.model)
        J, s_model, depth = image_jacobian_of(c, q, depths=True)  # (2, M, 2, n), (2, M, 2), (2, M)
        s_pred = np.where((depth * c.sign <= 0)[..., None], np.nan, s_model)  # as `predict`: NaN behind
        if learned and self._q_read_before is not None and self._q_read_before.shape == q.shape:
            # The images against the model at the reading (first order from where they were
            # taken), along the readings' last motion: how far behind they show the arm.
            at_reading = s_pred + J @ (self._q_read - q)
            self._lag.observe(s_now - at_reading, J @ (self._q_read - self._q_read_before))
        s_now, bridged, speed_loss = self._bridged(s_now, s_pred, J)
        left, right = s_now
        e, used, rms = image_error(left, right, self.target_left, self.target_right)
        n_vis = (int(used[0].sum()), int(used[1].sum()))
        n_bridged = int((bridged & used).sum())
        if n_bridged and rms < 2.0 * cfg.tol_px:
            # Near the target only real detections count: convergence is never declared on
            # the model's own predictions.
            s_now = np.where(bridged[..., None], np.nan, s_now)
            left, right = s_now
            e, used, rms = image_error(left, right, self.target_left, self.target_right)
            n_vis = (int(used[0].sum()), int(used[1].sum()))
            bridged, n_bridged = np.zeros_like(bridged), 0
        if min(n_vis) < cfg.min_markers:
            if self._settle or self._settled:
                # At the target with markers unseen this period: hold still (the way back along
                # the path is for markers lost on the way there).
                return ServoCommand(zero, rms, self._settled, n_visible=n_vis,
                                    reason=f"markers lost: {n_vis[0]} left, {n_vis[1]} right visible; settling, holding still")
            return self._recover(q, rms, n_vis, J)
        if (used & ~bridged).sum() == np.isfinite(np.stack([self.target_left, self.target_right])).all(-1).sum():
            # Every marker with a target is seen: a configuration to come back to.
            if not self._path or np.linalg.norm(q - self._path[-1]) > 1e-3:
                self._path.append(q.copy())
        dev = self._innovation(q, s_now, (c, s_pred))  # (2, M), NaN where unseen
        jumped = np.nan_to_num(dev, nan=0.0) > cfg.jump_px
        if jumped.any():
            n_jump = jumped.sum(axis=1)
            left_after = (np.array(n_vis) - (jumped & used).sum(axis=1))
            worst = float(np.nanmax(dev))
            if n_jump.max() > cfg.max_ignored or left_after.min() < cfg.min_markers:
                return ServoCommand(zero, rms, False, n_visible=n_vis,
                                    reason=f"image jump: {int(n_jump.sum())} marker image(s) up to "
                                           f"{worst:.1f} px off the model's prediction")
            s_now = np.where(jumped[..., None], np.nan, s_now)  # this period without them
            left, right = s_now
            e, used, rms = image_error(left, right, self.target_left, self.target_right)
            n_vis = (int(used[0].sum()), int(used[1].sum()))
        self._last = (q.copy(), s_now, (c, s_pred))
        self.last_error_px = rms
        if rms < cfg.tol_px or self._settle or self._settled:
            cmd = self._settle_step(q, e, used, rms, n_vis, J, s_model)
            if cmd is not None:
                return cmd
        Jv = J[used].reshape(-1, n)
        ev = e[used].reshape(-1)
        J_pinv, cond = damped_pinv(Jv, cfg.damping_threshold)
        if cfg.settle_periods and rms <= 2.0 * cfg.tol_px:
            # Above tol_px only by the part no motion removes (the noise): settle now rather
            # than wait for a lucky frame below it.
            removable_px = float(np.sqrt(np.sum((Jv @ (J_pinv @ ev)) ** 2) / max(used.sum(), 1)))
            if removable_px < cfg.tol_px:
                return self._settle_step(q, e, used, rms, n_vis, J, s_model)
        lam = cfg.gain_at(rms)
        # Plan from where the commands already sent will have put the arm (latency), the error
        # moved there from the configuration the images show.
        q_ahead = self._ahead(q)
        ev_ahead = ev + Jv @ (q_ahead - q)
        qdot = None
        near = rms <= PLANNED_NEAR_PX
        if cfg.law == "model":
            # The part of the error no motion removes to first order sets the IK's floor.
            r_lin = ev - Jv @ (J_pinv @ ev)
            floor_px = float(np.sqrt(np.sum(r_lin**2) / max(used.sum(), 1)))
            near = rms <= max(PLANNED_NEAR_PX, 3.0 * floor_px)
            qdot = self._model_step(q, e, used, s_model, rms, lam, max(cfg.ik_accept_px, 3.0 * floor_px), q_ahead,
                                    deadbeat=cfg.gain == "planned" and not near,
                                    fixed_by_images=Jv.shape[0] >= n and cond < 1e3)
        model_step = qdot is not None
        if qdot is None:
            qdot = -lam * (J_pinv @ ev_ahead)
        q_now = q
        q = q_ahead  # the step, its limits and its line search start there
        planned = model_step and cfg.gain == "planned" and not near
        if planned:
            qdot = self._accelerate(qdot, self._q_goal - q)
        qdot = self._bounded(q, qdot)
        if cfg.line_search and not planned:
            qdot, descends = self._line_search(q, qdot, e, used, s_model, q_now)
            if not descends and model_step:
                # The warm IK goal no longer lowers the predicted error (it can creep along a
                # direction the images barely see): drop it, so the next period solves cold,
                # and take the linear law's step this period.
                self._q_goal = None
                qdot, descends = self._line_search(q, self._bounded(q, -lam * (J_pinv @ ev_ahead)), e, used, s_model,
                                                   q_now)
            if not descends:
                # Clipped by joint limits a step can stop being a descent direction; the
                # steepest-descent direction -Jᵀe stays one under clipping (same signs).
                lin = lam * (J_pinv @ ev_ahead)
                g = Jv.T @ ev_ahead
                scale = np.max(np.abs(lin)) / max(np.max(np.abs(g)), 1e-300)
                qdot, descends = self._line_search(q, self._bounded(q, -scale * g), e, used, s_model, q_now)
            if not descends:
                qdot = np.zeros(n)  # no step lowers the predicted error: hold still this period
        kept_in_view = True
        if cfg.keep_in_view:
            qdot, kept_in_view = self._in_view(q, qdot, s_now, s_model, lam)
        reason = "servoing" if kept_in_view else "servoing (step changed to keep the markers in view)"
        if jumped.any():
            cams = ("left", "right")
            reason = "servoing without " + ", ".join(
                f"marker {m} {cams[c]} ({dev[c, m]:.0f} px jump)" for c, m in zip(*np.nonzero(jumped)))
        qdot, slowed = self._image_speed(qdot, J)
        reason += self._notes(n_bridged, slowed, speed_loss)
        # The cap last, on exactly what is returned (idempotent on a command already bounded),
        # with the limits from the reading itself, not from where the motion in flight leads.
        qdot = self._bounded(self._q_read, qdot)
        return ServoCommand(qdot, rms, False, cond=cond, reason=reason, gain=lam, n_visible=n_vis,
                            bridged=n_bridged, image_speed_px=self._speed.limit_px)

    def _bridged(self, s_now: np.ndarray, s_pred: np.ndarray, J: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, bool]:
        """The images with markers lost for a period or two filled in by the model, which of
        them were, and whether markers were lost to speed this period (the limit learns).

        Args:
            s_now: (2, M, 2) this period's (pinhole) detections, NaN where lost.
            s_pred: (2, M, 2) the model's images where they were taken (NaN behind a camera).
            J: (2, M, 2, n) the image Jacobian there.
        """
        measured = (lambda p: p) if self._lenses is None else self._lenses.distort
        seen = np.isfinite(s_now).all(-1)
        inside = np.isfinite(s_pred).all(-1) & ~outside_images(measured(s_pred), self.model.image_size,
                                                                self.config.image_margin_px)
        speed_loss = False
        reading, before = self._q_read, self._q_read_before
        if self._seen_before is not None and before is not None and reading is not None and \
                self._seen_before.shape == seen.shape and before.shape == reading.shape:
            # The speed the images were taken at: the readings' last motion (the velocity at the
            # exposure, whatever was commanded), to first order.
            moved = np.linalg.norm(J @ (reading - before), axis=-1)
            speed_loss = self._speed.observe(moved, self._seen_before, seen, inside)
        self._q_read_before = None if reading is None else reading.copy()
        if self._settle or self._settled:  # at rest the settle averages real images only
            self._seen_before = seen
            return s_now, np.zeros_like(seen), speed_loss
        w = self._response.weights
        latency = int(round(float(np.arange(w.size) @ w) / max(float(w.sum()), 1e-12)))
        self._bridge.max_periods = 0 if self.config.bridge_periods == 0 else self.config.bridge_periods + latency
        filled, bridged = self._bridge.fill(s_now, np.where(inside[..., None], s_pred, np.nan))
        self._seen_before = seen | bridged
        return filled, bridged, speed_loss

    def _image_speed(self, qdot: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, bool]:
        """qdot scaled so that no marker's image moves faster than the limit (px per period,
        to first order: J q̇ dt), and whether it was."""
        rate = np.linalg.norm(J @ qdot, axis=-1) * self.config.dt  # (2, M) px per period
        peak = float(np.nanmax(rate)) if np.isfinite(rate).any() else float("nan")
        k = self._speed.scale(peak)
        return (qdot * k, True) if k < 1.0 else (qdot, False)

    def _notes(self, n_bridged: int, slowed: bool, speed_loss: bool) -> str:
        notes = []
        if n_bridged:
            notes.append(f"{n_bridged} marker image(s) predicted by the model over a short loss")
        if speed_loss:
            notes.append("markers lost at speed")
        if slowed:
            notes.append(f"image speed limited to {self._speed.limit_px:.1f} px per period")
        return "" if not notes else " (" + "; ".join(notes) + ")"

    def _settle_step(self, q, e, used, rms, n_vis, J, s_model) -> ServoCommand | None:
        """Near the target: converged, a settle step, or None (a disturbance: servo as usual).

        The settle starts at the first measured error below ``tol_px``, or below 2 × ``tol_px``
        when the part of it that motion can remove is below ``tol_px`` (the rest is noise).

        Each settle period's error is moved to the current reading by the model's prediction
        (e_j + ŝ(q) - ŝ(q_j), exact to first order for the sub-pixel motions here) and the mean
        of those k errors is cancelled by a deadbeat step (J⁺ at q, planned from where the
        commands in flight put the arm, and only if the model predicts it lowers the mean). The
        arm then sits at the mean of k measurements: a running average, the noise of its pose
        σ/√k (from k = 5 on, an image point farther than 5 robust σ from its median over the
        settle is left out of it). σ is estimated from the scatter of the k errors about their
        mean (k ≥ 2), or from the first error's part that no motion removes (k = 1: zero on a
        noise-free image, which thus converges at once). The predicted error left by the noise
        is σ √(2r / (d k)) px RMS (r = rank of J, d coordinates used). A mean whose removable
        part exceeds ``tol_px``, or a period whose kept points are more than 2 × ``tol_px`` off
        (the arm was moved), ends the settle: the usual law goes on.
        """
        cfg = self.config
        n = self.model.n_joints
        zero = np.zeros(n)
        if self._settled:
            if rms <= 2.0 * cfg.tol_px:
                return ServoCommand(zero, rms, True, reason="converged (settled)", n_visible=n_vis)
            self._settled = False  # moved away from the target: servo again
            return None
        if cfg.settle_periods == 0:
            return ServoCommand(zero, rms, True, reason="converged", n_visible=n_vis)
        self._settle.append((q.copy(), e.copy(), s_model))
        k = len(self._settle)
        E = np.stack([ej + (s_model - sj) for _, ej, sj in self._settle])  # (k, 2, M, 2)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a marker unseen in every period
            if k >= 5:
                # A gross outlier under the jump threshold must not pull the mean: an image point
                # farther than 5 robust σ from its median over the settle is left out (σ from the
                # MAD without the zeros an odd k puts there; 5 σ: < 0.5 % of good points).
                med = np.nanmedian(E, axis=0)
                dev = np.abs(E - med)
                s_rob = 1.4826 * float(np.nanmedian(dev[dev > 0])) if (dev > 0).any() else 0.0
                far = np.linalg.norm(E - med, axis=-1) > max(5.0 * s_rob, 0.01)
                E = np.where(far[..., None], np.nan, E)
            e_mean = np.nanmean(E, axis=0)
        kept = used & np.isfinite(E[-1]).all(-1)
        now = E[-1][kept]  # this period's image points kept
        if k > 1 and not (len(now) and np.sqrt(np.mean(np.sum(now ** 2, axis=-1))) <= 2.0 * cfg.tol_px
                          and 2 * kept.sum() >= used.sum()):
            # Far above the noise the settle assumes, or most of this period's points far from
            # their median (beyond a few outliers): a disturbance. Markers merely unseen this
            # period are none: the mean goes on without them.
            self._settle = []
            return None
        count = np.isfinite(E).all(-1).sum(axis=0)  # (2, M) periods averaged per image point
        use = used & np.isfinite(e_mean).all(-1)
        Jv = J[use].reshape(-1, n)
        ev = e_mean[use].reshape(-1)
        d = ev.size
        J_pinv, cond = damped_pinv(Jv, cfg.damping_threshold, max_rank=RIGID_DOF)
        removable = Jv @ (J_pinv @ ev)
        r = min(n, d, RIGID_DOF)
        k_eff = float(np.mean(count[use])) if use.any() else 1.0
        if k_eff <= 1.0:
            sigma2 = float(np.sum((ev - removable) ** 2)) / max(d - r, 1)
        else:
            dev = E[:, use] - e_mean[use]
            sigma2 = float(np.nansum(dev ** 2)) / max(2 * int(count[use].sum() - use.sum()), 1)
        noise_px = float(np.sqrt(sigma2 * 2.0 * r / max(d * k_eff, 1)))
        mean_px = float(np.sqrt(np.sum(removable ** 2) / max(d // 2, 1)))
        what = f"mean of {k} error(s) {mean_px:.3f} px, its noise {noise_px:.3f} px"
        if mean_px > cfg.tol_px:
            # The mean says the arm is not near after all (a poorly observed direction, a model
            # error the steps cannot cancel): the usual law, whose IK goal and line search guard it.
            self._settle = []
            return None
        if (mean_px <= cfg.settle_px and noise_px <= cfg.settle_px) or k > cfg.settle_periods:
            self._settle = []
            self._settled = True
            return ServoCommand(zero, rms, True, cond=cond, reason=f"converged (settled: {what})", n_visible=n_vis)
        q_ahead = self._ahead(q)
        ev_ahead = ev + Jv @ (q_ahead - q)
        qdot = self._bounded(q_ahead, -(_shrunk_pinv(Jv, ev, sigma2 / k_eff, J_pinv) @ ev_ahead) / cfg.dt)
        # The model must predict a smaller mean error (a poorly conditioned J can ask for a long,
        # wrong step); none: hold still, the mean goes on averaging.
        qdot, descends = self._line_search(q_ahead, qdot, e_mean, use, s_model, q)
        qdot = self._bounded(self._q_read if self._q_read is not None else q, qdot if descends else zero)
        return ServoCommand(qdot, rms, False, cond=cond, reason=f"settling ({what})", gain=1.0 / cfg.dt,
                            n_visible=n_vis)

    def _recover(self, q: np.ndarray, rms: float, n_vis: tuple[int, int], J: np.ndarray) -> ServoCommand:
        """Too few markers seen: back along the path to the last configuration where all were,
        planned from where the commands already sent will put the arm (as every step is)."""
        lost = f"markers lost: {n_vis[0]} left, {n_vis[1]} right visible"
        ahead = self._ahead(q)
        while self._path and np.linalg.norm(self._path[-1] - ahead) < 1e-3:  # reached (or will be)
            self._path.pop()
        if not self.config.recover or not self._path:
            return ServoCommand(np.zeros(self.model.n_joints), rms, False, reason=lost, n_visible=n_vis)
        self._q_goal = None  # the way forward failed: solve afresh once the markers are back
        back = self._bounded(ahead, (self._path[-1] - ahead) / self.config.dt)
        back, slowed = self._image_speed(back, J)
        reading = self._q_read if self._q_read is not None else q
        return ServoCommand(self._bounded(reading, back), rms, False, n_visible=n_vis,
                            image_speed_px=self._speed.limit_px,
                            reason=f"{lost}; moving back along the path to where they were seen"
                                   + self._notes(0, slowed, False))

    def _in_view(self, q, qdot, s_now, s_model, lam) -> tuple[np.ndarray, bool]:
        """A step that keeps every seen marker inside both images, and whether qdot was one.

        The model predicts the images after a step Δq (s + ŝ(q + Δq) - ŝ(q)). If qdot's step would
        take a seen marker out of an image (closer than ``image_margin_px`` to the border), the
        step is chosen instead by constrained least squares (SLSQP): the predicted error as near
        (1 - λ dt) of the current one as it can get, every seen marker predicted inside, each
        joint within the speed cap. Δq = 0 is feasible, so the arm at worst holds still.
        """
        cfg = self.config
        margin = cfg.image_margin_px
        size = self.model.image_size
        # The image borders bound the measured (distorted) points.
        measured = (lambda p: p) if self._lenses is None else self._lenses.distort
        # Markers seen well inside now must stay so (one already at the border may stay there).
        seen = np.isfinite(s_now).all(-1) & ~outside_images(measured(s_now), size, margin)
        if not seen.any():
            return qdot, True
        w, h = size
        lo = margin - 0.5
        hi = np.array([w - 1 - lo, h - 1 - lo])

        known = self._next_images  # the line search's prediction of this very step, if it made one
        self._next_images = None

        def predicted(dq):
            if known is not None and np.array_equal(known[0], q) and np.array_equal(cfg.dt * known[1], dq):
                images = known[2]
            else:
                images = np.stack(predict(self.model, q + dq))
            return measured(s_now + (images - s_model))[seen]  # (k, 2)

        def slack(dq):
            p = predicted(dq)
            return np.nan_to_num(np.concatenate([(p - lo).ravel(), (hi - p).ravel()]), nan=-1e6)

        if slack(cfg.dt * qdot).min() >= 0:
            return qdot, True
        from scipy.optimize import minimize

        e = np.stack([s_now[0] - self.target_left, s_now[1] - self.target_right])
        used = np.isfinite(e).all(-1)
        want = (1.0 - min(lam * cfg.dt, 1.0)) * e[used]

        def cost(dq):
            p = s_now + (np.stack(predict(self.model, q + dq)) - s_model)
            target = np.stack([self.target_left, self.target_right])
            r = (p - target)[used] - want
            # A little joint motion in the cost: of equally good steps (a redundant arm's
            # self-motion), the shortest.
            return float(np.nansum(r * r)) + 10.0 * float(dq @ dq)

        cap = cfg.dt * cfg.max_qdot
        res = minimize(cost, np.zeros_like(q), method="SLSQP", bounds=[(-cap, cap)] * len(q),
                       constraints=[{"type": "ineq", "fun": slack}], options={"maxiter": 50, "ftol": 1e-10})
        dq = res.x if np.isfinite(res.x).all() else np.zeros_like(q)
        # SLSQP can stop a hair outside the constraints (e.g. -2e-6 px after a failed line
        # search); Δq = 0 is feasible, so shrinking towards it restores feasibility — rejecting
        # the step instead held the arm still in the same state, period after period.
        for _ in range(20):
            if slack(dq).min() >= -1e-6:
                break
            dq = 0.7 * dq
        else:
            dq = np.zeros_like(q)
        if cost(dq) >= cost(np.zeros_like(q)):
            dq = np.zeros_like(q)
        return safe_command(q, dq / cfg.dt, cfg.dt, None, cfg.q_lower, cfg.q_upper), False  # the cap comes last

    def _innovation(self, q: np.ndarray, s_now: np.ndarray, model_at_q) -> np.ndarray:
        """(2, M) px deviation of each marker image from what the model expects (NaN: unseen).

        The smaller of: the measured image motion since the last accepted step against the
        motion the model predicts from the joint readings (robust to a model's absolute error),
        and the image against the model's prediction at q (robust to a corrupted reference).
        Before the first accepted step only the latter (a mislabelled first image must not
        become the reference). 0 right after `accept_images()`. ``model_at_q``: (chain constants,
        the model's prediction at q); the last period's is reused for its reading while the
        model is the same.
        """
        seen = np.isfinite(s_now).all(-1)
        if self._accept_next:
            self._accept_next = False
            return np.where(seen, 0.0, np.nan)
        c, s_model = model_at_q
        if self._last is not None:
            q_prev, s_prev, (c_prev, s_model_prev) = self._last
            if c_prev is not c:
                s_model_prev = np.stack(predict(self.model, q_prev))
        dev = np.linalg.norm(s_now - s_model, axis=-1)
        if self._last is not None:
            moved = (s_now - s_prev) - (s_model - s_model_prev)
            rel = np.linalg.norm(moved, axis=-1)
            dev = np.where(np.isfinite(rel), np.fmin(rel, dev), dev)
        return np.where(seen, dev, np.nan)

    def accept_images(self) -> None:
        """Take the next measurement as the new reference even if it jumped (operator override)."""
        self._last = None
        self._accept_next = True

    def _model_step(self, q, e, used, s_model, rms, lam, accept_px, q_ahead=None,
                    deadbeat: bool = False, fixed_by_images: bool = False) -> np.ndarray | None:
        """Joint velocity towards the model's configuration for the measured error, or None.

        The measured error moves the model's own prediction: the goal for the model is
        ŝ(q) - (s - s*), so the loop closes on the images and model errors cancel at
        convergence. Inverse kinematics in image space (warm-started from the last goal) gives
        the configuration; the arm moves a fraction λ·dt of the way there each period, along a
        straight joint-space line instead of the linearisation's curve.
        """
        s_goal = np.where(used[..., None], s_model - e, np.nan)
        warm = self._q_goal is not None
        if warm:
            # Warm: the goal only moves with the measurement noise and the model error. The last
            # solve's images at that goal are reused while the model is the same.
            c = chain_constants(self.model)
            images = self._goal_images[1] if self._goal_images is not None and self._goal_images[0] is c else None
            # On a redundant arm the warm solve keeps to the directions the images fix: free to
            # slide along the (nearly invisible) self-motion, it drifts by tenths of a radian a
            # period on noise, and `nearest_solution` pulls it back: a wandering goal.
            ik = solve_image_ik(self.model, s_goal, self._q_goal, used, max_iter=self.config.ik_iterations,
                                tol_px=1e-3 * rms, mu0=1e-6, start_images=images, rtol=1e-4,
                                max_rank=RIGID_DOF if self.model.n_joints > RIGID_DOF else None)
        else:
            # Cold: the whole way to the goal, past local minima of the image error.
            # Its acceptance ignores the noise floor: far from the target the linearisation's
            # residual is no noise estimate, and accepting it would accept local minima.
            ik = solve_image_ik_multistart(
                self.model, s_goal, q, used, rng=np.random.default_rng(self.config.seed),
                accept_px=self.config.ik_accept_px, explore=True,
            )
            if self.model.n_joints > RIGID_DOF and self.config.posture is None:
                # A redundant arm: the multistart's solution lies anywhere on the goal's solution
                # set, and walking along it towards q can stop at a local minimum of the distance.
                # Minimum-norm Gauss–Newton steps from q itself land near the nearest point.
                direct = solve_image_ik(self.model, s_goal, q, used, max_iter=120, max_rank=RIGID_DOF)
                if direct.success and direct.error_px <= ik.error_px + max(0.1, 0.25 * ik.error_px) and \
                        np.linalg.norm(direct.q - q) < np.linalg.norm(ik.q - q):
                    ik = direct
        if not ik.success or ik.error_px > max(accept_px, 0.5 * rms):
            self._q_goal = None
            return None
        # A redundant arm: of all configurations with these images, the one nearest the current
        # reading (least joint motion) or the preferred posture (a null-space secondary task).
        # A warm goal near a reading whose Jacobian is well conditioned (cond < 1e3, far from
        # nearest_solution's null-space test at 1e4) has no self-motion to walk: skipped.
        if not (warm and fixed_by_images):
            ref = q if self.config.posture is None else self.config.posture
            # Far from the target the goal's pixels need not be exact (the warm solves refine
            # it on the way): the walk may give up 2 % of the error to reach the nearest goal.
            slack = 0.01 + 0.02 * rms
            near = nearest_solution(self.model, s_goal, ik.q, ref, used, slack_px=slack)
            if near.success and near.error_px <= ik.error_px + slack:
                ik = near
        self._q_goal = ik.q
        self._goal_images = None if ik.images is None else (chain_constants(self.model), ik.images)
        if deadbeat:
            # Land on the goal; the limits shape the way there. Once near, λ₀ again: a
            # fraction of the way each period filters the goal's noise.
            lam = 1.0 / self.config.dt
        return min(lam, 1.0 / self.config.dt) * (ik.q - (q if q_ahead is None else q_ahead))

    def _accelerate(self, qdot: np.ndarray, remaining: np.ndarray) -> np.ndarray:
        """The planned command under the acceleration limit: slow enough to stop on the goal
        (|q̇| ≤ √(2 a |r|) per joint, the whole vector scaled so joints still arrive together),
        and within ``a·dt`` of the previous command per joint."""
        a = self.config.max_qddot
        if a is None:
            return qdot
        dt = self.config.dt
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.sqrt(2.0 * a * np.abs(remaining)) + a * dt  # reachable and still stoppable
            scale = np.nanmin(np.where(np.abs(qdot) > 0, room / np.abs(qdot), np.inf))
        if np.isfinite(scale) and scale < 1.0:
            qdot = qdot * scale
        prev = self._response.last_command()
        if prev is None or prev.shape != qdot.shape:
            prev = np.zeros_like(qdot)  # the first command starts the arm from rest
        qdot = prev + np.clip(qdot - prev, -a * dt, a * dt)
        return qdot

    def _bounded(self, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """The joint limits, then the speed cap, applied to a command (see `safe_command`)."""
        cfg = self.config
        return safe_command(q, qdot, cfg.dt, cfg.max_qdot, cfg.q_lower, cfg.q_upper)

    def _line_search(self, q, qdot, e, used, s_model, q_measured=None) -> tuple[np.ndarray, bool]:
        """Shrink the step until the model predicts a smaller image error; (step, found one).

        The linearised law overshoots where J is nearly singular or the step is long; the full
        projective model predicts the next image (s + ŝ(q + Δq) - ŝ(q)) at almost no cost, so
        the step is halved until that prediction improves on the error without it. ``q`` is
        where the step starts (the reading plus the motion in flight), ``q_measured`` the
        reading the images ``s_model`` belong to (default ``q``).
        """
        dt = self.config.dt
        if q_measured is None or np.array_equal(q_measured, q):
            e0 = np.sum(e[used] ** 2)
        else:
            e0 = np.sum((e + np.stack(predict(self.model, q)) - s_model)[used] ** 2)
        # All eight halvings predicted in one batched call; the longest that descends wins.
        scales = 0.5 ** np.arange(8)
        steps = scales[:, None] * qdot
        left, right = predict(self.model, q + dt * steps)  # (8, M, 2) each
        e_pred = e + (np.stack([left, right], axis=1) - s_model)  # (8, 2, M, 2)
        with np.errstate(invalid="ignore"):
            descends = np.flatnonzero(np.sum(e_pred[:, used] ** 2, axis=(1, 2)) < e0)
        if descends.size:
            k = descends[0]
            # The model's images after that step, for the in-view check of the same step.
            self._next_images = (q.copy(), steps[k].copy(), np.stack([left[k], right[k]]))
            return steps[k], True
        return 0.5 * steps[-1], False



def safe_command(q: np.ndarray, qdot: np.ndarray, dt: float, max_qdot: float | None,
                 q_lower: np.ndarray | None = None, q_upper: np.ndarray | None = None) -> np.ndarray:
    """The command a robot may apply: joint limits first, the speed cap last, always.

    The limits cut the step so that one period ends within [q_lower, q_upper] (a reading outside
    them is steered back towards them); the cap then scales the whole vector (keeping its
    direction) so that no component exceeds ``max_qdot``. In that order the cap holds whatever
    the readings: snapping a joint back from outside its limits in one period could otherwise
    ask for any speed. Scaling a step that ends within the limits keeps it within them.

    Args:
        q: (n,) joint readings.
        qdot: (n,) proposed joint velocity; a non-finite one gives zero (stop).
        dt: control period (s).
        max_qdot: speed cap (rad/s or m/s per joint), or None for none.
        q_lower, q_upper: optional (n,) joint limits.

    Returns:
        (n,) joint velocity with every |component| <= max_qdot.
    """
    q = np.asarray(q, dtype=float)
    qdot = np.array(qdot, dtype=float)
    if not np.isfinite(qdot).all() or not np.isfinite(q).all():
        return np.zeros_like(qdot)
    if q_lower is not None or q_upper is not None:
        lo = np.full_like(q, -np.inf) if q_lower is None else np.asarray(q_lower, float)
        hi = np.full_like(q, np.inf) if q_upper is None else np.asarray(q_upper, float)
        qdot = (np.clip(q + dt * qdot, lo, hi) - q) / dt
        if not np.isfinite(qdot).all():
            return np.zeros_like(qdot)
    if max_qdot is not None and qdot.size:
        peak = float(np.max(np.abs(qdot)))
        if peak > max_qdot:
            qdot = qdot * (max_qdot / peak)
        # Rounding of the scaling can overshoot by an ulp: the cap is a promise, so clip too.
        qdot = np.clip(qdot, -max_qdot, max_qdot)
    return qdot


MAX_ABS_TIME = 1e12  # s (~31,700 years): beyond this t + dt == t in floats, or a ns clock sent as s


@dataclass
class TimeStamps:
    """Checks the optional time stamps ``t`` (s) of a servo's input, line after line.

    A stamp that is not a finite number of seconds of plausible size, or that goes back in time
    (a stale reading delivered late), is refused: that line must be answered with a stop. A
    stamp equal to the previous one is accepted with a warning (a repeated reading).
    """

    last: float | None = None

    def check(self, t) -> tuple[float | None, str | None]:
        """(t as a float, or None when there is none, warning or None); ValueError if refused."""
        if t is None:
            return None, None
        if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, float, np.integer, np.floating)):
            raise ValueError(f"t: expected a time in seconds, got a {type(t).__name__}")
        try:
            v = float(t)
        except OverflowError:  # an integer with hundreds of digits
            raise ValueError(f"t: implausible time stamp, an integer of about {int(int(t).bit_length() * 0.30103) + 1} "
                             f"digits (expected seconds, |t| <= {MAX_ABS_TIME:g})") from None
        if not np.isfinite(v):
            raise ValueError(f"t: expected a finite time in seconds, got {v}")
        if abs(v) > MAX_ABS_TIME:
            raise ValueError(f"t: implausible time stamp {v:g} (expected seconds, |t| <= {MAX_ABS_TIME:g})")
        warning = None
        if self.last is not None:
            if v < self.last:
                raise ValueError(f"t: {v!r} is before the previous line's t = {self.last!r} "
                                 "(out of order: a stale reading is not served)")
            if v == self.last:
                warning = f"t: {v!r} repeats the previous line's time stamp"
        self.last = v
        return v, warning


@dataclass
class Watchdog:
    """The command a robot may apply now: the last one, while it is younger than one period.

    A late or lost answer must never keep the arm moving on an old velocity, so a command older
    than `period` seconds reads as zero.
    """

    period: float
    qdot: np.ndarray | None = None
    stamp: float = float("-inf")

    def __post_init__(self):
        if not (np.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period: must be a positive number of seconds, got {self.period}")

    def command(self, qdot: np.ndarray, t: float) -> None:
        """Record a new command (n,) issued at time t (s)."""
        self.qdot = np.array(qdot, dtype=float)
        self.stamp = float(t)

    def applied(self, t: float, n_joints: int | None = None) -> np.ndarray:
        """(n,) joint velocity to apply at time t: the last command, or zero if it is stale."""
        if self.qdot is None:
            return np.zeros(0 if n_joints is None else n_joints)
        if t - self.stamp > self.period + 1e-9 or t < self.stamp:
            return np.zeros_like(self.qdot)
        return self.qdot
