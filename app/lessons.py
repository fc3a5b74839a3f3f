"""Five guided exercises for a class, run in the lab itself: each is a few short steps, each
step a thing to do, a question, and the answer *measured in this lab* revealed on request (so
the answer is the student's own data, not a number from the book).

(a) Why one trial motion fixes one joint's operator (the paper's Fig 2, eq 13–14 and 26).
(b) What the fixed and free residuals of Table 1 mean: the noise floor σ√2 (eq 29).
(c) Constant vs adaptive gain, and a fair race of the servo methods (Fig 6, eq 25).
(d) Why a real camera slows the servo down: motion blur, images stamped mid-exposure, command
latency and the image-speed limit learned from markers lost at speed (Setup ▸ Real camera).
(e) Why one resection is enough for a camera that moved (docs/method.md §12; Model ▸ Cameras
that move).
A teacher can follow them from docs/lessons.md without reading the code.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from app.lab import RACE_THRESHOLDS_PX, Lab, blur_lag, camera_summary, first_motion, periods_to, race_rows
from app.lab_state import Phase


@dataclass
class LessonLog:
    """What a lab produced while a class followed the lessons: fits and races, in order.

    Attributes:
        fits: (σ px — the trials' markers' image noise as the detector finds it, the realistic
            images' floor when σ was set below it —, positions per motion, per-joint (joint
            1-based, RMS fixed, RMS free), held-out median px) per fit seen.
        races: (gain mode, λ, λ₀, race rows) per race seen.
        fit_cameras: per fit seen, {"real_camera", "lens" (a lens model kept), "residual_px",
            "held_out_px"}.
        runs: per single servo run seen once it ended (not the race's), what it measured:
            camera on or off, gain, start error, periods to 0.5 px, what the camera did
            (`app.lab.camera_summary`), the first command and first motion (`app.lab.first_motion`)
            and the blur's lag (`app.lab.blur_lag`).
    """

    fits: list = field(default_factory=list)
    races: list = field(default_factory=list)
    fit_cameras: list = field(default_factory=list)
    runs: list = field(default_factory=list)
    _fit_seen: object = None
    _race_seen: tuple = ()
    _run_seen: object = None

    def observe(self, lab: Lab) -> bool:
        """Record a new fit or a finished race; returns whether anything was new."""
        st, new = lab.state, False
        if st.fit is not None and st.fit is not self._fit_seen:
            self._fit_seen = st.fit
            sigma = _trials_sigma(st.trials.meta if st.trials is not None else {}, st.settings.sigma_px)
            noise = lab.pipeline.marker_noise  # None on flat images, which carry σ as drawn
            self.fits.append(
                (
                    sigma if noise is None else noise.effective_px(sigma),
                    st.settings.n_steps,
                    [(j + 1, rf, rr) for j, _n, rf, rr in st.fit.per_joint],
                    st.fit.held_out_median_px,
                )
            )
            self.fit_cameras.append(
                {
                    "real_camera": lab.camera is not None,
                    "lens": st.fit.lens,
                    "residual_px": st.fit.residual_rms_px,
                    "held_out_px": st.fit.held_out_median_px,
                }
            )
            new = True
        log = st.log
        in_race = any(l is log for l in st.race.values())
        if (
            st.phase != Phase.SERVOING
            and log.iterations
            and log is not self._run_seen
            and not in_race
            and len(log.lost) == log.iterations
        ):
            self._run_seen = log
            self.runs.append(
                {
                    "real_camera": log.real_camera,
                    "method": log.method,
                    "gain": st.settings.gain,
                    "start_px": log.error_px[0],
                    "periods": periods_to(log, RACE_THRESHOLDS_PX[0]),
                    "iterations": log.iterations,
                    "final_px": log.error_px[-1],
                    "converged": log.converged,
                    "camera": camera_summary(log),
                    "motion": first_motion(log),
                    "lag": blur_lag(lab, log) if log.real_camera else None,
                }
            )
            new = True
        key = tuple((m, log.iterations) for m, log in st.race.items())
        if st.status.endswith("Race done") and key and key != self._race_seen:
            self._race_seen = key
            s = st.settings
            self.races.append((s.gain, s.lam, s.lam_0, race_rows(st.race)))
            new = True
        return new


@dataclass(frozen=True)
class Step:
    """One step: what to do, what to think about, and the answer measured in the lab."""

    do: str
    question: str
    answer: Callable[[Lab, LessonLog], str]


@dataclass(frozen=True)
class Lesson:
    title: str
    steps: tuple[Step, ...]


def _need_fit(log: LessonLog) -> str | None:
    return None if log.fits else "*Not measured yet: press Run trial motions, then Fit model.*"


def _arcs(lab: Lab, log: LessonLog) -> str:
    st = lab.state
    if not st.trail_history and st.trials is None:
        return "*Not measured yet: press Run trial motions and watch the images.*"
    n = lab.n_joints
    spans = (
        ""
        if st.plan is None
        else ", ".join(f"joint {j + 1}: {np.degrees(v):.0f}°" for j, v in enumerate(st.plan.spans))
    )
    return (
        f"{n} motions, one per joint, each joint alone: every marker traces an arc (a circle "
        f"in space, seen as a conic in each image). Spans this time: {spans}. One rotation axis "
        "per motion, so each arc set belongs to one joint's operator Ĥⱼ alone."
    )


def _fixed_per_joint(lab: Lab, log: LessonLog) -> str:
    if (msg := _need_fit(log)) is not None:
        return msg
    _s, _n, joints, _h = log.fits[-1]
    rows = ", ".join(f"joint {j}: {rf:.2f} px" for j, rf, _rr in joints)
    return (
        "Step 1 of the fit (eq 26) estimates each Ĥⱼ from its own motion only, markers fixed. "
        f"How well each single operator explains its motion (RMS, eq 29): {rows}. Seven "
        "parameters of a projective rotation (eq 13–14) per joint, fixed by the arcs of that "
        "joint's motion alone — the circles you can draw with View ▸ Predicted trial circles."
    )


def _positions_effect(lab: Lab, log: LessonLog) -> str:
    if len(log.fits) < 2:
        return "*Not measured yet: change Positions per motion, Run trial motions and Fit model again.*"
    (_s0, n0, _j0, h0), (_s1, n1, _j1, h1) = log.fits[-2], log.fits[-1]
    return (
        f"Held-out median error (views never used in the fit): {h0:.3f} px with {n0} positions per "
        f"motion, {h1:.3f} px with {n1}. More positions along the same arcs average the noise "
        "down; wider spans (Trial span) pin the axis down better still."
    )


def _noise_floor(lab: Lab, log: LessonLog) -> str:
    if (msg := _need_fit(log)) is not None:
        return msg
    sigma, _n, joints, _h = log.fits[-1]
    free = np.mean([rr for _j, _rf, rr in joints])
    fixed = np.mean([rf for _j, rf, _rr in joints])
    floor = sigma * np.sqrt(2)
    return (
        f"σ = {sigma:.3g} px per coordinate (the markers' image noise as the detector finds it), so "
        f"the distance between a detection and a perfect prediction has RMS σ√2 = {floor:.3f} px: "
        f"the floor no model can beat. Measured: free residual {free:.3f} px (markers re-estimated, "
        f"step 3, eq 28) — {_versus(free, floor)}; fixed {fixed:.3f} px (markers held at their first "
        f"estimate, eq 26–27) — {_versus(fixed, floor)}, fixed markers carrying their own estimation "
        "error. The paper's Table 1: 0.09–0.16 px free, 0.14–0.55 px fixed."
    )


def _trials_sigma(meta: dict, default: float) -> float:
    """The σ the trials were recorded at (the lab writes it in their meta), else ``default``: an
    uploaded file's meta may hold anything."""
    try:
        sigma = float((meta or {}).get("sigma_px", default))
    except (TypeError, ValueError):
        return float(default)
    return sigma if np.isfinite(sigma) and sigma >= 0 else float(default)


def _versus(residual: float, floor: float) -> str:
    """Where a residual sits against the floor σ√2, in words (within 25 %: at it)."""
    if floor <= 0:
        return "with no noise, no floor"
    r = residual / floor
    if r < 0.75:
        return f"below the floor ({r:.2f}×: the fit's parameters absorb part of the noise)"
    return f"at the floor ({r:.2f}×)" if r <= 1.25 else f"above the floor ({r:.2f}×)"


def _noise_scaling(lab: Lab, log: LessonLog) -> str:
    if len(log.fits) < 2:
        return "*Not measured yet: set Noise σ to 0.5, Run trial motions and Fit model again.*"
    (s0, _n0, j0, _h0), (s1, _n1, j1, _h1) = log.fits[-2], log.fits[-1]
    f0, f1 = (np.mean([rr for _j, _rf, rr in j]) for j in (j0, j1))
    ratio, sigma_ratio = f1 / max(f0, 1e-12), s1 / max(s0, 1e-12)
    text = (
        f"Free residual {f0:.3f} px at σ = {s0:.3g}, {f1:.3f} px at σ = {s1:.3g}: ratio {ratio:.1f} for a "
        f"σ ratio of {sigma_ratio:.1f}. "
    )
    if abs(ratio / sigma_ratio - 1.0) <= 0.25:
        return text + "The residual follows the noise (σ√2 each time): it measures the images, not a flaw of the model."
    return text + (
        "The residual does not follow σ here: the same σ twice, or something other than the noise "
        "(too few positions, a lens the pinhole fit cannot absorb) dominates it."
    )


def _race_answer(k: int) -> Callable[[Lab, LessonLog], str]:
    def answer(lab: Lab, log: LessonLog) -> str:
        if len(log.races) < k:
            return f"*Not measured yet: press Race all methods{' again' if k > 1 else ''} and wait for Race done.*"
        gain, lam, lam_0, rows = log.races[k - 1]
        t = RACE_THRESHOLDS_PX[0]
        g = {"constant": f"constant λ = {lam:g}", "adaptive": f"adaptive λ₀ = {lam_0:g}"}.get(gain, f"the {gain} gain")
        parts = [f"{r['method']}: {r['periods_to_px'][f'{t:g}'] or '–'} periods" for r in rows]
        text = f"Periods to {t:g} px with {g}: " + "; ".join(parts) + "."
        if k == 2 and len(log.races) >= 2:
            g0, l0, l00, rows0 = log.races[0]
            a = {r["method"]: r["periods_to_px"][f"{t:g}"] for r in rows0}
            b = {r["method"]: r["periods_to_px"][f"{t:g}"] for r in rows}
            m = rows[0]["method"]
            if a.get(m) and b.get(m):
                text += (
                    f" For {m}: {a[m]} → {b[m]} periods. The adaptive gain is large near the "
                    "target, where a constant gain crawls (exponential approach), and capped "
                    "far from it, where a large gain would jump (the paper's Fig 6)."
                )
        return text

    return answer


def _last_run(log: LessonLog, real_camera: bool) -> dict | None:
    return next((r for r in reversed(log.runs) if r["real_camera"] == real_camera), None)


def _periods(r: dict) -> str:
    t = RACE_THRESHOLDS_PX[0]
    p = "never" if r["periods"] is None else f"{r['periods']} periods"
    return f"{p} to {t:g} px from {r['start_px']:.0f} px ({r['method']}, {r['gain']} gain)"


def _ideal_run(lab: Lab, log: LessonLog) -> str:
    r = _last_run(log, False)
    if r is None:
        return "*Not measured yet: with Real camera off, press Random target, then Start servo and wait for it to end.*"
    cmd, moved = r["motion"]
    moved_txt = (
        ""
        if cmd is None or moved is None
        else (f" The first command (period {cmd}) shows in the joint reading of period {moved}: at once.")
    )
    return (
        f"Ideal cameras: {_periods(r)}. Each image is sharp and taken at the joint reading, and each "
        f"command acts in the period it is sent.{moved_txt}"
    )


def _lens_fit(lab: Lab, log: LessonLog) -> str:
    fit = next((f for f in reversed(log.fit_cameras) if f["real_camera"]), None)
    if fit is None:
        return "*Not measured yet: tick Real camera, press Reset, Run trial motions and Fit model.*"
    cam = lab.camera
    lens = (
        f"k1 {cam.k1:g}, k2 {cam.k2:g}, principal points {cam.principal_offset[0]:+g}, "
        f"{cam.principal_offset[1]:+g} px off centre"
        if cam is not None
        else "the real camera's"
    )
    kept = (
        "kept a lens model: the trial images show the lens's curvature, and the model predicts the "
        "markers where the distorted images have them"
        if fit["lens"]
        else "kept pinhole cameras: these trial images gave too little sign of the lens to fit one"
    )
    ideal = next((f for f in reversed(log.fit_cameras) if not f["real_camera"]), None)
    before = (
        ""
        if ideal is None
        else (f" (ideal cameras: residual {ideal['residual_px']:.3f} px, held-out {ideal['held_out_px']:.3f} px)")
    )
    return (
        f"Through the lens ({lens}) the fit {kept}: residual {fit['residual_px']:.3f} px RMS, held-out "
        f"median {fit['held_out_px']:.3f} px{before}. An off-centre principal point is just another "
        "projective camera: the projective model absorbs it."
    )


def _real_camera_run(lab: Lab, log: LessonLog) -> str:
    r = _last_run(log, True)
    if r is None:
        return (
            "*Not measured yet: with Real camera on (and Reset, trials, fit), press Random target, "
            "then Start servo and wait for it to end.*"
        )
    parts = [f"Real camera: {_periods(r)}"]
    ideal = _last_run(log, False)
    if ideal is not None:
        parts[0] += f"; ideal cameras: {_periods(ideal)}"
    parts[0] += "."
    cmd, moved = r["motion"]
    if cmd is not None and moved is not None:
        late = moved - cmd - 1
        parts.append(
            f"**Latency**: the first command (period {cmd}) shows in the joint reading of period "
            f"{moved}, {late} period{'s' if late != 1 else ''} later than on the ideal plant: every "
            "correction acts late, so the servo plans from where the commands already sent will put "
            "the arm, not from where it is."
        )
    lag = r["lag"]
    if lag is not None:
        parts.append(
            f"**Motion blur**: in period {lag['period']} the markers moved {lag['speed_px']:.0f} px; "
            f"their blurred images were detected {lag['from_reading_px']:.1f} px from where the "
            f"markers were at the joint reading but {lag['from_mid_exposure_px']:.1f} px from "
            "where they were in the middle of the exposure. The images are stamped mid-exposure "
            "(t_image), so the servo compares them with the model at that moment, not at the "
            "reading."
        )
    cam = r["camera"]
    if cam["markers_lost"] or cam["image_speed_px"] is not None:
        text = (
            f"**Markers lost at speed**: {cam['markers_lost']} marker image(s) lost in "
            f"{cam['periods_with_losses']} period(s), {cam['bridged']} of them bridged by the model's "
            "prediction for a period or two"
        )
        if cam["image_speed_px"] is not None:
            text += (
                f"; from those losses the servo learned an image-speed limit of "
                f"{cam['image_speed_px']:.0f} px per period (in force from period "
                f"{cam['image_speed_first_period']}) and slowed down to what the images survive"
            )
        parts.append(text + ".")
    else:
        parts.append(
            "**No marker was lost** at this run's speeds: the servo needed no image-speed limit. A "
            "farther goal (Servo ▸ Goal configuration) moves the markers faster."
        )
    return " ".join(parts)


LESSONS: tuple[Lesson, ...] = (
    Lesson(
        "(a) One trial motion fixes one joint's operator",
        (
            Step(
                "Press **Run trial motions** and watch both camera images (Cameras tab).",
                "How many motions are there, and what does each marker trace during one of them?",
                _arcs,
            ),
            Step(
                "Press **Fit model**. In View, choose *Predicted trial circles* ▸ joint 1, then 2, ….",
                "Why is one joint's motion enough to fix that joint's operator Ĥⱼ?",
                _fixed_per_joint,
            ),
            Step(
                "Set *Positions per motion* to 4, press **Run trial motions** and **Fit model** again.",
                "Does the model predict new views better or worse with fewer positions per motion?",
                _positions_effect,
            ),
        ),
    ),
    Lesson(
        "(b) Fixed vs free residuals (Table 1)",
        (
            Step(
                "With *Noise σ* at 0.1 px, press **Run trial motions**, then **Fit model**; read the "
                "table in the Model folder.",
                "Why can no model reach a residual below σ√2, and which column reaches it?",
                _noise_floor,
            ),
            Step(
                "Set *Noise σ* to 0.5 px, press **Run trial motions** and **Fit model** again.",
                "How do the residuals change with σ?",
                _noise_scaling,
            ),
        ),
    ),
    Lesson(
        "(c) Constant vs adaptive gain, and the race (Fig 6)",
        (
            Step(
                "After a fit, press **Random target**. Set *Gain mode* to constant, λ = 1, then press "
                "**Race all methods** and open the Race tab.",
                "Which method reaches 0.5 px first, and how does a constant gain approach the target?",
                _race_answer(1),
            ),
            Step(
                "Press **Back to start**, set *Gain mode* to adaptive, and press **Race all methods** again.",
                "How many periods does the adaptive gain save, and why?",
                _race_answer(2),
            ),
        ),
    ),
)
#: Beyond the paper's rig (GitHub issue 28): the servo through a real camera (Setup ▸ Real camera).
REAL_CAMERA_LESSON = Lesson(
    "(d) Why a real camera slows the servo down",
    (
        Step(
            "With *Real camera* off (Setup), run the trial motions and fit; set *Gain mode* to planned, "
            "press **Random target**, then **Start servo**.",
            "How many periods does the servo take to 0.5 px with ideal cameras?",
            _ideal_run,
        ),
        Step(
            "Tick *Real camera* (Setup), press **Reset**, then **Run trial motions** and **Fit model**.",
            "The trial images now go through a lens whose principal points are off centre: what does the "
            "fit make of it?",
            _lens_fit,
        ),
        Step(
            "Set *Gain mode* to planned, press **Random target** and **Start servo**; watch the camera "
            "readout under the status (Cameras tab).",
            "Why does the servo slow down, and what did the camera do to it?",
            _real_camera_run,
        ),
    ),
)


def _bump_answer(lab: Lab, log: LessonLog) -> str:
    b = lab.bumps.last_bump
    if b is None:
        return "No camera bumped yet: press **Bump a camera** (Model ▸ Cameras that move) after a fit."
    c = ("left", "right").index(b.camera)
    other = ("left", "right")[1 - c]
    return (
        f"Camera {b.camera} moved: its markers are {b.off_px[c]:.1f} px (median) off the model's predictions, "
        f"camera {other}'s {b.off_px[1 - c]:.2f} px. The arm and the other camera did not move, so the model's "
        f"operators, markers and camera {other} still hold; only camera {b.camera}'s matrix P is no longer "
        "the one the fit found."
    )


def _reregister_answer(lab: Lab, log: LessonLog) -> str:
    f = lab.bumps.last_fit
    if f is None:
        return "Not re-registered yet: press **Random target**, then **Re-register cameras**."
    if not f.moved:
        return f"No camera moved: every camera's markers were within {f.after:.2f} px of the predictions."
    fits = "; ".join(
        f"camera {n}: {f.n_points[n]} marker images, RMS {f.residual_px[n][0]:.2f} → {f.residual_px[n][1]:.3f} px"
        for n in f.moved
    )
    return (
        f"{fits}, from views at {f.n_configurations} joint readings; the predictions are now {f.after:.2f} px off "
        f"(were {f.before:.1f} px). At every reading q the model's markers H(q) M are known points of its "
        "projective frame, and a camera is a 3×4 matrix up to scale: 11 unknowns, two equations per marker "
        "image, so six points or more not all in one plane fix it (the plate turned between the two readings: "
        "not one plane). The operators and markers were not touched and no trial motion was needed; the frame "
        "stays the one the first two cameras fixed."
    )


def _servo_after_answer(lab: Lab, log: LessonLog) -> str:
    f, st = lab.bumps.last_fit, lab.state
    if f is None or st.log is f.log or not st.log.iterations or st.phase == Phase.SERVOING:
        return "No servo run since the re-registration yet: press **Start servo** and wait for it to end."
    p = periods_to(st.log, RACE_THRESHOLDS_PX[0])
    return (
        f"The servo ended at {st.log.error_px[-1]:.2f} px after {st.log.iterations} periods "
        f"({'to 0.5 px in ' + str(p) + ' periods' if p is not None else 'never below 0.5 px'}): its image "
        "Jacobian (eq 19–24) is the model's, with the new camera matrix in place of the old one — nothing "
        "else changed."
    )


def _tracking_answer(lab: Lab, log: LessonLog) -> str:
    runs = lab.state.tracking
    if len(runs) < 2 or lab.state.phase == Phase.SERVOING:
        return "No comparison yet: press **Compare tracking (drifting camera)** and wait for `Race done` (Race tab)."
    off, on = runs["tracking off"], runs["tracking on"]
    end = "converged" if on.converged else f"stopped at {on.error_px[-1]:.2f} px ({on.reason[-1]})"
    return (
        f"Without tracking the servo held the arm still after {off.iterations} periods: {off.reason[-1]}. "
        f"With tracking it {end} after {on.iterations} periods, camera {lab.drift.camera} re-estimated "
        f"{sum('re-estimated' in r for r in on.reason)} times: each period's joint reading and marker images are "
        "one more view for the resection, so the camera is fitted again over a sliding window of readings as it "
        "drifts, and its target moves with it."
    )


#: Beyond the paper (GitHub issue 25): a knocked camera, re-registered by one resection.
MOVED_CAMERA_LESSON = Lesson(
    "(e) Why one resection is enough for a camera that moved",
    (
        Step(
            "After a fit, open Model ▸ Cameras that move and press **Bump a camera**; compare the cyan "
            "predictions with the green detections in both camera panels.",
            "Which camera moved, and what of the model still holds?",
            _bump_answer,
        ),
        Step(
            "Press **Random target** (the cameras see the arm at the goal: a second configuration), then "
            "**Re-register cameras**.",
            "The moved camera is fitted again from two views and no trial motion: why is that enough?",
            _reregister_answer,
        ),
        Step(
            "Press **Start servo**.",
            "Does the servo need anything else after the re-registration?",
            _servo_after_answer,
        ),
        Step(
            "Press **Compare tracking (drifting camera)** (Model ▸ Cameras that move): one camera drifts "
            "while the servo runs, twice from the same start; see both runs in the Race tab.",
            "Why does one run hold still and the other reach the goal?",
            _tracking_answer,
        ),
    ),
)
#: Every lesson the lab offers (its Lessons folder): the paper's three (`LESSONS`), then the real
#: camera's and the moved camera's.
ALL_LESSONS: tuple[Lesson, ...] = LESSONS + (REAL_CAMERA_LESSON, MOVED_CAMERA_LESSON)


def step_markdown(lesson: Lesson, k: int, revealed: bool, lab: Lab, log: LessonLog) -> str:
    """Markdown of step k (0-based) of a lesson; the measured answer when revealed."""
    step = lesson.steps[k]
    text = f"**Step {k + 1} of {len(lesson.steps)}.** {step.do}\n\n**Question:** {step.question}"
    if revealed:
        text += f"\n\n**Answer (measured here):** {step.answer(lab, log)}"
    return text


__all__ = [
    "ALL_LESSONS",
    "LESSONS",
    "MOVED_CAMERA_LESSON",
    "REAL_CAMERA_LESSON",
    "Lesson",
    "LessonLog",
    "Step",
    "step_markdown",
]
