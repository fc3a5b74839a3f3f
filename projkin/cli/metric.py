"""``projkin metric`` and ``report`` (docs/interface.md): the metric self-calibration (docs/method.md
§6), its standard deviations (§11) and the markdown report."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from pathlib import Path

import numpy as np

from projkin import io as pio
from projkin.cli import robot_frame
from projkin.cli.common import (
    EXIT_OK,
    CommandError,
    Progress,
    check_calibratable,
    check_output,
    info_stream,
    load_matching_trials,
    model_uncertainty,
    module,
    write_line,
)
from projkin.model import ProjectiveModel
from projkin.trials import TrialData


def _self_calibrate(metric, model: ProjectiveModel, where: str, trials: TrialData | None = None, refine: bool = True):
    """``metric.self_calibrate`` with its failures turned into one-line command errors."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # numerical chatter is not the user's business here
        try:
            return metric.self_calibrate(model, trials, refine=refine)
        except np.linalg.LinAlgError as e:  # before ValueError: it is a subclass
            raise CommandError(f"metric: {where}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"metric: {where}: {e}") from None


def cmd_metric(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    trials = load_matching_trials(args.trials, model) if args.trials else None
    if getattr(args, "urdf", None):
        robot_frame.check_urdf(args, model)  # a bad URDF before the long part
    metric = module("projkin.metric")
    result = _self_calibrate(metric, model, args.model, trials, refine=not args.no_refine)
    std = _metric_std(model, args.model, args.trials, args.std) if args.std else None
    urdf = robot_frame.metric_urdf(args, model, result, trials) if getattr(args, "urdf", None) else {}
    if args.table:
        truth = trials.meta.get("truth") if trials is not None else None
        text = metric.format_table(result, truth)
        if std is not None:
            text += "\n" + _metric_std_lines(std)
        if urdf:
            text += "\n" + robot_frame.robot_frame_lines(urdf)
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    else:
        more = more_cameras_metric(model, result)
        write_line(sys.stdout, result.to_json() | more | ({} if std is None else {"std": std}) | urdf)
    return EXIT_OK


def more_cameras_metric(model: ProjectiveModel, result) -> dict:
    """``K_<name>`` (3×3) and ``T_world_<name>`` (4×4, camera to the recovered base frame) of the
    model's cameras after the first two, through the self-calibration's upgrade."""
    out: dict = {}
    geometry = module("projkin.metric.geometry")
    for name in model.camera_names[2:]:
        K, T = geometry.camera_in_frame(model.camera(name), result.H_upgrade)
        out[f"K_{name}"], out[f"T_world_{name}"] = K.tolist(), T.tolist()
    return out


def _metric_std(model: ProjectiveModel, where: str, trials_path: str | None, n: int) -> dict:
    """Standard deviations of the metric results from the fit's covariance (Monte Carlo)."""
    if n < 2:
        raise CommandError(f"--std: expected a number of sampled models >= 2, got {n}")
    u = model_uncertainty(model, where, trials_path)
    metric_std = module("projkin.metric.std")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            std = metric_std.metric_std(dataclasses.replace(model, uncertainty=u), n=n)
        except (ValueError, np.linalg.LinAlgError) as e:
            raise CommandError(f"metric: {where}: --std: {e}") from None
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in std.items()}


def _metric_std_lines(std: dict) -> str:
    def row(v):
        return ", ".join(f"{x:.3g}" for x in np.ravel(v))

    return "\n".join(
        [
            f"standard deviations (fit covariance, {std['n_samples']} sampled models, linear upgrade):",
            f"  axis angles [deg]: {row(std['axis_angles_deg'])}",
            f"  link lengths: {row(std['link_lengths'])}",
            f"  K_left  fx, fy, skew, cx, cy: {row(np.asarray(std['K_left'])[[0, 1, 0, 0, 1], [0, 1, 1, 2, 2]])}",
            f"  K_right fx, fy, skew, cx, cy: {row(np.asarray(std['K_right'])[[0, 1, 0, 0, 1], [0, 1, 1, 2, 2]])}",
        ]
    )


def cmd_report(args: argparse.Namespace) -> int:
    if args.std < 0 or args.std == 1:
        raise CommandError(f"--std: expected 0 (off) or a number of sampled models >= 2, got {args.std}")
    trials = pio.load_trials(args.trials)
    if args.output is not None:
        check_output(args.output, args.trials, args.model)
    if args.model is not None:
        model = pio.load_model(args.model)
        if trials.n_joints != model.n_joints or trials.n_markers != model.n_markers:
            raise CommandError(
                f"{args.trials}: {trials.n_joints} joints and {trials.n_markers} markers, but "
                f"{args.model} has {model.n_joints} joints and {model.n_markers} markers"
            )
    else:
        check_calibratable(trials, args.trials)
        calibration = module("projkin.estimation.calibration")
        progress = Progress(sys.stderr, enabled=not args.quiet)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                model = calibration.calibrate(trials, progress=progress)
            except np.linalg.LinAlgError as e:
                raise CommandError(f"calibrate: {args.trials}: numerical failure: {e}") from None
            except ValueError as e:
                raise CommandError(f"calibrate: {args.trials}: {e}") from None
            finally:
                progress.close()
    metric = module("projkin.metric")
    result, failure = None, None
    try:
        result = _self_calibrate(metric, model, args.model or args.trials, trials)
    except CommandError as e:  # a report without the metric part is still a report
        failure = str(e)
    truth = (trials.meta or {}).get("truth")
    std = None
    if result is not None and args.std:
        if model.uncertainty is None:  # an older model file: from its trials, no refit
            try:
                model = dataclasses.replace(
                    model, uncertainty=module("projkin.estimation.uncertainty").uncertainty_from_trials(model, trials)
                )
            except (ValueError, np.linalg.LinAlgError):
                pass  # the report says the std is not available
        std = module("projkin.metric.std").safe_metric_std(model, n=args.std)
    text = metric.report_markdown(
        model, result, trials=trials, truth=truth, source=Path(args.trials).name, metric_error=failure, std=std
    )
    if args.output is None:
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        pio.write_output(args.output, text)
        if info_stream(args.output) is sys.stdout:
            print(f"report written to {args.output}")
    return EXIT_OK
