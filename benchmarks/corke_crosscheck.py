"""Cross-check of the calibrated IBVS baseline against Peter Corke's Machine Vision Toolbox.

Two checks, both against machinevision-toolbox-python (an optional dependency:
``pip install -e '.[corke]'``; without it the script says so and exits):

1. The interaction matrix: `projkin.baselines.ibvs.interaction_matrix` (normalised image
   coordinates, camera twist (v, ω)) taken to pixels, against ``CentralCamera.visjac_p`` at random
   image points and depths.
2. Corke's classic 4-point IBVS example (a free-flying camera, four points on a 0.5 m square,
   start pose Trans(1, 1, -3)·Rz(0.6), goal a 400 px square about the principal point, true
   depths, constant gain λ, stop below 0.5 px of error norm): his ``IBVS`` class against the same
   loop with our baseline's law (``interaction_matrix`` and ``damped_pinv``, v = -λ L⁺ e in
   normalised units). Same camera, same pose update (``SE3.Delta``), same stopping rule: the step
   counts and the trajectories must agree.

    python benchmarks/corke_crosscheck.py

Writes benchmarks/results/corke_crosscheck.md and corke_crosscheck.json.
"""

from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path

import numpy as np

from _common import RESULTS, Run, parser, write_json, write_markdown
from projkin.baselines.ibvs import interaction_matrix
from projkin.control.law import damped_pinv

GAINS = (0.08, 0.1)
ETERM_PX = 0.5  # Corke's IBVS default termination threshold on ‖e‖ (px)


def toolbox():
    """(machinevisiontoolbox, spatialmath) modules, or None when the toolbox is not installed."""
    try:
        import machinevisiontoolbox as mvt
        import spatialmath as sm
    except ImportError:
        return None
    return mvt, sm


def interaction_check(mvt, rng: np.random.Generator, n_points: int = 200) -> dict:
    """Largest difference between our interaction matrix (to pixels) and ``visjac_p``."""
    cam = mvt.CentralCamera.Default()
    K = cam.K
    uv = np.c_[rng.uniform(0, 1000, n_points), rng.uniform(0, 1000, n_points)]  # (N, 2) px
    Z = rng.uniform(0.5, 5.0, n_points)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    ours = interaction_matrix(x, y, Z) * np.array([K[0, 0], K[1, 1]])[None, :, None]  # (N, 2, 6) px
    his = cam.visjac_p(uv.T, Z).reshape(n_points, 2, 6)
    scale = float(np.max(np.abs(his)))
    return {"points": n_points, "max_abs_diff": float(np.max(np.abs(ours - his))), "max_abs": scale,
            "max_rel_diff": float(np.max(np.abs(ours - his)) / scale)}


def classic_setup(mvt, sm):
    """Corke's classic 4-point example: camera at its start pose, world points, goal pixels."""
    camera = mvt.CentralCamera.Default(pose=sm.SE3.Trans(1, 1, -3) * sm.SE3.Rz(0.6))
    P = mvt.mkgrid(2, side=0.5, pose=sm.SE3.Tz(3))
    p_d = 200 * np.array([[-1, -1, 1, 1], [-1, 1, 1, -1]]) + np.c_[camera.pp]
    return camera, P, p_d


def run_corke(mvt, sm, lam: float, niter: int = 500) -> dict:
    """His ``IBVS`` class on the example (true depth): steps and the camera poses."""
    camera, P, p_d = classic_setup(mvt, sm)
    ibvs = mvt.IBVS(camera, P=P, p_d=p_d, lmbda=lam, eterm=ETERM_PX, graphics=False)
    with contextlib.redirect_stdout(io.StringIO()):  # it prints how it finished
        ibvs.run(niter)
    poses = np.stack([np.asarray(h.pose.A) for h in ibvs.history])
    return {"steps": len(ibvs.history), "final_error_px": float(ibvs.history[-1].enorm), "poses": poses}


