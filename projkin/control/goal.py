"""The servo's goal configuration (docs/method.md §4–5): image inverse kinematics on the measured
error (the model law of eq 25's loop), warm-started from the last goal, and the planned command
under the acceleration limit.

Part of `projkin.control.servo.Servo` (``servo.goal``), which it reads: the model, the settings and
the commands already sent.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from projkin.control.image_ik import (
    RIGID_DOF,
    expected_ik_error_px,
    nearest_solution,
    solve_image_ik,
    solve_image_ik_multistart,
)
from projkin.geometry.kinematics import chain_constants

if TYPE_CHECKING:
    from projkin.control.servo import Servo


class Goal:
    """The goal's state: the configuration the servo heads for (`q_goal`, None: solve afresh) and
    the images the last solve predicted there (`goal_images`: (chain constants, images))."""

    def __init__(self, servo: Servo) -> None:
        self.servo = servo
        self.q_goal: np.ndarray | None = None
        self.goal_images: tuple | None = None

    def model_step(
        self,
        q,
        e,
        used,
        s_model,
        rms,
        lam,
        accept_px,
        q_ahead=None,
        deadbeat: bool = False,
        fixed_by_images: bool = False,
    ) -> np.ndarray | None:
        """Joint velocity towards the model's configuration for the measured error, or None.

        The measured error moves the model's own prediction: the goal for the model is
        ŝ(q) - (s - s*), so the loop closes on the images and model errors cancel at
        convergence. Inverse kinematics in image space (warm-started from the last goal) gives
        the configuration; the arm moves a fraction λ·dt of the way there each period, along a
        straight joint-space line instead of the linearisation's curve.
        """
        s_goal = np.where(used[..., None], s_model - e, np.nan)
        q_warm = self.q_goal
        warm = q_warm is not None
        if q_warm is not None:
            # Warm: the goal only moves with the measurement noise and the model error. The last
            # solve's images at that goal are reused while the model is the same.
            c = chain_constants(self.servo.model)
            images = self.goal_images[1] if self.goal_images is not None and self.goal_images[0] is c else None
            # On a redundant arm the warm solve keeps to the directions the images fix: free to
            # slide along the (nearly invisible) self-motion, it drifts by tenths of a radian a
            # period on noise, and `nearest_solution` pulls it back: a wandering goal.
            ik = solve_image_ik(
                self.servo.model,
                s_goal,
                q_warm,
                used,
                max_iter=self.servo.config.ik_iterations,
                tol_px=1e-3 * rms,
                mu0=1e-6,
                start_images=images,
                rtol=1e-4,
                max_rank=RIGID_DOF if self.servo.model.n_joints > RIGID_DOF else None,
            )
        else:
            # Cold: the whole way to the goal, past local minima of the image error.
            # Its acceptance ignores the noise floor: far from the target the linearisation's
            # residual is no noise estimate, and accepting it would accept local minima.
            ik = solve_image_ik_multistart(
                self.servo.model,
                s_goal,
                q,
                used,
                rng=np.random.default_rng(self.servo.config.seed),
                accept_px=self.servo.config.ik_accept_px,
                explore=True,
                # The goal carries the noise of the measured and of the target images (√2 σ):
                # a best solution well above that may be a look-alike, the search goes wider.
                expected_px=np.sqrt(2.0) * expected_ik_error_px(self.servo.model, used),
            )
            if self.servo.model.n_joints > RIGID_DOF and self.servo.config.posture is None:
                # A redundant arm: the multistart's solution lies anywhere on the goal's solution
                # set, and walking along it towards q can stop at a local minimum of the distance.
                # Minimum-norm Gauss–Newton steps from q itself land near the nearest point.
                direct = solve_image_ik(self.servo.model, s_goal, q, used, max_iter=120, max_rank=RIGID_DOF)
                if (
                    direct.success
                    and direct.error_px <= ik.error_px + max(0.1, 0.25 * ik.error_px)
                    and np.linalg.norm(direct.q - q) < np.linalg.norm(ik.q - q)
                ):
                    ik = direct
        if not ik.success or ik.error_px > max(accept_px, 0.5 * rms):
            self.q_goal = None
            return None
        # A redundant arm: of all configurations with these images, the one nearest the current
        # reading (least joint motion) or the preferred posture (a null-space secondary task).
        # A warm goal near a reading whose Jacobian is well conditioned (cond < 1e3, far from
        # nearest_solution's null-space test at 1e4) has no self-motion to walk: skipped.
        if not (warm and fixed_by_images):
            ref = q if self.servo.config.posture is None else self.servo.config.posture
            # Far from the target the goal's pixels need not be exact (the warm solves refine
            # it on the way): the walk may give up 2 % of the error to reach the nearest goal.
            slack = 0.01 + 0.02 * rms
            near = nearest_solution(self.servo.model, s_goal, ik.q, ref, used, slack_px=slack)
            if near.success and near.error_px <= ik.error_px + slack:
                ik = near
        self.q_goal = ik.q
        self.goal_images = None if ik.images is None else (chain_constants(self.servo.model), ik.images)
        if deadbeat:
            # Land on the goal; the limits shape the way there. Once near, λ₀ again: a
            # fraction of the way each period filters the goal's noise.
            lam = 1.0 / self.servo.config.dt
        return min(lam, 1.0 / self.servo.config.dt) * (ik.q - (q if q_ahead is None else q_ahead))

    def accelerate(self, qdot: np.ndarray, remaining: np.ndarray) -> np.ndarray:
        """The planned command under the acceleration limit: slow enough to stop on the goal
        (|q̇| ≤ √(2 a |r|) per joint, the whole vector scaled so joints still arrive together),
        and within ``a·dt`` of the previous command per joint."""
        a = self.servo.config.max_qddot
        if a is None:
            return qdot
        dt = self.servo.config.dt
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.sqrt(2.0 * a * np.abs(remaining)) + a * dt  # reachable and still stoppable
            scale = np.nanmin(np.where(np.abs(qdot) > 0, room / np.abs(qdot), np.inf))
        if np.isfinite(scale) and scale < 1.0:
            qdot = qdot * scale
        prev = self.servo.response.last_command()
        if prev is None or prev.shape != qdot.shape:
            prev = np.zeros_like(qdot)  # the first command starts the arm from rest
        qdot = prev + np.clip(qdot - prev, -a * dt, a * dt)
        return qdot
