"""Large chain problems: Levenberg–Marquardt on normal equations accumulated over chunks of
samples (`bundle.solve` above `bundle.LARGE_PROBLEM_RESIDUALS`): time and memory linear in the
samples, a few (p, p) matrices whatever their number."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from projkin.estimation.losses import loss_terms

if TYPE_CHECKING:
    from projkin.estimation.bundle import ChainProblem

CHUNK_SAMPLES = 1024
# Levenberg–Marquardt's initial damping (times the normal matrix's diagonal); one started at a
# subset's optimum (the final polish on every sample) nearly none: 2 steps, not 7 (same cost to 1e-8).
DAMPING, POLISH_DAMPING = 1e-3, 1e-6


def sample_chunks(problem: ChainProblem, size: int | None = None):
    """The problem restricted to consecutive chunks of its samples (shared chart and state)."""
    size = CHUNK_SAMPLES if size is None else size
    S = len(problem.t)
    for s0 in range(0, S, size):
        sub = copy.copy(problem)
        sl = slice(s0, min(s0 + size, S))
        sub.t, sub.obs, sub.obs_filled, sub.weights = (
            problem.t[sl],
            problem.obs[sl],
            problem.obs_filled[sl],
            problem.weights[sl],
        )
        yield sub


@dataclass
class LMResult:
    """What `levenberg_marquardt` found: the solution, its cost, the evaluations it took."""

    x: np.ndarray
    cost: float
    nfev: int
    converged: bool = False  # stopped by ftol or xtol (not by max_nfev or a damping blow-up)


def normal_equations(problem: ChainProblem, x: np.ndarray, loss: str, f_scale: float, with_jac: bool):
    """(cost, JᵀWJ, JᵀWr) at x, the robust loss on the pixel residuals (IRLS weights ρ'),
    plain squares on the rigidity prior; cost = ½ Σ f_scale² ρ((r/f_scale)²) as scipy's."""
    p = problem.n_params
    A = np.zeros((p, p)) if with_jac else None
    g = np.zeros(p) if with_jac else None
    cost = 0.0
    prior = None
    for sub in sample_chunks(problem):
        r, J = sub.evaluate(x, with_jac=with_jac)
        nd = sub.obs.size
        rd = r[:nd]
        rho = loss_terms(loss, (rd / f_scale) ** 2)
        cost += 0.5 * f_scale**2 * float(np.sum(rho[0]))
        if with_jac:
            Jd = J[:nd]
            Jw = Jd if loss == "linear" else Jd * rho[1][:, None]  # ρ' = 1: no weighted copy of J
            A += Jw.T @ Jd
            g += Jw.T @ rd
        prior = (r[nd:], None if J is None else J[nd:])
    if prior is not None and prior[0].size:  # the prior's rows are the same in every chunk
        rp, Jp = prior
        cost += 0.5 * float(rp @ rp)
        if A is not None and g is not None and Jp is not None:  # with_jac
            A += Jp.T @ Jp
            g += Jp.T @ rp
    return cost, A, g


def levenberg_marquardt(
    problem: ChainProblem,
    x0: np.ndarray,
    loss: str,
    f_scale: float,
    lower: np.ndarray,
    upper: np.ndarray,
    max_nfev: int,
    on_eval: Callable[[], None] | None = None,
    ftol: float = 1e-12,
    xtol: float = 1e-12,
    damping: float = DAMPING,
) -> LMResult:
    """Minimise the (robust) cost of a chain problem within bounds by Levenberg–Marquardt.

    Steps solve (JᵀWJ + μ D) h = -JᵀWr, D the diagonal of JᵀWJ (scale invariance, as scipy's
    ``x_scale="jac"``), and are clipped to the bounds; μ follows Nielsen's update. Each
    evaluation streams the samples in chunks, so memory stays O(chunk · params + params²).
    """
    x = np.clip(x0.astype(float), lower, upper)
    cost, A, g = normal_equations(problem, x, loss, f_scale, True)
    nfev = 1
    if on_eval is not None:
        on_eval()
    D = np.maximum(np.diag(A), 1e-12 * max(float(np.max(np.diag(A), initial=0.0)), 1e-300))
    mu, nu = damping, 2.0
    converged = False
    while nfev < max_nfev:
        D = np.maximum(D, np.diag(A))
        try:
            h = np.linalg.solve(A + mu * np.diag(D), -g)
        except np.linalg.LinAlgError:
            h = np.linalg.lstsq(A + mu * np.diag(D), -g, rcond=None)[0]
        x_new = np.clip(x + h, lower, upper)
        h = x_new - x
        if np.linalg.norm(h) <= xtol * (np.linalg.norm(x) + xtol):
            converged = True
            break
        # The Jacobian at the trial point too: most steps are taken, and its second pass over
        # the samples would cost more than the Jacobian of a step that is not.
        new_cost, A_new, g_new = normal_equations(problem, x_new, loss, f_scale, True)
        nfev += 1
        if on_eval is not None:
            on_eval()
        predicted = -(h @ g + 0.5 * h @ (A @ h))
        ratio = (cost - new_cost) / predicted if predicted > 0 else -1.0
        if np.isfinite(new_cost) and new_cost < cost and ratio > 0:
            decrease = cost - new_cost
            x, cost, A, g = x_new, new_cost, A_new, g_new
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3)
            nu = 2.0
            if decrease <= ftol * max(cost, 1e-300):
                converged = True
                break
        else:
            mu *= nu
            nu *= 2.0
            if mu > 1e16:
                break
    return LMResult(x=x, cost=cost, nfev=nfev, converged=converged)
