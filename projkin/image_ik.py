"""Inverse kinematics in image space: the joint configuration whose predicted marker images match
given image points, on a projective kinematic model.

A trust-region Levenberg–Marquardt from a start configuration: the step cap keeps it on the
branch of solutions nearest the start (an arm usually has several configurations that put the
marker plate at the same pose).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .jacobian import image_jacobian
from .model import ProjectiveModel


@dataclass
class ImageIKResult:
    """q (n,), RMS pixel error of the used markers, iterations, success flag."""

    q: np.ndarray
    error_px: float
    iterations: int
    success: bool


def _residual(model, q, s_goal, used):
    J, s = image_jacobian(model, q)
    return (s - s_goal)[used].ravel(), J[used].reshape(-1, model.n_joints)


def solve_image_ik(
    model: ProjectiveModel,
    s_goal: np.ndarray,
    q_start: np.ndarray,
    used: np.ndarray | None = None,
    *,
    max_step: float = 0.2,
    max_iter: int = 50,
    tol_px: float = 1e-9,
    mu0: float = 1e-3,
) -> ImageIKResult:
    """Configuration nearest q_start whose model images are s_goal.

    Args:
        model: projective kinematic model.
        s_goal: (2, M, 2) goal pixels (left, right), NaN where no goal.
        q_start: (n,) start configuration.
        used: (2, M) bool, marker images to match; default: all finite goals.
        max_step: joint-space step cap per iteration (rad, Euclidean norm).
        max_iter: iteration limit.
        tol_px: stop when the RMS error falls below this.
        mu0: initial Levenberg–Marquardt damping, relative to diag(JᵀJ). Near the solution (a
            warm start) a small one is Gauss–Newton: the default 1e-3 exceeds the smallest
            eigenvalue of JᵀJ of a poorly conditioned arm and crawls along that direction.
    """
    s_goal = np.asarray(s_goal, dtype=float)
    M = model.n_markers
    if s_goal.shape != (2, M, 2):
        raise ValueError(f"s_goal: expected shape (2, {M}, 2), got {s_goal.shape}")
    q = np.asarray(q_start, dtype=float).copy()
    if q.shape != (model.n_joints,) or not np.isfinite(q).all():
        raise ValueError(f"q_start: expected {model.n_joints} finite numbers, got shape {q.shape}")
    used = np.isfinite(s_goal).all(-1) if used is None else np.asarray(used, bool) & np.isfinite(s_goal).all(-1)
    n_used = int(used.sum())
    if n_used == 0:
        raise ValueError("s_goal: no marker image to match")
    r, J = _residual(model, q, s_goal, used)
    cost = r @ r
    mu = None
    it = 0
    for it in range(1, max_iter + 1):
        if np.sqrt(cost / n_used) < tol_px:
            break
        cost_before = cost
        A = J.T @ J
        g = J.T @ r
        # First-order optimality: the residual is (nearly) orthogonal to the range of J, so
        # the rest of the misfit cannot be reached (noise, model error or a local minimum).
        if np.linalg.norm(g) <= 1e-6 * np.linalg.norm(J) * np.sqrt(cost):
            break
        D = np.diag(np.maximum(np.diag(A), 1e-12))
        if mu is None:
            mu = mu0
        improved = False
        for k in range(8):  # past that, no step of any length helps: a (local) minimum
            dq = -np.linalg.solve(A + mu * D, g)
            norm = np.linalg.norm(dq)
            if norm > max_step:
                dq *= max_step / norm
            if k == 0:
                # The linearisation's predicted decrease: below the stopping test's share of
                # the cost, the step would end the solve anyway, so it is not evaluated.
                r_lin = r + J @ dq
                if cost - r_lin @ r_lin < 1e-9 * cost:
                    break
            r_new, J_new = _residual(model, q + dq, s_goal, used)
            if np.isfinite(r_new).all() and r_new @ r_new < cost:
                q, r, J, cost = q + dq, r_new, J_new, r_new @ r_new
                mu = max(mu / 3.0, 1e-12)
                improved = True
                break
            mu *= 4.0
        if not improved or np.linalg.norm(dq) < 1e-12:
            break
        if cost_before - cost < 1e-9 * cost_before:
            break
    err = float(np.sqrt(cost / n_used))
    return ImageIKResult(q=q, error_px=err, iterations=it, success=bool(np.isfinite(err)))


def solve_image_ik_multistart(
    model: ProjectiveModel,
    s_goal: np.ndarray,
    q_start: np.ndarray,
    used: np.ndarray | None = None,
    *,
    rng: np.random.Generator | None = None,
    n_starts: int = 24,
    spread: float = 0.5,
    accept_px: float = 0.5,
    max_iter: int = 120,
    explore: bool = False,
) -> ImageIKResult:
    """`solve_image_ik` from q_start, then from random starts around it if that ends in a local
    minimum (error above accept_px) — or always, with ``explore``, until three solutions below
    accept_px are found. Of the solutions below accept_px, those within 0.1 px (or 25 %) of the
    smallest error compete and the one nearest q_start wins; if there is none, the one with the
    smallest error.

    ``explore`` guards against look-alikes: another configuration can put the markers within a
    pixel or two of the goal images, below any acceptance threshold that tolerates noise; it
    loses to the true solution on error.

    Args:
        rng: generator of the random starts (uniform within ±spread rad of q_start).
    """
    best = solve_image_ik(model, s_goal, q_start, used, max_iter=max_iter)
    if best.error_px <= accept_px and not explore:
        return best
    rng = np.random.default_rng(0) if rng is None else rng
    q_start = np.asarray(q_start, dtype=float)
    found: list[ImageIKResult] = [best] if best.error_px <= accept_px else []
    for _ in range(n_starts):
        if len(found) >= 3:
            break
        start = q_start + rng.uniform(-spread, spread, size=q_start.shape)
        res = solve_image_ik(model, s_goal, start, used, max_iter=max_iter)
        if res.error_px <= accept_px:
            found.append(res)
        elif res.error_px < best.error_px:
            best = res
    if found:
        low = min(r.error_px for r in found)
        close = [r for r in found if r.error_px <= low + max(0.1, 0.25 * low)]
        return min(close, key=lambda r: np.linalg.norm(r.q - q_start))
    return best


def nearest_solution(
    model: ProjectiveModel,
    s_goal: np.ndarray,
    q_solution: np.ndarray,
    q_ref: np.ndarray,
    used: np.ndarray | None = None,
    *,
    max_iter: int = 30,
    max_step: float = 0.3,
    null_tol: float = 1e-4,
    slack_px: float = 0.01,
) -> ImageIKResult:
    """The solution of the image IK nearest q_ref, from a solution q_solution, for redundant arms.

    With more joints than the images constrain (7 joints: a one-dimensional self-motion), the
    configurations whose predicted images are s_goal form a manifold; this walks on it to the
    point nearest q_ref: each step keeps the images (-J⁺ r) and moves in J's null space towards
    q_ref (N (q_ref - q), N = I - J⁺J), i.e. it minimises ‖q - q_ref‖ subject to ŝ(q) = s_goal.
    Without a null space at q_solution (the images fix every joint) it returns q_solution as
    it is.

    Args:
        model, s_goal, used: as `solve_image_ik`.
        q_solution: (n,) a configuration whose images are (near) s_goal.
        q_ref: (n,) the configuration to stay near (the current reading: least joint motion; or a
            preferred posture).
        null_tol: singular values of J below this fraction of the largest span the null space.
        slack_px: how much the RMS image error may grow on the way (a fitted model's self-motion
            is only nearly invisible).

    Returns:
        ImageIKResult at the nearest solution (the image error at most ``slack_px`` above that
        at q_solution, once corrected).
    """
    s_goal = np.asarray(s_goal, dtype=float)
    q = np.asarray(q_solution, dtype=float).copy()
    q_ref = np.asarray(q_ref, dtype=float)
    n = model.n_joints
    if q.shape != (n,) or q_ref.shape != (n,) or not (np.isfinite(q).all() and np.isfinite(q_ref).all()):
        raise ValueError(f"q_solution, q_ref: expected {n} finite numbers each")
    used = np.isfinite(s_goal).all(-1) if used is None else np.asarray(used, bool) & np.isfinite(s_goal).all(-1)
    n_used = max(int(used.sum()), 1)
    def correct(q, r, J, n_steps=4):
        # Gauss–Newton back onto the solution set: the least-norm step that zeroes r, blind to
        # the (near-)null directions (1/σ there would turn noise into self-motion).
        for _ in range(n_steps):
            dq = -np.linalg.lstsq(J, r, rcond=null_tol)[0]
            r_new, J_new = _residual(model, q + dq, s_goal, used)
            if not (np.isfinite(r_new).all() and r_new @ r_new < r @ r):
                break
            q, r, J = q + dq, r_new, J_new
        return q, r, J

    r, J = _residual(model, q, s_goal, used)
    s = np.linalg.svd(J, compute_uv=False)
    if int(np.sum(s > null_tol * s[0])) >= n:
        # No self-motion (the images fix every joint): q_solution is the only nearby solution.
        return ImageIKResult(q=q, error_px=float(np.sqrt(r @ r / n_used)), iterations=0,
                             success=bool(np.isfinite(r).all()))
    q, r, J = correct(q, r, J)
    err0 = float(np.sqrt(r @ r / n_used))
    step = max_step
    it = 0
    for it in range(1, max_iter + 1):
        s = np.linalg.svd(J, compute_uv=False)
        k = int(np.sum(s > null_tol * s[0]))
        if k >= n:
            break  # no self-motion: nothing to choose
        V_null = np.linalg.svd(J)[2][k:]  # (n - k, n) null-space basis
        toward = V_null.T @ (V_null @ (q_ref - q))
        norm = np.linalg.norm(toward)
        if norm < 1e-8:
            break
        moved = False
        while step > 1e-4:
            dq = toward * min(1.0, step / norm)
            q_new, r_new, J_new = correct(q + dq, *_residual(model, q + dq, s_goal, used))
            err_new = float(np.sqrt(r_new @ r_new / n_used))
            if np.isfinite(err_new) and err_new <= err0 + slack_px and \
                    np.linalg.norm(q_new - q_ref) < np.linalg.norm(q - q_ref):
                q, r, J = q_new, r_new, J_new
                moved = True
                step = min(2 * step, max_step)
                break
            step *= 0.5
        if not moved:
            break
    err = float(np.sqrt(r @ r / n_used))
    return ImageIKResult(q=q, error_px=err, iterations=it, success=bool(np.isfinite(err)))
