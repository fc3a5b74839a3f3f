"""Bundle adjustment of a projective kinematic chain: residuals and analytic Jacobians (eq 26–29).

The chain is parameterised about a reference configuration Q: M(q) = ∏ exp((q_i - Q_i) Ĥ_i) M_Q,
each operator on its 10-dof chart Ĥ_i(δ) = S Ĥ_i⁰ S⁻¹ (design.md §3), each marker as a finite
point (x, y, z, 1) of the conditioned frame. Cameras are fixed (they fix the projective gauge).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import least_squares

from .jacobian import prefix_suffix, projection_jacobian
from .projective_rotation import chart_basis, chart_derivatives, expm_operator, frame_of


@dataclass
class ChainProblem:
    """Observations of a chain and which of its parameters are free.

    Attributes:
        t: (S, n) joint angles relative to the reference configuration.
        obs: (S, 2, M, 2) observed pixels (camera, marker, uv); NaN where missing.
        cameras: (2, 3, 4) fixed projection matrices.
        operators: (n, 4, 4) current operators at the reference.
        markers: (M, 4) current markers at the reference (last coordinate 1).
        free_joints: joints whose operators are optimised.
        free_markers: optimise the markers too.
        weights: (S, 2, M) 1 for used observations, 0 for missing or rejected ones.
    """

    t: np.ndarray
    obs: np.ndarray
    cameras: np.ndarray
    operators: np.ndarray
    markers: np.ndarray
    free_joints: list[int]
    free_markers: bool
    weights: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self):
        if self.weights is None:
            self.weights = np.isfinite(self.obs).all(-1).astype(float)
        self.obs_filled = np.where(np.isfinite(self.obs), self.obs, 0.0)
        self._recentre()

    def _recentre(self) -> None:
        self.bases = {i: chart_basis(self.operators[i]) for i in self.free_joints}

    @property
    def n_params(self) -> int:
        return 10 * len(self.free_joints) + (3 * len(self.markers) if self.free_markers else 0)

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
        """Operators (n, 4, 4), markers (M, 4) and chart generators {joint: (10, 4, 4)} at x."""
        ops = self.operators.copy()
        gens = {}
        for k, i in enumerate(self.free_joints):
            ops[i], gens[i] = chart_derivatives(self.operators[i], self.bases[i], x[10 * k : 10 * k + 10])
        markers = self.markers
        if self.free_markers:
            off = 10 * len(self.free_joints)
            markers = np.c_[x[off:].reshape(-1, 3), np.ones(len(self.markers))]
        return ops, markers, gens

    def evaluate(self, x: np.ndarray, with_jac: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Weighted residuals (S·2·M·2,) and their Jacobian (S·2·M·2, n_params)."""
        ops, markers, gens = self.unpack(x)
        S, n = self.t.shape
        E = expm_operator(ops, self.t)  # (S, n, 4, 4)
        L, R = prefix_suffix(E)
        X = np.einsum("sij,mj->smi", R[:, 0], markers)  # (S, M, 4)
        m = np.einsum("cij,smj->scmi", self.cameras, X)  # (S, 2, M, 3)
        uv = m[..., :2] / m[..., 2:]
        w = self.weights[..., None]
        r = (uv - self.obs_filled) * w
        if not with_jac:
            return r.ravel(), None
        JGP = np.einsum("scmab,cbd->scmad", projection_jacobian(m), self.cameras)  # (S,2,M,2,4)
        cols = []
        for i in self.free_joints:
            a = np.einsum("sij,mj->smi", R[:, i], markers)  # E_i R_{i+1} M
            b = np.einsum("sij,mj->smi", R[:, i + 1], markers)  # R_{i+1} M
            U = np.einsum("scmad,sde->scmae", JGP, L[:, i])
            W = np.einsum("scmad,sde->scmae", JGP, L[:, i + 1])
            G = np.einsum("scmap,smq->scmapq", U, a) - np.einsum("scmap,smq->scmapq", W, b)
            cols.append(np.einsum("scmapq,kpq->scmak", G, gens[i]))  # (S,2,M,2,10)
        if self.free_markers:
            D = np.einsum("scmad,sde->scmae", JGP, R[:, 0])[..., :3]  # (S,2,M,2,3)
            Mn = len(markers)
            Dm = np.zeros(D.shape[:-1] + (Mn, 3))
            idx = np.arange(Mn)
            Dm[:, :, idx, :, idx, :] = D.transpose(2, 0, 1, 3, 4)
            cols.append(Dm.reshape(D.shape[:-1] + (3 * Mn,)))
        J = np.concatenate(cols, axis=-1) * w[..., None]
        return r.ravel(), J.reshape(-1, J.shape[-1])

    def commit(self, x: np.ndarray) -> None:
        """Move the chart origins to x (so the next solve starts at δ = 0)."""
        ops, markers, _ = self.unpack(x)
        self.operators = ops
        self.markers = markers
        self._recentre()

    def x0(self) -> np.ndarray:
        x = np.zeros(self.n_params)
        if self.free_markers:
            x[10 * len(self.free_joints) :] = self.markers[:, :3].ravel()
        return x

    def observation_errors(self) -> np.ndarray:
        """(S, 2, M) Euclidean pixel error of every observation (rejected ones too), NaN if missing."""
        saved = self.weights
        self.weights = np.isfinite(self.obs).all(-1).astype(float)
        try:
            r, _ = self.evaluate(self.x0(), with_jac=False)
        finally:
            self.weights = saved
        err = np.linalg.norm(r.reshape(self.obs.shape), axis=-1)
        err[~np.isfinite(self.obs).all(-1)] = np.nan
        return err


