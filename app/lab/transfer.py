"""Files in and out of a lab: uploaded trials (parsed off the loop, checked against this rig),
and the downloads (model, trials, servo log, report; the cameras in the robot's frame as tf,
URDF, OpenCV and ROS files; the target file is the hand targets')."""

from __future__ import annotations

import concurrent.futures
import io
import json
import zipfile
from dataclasses import asdict
from typing import TYPE_CHECKING

import numpy as np

from app.lab.race import RACE_THRESHOLDS_PX, periods_to, race_rows
from app.lab.readout import camera_summary
from app.lab_state import Phase
from projkin import io as pio

if TYPE_CHECKING:
    from app.lab.engine import Lab

CAMERAS = ("left", "right")

#: Largest trials file a lab accepts (a projkin-trials/1 file of thousands of samples is < 5 MB).
MAX_UPLOAD_BYTES = 20 * 2**20
#: What an uploaded trials file may hold (checked before anything is allocated): a 6,000-sample
#: upload's fit held the lab's shared fit worker 62 s; the lab's arms have at most 7 joints. A fit's
#: Jacobian is dense in the markers, so its cost grows with markers²: 2,000 samples of 16 markers fit
#: in 36 s and 0.5 GB, of 64 markers in 152 s and 2.9 GB (past the fit's 120 s limit).
LAB_CAPS = pio.Caps(joints=12, markers=16, samples=2_000)
#: Uploads are parsed here, off the loop thread, so a big file never stalls any lab's loop.
UPLOADS = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="upload")
#: Uploaded trials are of this rig when its cameras see the markers within this of the file's
#: image points (median, px) at the recorded joint readings.
UPLOAD_MATCH_PX = 2.0


def robot_frame_in(model, result, urdf_xml: str) -> tuple | None:
    """``(chain, RobotFrame, std)``: the cameras in the URDF's base frame (`metric --urdf`'s
    route, in the worker pool), or None when the URDF does not fit the model."""
    from projkin.geometry.urdf import parse_urdf
    from projkin.metric.robot_frame import robot_frame
    from projkin.metric.std import robot_frame_std

    try:
        chain = parse_urdf(urdf_xml, n_joints=model.n_joints)
        frame = robot_frame(model, result, chain)
        std = robot_frame_std(model, frame) if model.uncertainty is not None else None
    except (ValueError, np.linalg.LinAlgError):
        return None
    return chain, frame, std


def robot_frame_markdown(
    rf: tuple | None, truth: list[np.ndarray] | None = None, names: list[str] | tuple[str, ...] = CAMERAS
) -> str:
    """The metric report's table of the cameras ``names`` in the robot's frame (metres), with their
    standard deviations and, on the simulator, their errors (``truth``: each camera's pose)."""
    if rf is None:
        return ""
    chain, frame, std = rf
    head = "| camera | centre in the base frame (m) | ± mm | ± ° |" + (" error mm | error ° |" if truth else "")
    lines = [
        "",
        f"### Cameras in the robot's frame (URDF {chain.robot_name}, base link `{chain.base_link}`)",
        "",
        head,
        "|---|---|---|---|" + ("---|---|" if truth else ""),
    ]
    for c, name in enumerate(list(names)[: len(frame.T_base_cam)]):
        T = frame.T_base_cam[c]
        has_sd = std is not None and c < len(std["position_mm"])
        sd = f"{std['position_mm'][c]:.2g} | {std['rotation_deg'][c]:.2g}" if has_sd else "– | –"
        row = f"| {name} | {', '.join(f'{v:.4f}' for v in T[:3, 3])} | {sd} |"
        if truth and c < len(truth):
            R = T[:3, :3] @ truth[c][:3, :3].T
            deg = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
            row += f" {1000 * np.linalg.norm(T[:3, 3] - truth[c][:3, 3]):.2f} | {deg:.3f} |"
        lines.append(row)
    lines += ["", f"Fitted to the model's predictions with the URDF's kinematics: {frame.rms_px:.3g} px RMS."]
    return "\n".join(lines) + "\n"