def run_ours(mvt, sm, lam: float, niter: int = 500) -> dict:
    """The same loop with our baseline's control law: v = -λ L⁺ e (normalised units, true depth)."""
    camera, P, p_d = classic_setup(mvt, sm)
    K = camera.K
    Kinv = np.linalg.inv(K)
    s_star = (Kinv @ np.r_[p_d, np.ones((1, p_d.shape[1]))])[:2]  # (2, N) normalised
    poses, enorm = [], float("nan")
    for _ in range(niter):
        uv = camera.project_point(P)  # (2, N) px: the same camera model measures both runs
        depth = (camera.pose.inv() * P)[2]
        enorm = float(np.linalg.norm((uv - p_d).ravel(order="F")))
        done = enorm < ETERM_PX
        s = (Kinv @ np.r_[uv, np.ones((1, uv.shape[1]))])[:2]
        L = interaction_matrix(s[0], s[1], depth).reshape(-1, 6)  # rows (x₁, y₁, x₂, …)
        e = (s - s_star).ravel(order="F")
        v = -lam * (damped_pinv(L)[0] @ e)
        camera.pose @= sm.SE3.Delta(v)
        poses.append(np.asarray(camera.pose.A))
        if done:
            break
    return {"steps": len(poses), "final_error_px": enorm, "poses": np.stack(poses)}


def main(out: Path = RESULTS) -> dict | None:
    run = Run(__file__)
    mods = toolbox()
    if mods is None:
        print("machinevision-toolbox-python is not installed (pip install -e '.[corke]'): cross-check skipped")
        return None
    mvt, sm = mods
    from importlib.metadata import version

    res = {"toolbox": f"machinevision-toolbox-python {version('machinevision-toolbox-python')}",
           "interaction": interaction_check(mvt, np.random.default_rng(0)), "classic": []}
    for lam in GAINS:
        his, ours = run_corke(mvt, sm, lam), run_ours(mvt, sm, lam)
        n = min(len(his["poses"]), len(ours["poses"]))
        dev = float(np.max(np.abs(his["poses"][:n] - ours["poses"][:n])))
        res["classic"].append({"lam": lam, "corke_steps": his["steps"], "ours_steps": ours["steps"],
                               "corke_final_px": his["final_error_px"], "ours_final_px": ours["final_error_px"],
                               "max_pose_diff": dev})
    meta = run.meta()
    write_json(out / "corke_crosscheck.json", res, meta)
    write_report(res, out / "corke_crosscheck.md", meta)
    return res


def write_report(res: dict, path: Path, meta: dict | None = None) -> None:
    ic = res["interaction"]
    lines = ["# Cross-check against Peter Corke's Machine Vision Toolbox (`benchmarks/corke_crosscheck.py`)", "",
             f"{res['toolbox']}. **Interaction matrix**: `projkin.baselines.ibvs.interaction_matrix` taken to "
             f"pixels against `CentralCamera.visjac_p` (default camera, f = 800 px) at {ic['points']} random "
             f"image points and depths 0.5–5 m: largest difference {ic['max_abs_diff']:.1e} "
             f"(relative to the largest entry, {ic['max_rel_diff']:.1e}).", "",
             "**Classic 4-point IBVS example** (free-flying camera, start Trans(1, 1, -3)·Rz(0.6), goal a 400 px "
             "square about the principal point, true depths, constant gain λ, stop once ‖e‖ < 0.5 px): Corke's "
             "`IBVS` class against the same loop with our baseline's law (`interaction_matrix`, `damped_pinv`, "
             "v = -λ L⁺ e in normalised units); same camera, pose update and stopping rule.", "",
             "| λ | steps: Corke's IBVS | steps: projkin's IBVS law | final ‖e‖ [px]: Corke / ours | "
             "largest camera-pose difference over the run |",
             "|---:|---:|---:|---|---:|"]
    for r in res["classic"]:
        lines.append(f"| {r['lam']:g} | {r['corke_steps']} | {r['ours_steps']} | "
                     f"{r['corke_final_px']:.3f} / {r['ours_final_px']:.3f} | {r['max_pose_diff']:.1e} |")
    write_markdown(path, lines, meta)


def cli() -> None:
    a = parser(__doc__).parse_args()
    if main(a.out) is not None:
        print((a.out / "corke_crosscheck.md").read_text())


if __name__ == "__main__":
    sys.exit(cli())
