"""The servo's settle phase near the target (docs/method.md §5): measurements averaged over the
settle periods, the mean error cancelled by deadbeat steps, convergence declared on the mean.

Part of `projkin.control.servo.Servo` (``servo.settle``), which it reads: the model, the settings,
the joint reading, where the motion in flight leads and the line search of its view.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import numpy as np

from projkin.control.config import ServoCommand
from projkin.control.image_ik import RIGID_DOF
from projkin.control.law import damped_pinv, shrunk_pinv

if TYPE_CHECKING:
    from projkin.control.servo import Servo


class Settle:
    """The settle phase's state: each settle period's ``(q, e, ŝ(q))`` (`history`) and whether the
    servo has settled (`settled`)."""

    def __init__(self, servo: Servo) -> None:
        self.servo = servo
        self.history: list = []  # (q, e, ŝ(q)) of each settle period
        self.settled = False

    @property
    def active(self) -> bool:
        """Settling or settled: at the target (markers lost now are held still, not recovered)."""
        return bool(self.history) or self.settled

    def step(self, q, e, used, rms, n_vis, J, s_model) -> ServoCommand | None:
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
        cfg = self.servo.config
        n = self.servo.model.n_joints
        zero = np.zeros(n)
        if self.settled:
            if rms <= 2.0 * cfg.tol_px:
                return ServoCommand(zero, rms, True, reason="converged (settled)", n_visible=n_vis)
            self.settled = False  # moved away from the target: servo again
            return None
        if cfg.settle_periods == 0:
            return ServoCommand(zero, rms, True, reason="converged", n_visible=n_vis)
        self.history.append((q.copy(), e.copy(), s_model))
        k = len(self.history)
        E = np.stack([ej + (s_model - sj) for _, ej, sj in self.history])  # (k, 2, M, 2)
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
        if k > 1 and not (
            len(now) and np.sqrt(np.mean(np.sum(now**2, axis=-1))) <= 2.0 * cfg.tol_px and 2 * kept.sum() >= used.sum()
        ):
            # Far above the noise the settle assumes, or most of this period's points far from
            # their median (beyond a few outliers): a disturbance. Markers merely unseen this
            # period are none: the mean goes on without them.
            self.history = []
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
            sigma2 = float(np.nansum(dev**2)) / max(2 * int(count[use].sum() - use.sum()), 1)
        noise_px = float(np.sqrt(sigma2 * 2.0 * r / max(d * k_eff, 1)))
        mean_px = float(np.sqrt(np.sum(removable**2) / max(d // 2, 1)))
        what = f"mean of {k} error(s) {mean_px:.3f} px, its noise {noise_px:.3f} px"
        if mean_px > cfg.tol_px:
            # The mean says the arm is not near after all (a poorly observed direction, a model
            # error the steps cannot cancel): the usual law, whose IK goal and line search guard it.
            self.history = []
            return None
        if (mean_px <= cfg.settle_px and noise_px <= cfg.settle_px) or k > cfg.settle_periods:
            self.history = []
            self.settled = True
            return ServoCommand(zero, rms, True, cond=cond, reason=f"converged (settled: {what})", n_visible=n_vis)
        q_ahead = self.servo.ahead(q)
        ev_ahead = ev + Jv @ (q_ahead - q)
        qdot = self.servo.bounded(q_ahead, -(shrunk_pinv(Jv, ev, sigma2 / k_eff, J_pinv) @ ev_ahead) / cfg.dt)
        # The model must predict a smaller mean error (a poorly conditioned J can ask for a long,
        # wrong step); none: hold still, the mean goes on averaging.
        qdot, descends = self.servo.view.line_search(q_ahead, qdot, e_mean, use, s_model, q)
        qdot = self.servo.bounded(self.servo.q_read if self.servo.q_read is not None else q, qdot if descends else zero)
        return ServoCommand(
            qdot, rms, False, cond=cond, reason=f"settling ({what})", gain=1.0 / cfg.dt, n_visible=n_vis
        )
