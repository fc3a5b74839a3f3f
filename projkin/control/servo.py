"""Image-based visual servo on the projective motor–image Jacobian (eq 25).

q̇ = -λ J⁺ (s - s*), with J from the model at the current joint reading, a constant or
error-dependent gain, a damped pseudo-inverse near singularities, a joint-velocity limit and a
safe stop when too few markers are visible. Targets outside an image are refused; the step keeps
every seen marker inside both images (the model predicts where they go); when markers are lost
the arm moves back along its own path to where they were seen; on a redundant arm the goal
configuration is the one nearest the current reading (least joint motion) or a preferred posture.

`Servo` runs the period; its parts own their state: `settle.Settle` (the settle phase near the
target), `goal.Goal` (the goal configuration by image IK, the planned command) and `view.View`
(the markers kept in view, the line search, image jumps). The law's algebra is in `law`, the
settings in `config`, the limits on every command in `safety`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from projkin.control.config import PLANNED_NEAR_PX, ServoCommand, ServoConfig
from projkin.control.goal import Goal
from projkin.control.image_speed import ImageLag, ImageSpeedLimit, LostMarkers, ReadingHistory
from projkin.control.latency import MotionResponse
from projkin.control.law import damped_pinv, image_error
from projkin.control.safety import safe_command
from projkin.control.settle import Settle
from projkin.control.targets import outside_images, target_refusal
from projkin.control.view import View
from projkin.geometry.camera import lenses_of
from projkin.geometry.jacobian import image_jacobian_of
from projkin.geometry.kinematics import chain_constants
from projkin.model import ProjectiveModel
from projkin.threads import single_threaded

#: How the reason of a stop on an image jump begins (`projkin.control.camera_watch.is_image_jump`).
IMAGE_JUMP = "image jump"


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
    response: MotionResponse = field(init=False, repr=False)  # made by __post_init__
    _path: list = field(default_factory=list, repr=False)
    q_read: np.ndarray | None = field(default=None, init=False, repr=False)  # this period's joint reading
    _clock: float | None = field(default=None, repr=False)

    def __post_init__(self):
        cfg = self.config
        self.response = MotionResponse(cfg.dt, fixed_lag=cfg.latency_periods)
        self.settle = Settle(self)  # the settle phase near the target
        self.goal = Goal(self)  # the goal configuration (image IK)
        self.view = View(self)  # the markers in view, the line search, image jumps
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
        refusal = target_refusal(
            np.stack([self.target_left, self.target_right]), self.model.image_size, self.config.min_markers
        )
        if refusal is not None:
            raise ValueError(refusal)
        if self.config.posture is not None and self.config.posture.shape != (self.model.n_joints,):
            raise ValueError(f"posture: expected {self.model.n_joints} joint readings, got {self.config.posture.shape}")
        # A model with a lens model works on pinhole points inside: targets and measurements are
        # undistorted on the way in (docs/method.md §10).
        self.lenses = lenses_of(self.model)
        if self.lenses is not None:
            self.target_left = self.lenses.left.undistort(self.target_left)
            self.target_right = self.lenses.right.undistort(self.target_right)

    @single_threaded  # BLAS threads limited at run time, whatever the import order
    def step(
        self, q: np.ndarray, left: np.ndarray, right: np.ndarray, t: float | None = None, t_image: float | None = None
    ) -> ServoCommand:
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
        self.response.record(q, cmd.qdot)  # how the arm follows its commands (latency)
        return cmd

    def hold(self) -> None:
        """The robot was told to stop by an answer that is not a step (a line the servo could
        not use): a zero command at the last reading, so the motion still in flight is known."""
        if self.q_read is not None:
            self.response.record(self.q_read, np.zeros_like(self.q_read))

    def _check_times(self, t, t_image) -> float:
        """The reading's time on the servo's clock (the last plus dt when not given)."""
        for name, v in (("t", t), ("t_image", t_image)):
            if v is not None and not (
                isinstance(v, (int, float, np.number)) and not isinstance(v, bool) and np.isfinite(v)
            ):
                raise ValueError(f"{name}: expected a finite time in seconds, got {v!r}")
        if t is not None:
            t_read = float(t)
        else:
            t_read = 0.0 if self._clock is None else self._clock + self.config.dt
        if t_image is not None and t is not None and t_image > t_read + 1e-9:
            raise ValueError(
                f"t_image: {t_image!r} is after the reading's t = {t_read!r} "
                "(images are exposed before their joint reading is served)"
            )
        return t_read

    def ahead(self, q: np.ndarray) -> np.ndarray:
        """Where the arm will be when the next command acts: the reading plus the motion still
        in flight (``q``: the reading, the configuration the images show, or a goal on the way)."""
        reading = q if self.q_read is None else self.q_read
        flight = self.response.in_flight(reading)
        return reading + flight if flight.shape == reading.shape else q

    def _step(
        self, q: np.ndarray, left: np.ndarray, right: np.ndarray, t_read: float, t_image: float | None
    ) -> ServoCommand:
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
        self.q_read = q.copy()
        learned = t_image is None and not cfg.exposure_s and cfg.learn_image_lag
        if t_image is None and cfg.exposure_s:
            t_image = t_read - 0.5 * cfg.exposure_s
        elif learned and self._lag.periods > 0:
            t_image = t_read - self._lag.periods * cfg.dt
        # The configuration the images show: the readings at the image's time (mid-exposure).
        q = self._history.q_at(t_image) if t_image is not None and t_image < t_read else q
        if self.lenses is not None:
            left, right = self.lenses.left.undistort(left), self.lenses.right.undistort(right)
        s_now = np.stack([left, right])
        # The model where the images were taken, once: the innovation test, the Jacobian, the
        # bridge over lost markers and the step use it.
        c = chain_constants(self.model)
        J, s_model, depth = image_jacobian_of(c, q, depths=True)  # (2, M, 2, n), (2, M, 2), (2, M)
        s_pred = np.where((depth * c.sign <= 0)[..., None], np.nan, s_model)  # as `predict`: NaN behind
        if learned and self._q_read_before is not None and self._q_read_before.shape == q.shape:
            # The images against the model at the reading (first order from where they were
            # taken), along the readings' last motion: how far behind they show the arm.
            at_reading = s_pred + J @ (self.q_read - q)
            self._lag.observe(s_now - at_reading, J @ (self.q_read - self._q_read_before))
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
            if self.settle.active:
                # At the target with markers unseen this period: hold still (the way back along
                # the path is for markers lost on the way there).
                return ServoCommand(
                    zero,
                    rms,
                    self.settle.settled,
                    n_visible=n_vis,
                    reason=f"markers lost: {n_vis[0]} left, {n_vis[1]} right visible; settling, holding still",
                )
            return self._recover(q, rms, n_vis, J)
        if (used & ~bridged).sum() == np.isfinite(np.stack([self.target_left, self.target_right])).all(-1).sum():
            # Every marker with a target is seen: a configuration to come back to.
            if not self._path or np.linalg.norm(q - self._path[-1]) > 1e-3:
                self._path.append(q.copy())
        dev = self.view.innovation(q, s_now, (c, s_pred))  # (2, M), NaN where unseen
        jumped = np.nan_to_num(dev, nan=0.0) > cfg.jump_px
        if jumped.any():
            n_jump = jumped.sum(axis=1)
            left_after = np.array(n_vis) - (jumped & used).sum(axis=1)
            worst = float(np.nanmax(dev))
            if n_jump.max() > cfg.max_ignored or left_after.min() < cfg.min_markers:
                return ServoCommand(
                    zero,
                    rms,
                    False,
                    n_visible=n_vis,
                    reason=f"{IMAGE_JUMP}: {int(n_jump.sum())} marker image(s) up to "
                    f"{worst:.1f} px off the model's prediction",
                )
            s_now = np.where(jumped[..., None], np.nan, s_now)  # this period without them
            left, right = s_now
            e, used, rms = image_error(left, right, self.target_left, self.target_right)
            n_vis = (int(used[0].sum()), int(used[1].sum()))
        self.view.last = (q.copy(), s_now, (c, s_pred))
        self.last_error_px = rms
        if rms < cfg.tol_px or self.settle.active:
            cmd = self.settle.step(q, e, used, rms, n_vis, J, s_model)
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
                cmd = self.settle.step(q, e, used, rms, n_vis, J, s_model)
                if cmd is not None:  # None: not settling after all, the usual law below
                    return cmd
        lam = cfg.gain_at(rms)
        # Plan from where the commands already sent will have put the arm (latency), the error
        # moved there from the configuration the images show.
        q_ahead = self.ahead(q)
        ev_ahead = ev + Jv @ (q_ahead - q)
        qdot = None
        near = rms <= PLANNED_NEAR_PX
        if cfg.law == "model":
            # The part of the error no motion removes to first order sets the IK's floor.
            r_lin = ev - Jv @ (J_pinv @ ev)
            floor_px = float(np.sqrt(np.sum(r_lin**2) / max(used.sum(), 1)))
            near = rms <= max(PLANNED_NEAR_PX, 3.0 * floor_px)
            qdot = self.goal.model_step(
                q,
                e,
                used,
                s_model,
                rms,
                lam,
                max(cfg.ik_accept_px, 3.0 * floor_px),
                q_ahead,
                deadbeat=cfg.gain == "planned" and not near,
                fixed_by_images=Jv.shape[0] >= n and cond < 1e3,
            )
        model_step = qdot is not None
        if qdot is None:
            qdot = -lam * (J_pinv @ ev_ahead)
        q_now = q
        q = q_ahead  # the step, its limits and its line search start there
        planned = model_step and cfg.gain == "planned" and not near
        if planned:
            qdot = self.goal.accelerate(qdot, self.goal.q_goal - q)
        qdot = self.bounded(q, qdot)
        if cfg.line_search and not planned:
            qdot, descends = self.view.line_search(q, qdot, e, used, s_model, q_now)
            if not descends and model_step:
                # The warm IK goal no longer lowers the predicted error (it can creep along a
                # direction the images barely see): drop it, so the next period solves cold,
                # and take the linear law's step this period.
                self.goal.q_goal = None
                qdot, descends = self.view.line_search(
                    q, self.bounded(q, -lam * (J_pinv @ ev_ahead)), e, used, s_model, q_now
                )
            if not descends:
                # Clipped by joint limits a step can stop being a descent direction; the
                # steepest-descent direction -Jᵀe stays one under clipping (same signs).
                lin = lam * (J_pinv @ ev_ahead)
                g = Jv.T @ ev_ahead
                scale = np.max(np.abs(lin)) / max(np.max(np.abs(g)), 1e-300)
                qdot, descends = self.view.line_search(q, self.bounded(q, -scale * g), e, used, s_model, q_now)
            if not descends:
                qdot = np.zeros(n)  # no step lowers the predicted error: hold still this period
        kept_in_view = True
        if cfg.keep_in_view:
            qdot, kept_in_view = self.view.in_view(q, qdot, s_now, s_model, lam)
        reason = "servoing" if kept_in_view else "servoing (step changed to keep the markers in view)"
        if jumped.any():
            cams = ("left", "right")
            reason = "servoing without " + ", ".join(
                f"marker {m} {cams[c]} ({dev[c, m]:.0f} px jump)" for c, m in zip(*np.nonzero(jumped), strict=True)
            )
        qdot, slowed = self._image_speed(qdot, J)
        reason += self._notes(n_bridged, slowed, speed_loss)
        # The cap last, on exactly what is returned (idempotent on a command already bounded),
        # with the limits from the reading itself, not from where the motion in flight leads.
        qdot = self.bounded(self.q_read, qdot)
        return ServoCommand(
            qdot,
            rms,
            False,
            cond=cond,
            reason=reason,
            gain=lam,
            n_visible=n_vis,
            bridged=n_bridged,
            image_speed_px=self._speed.limit_px,
        )

    def _bridged(self, s_now: np.ndarray, s_pred: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """The images with markers lost for a period or two filled in by the model, which of
        them were, and whether markers were lost to speed this period (the limit learns).

        Args:
            s_now: (2, M, 2) this period's (pinhole) detections, NaN where lost.
            s_pred: (2, M, 2) the model's images where they were taken (NaN behind a camera).
            J: (2, M, 2, n) the image Jacobian there.
        """
        measured = (lambda p: p) if self.lenses is None else self.lenses.distort
        seen = np.isfinite(s_now).all(-1)
        inside = np.isfinite(s_pred).all(-1) & ~outside_images(
            measured(s_pred), self.model.image_size, self.config.image_margin_px
        )
        speed_loss = False
        reading, before = self.q_read, self._q_read_before
        if (
            self._seen_before is not None
            and before is not None
            and reading is not None
            and self._seen_before.shape == seen.shape
            and before.shape == reading.shape
        ):
            # The speed the images were taken at: the readings' last motion (the velocity at the
            # exposure, whatever was commanded), to first order.
            moved = np.linalg.norm(J @ (reading - before), axis=-1)
            speed_loss = self._speed.observe(moved, self._seen_before, seen, inside)
        self._q_read_before = None if reading is None else reading.copy()
        if self.settle.active:  # at rest the settle averages real images only
            self._seen_before = seen
            return s_now, np.zeros_like(seen), speed_loss
        w = self.response.weights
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

    def _recover(self, q: np.ndarray, rms: float, n_vis: tuple[int, int], J: np.ndarray) -> ServoCommand:
        """Too few markers seen: back along the path to the last configuration where all were,
        planned from where the commands already sent will put the arm (as every step is)."""
        lost = f"markers lost: {n_vis[0]} left, {n_vis[1]} right visible"
        ahead = self.ahead(q)
        while self._path and np.linalg.norm(self._path[-1] - ahead) < 1e-3:  # reached (or will be)
            self._path.pop()
        if not self.config.recover or not self._path:
            return ServoCommand(np.zeros(self.model.n_joints), rms, False, reason=lost, n_visible=n_vis)
        self.goal.q_goal = None  # the way forward failed: solve afresh once the markers are back
        back = self.bounded(ahead, (self._path[-1] - ahead) / self.config.dt)
        back, slowed = self._image_speed(back, J)
        reading = self.q_read if self.q_read is not None else q
        return ServoCommand(
            self.bounded(reading, back),
            rms,
            False,
            n_visible=n_vis,
            image_speed_px=self._speed.limit_px,
            reason=f"{lost}; moving back along the path to where they were seen" + self._notes(0, slowed, False),
        )

    def accept_images(self) -> None:
        """Take the next measurement as the new reference even if it jumped (operator override)."""
        self.view.accept()

    def bounded(self, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """The joint limits, then the speed cap, applied to a command (see `safe_command`)."""
        cfg = self.config
        return safe_command(q, qdot, cfg.dt, cfg.max_qdot, cfg.q_lower, cfg.q_upper)
