"""The fit of the projective model (``projkin.calibration.calibrate``, in the shared worker pool:
the loop keeps running), judged on the held-out views and aligned to the world only to draw it;
and the metric upgrade (self-calibration, docs/method.md §6) with its standard deviations."""

from __future__ import annotations

import concurrent.futures
import copy
import time
from typing import TYPE_CHECKING

import numpy as np

from app.align import align_projective_to_world
from app.lab.more_cameras import fit_all_cameras
from app.lab.transfer import robot_frame_in, robot_frame_markdown
from app.lab_state import FitSummary, Phase
from app.render import fundamental_from_cameras
from projkin.estimation.calibration import calibrate
from projkin.geometry.kinematics import markers_at, predict_images
from projkin.metric import align_similarity, report_markdown, self_calibrate
from projkin.metric.std import safe_metric_std
from projkin.sim.trials import ground_truth

if TYPE_CHECKING:
    from app.lab.engine import Lab


def metric_with_std(model, trials, urdf_xml: str = ""):
    """Self-calibration and its standard deviations from the fit's covariance, and the cameras in
    the robot's frame when the robot's URDF is given (in the pool)."""
    result = self_calibrate(model, trials)
    return result, safe_metric_std(model), robot_frame_in(model, result, urdf_xml) if urdf_xml else None


