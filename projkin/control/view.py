"""What the servo's cameras see (docs/method.md §5): the markers kept inside both images, the
step's line search on the model's predicted images, and each marker image's innovation against
the model (image jumps).

Part of `projkin.control.servo.Servo` (``servo.view``), which it reads: the model, the settings,
the targets and the lens model.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from projkin.control.safety import safe_command
from projkin.control.targets import outside_images
from projkin.geometry.kinematics import predict

if TYPE_CHECKING:
    from projkin.control.servo import Servo


class View:
    """The view's state: the last accepted measurement (`last`: (q, images, model there)), whether
    the next one is taken as the reference whatever it shows (`accept_next`), and the line
    search's predicted images of the step it chose (`next_images`)."""

    def __init__(self, servo: Servo) -> None:
        self.servo = servo
        self.last: tuple | None = None
        self.accept_next = False
        self.next_images: tuple | None = None

    def in_view(self, q, qdot, s_now, s_model, lam) -> tuple[np.ndarray, bool]:
        """A step that keeps every seen marker inside both images, and whether qdot was one.

        The model predicts the images after a step Δq (s + ŝ(q + Δq) - ŝ(q)). If qdot's step would
        take a seen marker out of an image (closer than ``image_margin_px`` to the border), the
        step is chosen instead by constrained least squares (SLSQP): the predicted error as near
        (1 - λ dt) of the current one as it can get, every seen marker predicted inside, each
        joint within the speed cap. Δq = 0 is feasible, so the arm at worst holds still.
        """
        cfg = self.servo.config
        margin = cfg.image_margin_px
        size = self.servo.model.image_size
        # The image borders bound the measured (distorted) points.
        measured = (lambda p: p) if self.servo.lenses is None else self.servo.lenses.distort
        # Markers seen well inside now must stay so (one already at the border may stay there).
        seen = np.isfinite(s_now).all(-1) & ~outside_images(measured(s_now), size, margin)
        if not seen.any():
            return qdot, True
        w, h = size
        lo = margin - 0.5
        hi = np.array([w - 1 - lo, h - 1 - lo])

        known = self.next_images  # the line search's prediction of this very step, if it made one
        self.next_images = None

        def predicted(dq):
            if known is not None and np.array_equal(known[0], q) and np.array_equal(cfg.dt * known[1], dq):
                images = known[2]
            else:
                images = np.stack(predict(self.servo.model, q + dq))
            return measured(s_now + (images - s_model))[seen]  # (k, 2)

        def slack(dq):
            p = predicted(dq)
            return np.nan_to_num(np.concatenate([(p - lo).ravel(), (hi - p).ravel()]), nan=-1e6)

        if slack(cfg.dt * qdot).min() >= 0:
            return qdot, True
        from scipy.optimize import minimize

        e = np.stack([s_now[0] - self.servo.target_left, s_now[1] - self.servo.target_right])
        used = np.isfinite(e).all(-1)
        want = (1.0 - min(lam * cfg.dt, 1.0)) * e[used]

        def cost(dq):
            p = s_now + (np.stack(predict(self.servo.model, q + dq)) - s_model)
            target = np.stack([self.servo.target_left, self.servo.target_right])
            r = (p - target)[used] - want
            # A little joint motion in the cost: of equally good steps (a redundant arm's
            # self-motion), the shortest.
            return float(np.nansum(r * r)) + 10.0 * float(dq @ dq)

        cap = cfg.dt * cfg.max_qdot
        res = minimize(
            cost,
            np.zeros_like(q),
            method="SLSQP",
            bounds=[(-cap, cap)] * len(q),
            constraints=[{"type": "ineq", "fun": slack}],
            options={"maxiter": 50, "ftol": 1e-10},
        )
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

    def line_search(self, q, qdot, e, used, s_model, q_measured=None) -> tuple[np.ndarray, bool]:
        """Shrink the step until the model predicts a smaller image error; (step, found one).

        The linearised law overshoots where J is nearly singular or the step is long; the full
        projective model predicts the next image (s + ŝ(q + Δq) - ŝ(q)) at almost no cost, so
        the step is halved until that prediction improves on the error without it. ``q`` is
        where the step starts (the reading plus the motion in flight), ``q_measured`` the
        reading the images ``s_model`` belong to (default ``q``).
        """
        dt = self.servo.config.dt
        if q_measured is None or np.array_equal(q_measured, q):
            e0 = np.sum(e[used] ** 2)
        else:
            e0 = np.sum((e + np.stack(predict(self.servo.model, q)) - s_model)[used] ** 2)
        # All eight halvings predicted in one batched call; the longest that descends wins.
        scales = 0.5 ** np.arange(8)
        steps = scales[:, None] * qdot
        left, right = predict(self.servo.model, q + dt * steps)  # (8, M, 2) each
        e_pred = e + (np.stack([left, right], axis=1) - s_model)  # (8, 2, M, 2)
        with np.errstate(invalid="ignore"):
            descends = np.flatnonzero(np.sum(e_pred[:, used] ** 2, axis=(1, 2)) < e0)
        if descends.size:
            k = descends[0]
            # The model's images after that step, for the in-view check of the same step.
            self.next_images = (q.copy(), steps[k].copy(), np.stack([left[k], right[k]]))
            return steps[k], True
        return 0.5 * steps[-1], False

    def innovation(self, q: np.ndarray, s_now: np.ndarray, model_at_q) -> np.ndarray:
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
        if self.accept_next:
            self.accept_next = False
            return np.where(seen, 0.0, np.nan)
        c, s_model = model_at_q
        if self.last is not None:
            q_prev, s_prev, (c_prev, s_model_prev) = self.last
            if c_prev is not c:
                s_model_prev = np.stack(predict(self.servo.model, q_prev))
        dev = np.linalg.norm(s_now - s_model, axis=-1)
        if self.last is not None:
            moved = (s_now - s_prev) - (s_model - s_model_prev)
            rel = np.linalg.norm(moved, axis=-1)
            dev = np.where(np.isfinite(rel), np.fmin(rel, dev), dev)
        return np.where(seen, dev, np.nan)

    def accept(self) -> None:
        """Take the next measurement as the new reference even if it jumped (operator override)."""
        self.last = None
        self.accept_next = True
