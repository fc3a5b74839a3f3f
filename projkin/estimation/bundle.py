"""Bundle adjustment of a projective kinematic chain: residuals and analytic Jacobians (eq 26–29).

The chain is parameterised about a reference configuration Q: M(q) = ∏ exp((q_i - Q_i) Ĥ_i) M_Q,
each operator on the chart of its kind (`joints.JointKind`: Ĥ_i(δ) = S Ĥ_i⁰ S⁻¹, 10 dof for a
rotation, docs/method.md §3, 6 for a translation, §9), each marker as a finite point (x, y, z, 1) of
the conditioned frame. Cameras are fixed (they fix the projective gauge).

Optionally (``rigidity > 0``) a soft *rigidity prior* ties the operators together: every joint of
a rigid arm is one metric twist seen through the same H_PE, so all operators annihilate one dual
absolute quadric, Ĥ_i Q* + Q* Ĥ_iᵀ = 0 (docs/method.md §6; a prismatic joint's Ĥ_i Q* = 0, §9).
Q* (4×4 symmetric, unit norm) is estimated with the chain. The truth satisfies the prior exactly,
so it adds information without bias; it pins the directions a short trial motion leaves
undetermined (a weak wrist joint that could otherwise drift to a degenerate operator that fits its
own trial arc and nothing else).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, overload

import numpy as np
from scipy.optimize import least_squares

from projkin.estimation import chunked
from projkin.estimation.chunked import DAMPING, LMResult, levenberg_marquardt, sample_chunks
from projkin.estimation.losses import data_only_loss
from projkin.geometry.jacobian import prefix_suffix, projection_jacobian
from projkin.geometry.joints import exponentials, kinds_of
from projkin.geometry.kinematics import forward, operators_at
from projkin.geometry.rotations import chart_derivatives

if TYPE_CHECKING:
    from projkin.geometry.camera import LensPair
    from projkin.model import ProjectiveModel

# Above this many pixel residuals (500 samples of 4 markers) the solves switch from scipy's trf
# (an SVD of the whole Jacobian per iteration: 13 s and 225 MB at 20,000 extra samples) to
# Levenberg–Marquardt on normal equations accumulated over chunks of samples (`chunked`): time
# and memory linear in the samples, a few (p, p) matrices whatever their number (3x faster
# already at 2,000 samples, the same minimum).
LARGE_PROBLEM_RESIDUALS = 8_000
# The calibration's chain steps stop once an iteration lowers the cost by less than this many
# noise variances in all (χ²/2 units: the cost of N residuals at noise level σ is about N σ²/2,
# one standard error on one parameter costs σ²/2): a decrease the data cannot tell from zero.
# As a relative tolerance that is NOISE_FLOOR_CHI2 / N, scale-free in σ. Solves whose costs pick
# one candidate among several (step 1's initialisations) converge fully: there a knife-edge
# choice can change the basin the whole fit ends in.
NOISE_FLOOR_CHI2 = 1e-3
CHART_STEP_DONE = 1e-4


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
        free_camera: optimise the right camera's 7 epipolar degrees of freedom too (the left
            camera and the rest of the right one fix the projective gauge): the stereo frame is
            then refined with the kinematic chain instead of from stereo correspondences alone.
        weights: (S, 2, M) 1 for used observations, 0 for missing or rejected ones.
        rigidity: weight of the rigidity prior (0: off), in pixels per unit of
            ‖Ĥ_i Q* + Q* Ĥ_iᵀ‖ / ‖Ĥ_i‖ with ‖Q*‖ = 1.
        quadric: (4, 4) current Q* (estimated from the operators when None and rigidity > 0).
        joint_types: kind of each of the chain's joints (None: read off the operators).
        lens: (2,) division parameters λ (left, right) to fit with the chain (None: pinhole
            cameras, obs already undistorted). The residual is then measured in the images as
            the cameras see them: (1 + λ ρ²)(p - e) - (x - e) for a pinhole projection p and a
            measurement x at ρ = |x - e| / R from the centre e (`camera`, docs/method.md §10).
        lens_centre: (2,) e, or (2, 2) one per camera (left, right); lens_scale: R (pixels).
        free_lens_centre: fit the centres e of both cameras too (4 parameters, pixels, before the
            two λ): the residual's derivative in e is (1 - f) I - (2 λ / R²) (p - e)(x - e)ᵀ.
        charts: (operator bases {joint: basis}, camera basis or None) to use instead of fresh
            ones, with the cameras as given: a stored linearisation's coordinates are defined by
            its own bases (an SVD basis is unique only up to sign and rotation).
    """

    t: np.ndarray
    obs: np.ndarray
    cameras: np.ndarray
    operators: np.ndarray
    markers: np.ndarray
    free_joints: list[int]
    free_markers: bool
    weights: np.ndarray = field(default=None)  # type: ignore[arg-type]  # None: from obs, in __post_init__
    rigidity: float = 0.0
    quadric: np.ndarray | None = None
    free_camera: bool = False
    joint_types: list[str] | None = None
    lens: np.ndarray | None = None
    lens_centre: np.ndarray | None = None
    lens_scale: float = 1.0
    free_lens_centre: bool = False
    charts: tuple | None = None

    def __post_init__(self):
        if self.lens is not None:
            self.lens = np.asarray(self.lens, dtype=float).copy()
            c = np.zeros(2) if self.lens_centre is None else np.asarray(self.lens_centre, float)
            self.lens_centre = np.broadcast_to(c, (2, 2)).copy()  # (camera, uv)
        elif self.free_lens_centre:
            raise ValueError("free_lens_centre needs the lens parameters (lens=...)")
        self.kinds = kinds_of(self.joint_types, self.operators)
        self.joint_types = [k.name for k in self.kinds]
        self.op_slices = {}
        off = 0
        for i in self.free_joints:
            self.op_slices[i] = slice(off, off + self.kinds[i].dof)
            off += self.kinds[i].dof
        self.n_op = off
        if self.weights is None:
            self.weights = np.isfinite(self.obs).all(-1).astype(float)
        self.obs_filled = np.where(np.isfinite(self.obs), self.obs, 0.0)
        if self.rigidity > 0 and self.quadric is None:
            self.quadric = common_quadric(self.operators, joint_types=self.joint_types)[0]
        if self.charts is None:
            self._recentre()
        else:
            cameras = self.cameras
            if self.rigidity > 0:
                self._recentre()  # for the quadric's chart; bases and cameras as given
            self.cameras, self.bases = cameras, dict(self.charts[0])
            if self.free_camera:
                self.camera_basis = self.charts[1]

    @classmethod
    def from_model(
        cls,
        model: ProjectiveModel,
        q: np.ndarray,
        obs: np.ndarray,
        Q: np.ndarray,
        *,
        joint_types: list[str] | None = None,
        weights: np.ndarray | None = None,
        rigidity: float = 0.0,
        free_camera: bool = True,
        lenses: LensPair | None = None,
        free_lens_centre: bool = False,
    ) -> ChainProblem:
        """A fitted model's chain problem about the reference Q (step 3's, eq 16): its operators
        and markers carried to Q, t = q - Q, every joint and the markers free, its two cameras.

        Args:
            model: the fitted model (operators at zero, markers, cameras).
            q: (S, n) joint readings; obs: (S, 2, M, 2) their pixels (NaN where missing).
            Q: (n,) the reference configuration.
            joint_types: the joints' kinds (None: the model's).
            weights: (S, 2, M) (None: 1 where obs is finite).
            rigidity, free_camera, free_lens_centre: as the attributes.
            lenses: a `projkin.geometry.camera.LensPair` whose division parameters (at its λ,
                centres and scale) are fitted with the chain; None: pinhole cameras.
        """
        types = model.joint_types if joint_types is None else joint_types
        M_Q = model.markers @ forward(model.operators, Q, types).T
        lens: dict[str, Any] = {}
        if lenses is not None:
            lens = dict(
                lens=np.array([ln.lam for ln in lenses.lenses]),
                lens_centre=np.stack([ln.centre for ln in lenses.lenses]),
                lens_scale=lenses.left.scale,
                free_lens_centre=free_lens_centre,
            )
        return cls(
            t=q - Q,
            obs=obs,
            cameras=model.cameras,
            operators=operators_at(model.operators, Q, types),
            markers=M_Q / M_Q[:, 3:],
            free_joints=list(range(model.n_joints)),
            free_markers=True,
            weights=weights,  # type: ignore[arg-type]  # None: from obs, in __post_init__
            rigidity=rigidity,
            free_camera=free_camera,
            joint_types=types,
            **lens,
        )

    def _recentre(self) -> None:
        self.bases = {i: self.kinds[i].chart_basis(self.operators[i]) for i in self.free_joints}
        if self.free_camera:
            self.cameras = self.cameras.copy()
            self.cameras[1] /= np.linalg.norm(self.cameras[1])
            self.camera_basis = epipolar_basis(self.cameras[0], self.cameras[1])
        if self.rigidity > 0:
            assert self.quadric is not None  # set by __post_init__
            q = _sym_coords(self.quadric)
            q /= np.linalg.norm(q)
            self.quadric = _sym_matrix(q)
            # Tangent of the unit sphere at Q*: the quadric's scale is a gauge, not a parameter.
            self.quadric_basis = _sym_matrix(np.linalg.svd(q[None])[2][1:])  # (9, 4, 4)
            self.op_scale = 1.0 / np.linalg.norm(self.operators, axis=(1, 2))

    @property
    def n_quadric(self) -> int:
        return 9 if self.rigidity > 0 else 0

    @property
    def n_camera(self) -> int:
        return 7 if self.free_camera else 0

    @property
    def n_lens(self) -> int:
        return 0 if self.lens is None else 6 if self.free_lens_centre else 2

    @property
    def n_params(self) -> int:
        return (
            self.n_op
            + (3 * len(self.markers) if self.free_markers else 0)
            + self.n_camera
            + self.n_quadric
            + self.n_lens
        )

    @property
    def quadric_offset(self) -> int:
        return self.n_params - self.n_lens - self.n_quadric

    def lens_at(self, x: np.ndarray) -> np.ndarray | None:
        """(2,) λ at x, or None."""
        return None if self.lens is None else self.lens + x[self.n_params - 2 :]

    def lens_centre_at(self, x: np.ndarray) -> np.ndarray | None:
        """(2, 2) the lens centres (left, right) at x, or None."""
        if self.lens is None or not self.free_lens_centre:
            return self.lens_centre
        return self.lens_centre + x[self.n_params - 6 : self.n_params - 2].reshape(2, 2)

    def cameras_at(self, x: np.ndarray) -> np.ndarray:
        """(2, 3, 4) cameras at x."""
        if not self.free_camera:
            return self.cameras
        off = self.n_op + (3 * len(self.markers) if self.free_markers else 0)
        cams = self.cameras.copy()
        cams[1] = cams[1] + np.tensordot(x[off : off + 7], self.camera_basis, axes=1)
        return cams

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
        """Operators (n, 4, 4), markers (M, 4) and chart generators {joint: (dof, 4, 4)} at x."""
        ops = self.operators.copy()
        gens = {}
        for i in self.free_joints:
            ops[i], gens[i] = chart_derivatives(self.operators[i], self.bases[i], x[self.op_slices[i]])
        markers = self.markers
        if self.free_markers:
            off = self.n_op
            markers = np.c_[x[off : off + 3 * len(self.markers)].reshape(-1, 3), np.ones(len(self.markers))]
        return ops, markers, gens

    def quadric_at(self, x: np.ndarray) -> np.ndarray:
        """(4, 4) Q* at x (the chart origin plus the tangent step)."""
        off = self.quadric_offset
        return self.quadric + np.tensordot(x[off : off + 9], self.quadric_basis, axes=1)

    def _prior(self, x: np.ndarray, ops: np.ndarray, gens: dict, with_jac: bool):
        """Rigidity residuals (Σ_i len(prior_i),) and their Jacobian (…, n_params)."""
        Qs = self.quadric_at(x)
        n = len(ops)
        w = self.rigidity * self.op_scale  # (n,)
        r = [self.kinds[i].prior(ops[i], Qs) * w[i] for i in range(n)]
        if not with_jac:
            return np.concatenate(r), None
        J = [np.zeros((len(ri), self.n_params)) for ri in r]
        for i in self.free_joints:
            G = gens[i] @ ops[i] - ops[i] @ gens[i]  # (dof, 4, 4) dĤ_i/dδ
            J[i][:, self.op_slices[i]] = self.kinds[i].prior(G, Qs).T * w[i]
        B = self.quadric_basis
        off = self.quadric_offset
        for i in range(n):
            J[i][:, off : off + 9] = self.kinds[i].prior(ops[i][None], B).T * w[i]
        return np.concatenate(r), np.vstack(J)

    @overload
    def evaluate(self, x: np.ndarray, with_jac: Literal[True] = True) -> tuple[np.ndarray, np.ndarray]: ...
    @overload
    def evaluate(self, x: np.ndarray, with_jac: bool) -> tuple[np.ndarray, np.ndarray | None]: ...
    def evaluate(self, x: np.ndarray, with_jac: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Weighted residuals (S·2·M·2,) and their Jacobian (S·2·M·2, n_params)."""
        ops, markers, gens = self.unpack(x)
        cameras = self.cameras_at(x)
        S, n = self.t.shape
        E = exponentials(ops, self.t, self.joint_types)  # (S, n, 4, 4)
        L, R = prefix_suffix(E)
        X = _transport(R[:, 0], markers)  # (S, M, 4)
        m = X[:, None] @ cameras.swapaxes(1, 2)[None]  # (S, 2, M, 3)
        uv = m[..., :2] / m[..., 2:]
        w = self.weights[..., None]
        if self.lens is None:
            r = (uv - self.obs_filled) * w
        else:
            lam, centre = self.lens_at(x), self.lens_centre_at(x)
            assert lam is not None and centre is not None  # self.lens is set
            e = centre[None, :, None, :]  # (1, 2, 1, 2)
            xe = self.obs_filled - e
            rho2 = np.sum(xe * xe, axis=-1) / self.lens_scale**2  # (S, 2, M)
            f = (1.0 + lam[None, :, None] * rho2)[..., None]  # (S, 2, M, 1)
            r = (f * (uv - e) - xe) * w
        if self.rigidity > 0:
            r_p, J_p = self._prior(x, ops, gens, with_jac)
        if not with_jac:
            return (np.r_[r.ravel(), r_p] if self.rigidity > 0 else r.ravel()), None
        PJ = projection_jacobian(m)  # (S, 2, M, 2, 3)
        # Every column of a pixel row is linear in that row of PJ, so the lens's factor f (d/dp of
        # f (p - e) is f) and the weights scale the rows once here, not each block of columns.
        Mn, p = len(markers), self.n_params
        row = w if self.lens is None else f * w  # (S, 2, M, 1)
        PJw = PJ * row[..., None]
        JGP = PJw @ cameras[None, :, None]  # (S,2,M,2,4)
        # One (rows, n_params) array filled block by block (no concatenation, no second copy
        # for the prior's rows).
        n_prior = len(r_p) if self.rigidity > 0 else 0
        J_all = np.zeros((r.size + n_prior, p))
        J = J_all[: r.size].reshape(S, 2, Mn, 2, p)
        # (S, M, 2·2, 4): per sample and marker, both cameras' rows, for batched matmuls.
        JGPm = JGP.transpose(0, 2, 1, 3, 4).reshape(S, Mn, 4, 4)
        for i in self.free_joints:
            # d uv / d δ_k = JGP (L_i G_k a - L_{i+1} G_k b), a = E_i R_{i+1} M, b = R_{i+1} M:
            # (G_k a) first, so no (S, 2, M, 2, 4, 4) outer products are formed; L_i acts on all
            # markers and generators of a sample at once (S products of 4×4 by 4×(M·dof)).
            dof = gens[i].shape[0]
            Ga = np.tensordot(_transport(R[:, i], markers), gens[i], axes=([2], [2]))  # (S, M, dof, 4)
            Gb = np.tensordot(_transport(R[:, i + 1], markers), gens[i], axes=([2], [2]))
            La = (L[:, i] @ Ga.transpose(0, 3, 1, 2).reshape(S, 4, Mn * dof)).reshape(S, 4, Mn, dof)
            Lb = (L[:, i + 1] @ Gb.transpose(0, 3, 1, 2).reshape(S, 4, Mn * dof)).reshape(S, 4, Mn, dof)
            col = JGPm @ La.transpose(0, 2, 1, 3) - JGPm @ Lb.transpose(0, 2, 1, 3)  # (S, M, 4, dof)
            J[..., self.op_slices[i]] = col.reshape(S, Mn, 2, 2, dof).transpose(0, 2, 1, 3, 4)
        off = self.n_op
        if self.free_markers:
            D = (JGP.reshape(S, -1, 4) @ R[:, 0]).reshape(JGP.shape)[..., :3]  # (S,2,M,2,3)
            Jm = J[..., off : off + 3 * Mn].reshape(S, 2, Mn, 2, Mn, 3)  # a view: marker m's block
            idx = np.arange(Mn)
            Jm[:, :, idx, :, idx, :] = D.transpose(2, 0, 1, 3, 4)
            off += 3 * Mn
        if self.free_camera:
            J[:, 1, ..., off : off + 7] = PJw[:, 1] @ np.tensordot(X, self.camera_basis, axes=([2], [2])).transpose(
                0, 1, 3, 2
            )
            off += 7
        off += self.n_quadric  # the quadric's columns: zero on the pixel rows
        if self.lens is not None:
            assert lam is not None  # with f, e, xe and rho2 from the residual's lens branch above
            if self.free_lens_centre:
                pe = uv - e
                for c in range(2):
                    Jc = (1.0 - f[:, c, :, :, None]) * np.eye(2) - (2.0 * lam[c] / self.lens_scale**2) * pe[
                        :, c, :, :, None
                    ] * xe[:, c, :, None, :]
                    J[:, c, ..., off + 2 * c : off + 2 * c + 2] = Jc * w[:, c, :, :, None]
                off += 4
            for c in range(2):
                J[:, c, ..., off + c] = rho2[:, c, :, None] * (uv[:, c] - e[0, c]) * w[:, c]
        if self.rigidity > 0:
            J_all[r.size :] = J_p
            return np.r_[r.ravel(), r_p], J_all
        return r.ravel(), J_all

    def commit(self, x: np.ndarray) -> None:
        """Move the chart origins to x (so the next solve starts at δ = 0)."""
        ops, markers, _ = self.unpack(x)
        self.cameras = self.cameras_at(x)
        if self.lens is not None:
            self.lens_centre = self.lens_centre_at(x)
            self.lens = self.lens_at(x)
        if self.rigidity > 0:
            self.quadric = self.quadric_at(x)
        self.operators = ops
        self.markers = markers
        self._recentre()

    def x0(self) -> np.ndarray:
        x = np.zeros(self.n_params)
        if self.free_markers:
            off = self.n_op
            x[off : off + 3 * len(self.markers)] = self.markers[:, :3].ravel()
        return x

    def observation_errors(self) -> np.ndarray:
        """(S, 2, M) Euclidean pixel error of every observation (rejected ones too), NaN if missing."""
        if len(self.t) > chunked.CHUNK_SAMPLES:  # memory: a chunk of samples at a time
            return np.concatenate([sub.observation_errors() for sub in sample_chunks(self)])
        saved = self.weights
        self.weights = np.isfinite(self.obs).all(-1).astype(float)
        try:
            r, _ = self.evaluate(self.x0(), with_jac=False)
        finally:
            self.weights = saved
        err = np.linalg.norm(r[: self.obs.size].reshape(self.obs.shape), axis=-1)
        err[~np.isfinite(self.obs).all(-1)] = np.nan
        return err


def epipolar_basis(P_left: np.ndarray, P_right: np.ndarray) -> np.ndarray:
    """(7, 3, 4) orthonormal directions of P_right that change the epipolar geometry.

    With P_left fixed, a 4×4 change of frame X keeps it iff P_left X ∝ P_left (5 dimensions:
    the projective ambiguity of the right camera given F, and its scale); the right camera then
    moves along P_right X. The orthogonal complement of those 5 directions in the 12 entries
    of P_right is F's 7 degrees of freedom.
    """
    # Unknowns (vec X (16), μ): P_left X - μ P_left = 0, 12 equations.
    A = np.c_[np.kron(P_left, np.eye(4)), -P_left.ravel()]
    null = np.linalg.svd(A)[2][-5:]  # (5, 17)
    gauge = np.stack([(P_right @ v[:16].reshape(4, 4)).ravel() for v in null])  # (5, 12)
    U = np.linalg.svd(gauge)[2]  # rows: the gauge span first, then its complement
    return U[5:].reshape(7, 3, 4)


_IU4 = np.triu_indices(4)
_SYM_W4 = np.where(_IU4[0] == _IU4[1], 1.0, np.sqrt(2.0))


def _sym_coords(X: np.ndarray) -> np.ndarray:
    """(..., 10) coordinates of symmetric (..., 4, 4) matrices in an orthonormal basis (‖·‖ = ‖X‖_F)."""
    return X[..., _IU4[0], _IU4[1]] * _SYM_W4


def _sym_matrix(c: np.ndarray) -> np.ndarray:
    """Inverse of `_sym_coords`: (..., 10) → symmetric (..., 4, 4)."""
    X = np.zeros(c.shape[:-1] + (4, 4))
    X[..., _IU4[0], _IU4[1]] = c / _SYM_W4
    X[..., _IU4[1], _IU4[0]] = c / _SYM_W4
    return X


def common_quadric(
    operators: np.ndarray, weights: np.ndarray | None = None, joint_types=None
) -> tuple[np.ndarray, np.ndarray]:
    """Dual absolute quadric Q* (4, 4), unit norm, shared by operators (n, 4, 4) in least squares.

    Minimises Σ_i w_i ‖prior_i(Ĥ_i, Q)‖² / ‖Ĥ_i‖² over symmetric unit Q, prior_i the rigidity
    condition of joint i's kind (Ĥ Q + Q Ĥᵀ for a rotation, Ĥ Q for a translation): the
    smallest singular vector of the stacked linear system. Returns ``(Q*, per-operator
    residuals (n,))``.
    """
    ops = np.asarray(operators, dtype=float)
    kinds = kinds_of(joint_types, ops)
    basis = _sym_matrix(np.eye(10))  # (10, 4, 4)
    w = np.ones(len(ops)) if weights is None else np.asarray(weights, dtype=float)
    blocks = []
    for H, wi, kind in zip(ops, w, kinds, strict=True):
        Hn = H / np.linalg.norm(H)
        blocks.append(np.sqrt(wi) * kind.prior(Hn[None], basis).T)  # (equations, 10 unknowns)
    _, _, Vt = np.linalg.svd(np.vstack(blocks))
    Q = _sym_matrix(Vt[-1])
    res = np.array([np.linalg.norm(kind.prior(H, Q)) / np.linalg.norm(H) for H, kind in zip(ops, kinds, strict=True)])
    return Q, res


def _cached_evaluation(problem: ChainProblem, on_eval: Callable[[], None] | None):
    """``(fun, jac)`` for least_squares sharing one ``problem.evaluate`` per x (the last one)."""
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

    return fun, jac


def solve(
    problem: ChainProblem,
    loss: str = "linear",
    f_scale: float = 1.0,
    max_nfev: int = 100,
    rounds: int = 3,
    on_eval: Callable[[], None] | None = None,
    chart_bound: float = 0.5,
    noise_floor: float | None = None,
    damping: float = DAMPING,
) -> ChainProblem:
    """Minimise the pixel residuals of a chain problem in place (LM / TRF with robust loss).

    The chart is re-centred after each round, so the minimal parameterisation stays valid for
    large corrections. Each round bounds the chart coordinates (|δ| ≤ chart_bound), and a round
    that makes an operator's frame H_J degenerate is undone: a projective rotation's H_J is a
    rigid frame seen through the one fixed H_PE, so its conditioning cannot explode, while
    degenerate operators can still mimic short arcs of a trial motion.

    ``noise_floor`` (χ² units, e.g. `NOISE_FLOOR_CHI2`): stop once an iteration lowers the cost
    by less than that many noise variances in all; None: converge fully (relative 1e-12).
    ``damping``: Levenberg–Marquardt's initial damping (the many-sample solver only).
    """
    n_op = problem.n_op
    lower = np.full(problem.n_params, -np.inf)
    upper = np.full(problem.n_params, np.inf)
    lower[:n_op], upper[:n_op] = -chart_bound, chart_bound
    cond0 = _frame_conditioning(problem)
    rho = data_only_loss(loss, problem.obs.size) if problem.n_quadric and loss != "linear" else loss
    ftol = (
        1e-12
        if noise_floor is None
        else max(1e-12, noise_floor / max(2.0 * float(np.count_nonzero(problem.weights)), 1.0))
    )
    for _ in range(rounds):
        fun, jac = _cached_evaluation(problem, on_eval)
        x0 = problem.x0()
        if problem.obs.size > LARGE_PROBLEM_RESIDUALS:
            # Many samples: time and memory linear in them (normal equations in chunks).
            sol = levenberg_marquardt(
                problem, x0, loss, f_scale, lower, upper, max_nfev, on_eval, ftol=ftol, damping=damping
            )
        else:
            sol = least_squares(
                fun,
                x0,
                jac=jac,
                method="trf",
                loss=rho,
                f_scale=f_scale,
                bounds=(lower, upper),
                x_scale="jac",
                xtol=1e-12,
                ftol=ftol,
                gtol=1e-12,
                max_nfev=max_nfev,
            )
        saved = (problem.operators.copy(), problem.markers.copy())
        problem.commit(sol.x)
        cond = _frame_conditioning(problem)
        if np.any(cond > np.maximum(1e3, 30.0 * cond0)):
            problem.operators, problem.markers = saved
            problem._recentre()
            break
        step = np.abs(sol.x - x0)
        # Re-centring only undoes the chart's curvature, second order in the step: after a
        # round of chart steps below 1e-4 the next would move them by ~1e-8 (and it costs a
        # solve's setup and two evaluations).
        if np.max(step[:n_op], initial=0.0) < CHART_STEP_DONE:
            break
        if isinstance(sol, LMResult) and sol.converged and np.max(step[:n_op], initial=0.0) < 0.5 * chart_bound:
            # Converged inside the chart's bounds: a stationary point in every chart, so the next
            # round would stop after two passes over all the samples, moving nothing it can see.
            break
    return problem


def _frame_conditioning(problem: ChainProblem) -> np.ndarray:
    """(len(free_joints),) condition numbers of the free operators' frames H_J."""
    return np.array([problem.kinds[i].conditioning(problem.operators[i]) for i in problem.free_joints])


def rank_report(problem: ChainProblem, tol: float = 1e-7) -> tuple[float, list[int]]:
    """Conditioning of the normal matrix: (condition number, joints in its near-null space)."""
    # The data alone: the rigidity prior's rows and the quadric's columns are left out.
    off = problem.quadric_offset
    keep = np.delete(np.arange(problem.n_params), np.s_[off : off + problem.n_quadric])
    if problem.obs.size > LARGE_PROBLEM_RESIDUALS:
        # Many samples: the same singular values and vectors from the normal matrix,
        # accumulated in chunks, instead of an SVD of the whole (rows, p) Jacobian.
        A = np.zeros((keep.size, keep.size))
        for sub in sample_chunks(problem):
            _, Jc = sub.evaluate(sub.x0())
            Jc = Jc[: sub.obs.size][:, keep]
            A += Jc.T @ Jc
        norms = np.sqrt(np.maximum(np.diag(A), 0.0))
        inv = 1.0 / np.maximum(norms, 1e-300)
        lam, V = np.linalg.eigh(A * inv[:, None] * inv[None, :])
        order = np.argsort(lam)[::-1]
        s, Vt = np.sqrt(np.maximum(lam[order], 0.0)), V[:, order].T
    else:
        _, J = problem.evaluate(problem.x0())
        J = J[: problem.obs.size][:, keep]
        norms = np.linalg.norm(J, axis=0)
        Js = J / np.maximum(norms, 1e-300)
        _, s, Vt = np.linalg.svd(Js, full_matrices=False)
    cond = float(s[0] / max(s[-1], 1e-300))
    weak: list[int] = []
    for v, sv in zip(Vt, s, strict=True):
        if sv > tol * s[0]:
            continue
        for i in problem.free_joints:
            if np.sum(v[problem.op_slices[i]] ** 2) > 0.2 and i not in weak:
                weak.append(i)
    return cond, weak


def _transport(R: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """(S, M, 4) R_s M_m for (S, 4, 4) transforms and (M, 4) markers (evaluate's products are batched
    matmuls, not einsum: the same sums, ~5x faster on these small per-sample matrices)."""
    return (R @ markers.T).swapaxes(1, 2)