class FitRun:
    """The fit (phase ``FITTING``) and the metric upgrade of one lab."""

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self._future: concurrent.futures.Future | None = None
        self._metric_future: concurrent.futures.Future | None = None
        #: ``(chain, RobotFrame, std)`` of the last metric upgrade (`app.lab.transfer.robot_frame_in`).
        self.robot_frame: tuple | None = None
        self._progress: tuple[str, float] = ("", 0.0)
        self._started = 0.0
        #: The trial images are of the model's cameras (False once a camera was re-estimated since
        #: the fit: the metric upgrade then fits the model's own predictions).
        self.trials_match = True

    def start(self) -> None:
        lab = self.lab
        st = lab.state
        st.phase = Phase.FITTING
        st.progress = 0.0
        st.status = "Fitting the projective model…"
        self._progress = ("start", 0.0)
        self._started = time.perf_counter()
        trials = st.trials

        def progress(stage: str, fraction: float) -> None:
            # Called from the worker thread: a tuple assignment is atomic, the loop reads it.
            self._progress = (str(stage), float(fraction))

        fit = fit_all_cameras if len(trials.camera_names) > 2 else calibrate  # Setup ▸ Third camera
        self._future = lab.pool.submit(fit, trials, progress=progress)
        lab.changed()

    def cancel(self) -> None:
        """Drop a running fit (and the planning's): it finishes in the background, its result
        dropped."""
        self.lab.motions.cancel()
        if self._future is not None:
            # Queued: it never runs; running in a worker process: killed (on a thread it finishes
            # in the background, its result dropped).
            self.lab.pool.cancel(self._future)
            self._future = None

    def poll(self) -> None:
        """The loop's step in phase ``FITTING``: progress, or the fitted model."""
        lab = self.lab
        st = lab.state
        if lab.motions.fitting:
            lab.motions.poll_planning()
            return
        fut = self._future
        if fut is None:
            st.phase = Phase.TRIALS_DONE
            return
        stage, frac = self._progress
        ahead = lab.pool.ahead(fut)
        if ahead is not None:
            status = f"Fit queued, {ahead} fit{'s' if ahead != 1 else ''} ahead (one shared worker pool)"
            if status != st.status:
                st.status = status
                self._started = time.perf_counter()  # the fit's own time starts when it runs
                lab.changed()
            return
        if not fut.done():
            new = 100.0 * min(max(frac, 0.0), 1.0)
            if new != st.progress or stage not in st.status:
                st.progress = new
                st.status = f"Fitting the projective model: {stage} ({new:.0f}%)"
                lab.changed()
            return
        self._future = None
        try:
            model = fut.result()
        except Exception as e:
            st.phase = Phase.TRIALS_DONE
            st.status = f"Fit failed: {e}"
            lab.changed()
            return
        self.accept_model(model, time.perf_counter() - self._started)

    def accept_model(self, model, seconds: float) -> None:
        """Take ``model`` as the lab's (fitted in ``seconds``): its summary, alignment, status."""
        lab = self.lab
        st = lab.state
        st.model = model
        self.trials_match = True
        held = self.held_out_errors()
        st.T_world_proj = self.alignment() if lab.on_this_rig else None
        st.fit = FitSummary(
            residual_rms_px=float(model.residual_rms_px),
            held_out_median_px=float(np.median(held)) if held.size else float("nan"),
            per_joint=[(r.joint, r.n_positions, r.rms_fixed_px, r.rms_free_px) for r in model.joints],
            n_outliers=int(model.n_outliers),
            warnings=list(model.warnings),
            seconds=seconds,
            aligned=st.T_world_proj is not None,
            lens=getattr(model, "distortion", None) is not None,
        )
        st.F = fundamental_from_cameras(model.P_left, model.P_right)
        st.progress = 100.0
        st.frame = lab.capture(st.q)
        held_txt = "n/a" if not held.size else f"{st.fit.held_out_median_px:.2f} px"
        st.status = (
            f"Model fitted in {seconds:.1f} s: residual {st.fit.residual_rms_px:.3f} px RMS, "
            f"held-out median {held_txt}. "
            + (
                "Press Random target"
                if lab.on_this_rig
                else f"Download the model (Model ▸ Download): it cannot servo this arm, {lab.transfer.mismatch}"
            )
        )
        st.phase = Phase.FITTED  # last: other threads polling the phase see a complete state
        lab.changed()

    def held_out_errors(self) -> np.ndarray:
        """Pixel distances between model predictions and detections on the held-out views."""
        st = self.lab.state
        if st.held_out is None or len(st.held_out[0]) == 0 or st.model is None:
            return np.zeros(0)
        q, det = st.held_out
        left, right = predict_images(st.model, q)
        err = np.linalg.norm(np.stack([left, right], axis=1) - det, axis=-1)
        return err[np.isfinite(err)]

    def alignment(self) -> np.ndarray | None:
        """4×4 from the projective frame to the world, fitted on the trial configurations.

        Only for drawing: the model's marker points H(q) M₀ against the simulator's true marker
        positions. A real rig has no such ground truth; the method never uses it.
        """
        lab = self.lab
        st = lab.state
        q = st.trials.q
        X_proj = markers_at(st.model.operators, st.model.markers, q).reshape(-1, 4)
        X_world = np.stack([lab.scene.markers_world(qk) for qk in q]).reshape(-1, 3)
        try:
            return align_projective_to_world(X_proj, X_world)
        except ValueError:
            return None

    # --- Metric upgrade ----------------------------------------------------------------------

    @property
    def metric_running(self) -> bool:
        """A metric upgrade runs (or its result waits for the loop)."""
        return self._metric_future is not None

    def start_metric(self, why: str = "") -> None:
        """Self-calibration (docs/method.md §6) in the worker pool: the loop keeps running.
        ``why``: a note shown while it runs (a recomputation's cause)."""
        lab = self.lab
        model = lab.state.model
        # After a re-registration the trial images are the old cameras': the model's predictions.
        trials = lab.state.trials if self.trials_match else None
        lab.state.metric_md = f"*Metric upgrade running{f' ({why})' if why else ''}…*"
        self._metric_future = lab.pool.submit(metric_with_std, copy.deepcopy(model), trials, lab.robot.urdf_xml)
        lab.changed()

    def cameras_moved(self, names: list[str]) -> None:
        """Cameras ``names`` of the model were re-estimated (Re-register cameras, a tracked servo):
        a metric report of the old cameras is stale: dropped with what it placed (the cameras in
        the robot's frame, the metric arm drawn) and recomputed at once."""
        lab = self.lab
        st = lab.state
        self.trials_match = False
        if not st.metric_md:
            return  # no report yet: nothing went stale
        if self._metric_future is not None:
            lab.pool.cancel(self._metric_future)
            self._metric_future = None
        self.robot_frame = None
        st.metric = st.T_world_metric = None
        self.start_metric(f"camera {', '.join(names)} re-registered since the last report: recomputing")

    def poll_metric(self) -> None:
        """Take a finished metric upgrade (every tick, whatever the phase)."""
        if self._metric_future is not None and self._metric_future.done():
            self.finish_metric()

    def finish_metric(self) -> None:
        lab = self.lab
        st = lab.state
        fut, self._metric_future = self._metric_future, None
        assert fut is not None  # finished once, when it is done
        try:
            result, std, self.robot_frame = fut.result()
        except Exception as e:
            st.metric_md = f"Metric upgrade failed: {e}"
        else:
            truth = ground_truth(lab.scene) if lab.on_this_rig else None
            st.metric_md = report_markdown(st.model, result, truth=truth, source=st.data_source, std=std)
            poses = None
            if lab.on_this_rig:
                poses = [lab.scene.rig.T_world_left, lab.scene.rig.T_world_right]
                poses += [cam.T_world_cam for cam in lab.extra]
            st.metric_md += robot_frame_markdown(self.robot_frame, poses, list(st.model.camera_names))
            st.metric = result
            if lab.on_this_rig:
                # Only to draw the recovered robot over the real one: markers at q = 0 and the two
                # camera centres fix the similarity the metric frame is defined up to.
                n = lab.robot.n_joints
                src = np.r_[
                    result.markers_at(np.zeros(n)), result.T_world_left[None, :3, 3], result.T_world_right[None, :3, 3]
                ]
                dst = np.r_[lab.scene.markers_world(np.zeros(n)), lab.scene.rig.centers]
                st.T_world_metric = align_similarity(src, dst)
        lab.changed()

    def close(self) -> None:
        self.cancel()
        if self._metric_future is not None:
            self.lab.pool.cancel(self._metric_future)
