"""Cameras after the first two in the same bundle (docs/interface.md, "More than two cameras").

The first two cameras fix the projective frame and are fitted as with two (`calibration`); every
camera after them is then resected from the trial samples (`resection.with_more_cameras`), and
the chain — operators, markers and the second camera's epipolar parameters, with the rigidity
prior and the lens of the first two — is refined on the images of all cameras at once, the
extra cameras held at their resection; then they are resected again from the refined chain.
The extra cameras' observations enter as pinhole points (undistorted by their own lens).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import least_squares

from projkin.estimation.bundle import ChainProblem
from projkin.estimation.calibration import RIGIDITY
from projkin.estimation.resection import with_more_cameras
from projkin.estimation.uncertainty import fit_uncertainty
from projkin.geometry.camera import camera_lens, lenses_of
from projkin.geometry.kinematics import forward, operators_at_zero
from projkin.geometry.resection import project
from projkin.model import ProjectiveModel
from projkin.trials import TrialData

OUTLIER_PX = 3.0  # an extra camera's observation this far off its resection (and 5 σ̂) is left out


def _first_two_problem(model: ProjectiveModel, trials: TrialData, rigidity: float) -> tuple[ChainProblem, np.ndarray]:
    """The final chain problem of the first two cameras at the model (no refit), and Q."""
    Q = trials.infer_reference_q() if model.reference_q is None else np.asarray(model.reference_q, float)
    obs = np.stack([trials.left, trials.right], axis=1)
    weights = np.isfinite(obs).all(-1).astype(float)
    for s, m, c in model.outliers:
        if s < len(weights) and c < 2:
            weights[s, c, m] = 0.0
    chain = ChainProblem.from_model(
        model, trials.q, obs, Q, weights=weights, rigidity=rigidity, free_camera=True, lenses=lenses_of(model)
    )
    return chain, Q


def _extra_problem(chain: ChainProblem, P: np.ndarray, points: np.ndarray, used: np.ndarray) -> ChainProblem:
    """One extra camera's observations (S, M, 2) (pinhole; ``used`` (S, M)) as a chain problem
    on the same chart as ``chain``: its parameters are ``chain``'s operators and markers."""
    obs = np.stack([points, np.full_like(points, np.nan)], axis=1)
    weights = np.zeros(obs.shape[:-1])
    weights[:, 0] = used
    return ChainProblem(
        t=chain.t,
        obs=obs,
        cameras=np.stack([P, P]),
        operators=chain.operators,
        markers=chain.markers,
        free_joints=list(range(len(chain.operators))),
        free_markers=True,
        weights=weights,
        joint_types=chain.joint_types,
        charts=({i: chain.bases[i] for i in chain.free_joints}, None),
    )


def _solve_together(chain: ChainProblem, extras: list[ChainProblem], n_arm: int) -> None:
    """Least squares over ``chain``'s parameters on its residuals and the extra cameras' (which
    depend on its first ``n_arm``: operators and markers); ``chain`` moved to the solution."""

    def fun(x: np.ndarray) -> np.ndarray:
        r = [chain.evaluate(x, with_jac=False)[0]]
        return np.concatenate(r + [e.evaluate(x[:n_arm], with_jac=False)[0] for e in extras])

    def jac(x: np.ndarray) -> np.ndarray:
        blocks = [chain.evaluate(x)[1]]
        for e in extras:
            Je = e.evaluate(x[:n_arm])[1]
            blocks.append(np.c_[Je, np.zeros((len(Je), chain.n_params - n_arm))])
        return np.vstack(blocks)

    fit = least_squares(fun, chain.x0(), jac=jac, method="trf", x_scale="jac", max_nfev=30)
    chain.commit(fit.x)


def refine_with_more_cameras(
    model: ProjectiveModel, trials: TrialData, rigidity: float = RIGIDITY, rounds: int = 2
) -> ProjectiveModel:
    """The model of the first two cameras of ``trials`` with the cameras after them resected and
    the chain refined on every camera's images (see the module's note).

    Args:
        model: `calibration.calibrate` of ``trials`` (its first two cameras).
        trials: trial data naming three or more cameras.
        rigidity: the rigidity prior's weight the model was fitted with.
        rounds: refinements (each followed by a new resection of the extra cameras).
    """
    out = with_more_cameras(model, trials)
    names = list(trials.camera_names)
    if len(names) <= 2:
        return out
    chain, Q = _first_two_problem(out, trials, rigidity)
    n_arm = chain.n_op + 3 * len(chain.markers)  # the extra cameras' problems: operators and markers
    for _ in range(rounds):
        extras = []
        for name in names[2:]:
            lens = camera_lens(out, name)
            x = trials.points(name)
            pin = x if lens is None else lens.undistort(x)
            ops0, M0 = out.operators, out.markers
            X = np.einsum("sij,mj->smi", forward(ops0, trials.q, out.joint_types), M0)
            d = np.linalg.norm(project(out.camera(name), X) - pin, axis=-1)
            ok = np.isfinite(d)
            sigma = 1.4826 * np.median(d[ok]) / np.sqrt(2.0) if ok.any() else 0.0
            used = ok & (d <= max(OUTLIER_PX, 5.0 * sigma))
            extras.append(_extra_problem(chain, out.camera(name), np.where(used[..., None], pin, np.nan), used))

        _solve_together(chain, extras, n_arm)
        types = out.joint_types
        ops_zero = operators_at_zero(chain.operators, Q, types)
        pair = None  # the first two cameras' lenses under "left" and "right", as calibrate writes them
        if out.distortion is not None:
            pair = {"model": out.distortion.get("model", "division")}
            for c, (slot, name) in enumerate((("left", names[0]), ("right", names[1]))):
                entry = dict(out.distortion[name])
                if chain.lens is not None:
                    entry["lambda"] = float(chain.lens[c])
                pair[slot] = entry
        two = dataclasses.replace(
            out,
            operators=ops_zero,
            markers=np.linalg.solve(forward(ops_zero, Q, types), chain.markers.T).T,
            P_left=chain.cameras[0],
            P_right=chain.cameras[1],
            camera_names=["left", "right"],
            more_cameras={},
            distortion=pair,
        )
        out = with_more_cameras(two, trials)
    try:
        uncertainty = fit_uncertainty(chain, Q)  # the first two cameras' share (the others as exact)
    except Exception:  # an optional extra, as in calibrate
        uncertainty = None
    extra = names[2:]
    which = f"camera{'s' if len(extra) > 1 else ''} {', '.join(extra)}"
    notes = list(out.warnings) + [f"the chain refined on the images of {which} too"]
    return dataclasses.replace(out, uncertainty=uncertainty, warnings=notes)