def check_upload_size(name: str, n_bytes: int) -> None:
    """Raise ValueError naming the file when it is over :data:`MAX_UPLOAD_BYTES`."""
    if n_bytes > MAX_UPLOAD_BYTES:
        raise ValueError(
            f"{name}: {n_bytes / 2**20:.1f} MB is over the lab's upload limit of {MAX_UPLOAD_BYTES / 2**20:.0f} MB"
        )


class Transfers:
    """Uploads and downloads of one lab.

    Attributes:
        mismatch: why the uploaded trial data are not of this rig ("" when they are, or none
            were uploaded; read through ``Lab.upload_mismatch``).
    """

    def __init__(self, lab: Lab) -> None:
        self.lab = lab
        self._load_future: concurrent.futures.Future | None = None
        self._load_name = ""
        self.mismatch = ""  # why uploaded trials are not of this rig ("" = they are)
        self._mismatch_before = ""
        self._downloads: list[tuple[int | None, str, bytes]] = []

    # --- Uploads -------------------------------------------------------------------------------

    def load(self, name: str, content: bytes) -> None:
        """Load trial data (the command): parsed in :data:`UPLOADS`; commands wait meanwhile."""
        st = self.lab.state
        check_upload_size(name, len(content))
        st.status = f"Reading {name} ({len(content) / 2**20:.1f} MB)…"
        self._load_name = name
        self._mismatch_before = self.mismatch  # the lab's data stay these if the file is refused
        self.mismatch = f"{name} is still being read and checked"
        self._load_future = UPLOADS.submit(self.load_named, name, content)
        self.lab.changed()

    @property
    def uploading(self) -> bool:
        """An uploaded file is being read (commands wait)."""
        return self._load_future is not None

    def poll(self) -> bool:
        """Take a parsed upload; True while one is still being parsed (commands wait)."""
        if self._load_future is not None:
            if not self._load_future.done():
                return True
            self.finish_load()
        return False

    def load_named(self, name: str, content: bytes) -> None:
        """:meth:`load_trials` in the upload worker; every error names the file."""
        try:
            self.load_trials(name, content)
        except Exception as e:
            msg = str(e)
            raise ValueError(msg if name in msg else f"{name}: {msg}") from e

    def finish_load(self) -> None:
        lab = self.lab
        fut, self._load_future = self._load_future, None
        assert fut is not None  # finished once, when it is done
        try:
            fut.result()
        except Exception as e:
            # refused: the trial data (and their rig check) are the ones from before the upload
            self.mismatch = self._mismatch_before
            lab.state.status = f"Error: {e}"
            lab.notify(None, "Upload refused", str(e))
            lab.changed()
            return
        self.mismatch = self.check_upload_rig()
        st = lab.state
        if self.mismatch:
            st.status += f". Fit and download only: {self.mismatch}"
        else:
            st.status += " (recorded on this rig: the fitted model can servo the arm)"
        lab.changed()

    def load_trials(self, name: str, content: bytes) -> None:
        """Parse ``content`` as a trials file and make it the lab's trial data (no model yet)."""
        lab = self.lab
        st = lab.state
        if st.phase in (Phase.TRIALS, Phase.FITTING, Phase.SERVOING):  # changed while it was queued
            raise ValueError(f"cannot load trial data while {st.phase.value}")
        # The CLI's loader (same BOM handling and messages), with the lab's caps.
        trials = pio.trials_from_bytes(content, name, LAB_CAPS)
        st.trials = trials
        st.held_out = None
        st.model = None
        st.fit = None
        st.T_world_proj = None
        st.targets = None
        st.plan = None
        st.trail_history = []
        st.data_source = name
        st.phase = Phase.TRIALS_DONE
        st.F = lab.motions.fundamental_from_trials()
        st.status = (
            f"Loaded {name}: {trials.n_samples} samples, {trials.n_joints} joints, "
            f"{trials.n_markers} markers. Press Fit model"
        )
        lab.changed()

    @property
    def on_this_rig(self) -> bool:
        """The trial data (simulated here, or an upload checked against it) are of this rig."""
        return self.lab.state.data_source == "simulated" or not self.mismatch

    @property
    def model_drives_arm(self) -> bool:
        """The model describes this simulated rig, so it can servo the arm."""
        return self.lab.state.model is not None and self.on_this_rig

    @property
    def upload_mismatch(self) -> str:
        """Why the model of uploaded trials cannot drive this arm ("" when it can)."""
        return "" if self.lab.state.data_source == "simulated" else self.mismatch

    def check_upload_rig(self) -> str:
        """Whether the loaded trial data were recorded on this lab's rig: "" if so, else why not.

        Judged on the data, not on the file's labels: at the recorded joint readings, this rig's
        cameras must see the markers where the file says they were seen (a file downloaded from
        a lab with the same robot and seed passes; any other rig or seed does not).
        """
        lab = self.lab
        t, name = lab.state.trials, lab.state.data_source
        if t.n_joints != lab.n_joints:
            return (
                f"{name} has {t.n_joints} joints, this lab's {lab.robot.name} has {lab.n_joints}: "
                "it was recorded on another arm"
            )
        if t.n_markers != lab.scene.n_markers:
            return f"{name} has {t.n_markers} markers, this lab's plate has {lab.scene.n_markers}"
        if tuple(t.image_size) != tuple(lab.image_size):
            return (
                f"{name} has {t.image_size[0]}×{t.image_size[1]} images, this lab's cameras "
                f"{lab.image_size[0]}×{lab.image_size[1]}"
            )
        idx = np.unique(np.linspace(0, t.n_samples - 1, min(t.n_samples, 12)).astype(int))
        seen = np.stack([t.left[idx], t.right[idx]], axis=1)  # (K, 2, M, 2)
        here = np.stack([lab.scene.rig.project(lab.scene.markers_world(t.q[k])) for k in idx])
        d = np.linalg.norm(seen - here, axis=-1)
        med = float(np.nanmedian(d)) if np.isfinite(d).any() else float("inf")
        if not med <= UPLOAD_MATCH_PX:
            return (
                f"{name} was recorded on another rig: at its joint readings this lab's cameras "
                f"see the markers {med:.0f} px (median) from where the file has them (Reset to "
                "the robot and seed it came from, or fit it and download the model)"
            )
        return ""

    # --- Downloads -----------------------------------------------------------------------------

    def download(self, kind: str, client_id: int | None) -> None:
        """Queue a download (the command) for ``client_id``: "model", "trials", "log",
        "report", "target", or the cameras in the robot's frame: "cameras_tf", "cameras_urdf",
        "cameras_opencv", "cameras_ros" (a zip of one YAML per camera)."""
        name, content = {
            "model": ("projkin-model.json", self.model_json),
            "trials": ("projkin-trials.json", self.trials_json),
            "log": ("servo-log.csv", self.servo_log_csv),
            "report": ("report.json", self.report_json),
            "target": ("target.json", self.lab.target_tools.target_json),
            "cameras_tf": ("cameras_tf.json", lambda: self.cameras_file("tf")),
            "cameras_urdf": ("cameras.urdf", lambda: self.cameras_file("urdf")),
            "cameras_opencv": ("cameras_opencv.zip", lambda: self.cameras_file("opencv")),
            "cameras_ros": ("cameras_ros.zip", lambda: self.cameras_file("ros")),
        }[kind]
        self._downloads.append((client_id, name, content()))

    def pop_downloads(self) -> list[tuple[int | None, str, bytes]]:
        out, self._downloads = self._downloads, []
        return out

    @property
    def pending(self) -> bool:
        """Downloads wait to be delivered."""
        return bool(self._downloads)

    def cameras_file(self, kind: str) -> bytes:
        """The cameras in the robot's frame as ``projkin export --to kind`` writes them."""
        from projkin.geometry.camera import camera_lens
        from projkin.geometry.plumb_bob import fit_plumb_bob
        from projkin.io import export
        from projkin.metric.robot_frame import model_pinhole

        rf = self.lab.fitter.robot_frame
        if rf is None:
            raise ValueError("no cameras in the robot frame yet: press Metric upgrade first")
        chain, frame, _ = rf
        model = self.lab.state.model
        names = list(model.camera_names)[: len(frame.T_base_cam)]  # every camera the frame placed
        poses = {name: frame.T_base_cam[c] for c, name in enumerate(names)}
        if kind == "tf":
            return export.tf_json(chain.base_link, poses).encode()
        if kind == "urdf":
            return export.urdf_fragment(chain.base_link, poses).encode()
        pin = model_pinhole(model, frame.q)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            for c, name in enumerate(names):
                lens = camera_lens(model, name)
                covered = pin[c] if lens is None else lens.distort(pin[c])
                k = fit_plumb_bob(lens, frame.K[c], covered, model.image_size).coefficients
                text = (
                    export.opencv_yaml(frame.K[c], k, model.image_size)
                    if kind == "opencv"
                    else export.ros_yaml(name, frame.K[c], k, model.image_size)
                )
                z.writestr(f"{name}.yaml", text)
        return buf.getvalue()

    def model_json(self) -> bytes:
        if self.lab.state.model is None:
            raise ValueError("no model yet: press Fit model first")
        return (pio.dumps(pio.model_to_json(self.lab.state.model)) + "\n").encode()

    def trials_json(self) -> bytes:
        if self.lab.state.trials is None:
            raise ValueError("no trial data yet: press Run trial motions first")
        return (pio.dumps(pio.trials_to_json(self.lab.state.trials)) + "\n").encode()

    def servo_log_csv(self) -> bytes:
        if not self.lab.state.log.iterations:
            raise ValueError("no servo log yet: press Start servo first")
        return self.lab.state.log.to_csv().encode()

    def report(self) -> dict:
        """The headless report (also downloadable from the GUI)."""
        lab = self.lab
        st = lab.state
        fit = st.fit
        return {
            "note": "joint indices in this file are 0-based (the GUI numbers joints from 1)",
            "robot": st.settings.robot,
            "seed": st.settings.seed,
            "sigma_px": st.settings.sigma_px,
            "real_camera": lab.camera is not None,
            "cameras": ["left", "right", *lab.extra_names],
            "camera": None if lab.camera is None else asdict(lab.camera),
            "calibration": None
            if fit is None
            else {
                "residual_rms_px": fit.residual_rms_px,
                "held_out_median_px": fit.held_out_median_px,
                "n_outliers": fit.n_outliers,
                "seconds": fit.seconds,
                "spans_rad": None if st.plan is None else [float(v) for v in st.plan.spans],
                "per_joint": [
                    {"joint": j, "positions": n, "rms_fixed_px": f, "rms_free_px": r} for j, n, f, r in fit.per_joint
                ],
                "warnings": fit.warnings,
                "lens": fit.lens,
            },
            "servo": {
                "converged": st.phase == Phase.CONVERGED,
                "iterations": st.log.iterations,
                "final_error_px": st.log.error_px[-1] if st.log.error_px else None,
                "periods_to_px": {f"{t:g}": periods_to(st.log, t) for t in RACE_THRESHOLDS_PX},
                "camera": camera_summary(st.log),
                "method": st.settings.method,
                "gain": st.settings.gain,
                "lam": st.settings.lam,
                "goal_q": None if st.goal_q is None else [float(v) for v in st.goal_q],
                "final_q": [float(v) for v in st.q],
            },
            "race": race_rows(st.race) if st.race else None,
            "status": st.status,
        }

    def report_json(self) -> bytes:
        return (json.dumps(self.report(), indent=2, default=float) + "\n").encode()
