"""What the camera images show, derived from the lab's state: detections, the model's
predictions, the servo targets, the trial-motion trails and predicted circles (the paper's
Fig 2), the epipolar line of a selected marker, and the uncertainty ellipses of the predictions
(the fit's own covariance, docs/method.md §11; magnified, the factor in the caption). With a
fitted lens model (docs/method.md §10) everything the model predicts is drawn as the cameras
measure it: predictions and circles distorted, epipolar lines as curves, ellipses through the
lens's Jacobian.

Shared by the browser lab and the headless report, so both draw the same pictures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from app.lab import Lab
from app.lab_state import Phase
from app.render import Overlay, compose, epipolar_lines, fundamental_from_cameras, roi_around
from projkin.estimation.uncertainty import prediction_covariance, prediction_rms
from projkin.geometry.camera import lenses_of
from projkin.geometry.kinematics import predict_images

if TYPE_CHECKING:
    from projkin.geometry.camera import LensPair
    from projkin.model import ProjectiveModel

#: Joint motion (rad, any joint) after which the ellipses' covariance is computed anew.
ELLIPSE_Q_STEP = 0.02
ELLIPSE_MIN_PX = 12.0  # the largest magnified ellipse reaches this (full-res pixels): about a marker
#: Ellipses are never magnified more than this: ×1000 drew them over everything else.
ELLIPSE_MAX_MAGNIFICATION = 100.0


@dataclass
class ViewOptions:
    """The viewer's choices for the images (GUI "View" folder)."""

    zoom: bool = True
    circles_joint: int | None = None  # draw this joint's predicted trial-motion circles
    epipolar_marker: int | None = 0  # marker whose epipolar lines are drawn, or None
    trails: bool = True
    scale: float = 0.42  # display width / image width: 430 px, the docked panel's image width
    ellipses: bool = True  # uncertainty ellipses around the predicted markers
    ellipse_sigmas: float = 3.0


def magnification(axes: np.ndarray, min_px: float = ELLIPSE_MIN_PX, max_k: float = ELLIPSE_MAX_MAGNIFICATION) -> float:
    """The smallest of 1, 2, 5, 10, 20, ... that makes the largest semi-axis reach min_px, at
    most ``max_k``."""
    axes = np.asarray(axes, dtype=float)
    biggest = float(axes[np.isfinite(axes)].max(initial=0.0))
    k = 1.0
    while k * biggest < min_px and k < max_k:
        k *= 2.5 if str(int(k)).startswith("2") else 2.0
    return k


def ellipse_polylines(
    centres: np.ndarray, covs: np.ndarray, sigmas: float = 3.0, k: float = 1.0, n: int = 41
) -> list[np.ndarray]:
    """Polylines (n, 2) of the sigmas-σ ellipses, magnified k times, of predictions centres
    (M, 2) with covariances (M, 2, 2); none where a prediction is missing."""
    w, V = np.linalg.eigh(covs)  # (M, 2), (M, 2, 2)
    axes = sigmas * np.sqrt(np.maximum(w, 0.0))
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)  # (n, 2)
    ok = np.isfinite(centres).all(-1) & np.isfinite(axes).all(-1)
    return [centres[m] + k * (circle * axes[m]) @ V[m].T for m in np.flatnonzero(ok)]


