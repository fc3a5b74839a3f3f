"""Inverse kinematics in image space: the joint configuration whose predicted marker images match
given image points, on a projective kinematic model.

A trust-region Levenberg–Marquardt from a start configuration: the step cap keeps it on the
branch of solutions nearest the start (an arm usually has several configurations that put the
marker plate at the same pose).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from projkin.geometry.jacobian import image_jacobian, image_jacobian_of
from projkin.geometry.kinematics import ChainConstants, chain_constants
from projkin.model import ProjectiveModel


@dataclass
class ImageIKResult:
    """q (n,), RMS pixel error of the used markers, iterations, success flag; ``images``: the
    model's image Jacobian and images at q (`image_jacobian`'s J, s) where the solver has them
    (a warm start of the next solve from q can reuse them)."""

    q: np.ndarray
    error_px: float
    iterations: int
    success: bool
    images: tuple[np.ndarray, np.ndarray] | None = None


def residual(model, q, s_goal, used, constants=None, full=False):
    """Residuals (..., m) and their Jacobian (..., m, n) of the used marker images at q (..., n);
    with ``full`` also the whole image Jacobian and images (`image_jacobian`'s J, s)."""
    J, s = image_jacobian(model, q) if constants is None else image_jacobian_of(constants, q)
    lead = q.shape[:-1]
    out = (s - s_goal)[..., used, :].reshape(lead + (-1,)), J[..., used, :, :].reshape(lead + (-1, q.shape[-1]))
    return out + (J, s) if full else out


@dataclass
class BatchIKResult:
    """`solve_image_ik_batch`'s result per start: q (K, n), RMS pixel error (K,), iterations
    (K,), and whether each solve finished (False: ended early by ``until``)."""

    q: np.ndarray
    error_px: np.ndarray
    iterations: np.ndarray
    finished: np.ndarray

    def result(self, k: int) -> ImageIKResult:
        err = float(self.error_px[k])
        return ImageIKResult(
            q=self.q[k].copy(), error_px=err, iterations=int(self.iterations[k]), success=bool(np.isfinite(err))
        )


def _check_goal(model, s_goal, used, constants=None):
    s_goal = np.asarray(s_goal, dtype=float)
    M = model.n_markers
    C = 2 if constants is None else len(constants.cameras)
    if s_goal.shape != (C, M, 2):
        raise ValueError(f"s_goal: expected shape ({C}, {M}, 2), got {s_goal.shape}")
    used = np.isfinite(s_goal).all(-1) if used is None else np.asarray(used, bool) & np.isfinite(s_goal).all(-1)
    if not used.any():
        raise ValueError("s_goal: no marker image to match")
    return s_goal, used


def solve_image_ik_batch(
    model: ProjectiveModel,
    s_goal: np.ndarray,
    q_starts: np.ndarray,
    used: np.ndarray | None = None,
    *,
    max_step: float = 0.2,
    max_iter: int = 50,
    tol_px: float = 1e-9,
    mu0: float = 1e-3,
    rtol: float = 1e-9,
    until=None,
    constants: ChainConstants | None = None,
) -> BatchIKResult:
    """`solve_image_ik` from K starts at once: every evaluation of the model is one batched call
    over the starts still running (K starts cost little more than one: the work per start is
    a few 4×4 products, the overhead per call is the same).

    Each start follows exactly the iterations it would alone: a trust-region Levenberg–Marquardt
    whose trial steps are evaluated one per pass (a rejected step raises that start's damping
    for the next pass). `solve_image_ik` is the same algorithm written for one start: the servo's
    warm solve every period, where the masks' bookkeeping would cost 1.6× its time (tests check
    that the two agree start by start).

    Args:
        q_starts: (K, n) start configurations.
        until: optional callable ``until(error_px (K,), finished (K,) bool) -> bool``, called
            after every pass; True ends the solve (starts still running are returned where
            they are, not finished).
        others: as `solve_image_ik`.
    """
    s_goal, used = _check_goal(model, s_goal, used, constants)
    n = model.n_joints
    Q = np.array(q_starts, dtype=float)
    if Q.ndim != 2 or Q.shape[1] != n or not np.isfinite(Q).all():
        raise ValueError(f"q_starts: expected (K, {n}) finite numbers, got shape {Q.shape}")
    K = len(Q)
    n_used = int(used.sum())
    c = chain_constants(model) if constants is None else constants  # once: the model does not change
    r, J = residual(model, Q, s_goal, used, c)
    cost = np.einsum("km,km->k", r, r)
    mu = np.full(K, float(mu0))
    it = np.zeros(K, int)
    tries = np.zeros(K, int)
    fresh = np.ones(K, bool)  # a new linearisation: the outer iteration's tests are due
    running = np.ones(K, bool)
    diag = np.eye(n, dtype=bool)
    # Every pass works on all K rows (masks, no gathering: at these sizes a numpy call costs
    # the same for 1 or 25 rows); a finished row's state is left as it is.
    while running.any():
        A = np.swapaxes(J, 1, 2) @ J  # only changes where a step was accepted (fresh rows)
        g = (np.swapaxes(J, 1, 2) @ r[..., None])[..., 0]
        f = running & fresh
        if f.any():
            it += f
            # First-order optimality: the residual is (nearly) orthogonal to the range of J, so
            # the rest of the misfit cannot be reached (noise, model error or a local minimum).
            stop = (
                (it > max_iter)
                | (cost < n_used * tol_px**2)
                | (np.linalg.norm(g, axis=1) <= 1e-6 * np.linalg.norm(J, axis=(1, 2)) * np.sqrt(cost))
            )
            np.minimum(it, max_iter, out=it)
            running &= ~(f & stop)
        Am = A.copy()
        Am[:, diag] += mu[:, None] * np.maximum(A[:, diag], 1e-12)
        dq = -np.linalg.solve(Am, g[..., None])[..., 0]
        norm = np.linalg.norm(dq, axis=1)
        dq *= np.minimum(1.0, max_step / np.maximum(norm, 1e-300))[:, None]
        # The linearisation's predicted decrease: below the stopping test's share of the cost,
        # the step would end the solve anyway, so it is not evaluated.
        r_lin = r + (J @ dq[..., None])[..., 0]
        running &= ~(fresh & (cost - np.einsum("km,km->k", r_lin, r_lin) < rtol * cost))
        if not running.any():
            break
        fresh[:] = False
        dq *= running[:, None]
        r_new, J_new = residual(model, Q + dq, s_goal, used, c)
        cost_new = np.einsum("km,km->k", r_new, r_new)
        with np.errstate(invalid="ignore"):
            ok = running & np.isfinite(cost_new) & (cost_new < cost)
        done = ok & ((np.linalg.norm(dq, axis=1) < 1e-12) | (cost - cost_new < rtol * cost))
        Q += dq * ok[:, None]
        r = np.where(ok[:, None], r_new, r)
        J = np.where(ok[:, None, None], J_new, J)
        cost = np.where(ok, cost_new, cost)
        rejected = running & ~ok
        mu = np.where(ok, np.maximum(mu / 3.0, 1e-12), np.where(rejected, 4.0 * mu, mu))
        tries = np.where(ok, 0, tries + rejected)
        fresh = ok
        # Eight rejections in a row: no step of any length helps, a (local) minimum.
        running &= ~(done | (tries >= 8))
        if until is not None and running.any() and until(np.sqrt(cost / n_used), ~running):
            break
    return BatchIKResult(q=Q, error_px=np.sqrt(cost / n_used), iterations=it, finished=~running)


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
    start_images: tuple[np.ndarray, np.ndarray] | None = None,
    rtol: float = 1e-9,
    max_rank: int | None = None,
    constants: ChainConstants | None = None,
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
        start_images: `image_jacobian`'s (J, s) at q_start when known (a previous solve's
            ``images``): saves the first evaluation.
        rtol: a step that lowers the squared error by less than this fraction (or is predicted
            to, by the linearisation) ends the solve.
        max_rank: step only along J's ``max_rank`` strongest directions (minimum-norm
            Gauss–Newton steps), e.g. `RIGID_DOF` on a redundant arm: a fitted model's
            self-motion is only nearly invisible, and a solve free to slide along it drifts by
            tenths of a radian to gain hundredths of a pixel of noise. None: every direction.
        constants: the chain with other cameras (`projkin.geometry.kinematics.camera_constants`:
            C cameras, ``s_goal`` and ``used`` then (C, M, ...)); None: the model's two.
    """
    s_goal, used = _check_goal(model, s_goal, used, constants)
    q = np.asarray(q_start, dtype=float).copy()
    if q.shape != (model.n_joints,) or not np.isfinite(q).all():
        raise ValueError(f"q_start: expected {model.n_joints} finite numbers, got shape {q.shape}")
    if max_rank is not None and max_rank < 1:
        raise ValueError(f"max_rank: expected at least 1, got {max_rank}")
    n_used = int(used.sum())
    c = chain_constants(model) if constants is None else constants  # once: the model does not change
    if start_images is None:
        r, J, Jf, sf = residual(model, q, s_goal, used, c, True)
    else:
        Jf, sf = start_images
        r, J = (sf - s_goal)[used].ravel(), Jf[used].reshape(-1, model.n_joints)
    cost = r @ r
    mu = None
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007  the count is read after the loop
        if np.sqrt(cost / n_used) < tol_px:
            break
        cost_before = cost
        A = J.T @ J
        g = J.T @ r
        # First-order optimality: the residual is (nearly) orthogonal to the range of J, so
        # the rest of the misfit cannot be reached (noise, model error or a local minimum).
        if g @ g <= 1e-12 * np.sum(J * J) * cost:
            break
        D = np.diag(np.maximum(np.diag(A), 1e-12))
        if mu is None:
            mu = mu0
        improved = False
        if max_rank is not None and max_rank < model.n_joints:
            U, sv, Vt = np.linalg.svd(J, full_matrices=False)
            k_rank = min(max_rank, int(np.sum(sv > 1e-12 * sv[0])))
            dq_gn = -Vt[:k_rank].T @ ((U[:, :k_rank].T @ r) / sv[:k_rank])
        for k in range(8):  # past that, no step of any length helps: a (local) minimum
            if max_rank is not None and max_rank < model.n_joints:
                dq = dq_gn / (1.0 + mu)  # Marquardt damping, relative, within the kept directions
            else:
                dq = -np.linalg.solve(A + mu * D, g)
            norm = np.sqrt(dq @ dq)
            if norm > max_step:
                dq *= max_step / norm
            if k == 0:
                # The linearisation's predicted decrease: below the stopping test's share of
                # the cost, the step would end the solve anyway, so it is not evaluated.
                r_lin = r + J @ dq
                if cost - r_lin @ r_lin < rtol * cost:
                    break
            r_new, J_new, Jf_new, sf_new = residual(model, q + dq, s_goal, used, c, True)
            if np.isfinite(r_new).all() and r_new @ r_new < cost:
                q, r, J, cost, Jf, sf = q + dq, r_new, J_new, r_new @ r_new, Jf_new, sf_new
                mu = max(mu / 3.0, 1e-12)
                improved = True
                break
            mu *= 4.0
        if not improved or dq @ dq < 1e-24:
            break
        if cost_before - cost < rtol * cost_before:
            break
    err = float(np.sqrt(cost / n_used))
    return ImageIKResult(q=q, error_px=err, iterations=it, success=bool(np.isfinite(err)), images=(Jf, sf))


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
    batch: int = 8,
    expected_px: float | None = None,
    constants: ChainConstants | None = None,
) -> ImageIKResult:
    """`solve_image_ik` from q_start, then from random starts around it if that ends in a local
    minimum (error above accept_px) — or always, with ``explore``, until three solutions below
    accept_px are found. Of the solutions below accept_px, those within 0.1 px (or 25 %) of the
    smallest error compete and the one nearest q_start wins; if there is none, the one with the
    smallest error.

    ``explore`` guards against look-alikes: another configuration can put the markers within a
    pixel or two of the goal images, below any acceptance threshold that tolerates noise; it
    loses to the true solution on error.

    The starts run ``batch`` at a time (`solve_image_ik_batch`); a batch ends as soon as three
    solutions below accept_px are found and the solve from q_start (first in the first batch)
    has finished or is still above accept_px, so starts crawling in a local minimum cost nothing
    once enough are found. With ``explore``, when every solution found is more than
    `FAR_SOLUTION` from q_start in some joint, one more round of starts twice as wide looks for
    a nearer one.

    A look-alike can also win by being all the starts find: three solutions at 0.25 px in one
    basin end the search while the goal's own configuration, at 0.01 px, lies beyond the
    spread. With ``expected_px`` (what a reachable target's solution should leave: the target's
    noise, `expected_ik_error_px`), a best error above it by `LOOK_ALIKE_MARGIN_PX` sends up to
    two more rounds of starts, twice and four times as wide; the lowest-error solutions then
    compete as above, so the one that reproduces the target best wins.

    Its work is bounded whatever the target and the joint count: at most 1 + 4 ``n_starts``
    solves (q_start, a round of starts, the far round, the two wider rounds), each of at most
    ``max_iter`` iterations of at most 8 evaluations; a target no start reaches returns the best
    solution found (its error says how far it is). benchmarks/scale_joints.py measures it up to
    the CLI's 32 joints.

    Args:
        rng: generator of the random starts (uniform within ±spread rad of q_start).
        batch: starts solved at once.
        expected_px: RMS error a solution of a reachable target should reach (None: no such
            test).
        constants: as `solve_image_ik` (C cameras).
    """
    q_start = np.asarray(q_start, dtype=float)
    rng = np.random.default_rng(0) if rng is None else rng
    if not explore:
        best = solve_image_ik(model, s_goal, q_start, used, max_iter=max_iter, constants=constants)
        if best.error_px <= accept_px:
            return best
        pending = [q_start + rng.uniform(-spread, spread, size=q_start.shape) for _ in range(n_starts)]
    else:
        best = None
        pending = [q_start] + [q_start + rng.uniform(-spread, spread, size=q_start.shape) for _ in range(n_starts)]

    def search(pending, first):
        # Batches of starts until three solutions below accept_px are found.
        found: list[ImageIKResult] = []
        best_here: ImageIKResult | None = None
        while pending and len(found) < 3:
            starts, pending = np.stack(pending[:batch]), pending[batch:]
            need = 3 - len(found)

            def enough(err, done, wait_first=first, need=need):
                # The solve from q_start is waited for while it is converging (below accept_px):
                # its solution is usually the nearest. Still above it once the others are found,
                # it is crawling in another basin.
                return (not wait_first or done[0] or err[0] > accept_px) and int(
                    np.sum(done & (err <= accept_px))
                ) >= need

            res = solve_image_ik_batch(
                model, s_goal, starts, used, max_iter=max_iter, until=enough, constants=constants
            )
            for k in range(len(starts)):
                r = res.result(k)
                if res.finished[k] and r.error_px <= accept_px:
                    found.append(r)
                elif best_here is None or r.error_px < best_here.error_px:
                    best_here = r
            first = False
        return found, best_here

    found, best_round = search(pending, first=best is None)  # q_start first when exploring
    if explore and found and min(float(np.abs(r.q - q_start).max()) for r in found) > FAR_SOLUTION:
        # Every solution is far from q_start in some joint (a wrist flipped by π, when the
        # straight way crosses the wrist singularity): the nearby one can lie beyond the starts'
        # spread. One more round, twice as wide.
        more, _ = search(
            [q_start + rng.uniform(-2 * spread, 2 * spread, size=q_start.shape) for _ in range(n_starts)], first=False
        )
        found += more
    if best_round is not None and (best is None or best_round.error_px < best.error_px):
        best = best_round
    for wider in (2.0, 4.0) if expected_px is not None else ():
        assert expected_px is not None  # the loop runs only with it
        low = min([r.error_px for r in found] + ([best.error_px] if best is not None else []))
        if low <= expected_px + LOOK_ALIKE_MARGIN_PX:
            break
        more, other = search(
            [q_start + rng.uniform(-wider * spread, wider * spread, size=q_start.shape) for _ in range(n_starts)],
            first=False,
        )
        found += more
        if other is not None and (best is None or other.error_px < best.error_px):
            best = other
    if found:
        low = min(r.error_px for r in found)
        close = [r for r in found if r.error_px <= low + max(0.1, 0.25 * low)]
        return min(close, key=lambda r: np.linalg.norm(r.q - q_start))
    assert best is not None  # every start ends in found or in best_round
    return best


FAR_SOLUTION = 1.0  # rad (m): a solution farther than this from the start in a joint is "far"
#: A solution whose error exceeds a reachable target's expected error by more than this (px)
#: may be a look-alike: the multistart searches wider (`solve_image_ik_multistart`).
LOOK_ALIKE_MARGIN_PX = 0.1


def expected_ik_error_px(model: ProjectiveModel, used: np.ndarray, noise_px: float | None = None) -> float:
    """RMS error (px, per marker image) the exact configuration of a reachable target leaves
    when the target's images carry noise of RMS ``noise_px`` (default: the model's residual,
    the noise its trial images had): the share of the noise the n joints cannot absorb,
    noise · √((2m − n) / 2m) for m marker images (2m coordinates)."""
    used = np.asarray(used, bool)
    m = int(used.sum())
    if noise_px is None:
        noise_px = float(model.residual_rms_px) if np.isfinite(model.residual_rms_px) else 0.0
    if m == 0:
        return 0.0
    return float(noise_px) * float(np.sqrt(max(0.0, (2 * m - model.n_joints) / (2 * m))))


RIGID_DOF = 6  # the markers ride on one rigid link: their images fix at most its 6-dof pose


def _image_rank(s: np.ndarray, null_tol: float) -> int:
    """How many joint directions the images constrain, from J's singular values s (descending).

    At most the plate's 6 degrees of freedom, whatever the threshold says: a fitted model's
    self-motion is only nearly invisible (its singular value can be 1e-4 of the largest), and
    counting it as constrained would leave a 7-joint arm wherever the IK ended on it.
    """
    return min(int(np.sum(s > null_tol * s[0])), RIGID_DOF)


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
            r_new, J_new = residual(model, q + dq, s_goal, used)
            if not (np.isfinite(r_new).all() and r_new @ r_new < r @ r):
                break
            q, r, J = q + dq, r_new, J_new
        return q, r, J

    r, J = residual(model, q, s_goal, used)
    s = np.linalg.svd(J, compute_uv=False)
    if _image_rank(s, null_tol) >= n:
        # No self-motion (the images fix every joint): q_solution is the only nearby solution.
        return ImageIKResult(
            q=q, error_px=float(np.sqrt(r @ r / n_used)), iterations=0, success=bool(np.isfinite(r).all())
        )
    q, r, J = correct(q, r, J)
    err0 = float(np.sqrt(r @ r / n_used))
    step = max_step
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007  the count is read after the loop
        s = np.linalg.svd(J, compute_uv=False)
        k = _image_rank(s, null_tol)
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
            q_new, r_new, J_new = correct(q + dq, *residual(model, q + dq, s_goal, used))
            err_new = float(np.sqrt(r_new @ r_new / n_used))
            if (
                np.isfinite(err_new)
                and err_new <= err0 + slack_px
                and np.linalg.norm(q_new - q_ref) < np.linalg.norm(q - q_ref)
            ):
                q, r, J = q_new, r_new, J_new
                moved = True
                step = min(2 * step, max_step)
                break
            step *= 0.5
        if not moved:
            break
    err = float(np.sqrt(r @ r / n_used))
    return ImageIKResult(q=q, error_px=err, iterations=it, success=bool(np.isfinite(err)))