def solve(
    problem: ChainProblem,
    loss: str = "linear",
    f_scale: float = 1.0,
    max_nfev: int = 100,
    rounds: int = 3,
    on_eval: Callable[[], None] | None = None,
    chart_bound: float = 0.5,
) -> ChainProblem:
    """Minimise the pixel residuals of a chain problem in place (LM / TRF with robust loss).

    The chart is re-centred after each round, so the minimal parameterisation stays valid for
    large corrections. Each round bounds the chart coordinates (|δ| ≤ chart_bound), and a round
    that makes an operator's frame H_J degenerate is undone: a projective rotation's H_J is a
    rigid frame seen through the one fixed H_PE, so its conditioning cannot explode, while
    degenerate operators can still mimic short arcs of a trial motion.
    """
    n_op = 10 * len(problem.free_joints)
    lower = np.full(problem.n_params, -np.inf)
    upper = np.full(problem.n_params, np.inf)
    lower[:n_op], upper[:n_op] = -chart_bound, chart_bound
    cond0 = _frame_conditioning(problem)
    for _ in range(rounds):
        cache: dict = {}

        def fun(x):
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = problem.evaluate(x)
                if on_eval is not None:
                    on_eval()
            return cache[key][0]

        def jac(x):
            fun(x)
            return cache[x.tobytes()][1]

        x0 = problem.x0()
        sol = least_squares(
            fun, x0, jac=jac, method="trf", loss=loss, f_scale=f_scale, bounds=(lower, upper),
            x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=max_nfev,
        )
        saved = (problem.operators.copy(), problem.markers.copy())
        problem.commit(sol.x)
        cond = _frame_conditioning(problem)
        if np.any(cond > np.maximum(1e3, 30.0 * cond0)):
            problem.operators, problem.markers = saved
            problem._recentre()
            break
        step = np.abs(sol.x - x0)
        if np.max(step[:n_op], initial=0.0) < 1e-6:
            break
    return problem


def _frame_conditioning(problem: ChainProblem) -> np.ndarray:
    """(len(free_joints),) condition numbers of the free operators' frames H_J."""
    out = []
    for i in problem.free_joints:
        try:
            out.append(np.linalg.cond(frame_of(problem.operators[i])))
        except (ValueError, np.linalg.LinAlgError):
            out.append(np.inf)
    return np.array(out)


def rank_report(problem: ChainProblem, tol: float = 1e-7) -> tuple[float, list[int]]:
    """Conditioning of the normal matrix: (condition number, joints in its near-null space)."""
    _, J = problem.evaluate(problem.x0())
    norms = np.linalg.norm(J, axis=0)
    Js = J / np.maximum(norms, 1e-300)
    _, s, Vt = np.linalg.svd(Js, full_matrices=False)
    cond = float(s[0] / max(s[-1], 1e-300))
    weak: list[int] = []
    for v, sv in zip(Vt, s):
        if sv > tol * s[0]:
            continue
        for k, i in enumerate(problem.free_joints):
            if np.sum(v[10 * k : 10 * k + 10] ** 2) > 0.2 and i not in weak:
                weak.append(i)
    return cond, weak