class OverlayBuilder:
    """Builds :class:`~app.render.Overlay` objects and display images for both cameras."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self._circle_key: tuple[int, bytes] | None = None
        self._circle_model: ProjectiveModel | None = None  # held, not its id(): ids of freed objects get reused
        self._roi_state: dict[int, tuple[tuple, np.ndarray]] = {}
        self._circles: list[list[np.ndarray]] = [[], []]
        self._ellipse_key: tuple | None = None
        self._ellipse_model: ProjectiveModel | None = None
        self._ellipses: tuple[list[list[np.ndarray]], float] = ([[], []], 1.0)
        self._path_std: tuple = (None, None, np.zeros(0))  # (log, model, values so far)
        self._cov: tuple[ProjectiveModel, np.ndarray, np.ndarray] | None = None  # (model, q, (2, M, 2, 2) covariance)
        # (model, its LensPair or None, its F) for the epipolar curves
        self._lens_model: tuple[ProjectiveModel | None, LensPair | None, np.ndarray | None] | None = None

    def ellipses(self, sigmas: float) -> tuple[list[list[np.ndarray]], float]:
        """Per camera, the magnified uncertainty ellipses of the model's predictions at the
        frame's configuration, and the magnification (empty without a model or its uncertainty)."""
        st = self.lab.state
        frame = st.frame
        u = getattr(st.model, "uncertainty", None)
        if u is None or frame is None or frame.predictions is None or not np.isfinite(frame.predictions).any():
            return [[], []], 1.0
        key = (frame.q.tobytes(), sigmas)
        if key != self._ellipse_key or self._ellipse_model is not st.model:
            # The covariance changes slowly with q and costs more than the rest of a display
            # frame: it is recomputed once q has moved ELLIPSE_Q_STEP from where it was last
            # computed; the ellipses themselves follow the predictions at every frame.
            cov = self._cov if self._cov is not None and self._cov[0] is st.model else None
            if cov is None or np.max(np.abs(frame.q - cov[1])) > ELLIPSE_Q_STEP:
                try:
                    C = prediction_covariance(u, frame.q[None])[0]  # (2, M, 2, 2)
                except Exception:  # a picture aid: never take the lab down with it
                    return [[], []], 1.0
                self._cov = (st.model, frame.q.copy(), C)
            else:
                C = cov[2]
            lenses = lenses_of(st.model)
            if lenses is not None and getattr(u, "lens", None) is None:
                # An uncertainty without the lens (older model files): the pinhole predictions'
                # covariance carried to the images as the cameras measure them.
                J = np.stack(
                    [
                        lens.distort_jacobian(lens.undistort(frame.predictions[c]))
                        for c, lens in enumerate(lenses.lenses)
                    ]
                )  # (2, M, 2, 2)
                J[~np.isfinite(J).all(axis=(-1, -2))] = np.eye(2)  # markers not predicted
                C = J @ C @ np.swapaxes(J, -1, -2)
            # One magnification for both images, so that their ellipses compare.
            k = magnification(sigmas * np.sqrt(np.maximum(np.linalg.eigvalsh(C), 0.0)))
            polys = [ellipse_polylines(frame.predictions[c], C[c], sigmas, k) for c in range(2)]
            self._ellipses = (polys, k)
            self._ellipse_key, self._ellipse_model = key, st.model
        return self._ellipses

    def path_std(self, n: int, min_new: int = 1) -> np.ndarray:
        """(n,) the model's predicted RMS image error (px, 1σ) at the servo log's first n
        configurations: how sure the model is along the path (NaN without its uncertainty).

        ``min_new``: compute the periods not seen yet only once there are at least that many
        (NaN for them until then): each computation has a fixed cost of several milliseconds,
        whatever the number of periods (a running servo passes PATH_STD_BATCH)."""
        st = self.lab.state
        log, model = st.log, st.model
        u = getattr(model, "uncertainty", None)
        if u is None or n == 0:
            return np.full(n, np.nan)
        old_log, old_model, vals = self._path_std
        if old_log is not log or old_model is not model:
            vals = np.zeros(0)
        if len(vals) < n and n - len(vals) >= min_new:  # only the periods not seen yet
            try:
                new = prediction_rms(u, np.stack(log.q[len(vals) : n]))
            except Exception:  # a picture aid: never take the lab down with it
                new = np.full(n - len(vals), np.nan)
            vals = np.r_[vals, new]
        self._path_std = (log, model, vals)
        return np.r_[vals[:n], np.full(max(n - len(vals), 0), np.nan)]

    def circles(self, joint: int | None) -> list[list[np.ndarray]]:
        """Per camera, each marker's predicted image path when ``joint`` turns a full circle
        from the current configuration (an ellipse: the image of a circle)."""
        st = self.lab.state
        if joint is None or st.model is None or st.data_source != "simulated" or joint >= self.lab.n_joints:
            return [[], []]
        key = (joint, st.q.tobytes())
        if key != self._circle_key or self._circle_model is not st.model:
            theta = np.linspace(-np.pi, np.pi, 97)
            q = np.repeat(st.q[None], len(theta), axis=0)
            q[:, joint] = st.q[joint] + theta
            left, right = predict_images(st.model, q)  # (K, M, 2), as the cameras measure them
            self._circles = [[uv[:, m] for m in range(uv.shape[1])] for uv in (left, right)]
            self._circle_key, self._circle_model = key, st.model
        return self._circles

    def epipolar_curves(self, det: np.ndarray, m: int) -> list[np.ndarray | None] | None:
        """Per camera, the (K, 2) epipolar curve of the other camera's detection of marker m as
        the fitted lens model predicts it; None when the model has no lens (straight lines)."""
        model = self.lab.state.model
        if self._lens_model is None or self._lens_model[0] is not model:
            lenses = None if model is None else lenses_of(model)
            F = None if lenses is None else fundamental_from_cameras(model.P_left, model.P_right)
            self._lens_model = (model, lenses, F)
        _, lenses, F = self._lens_model
        if lenses is None or F is None:  # F with the lenses
            return None
        # The pinhole line of the other camera's undistorted point, then bent by this lens.
        in_right, in_left = epipolar_lines(F, lenses.left.undistort(det[0, m]), lenses.right.undistort(det[1, m]))
        return [
            None if ell is None else lens.distort_line(ell, self.lab.image_size)
            for ell, lens in ((in_left, lenses.left), (in_right, lenses.right))
        ]

    def overlays(self, options: ViewOptions) -> list[Overlay]:
        lab = self.lab
        st = lab.state
        frame = st.frame
        det = frame.detections if frame is not None else None
        pred = frame.predictions if frame is not None else None
        trails: list[np.ndarray] = []  # per motion (K, 2, M, 2)
        if options.trails and st.phase in (Phase.TRIALS, Phase.TRIALS_DONE, Phase.FITTING, Phase.FITTED):
            trails = [t for t in st.trail_history if len(t)]
            if st.trail:
                trails.append(np.array(st.trail))
            if st.targets is not None:
                trails = []  # once a target is set, the images are about the servo
        circles = self.circles(options.circles_joint)
        ellipses, k = self.ellipses(options.ellipse_sigmas) if options.ellipses else ([[], []], 1.0)
        epi, curves = [None, None], None
        m = options.epipolar_marker
        if (
            st.F is not None
            and st.data_source == "simulated"
            and m is not None
            and det is not None
            and m < det.shape[1]
        ):
            curves = self.epipolar_curves(det, m)
            if curves is None:
                # The line of the right detection in the left image, and vice versa.
                in_right, in_left = epipolar_lines(st.F, det[0, m], det[1, m])
                epi = [in_left, in_right]
        out = []
        head = self.caption_state()
        for c, name in enumerate(("left", "right")):
            caption = f"{name}  |  {head}"
            if ellipses[c]:  # a second line: the first stays short enough for a 400 px image
                caption += f"\n{options.ellipse_sigmas:g}-sigma ellipses x{k:g}"
            out.append(
                Overlay(
                    detections=None if det is None else det[c],
                    predictions=None if pred is None or not np.isfinite(pred).any() else pred[c],
                    targets=None if st.targets is None else st.targets[c],
                    trails=[t[:, c] for t in trails],
                    circles=circles[c] + ellipses[c],
                    epipolar=epi[c],
                    epipolar_curve=None if curves is None else curves[c],
                    selected=m,
                    caption=caption,
                )
            )
        return out

    def caption_state(self) -> str:
        """The captions' state: the phase and the last error, or, while a run is replayed, the
        period shown, its state and its error ("replay: period 10 of 21  |  servoing  |  0.35 px")."""
        st = self.lab.state
        log = st.log
        k = st.view_index
        if k is not None and log.iterations:
            k = min(int(k), log.iterations - 1)
            last = k == log.iterations - 1
            state = st.phase.value if last else "servoing"
            return f"replay: period {k + 1} of {log.iterations}  |  {state}  |  {log.error_px[k]:.2f} px"
        head = st.phase.value
        if st.phase in (Phase.SERVOING, Phase.CONVERGED) and log.error_px:
            head += f"  |  error {log.error_px[-1]:.2f} px"
        return head

    def roi(self, c: int) -> tuple[float, float, float]:
        """Zoom window of camera c: around everything the lab might draw there."""
        st = self.lab.state
        pts = []
        if st.frame is not None:
            pts.append(st.frame.detections[c])
        if st.targets is not None:
            pts.append(st.targets[c])
        if st.targets is None and st.phase in (Phase.TRIALS, Phase.TRIALS_DONE, Phase.FITTING, Phase.FITTED):
            for t in st.trail_history:  # the arcs drawn in these phases
                pts.append(t[:, c].reshape(-1, 2))
        # Keep the window steady over a phase: grow it, never shrink it, until the phase changes.
        key = (self.lab.scene, st.phase, st.targets)
        box = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in pts]) if pts else np.zeros((0, 2))
        box = box[np.isfinite(box).all(axis=1)]
        prev = self._roi_state.get(c)
        same = prev is not None and all(a is b for a, b in zip(prev[0], key, strict=True))
        if same and len(box) and prev is not None:
            box = np.vstack([box, prev[1]])
        if len(box):
            self._roi_state[c] = (key, np.array([box.min(axis=0), box.max(axis=0)]))
            box = self._roi_state[c][1]
        return roi_around(box, self.lab.image_size, pad=70.0)

    def display_images(self, options: ViewOptions) -> list[np.ndarray]:
        """(h, w, 3) RGB display images, left then right."""
        st = self.lab.state
        if st.frame is None:
            W, H = self.lab.image_size
            return [np.zeros((int(H * options.scale), int(W * options.scale), 3), np.uint8)] * 2
        out = []
        for c, ov in enumerate(self.overlays(options)):
            roi = self.roi(c) if options.zoom else None
            out.append(compose(st.frame.images[c], ov, scale=options.scale, roi=roi))
        return out

    def extra_display_images(self, options: ViewOptions) -> list[np.ndarray]:
        """(h, w, 3) RGB display images of the cameras after the first two (Setup ▸ Third camera):
        detections and the model's predictions, the whole image."""
        f = self.lab.state.frame
        if f is None:
            return []
        names = self.lab.extra_names
        return [
            compose(
                f.extra_images[e],
                Overlay(detections=f.extra_detections[e], predictions=f.extra_predictions[e], caption=names[e]),
                scale=options.scale,
            )
            for e in range(len(f.extra_images))
        ]
