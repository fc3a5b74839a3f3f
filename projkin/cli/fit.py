"""``projkin calibrate``, ``predict`` and ``plan`` (docs/interface.md): the fit of eq 26–29, its
predictions (eq 10, 16) with their covariance (§11), and trial motions planned from a model."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings

import numpy as np

from projkin import io as pio
from projkin.cli.common import (
    EXIT_OK,
    CommandError,
    Progress,
    check_calibratable,
    check_output,
    fmt_px,
    info_stream,
    model_uncertainty,
    module,
    one_line,
    points_json,
    read_joint_limits,
    read_q_file,
    same_file,
    write_line,
)
from projkin.model import ProjectiveModel
from projkin.trials import TrialData


def calibration_report(m: ProjectiveModel, t: TrialData | None = None, numerical: list[str] | None = None) -> str:
    """Short human-readable report of a fitted model (per-joint residuals, outliers, warnings)."""
    lines = []
    if t is not None:
        lines.append(f"data: {t.n_samples} samples, {t.n_joints} joints, {t.n_markers} markers")
    lines.append("joint  positions  rms fixed [px]  rms free [px]")
    reports = {r.joint: r for r in m.joints}
    for j in range(m.n_joints):
        r = reports.get(j)
        free = r.rms_free_px if r is not None else (m.per_joint_rms_px[j] if j < len(m.per_joint_rms_px) else None)
        flag = "  rank deficient" if r is not None and r.rank_deficient else ""
        lines.append(
            f"{j + 1:5d}  {(r.n_positions if r is not None else '-'):>9}  "
            f"{fmt_px(r.rms_fixed_px if r is not None else None):>14}  {fmt_px(free):>13}{flag}"
        )
    obs = f" over {m.n_observations} observations" if m.n_observations else ""
    lines.append(f"overall RMS: {fmt_px(m.residual_rms_px)} px{obs}")
    lines.append(f"outliers: {m.n_outliers}")
    if m.uncertainty is not None and t is not None:
        lines.append(_typical_error_line(m, t))
    if m.warnings:
        lines.append(f"warnings ({len(m.warnings)}):")
        lines += [f"  - {one_line(w)}" for w in m.warnings]
    else:
        lines.append("warnings: none")
    if numerical:
        lines.append(f"numerical warnings during the fit: {len(numerical)} (first: {one_line(numerical[0])})")
    return "\n".join(lines)


def _typical_error_line(m: ProjectiveModel, t: TrialData) -> str:
    """The predicted held-out error at typical configurations (from the fit's covariance)."""
    try:
        e = module("projkin.estimation.uncertainty").typical_error(m, t)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return f"predicted held-out error: not available ({one_line(str(exc))})"
    return (
        f"predicted held-out error: median {fmt_px(e['median_px'])} px, RMS {fmt_px(e['rms_px'])} px "
        f"(noise-free truth, random configurations within the trial motions' ranges; "
        f"noise σ̂ = {fmt_px(e['sigma_px'])} px)"
    )


def cmd_calibrate(args: argparse.Namespace) -> int:
    trials = pio.load_trials(args.trials)
    check_output(args.output, args.trials)  # fail before a long fit rather than after it
    check_calibratable(trials, args.trials)

    calibration = module("projkin.estimation.calibration")
    progress = Progress(sys.stderr, enabled=not args.quiet)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = calibration.calibrate(
                trials, progress=progress, rigidity=args.rigidity, distortion=getattr(args, "distortion", "auto")
            )
        except np.linalg.LinAlgError as e:  # before ValueError: it is a subclass
            raise CommandError(f"calibrate: {args.trials}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"calibrate: {args.trials}: {e}") from None
        finally:
            progress.close()
    if not isinstance(model, ProjectiveModel):
        raise CommandError(f"internal: calibrate returned a {type(model).__name__}, not a ProjectiveModel")
    if list(trials.camera_names) != ["left", "right"]:  # named cameras, or more than two
        try:
            if len(trials.camera_names) > 2:  # the others resected, then in the same bundle
                more = module("projkin.estimation.more_cameras")
                model = more.refine_with_more_cameras(model, trials, rigidity=args.rigidity)
            else:
                model = module("projkin.estimation.resection").with_more_cameras(model, trials)
        except np.linalg.LinAlgError as e:
            raise CommandError(f"calibrate: {args.trials}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"calibrate: {args.trials}: {e}") from None
    pio.save_model(model, args.output)
    numerical = [str(w.message) for w in caught]
    info = info_stream(args.output)
    if info is sys.stdout:
        print(f"model written to {args.output}", file=info)
    print(calibration_report(model, trials, numerical), file=info, flush=True)
    return EXIT_OK


def cmd_predict(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    q = read_q_file(args.q_file, model.n_joints)
    names = list(model.camera_names)
    shape = (len(q), model.n_markers, 2)
    if len(q):
        kinematics = module("projkin.geometry.kinematics")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # NaN for markers behind a camera is a result, not news
            if len(names) == 2:
                pair = kinematics.predict_images(model, q)  # as the cameras measure them
                images = {names[0]: pair[0], names[1]: pair[1]}
            else:
                images = kinematics.predict_all_images(model, q)
        images = {name: np.asarray(images[name], dtype=float) for name in names}
        if any(v.shape != shape for v in images.values()):
            got = ", ".join(str(v.shape) for v in images.values())
            raise CommandError(f"internal: predict returned shapes {got}, expected {shape}")
    else:
        images = {name: np.empty((0, model.n_markers, 2)) for name in names}
    out = {name: points_json(images[name]) for name in names}
    if args.covariance:
        left, right = images[names[0]], images[names[1]]
        covs = prediction_covariance_json(model, q, left, right, args.model, args.trials)
        out[f"{names[0]}_cov"], out[f"{names[1]}_cov"] = covs["left_cov"], covs["right_cov"]
        if len(names) > 2:
            out.update(more_cameras_covariance_json(model, q, images, args.model, args.trials))
    write_line(sys.stdout, out)
    return EXIT_OK


def more_cameras_covariance_json(model: ProjectiveModel, q: np.ndarray, images: dict, where: str, trials_path) -> dict:
    """``{"<name>_cov"}`` for the cameras after the first two: (K, M) 2×2 covariances (px²) from
    the arm's part of the fit's uncertainty (those cameras taken as exact), null where no prediction."""
    u = model_uncertainty(model, where, trials_path)
    uncertainty = module("projkin.estimation.uncertainty")
    camera = module("projkin.geometry.camera")
    out = {}
    for name in model.camera_names[2:]:
        C = (
            uncertainty.camera_prediction_covariance(u, model.camera(name), q, camera.camera_lens(model, name))
            if len(q)
            else np.empty((0, model.n_markers, 2, 2))
        )
        uv = images[name]
        out[f"{name}_cov"] = [
            [C[k, m].tolist() if np.isfinite(uv[k, m]).all() else None for m in range(model.n_markers)]
            for k in range(len(q))
        ]
    return out


def prediction_covariance_json(
    model: ProjectiveModel, q: np.ndarray, left: np.ndarray, right: np.ndarray, where: str, trials_path: str | None
) -> dict:
    """``{"left_cov", "right_cov"}``: (K, M) 2×2 covariances (px²), null where no prediction."""
    u = model_uncertainty(model, where, trials_path)
    uncertainty = module("projkin.estimation.uncertainty")
    C = uncertainty.prediction_covariance(u, q) if len(q) else np.empty((0, 2, model.n_markers, 2, 2))
    out = {}
    for c, (name, uv) in enumerate((("left_cov", left), ("right_cov", right))):
        out[name] = [
            [C[k, c, m].tolist() if np.isfinite(uv[k, m]).all() else None for m in range(model.n_markers)]
            for k in range(len(q))
        ]
    return out


def plan_report(plan) -> str:
    """Short human-readable summary of a trial plan."""
    lines = ["joint  interval used [rad]           positions  (feasible interval)"]
    for i in range(len(plan.reference_q)):
        v = plan.q[plan.joint == i, i]
        lo, hi = plan.intervals[i]
        lines.append(f"{i + 1:5d}  [{v.min():+.3f}, {v.max():+.3f}]  {v.size:>17}  ([{lo:+.3f}, {hi:+.3f}])")
    uniform = getattr(plan, "uniform_predicted_rms_px", float("nan"))
    gain = (plan.predicted_rms_px / uniform) ** 2 if uniform > 0 else float("nan")
    lines.append(
        f"predicted held-out RMS of the next fit: {fmt_px(plan.predicted_rms_px)} px "
        f"({gain:.2f}x the variance of uniform spacing on the same intervals; "
        f"{getattr(plan, 'criterion', 'A')}-optimal design; the given model's own: "
        f"{fmt_px(getattr(plan, 'model_predicted_rms_px', float('nan')))} px)"
    )
    lines.append(f"total joint travel: {plan.travel:.2f} (from the reference, through every sample, and back)")
    lines += [f"note: {one_line(n)}" for n in plan.notes]
    return "\n".join(lines)


def cmd_plan(args: argparse.Namespace) -> int:
    for given in (args.model, args.joint_limits, args.trials):
        if given is not None and args.output != "-" and same_file(given, args.output):
            raise CommandError(f"{args.output}: is an input file; refusing to overwrite it")
    model = pio.load_model(args.model)
    lower, upper = read_joint_limits(args.joint_limits, model.n_joints)
    if args.trials is not None or model.uncertainty is None:
        model = dataclasses.replace(model, uncertainty=model_uncertainty(model, args.model, args.trials))
    plan_module = module("projkin.estimation.plan")
    config = plan_module.PlanConfig(
        positions=args.positions,
        margin_px=args.margin_px,
        region_offset=args.region,
        criterion=args.criterion,
        distortion=args.distortion,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            plan = plan_module.plan_trials(model, lower, upper, config)
        except np.linalg.LinAlgError as e:
            raise CommandError(f"plan: {args.model}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"plan: {args.model}: {e}") from None
    text = pio.dumps(plan.to_json())
    report = plan_report(plan)
    if args.output == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        sys.stderr.write(report + "\n")
    else:
        pio.write_atomic(args.output, text)
        print(f"plan written to {args.output}: {len(plan.q)} samples")
        print(report)
    return EXIT_OK
