"""The ``projkin`` command (docs/interface.md): ``calibrate``, ``predict``, ``servo``, ``metric``, ``report``.

Every command exits 0 on success and 2 on bad input or failure, printing exactly one line
``error: <what and where>`` on stderr and never a traceback; SIGINT exits 130 and SIGTERM 143
(``projkin.cli.entry``). ``-o`` goes through ``projkin.io.write_output``, so nothing given is
overwritten on error. The maths modules are imported only
by the command that needs them: a bad input file is reported even if they are missing or broken.
"""

from __future__ import annotations

import argparse
import os
import sys

from projkin import __version__
from projkin.cli import cameras, signals
from projkin.cli.bags import add_bag_parser
from projkin.cli.common import (
    DEFAULT_DT,
    EXIT_ERROR,
    EXIT_OK,
    CommandError,
    Parser,
    float_list,
    int_list,
    non_negative,
    one_line,
    positive,
)
from projkin.cli.fit import cmd_calibrate, cmd_plan, cmd_predict
from projkin.cli.metric import cmd_metric, cmd_report
from projkin.cli.robot_frame import add_export_parser, add_urdf_arguments
from projkin.cli.servo import cmd_check_target, cmd_servo
from projkin.cli.vision import cmd_detect, cmd_trials_from_images

EXIT_INTERRUPTED = signals.EXIT_INTERRUPTED
EXIT_TERMINATED = signals.EXIT_TERMINATED
_Terminated = signals.Terminated  # SIGTERM as an exception (projkin.cli.signals), so temporary files are cleaned up


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="projkin",
        description="Visual servoing with projective kinematics and two uncalibrated "
        "cameras. File formats: docs/interface.md.",
    )
    p.add_argument("--version", action="version", version=f"projkin {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    c = sub.add_parser(
        "calibrate",
        help="fit the projective kinematic model to trial data",
        description="Fit the projective kinematic model (all steps) and print a short report.",
    )
    c.add_argument("trials", metavar="TRIALS.json", help="trial data (projkin-trials/1)")
    c.add_argument(
        "-o",
        "--output",
        metavar="MODEL.json",
        required=True,
        help="model file to write (projkin-model/1); '-' for stdout (the report then goes to stderr)",
    )
    c.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    c.add_argument(
        "--distortion",
        choices=("auto", "none", "division"),
        default="auto",
        help="lens model: auto — one radial division parameter per camera when the data support it "
        "(default; tested on the pinhole fit's inliers); none — pinhole cameras; division — "
        "always fitted",
    )
    c.add_argument(
        "--rigidity",
        type=non_negative("--rigidity"),
        default=1000.0,
        help="weight of the rigidity prior (all joints one rigid arm; 0: the plain "
        "projective model of the paper; default 1000)",
    )
    c.set_defaults(func=cmd_calibrate)

    pr = sub.add_parser(
        "predict",
        help="predicted marker images at given configurations",
        description='Print {"left": [[[u, v], ...], ...], "right": [...]} for each q of QS.json.',
    )
    pr.add_argument("model", metavar="MODEL.json")
    pr.add_argument("--q-file", metavar="QS.json", required=True, help='{"q": [[n numbers], ...]}')
    pr.add_argument(
        "--covariance",
        action="store_true",
        help='add "left_cov" and "right_cov": each prediction\'s 2x2 covariance [px^2] from the fit\'s own uncertainty',
    )
    pr.add_argument(
        "--trials",
        metavar="TRIALS.json",
        default=None,
        help="with --covariance: compute the uncertainty from the model's trial data "
        "(for a model file without an uncertainty block)",
    )
    pr.set_defaults(func=cmd_predict)

    pl = sub.add_parser(
        "plan",
        help="trial motions that make the next fit predict best",
        description="From a model (e.g. fitted to a short first trial), choose for each joint the "
        "positions of its trial motion, within the limits, every marker predicted inside "
        "every camera's image, that minimise the next fit's predicted held-out error over every "
        "camera's images (A- or D-optimal design, docs/method.md §11). Writes projkin-plan/1 in "
        "recording order.",
    )
    pl.add_argument("model", metavar="MODEL.json")
    pl.add_argument("--joint-limits", metavar="LIMITS.json", required=True, help='{"lower": [n], "upper": [n]}')
    pl.add_argument("--positions", type=int, default=9, help="positions per joint (default 9, at least 3)")
    pl.add_argument(
        "--margin-px",
        type=non_negative("--margin-px"),
        default=20.0,
        help="every marker predicted at least this far inside every camera's image (default 20)",
    )
    pl.add_argument(
        "--region",
        type=positive("--region"),
        default=None,
        help="working region: reference ± this per joint (default: every configuration the trial motions can see)",
    )
    pl.add_argument(
        "--criterion",
        choices=("A", "D"),
        default="A",
        help="A: least mean variance of the predicted images (default); D: least mean "
        "log-determinant of their 2x2 covariances (every point's relative gain alike)",
    )
    pl.add_argument(
        "--distortion",
        choices=("auto", "none"),
        default="auto",
        help="the lens model of the next calibrate: auto (default; both cameras' lens parameters "
        "are weighed too, at 0 when the model has no lens) or none (pinhole cameras)",
    )
    pl.add_argument(
        "--trials",
        metavar="TRIALS.json",
        default=None,
        help="the model's trial data, to compute its uncertainty (for a model file without it)",
    )
    pl.add_argument("-o", "--output", metavar="PLAN.json", required=True, help="plan file to write (- for stdout)")
    pl.set_defaults(func=cmd_plan)

    s = sub.add_parser(
        "servo",
        help="visual servo over JSON lines on stdin/stdout",
        description='Each stdin line {"q": [...], "left": [...], "right": [...], "t": s, "t_image": s} '
        '("t", the reading\'s time, and "t_image", when its images were exposed '
        '(mid-exposure), optional) is answered by one stdout line {"qdot": [...], '
        '"error_px": e, "converged": bool}; "error_px" is null when no marker with a target '
        "was measured (or predicted by the model over a short loss) that period. A line it "
        'cannot use (or a time stamp out of order) is answered by zero qdot and an "error" '
        "field.",
    )
    s.add_argument("model", metavar="MODEL.json")
    s.add_argument("--target", metavar="TARGET.json", required=True, help='{"left": [[u, v], ...], "right": [...]}')
    s.add_argument(
        "--dt", type=positive("--dt"), default=None, help=f"control period in seconds (default {DEFAULT_DT})"
    )
    s.add_argument(
        "--law",
        choices=("model", "jacobian"),
        default=None,
        help="model: move towards the model's configuration for the measured error (default); "
        "jacobian: the paper's q̇ = -λ J⁺ (s - s*) (eq 25)",
    )
    s.add_argument(
        "--gain",
        choices=("planned", "adaptive", "constant"),
        default=None,
        help="planned: straight to the verified goal at the speed/acceleration limits (default); "
        "adaptive: λ from λ₀ near to λ∞ far from the target; constant: λ = --lam",
    )
    s.add_argument("--lam", type=positive("--lam"), default=None, help="constant gain λ [1/s]")
    s.add_argument("--lam-0", type=positive("--lam-0"), default=None, help="adaptive gain at zero error [1/s]")
    s.add_argument("--lam-inf", type=positive("--lam-inf"), default=None, help="adaptive gain at large error [1/s]")
    s.add_argument(
        "--joint-limits",
        metavar="LIMITS.json",
        default=None,
        help='{"lower": [n], "upper": [n]} radians (metres for prismatic joints): no command leaves '
        "them within one period",
    )
    s.add_argument(
        "--max-qdot",
        type=positive("--max-qdot"),
        default=None,
        help="joint speed limit [rad/s; m/s for prismatic joints], applied last: no component of any "
        "answer exceeds it, whatever the readings and --joint-limits (default 1)",
    )
    s.add_argument(
        "--max-qddot",
        type=positive("--max-qddot"),
        default=None,
        help="joint acceleration limit of the planned motion [rad/s²] (default none)",
    )
    s.add_argument(
        "--latency-periods",
        type=int,
        default=None,
        metavar="N",
        help="the robot's command latency in periods, when known (default: measured from the readings)",
    )
    s.add_argument(
        "--exposure-s",
        type=non_negative("--exposure-s"),
        default=None,
        metavar="S",
        help='the cameras\' exposure time [s]: a line without "t_image" was exposed over the S before '
        "its reading, so the servo plans from the configuration at mid-exposure (default: the reading's)",
    )
    s.add_argument(
        "--max-image-speed",
        type=positive("--max-image-speed"),
        default=None,
        metavar="PX",
        help="fastest a marker's image may move per period [px], predicted by the model for each command "
        "(default: learned from the images: markers lost at speed lower it)",
    )
    s.add_argument("--tol-px", type=positive("--tol-px"), default=None, help="convergence tolerance [px]")
    s.add_argument(
        "--settle-periods",
        type=int,
        default=None,
        metavar="N",
        help="after the error falls below --tol-px, up to N periods servoing on the mean of the measured "
        "errors before converged (default 0: converged at the first line within --tol-px, as the "
        "JSON-lines protocol has it; 20 gives about 3x less error at rest at 0.1 px of noise)",
    )
    s.add_argument(
        "--settle-px",
        type=positive("--settle-px"),
        default=None,
        help="the settle ends once that mean and its noise are below this [px] (default 0.03)",
    )
    s.add_argument(
        "--posture",
        metavar="Q.json",
        default=None,
        help='{"q": [n]}: a redundant arm (more joints than the images fix) goes to the solution '
        "nearest this posture; default: the one nearest its current reading (least joint motion)",
    )
    s.add_argument(
        "--track-cameras",
        action="store_true",
        help="a camera may move during the run (a bumped tripod, a moving platform): re-estimate the cameras "
        "from the readings (resection on a sliding window) and move their targets with them; without it, a "
        'camera whose markers all stay off the prediction is named in the "reason" and the arm held still',
    )
    s.set_defaults(func=cmd_servo)

    ct = sub.add_parser(
        "check-target",
        help="whether an image target can be reached (the model's best configuration)",
        description='Print {"reachable": bool, "error_px": e, "q": [n], "inside_images": bool, ...}: '
        "the best configuration the model finds for the target (on every camera the target has an "
        "entry for), its image error, whether every target point lies inside its image; exit 0 either way.",
    )
    ct.add_argument("model", metavar="MODEL.json")
    ct.add_argument(
        "target",
        metavar="TARGET.json",
        help='{"left": [[u, v], ...], "right": [...]} (and "<name>": [...] for a camera after the first two)',
    )
    ct.add_argument(
        "--joint-limits",
        metavar="LIMITS.json",
        default=None,
        help='{"lower": [n], "upper": [n]}: the configuration must lie within them',
    )
    ct.add_argument(
        "--accept-px",
        type=positive("--accept-px"),
        default=None,
        help="largest RMS image error that counts as reached (default max(1, 3 × the model's residual))",
    )
    ct.set_defaults(func=cmd_check_target)

    m = sub.add_parser(
        "metric",
        help="self-calibration: axis angles, link lengths, intrinsics",
        description="Recover the metric robot and both cameras from a projective model and print "
        '{"axis_angles_deg": [...], "link_lengths": [...], "K_left": 3x3, "K_right": 3x3, '
        "...} (one JSON line), or tables with --table.",
    )
    m.add_argument("model", metavar="MODEL.json")
    m.add_argument(
        "--trials",
        metavar="TRIALS.json",
        default=None,
        help="refine on these observations (the model's trial data) instead of the model's predictions",
    )
    m.add_argument("--table", action="store_true", help="human-readable tables instead of JSON")
    m.add_argument("--no-refine", action="store_true", help="linear upgrade only (no metric bundle adjustment)")
    m.add_argument(
        "--std",
        type=int,
        default=0,
        metavar="N",
        help='add "std": standard deviations of axis angles, link lengths and intrinsics from the '
        "fit's covariance (N sampled models through the linear upgrade; e.g. 30)",
    )
    add_urdf_arguments(m)
    m.set_defaults(func=cmd_metric)

    add_export_parser(sub)

    r = sub.add_parser(
        "report",
        help="markdown report like the paper's Table 1 (residuals, axes, intrinsics)",
        description="Per-joint residuals with fixed and free markers, axis angles, link lengths, DH "
        "parameters and intrinsics from metric self-calibration, with the simulator's "
        "true values beside them when the trial file holds them. Calibrates TRIALS.json "
        "unless --model is given.",
    )
    r.add_argument("trials", metavar="TRIALS.json", help="trial data (projkin-trials/1)")
    r.add_argument("--model", metavar="MODEL.json", default=None, help="use this model instead of calibrating")
    r.add_argument(
        "-o", "--output", metavar="REPORT.md", default=None, help="write here instead of stdout ('-': stdout)"
    )
    r.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    r.add_argument(
        "--std",
        type=int,
        default=30,
        metavar="N",
        help="standard deviations of the metric results from N models sampled from the fit's "
        "covariance (default 30; 0: none)",
    )
    r.set_defaults(func=cmd_report)

    d = sub.add_parser(
        "detect",
        help="find the markers in one stereo pair of images",
        description='Print {"left": [[u, v] | null, ...], "right": [...]}. With --aruco, marker i is '
        "tag ids[i] (its point the intersection of its diagonals); without it, bright "
        "discs ordered by the model's prediction at --q.",
    )
    d.add_argument("left", metavar="LEFT_IMAGE")
    d.add_argument("right", metavar="RIGHT_IMAGE")
    d.add_argument("--n-markers", type=int, required=True, help="number of markers M")
    d.add_argument("--aruco", metavar="DICT", default=None, help="OpenCV ArUco dictionary, e.g. DICT_4X4_50")
    d.add_argument("--ids", type=int_list, default=None, metavar="I0,I1,...", help="tag id of each marker")
    d.add_argument("--model", metavar="MODEL.json", default=None, help="model predicting the discs (blobs)")
    d.add_argument(
        "--q",
        type=float_list,
        default=None,
        metavar="q1,q2,...",
        help="joint readings (blobs); write --q=-0.1,... when the first one is negative",
    )
    d.add_argument(
        "--camera",
        action="append",
        metavar="NAME=IMAGE",
        default=None,
        help="the image of a camera after the first two (repeat for each); with blobs, --model must have it",
    )
    d.set_defaults(func=cmd_detect)

    ti = sub.add_parser(
        "trials-from-images",
        help="detect markers in a projkin-images/1 folder, write trial data",
        description="Detect the markers in every image pair of INDEX.json and write the trial data "
        "(projkin-trials/1); lost markers are null.",
    )
    ti.add_argument("index", metavar="INDEX.json", help="image index (projkin-images/1)")
    ti.add_argument("-o", "--output", metavar="TRIALS.json", required=True, help="trial data to write, - for stdout")
    ti.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    ti.set_defaults(func=cmd_trials_from_images)

    cameras.add_parser(sub)
    add_bag_parser(sub)
    return p


def _error(message: str) -> None:
    if signals.signal_received():
        # A failure caused by the signal (a library can turn its exception into another, as
        # numpy's import makes an ImportError of it): the signal is the outcome, and
        # projkin.cli.entry sets the exit code.
        message = signals.signal_message()
    signals.mark_reported()  # the run's one error line (a signal after it adds none)
    try:
        sys.stderr.write(f"error: {one_line(message)}\n")
        sys.stderr.flush()
    except Exception:
        pass


def main(argv: list[str] | None = None) -> int:
    """Run the ``projkin`` command line; returns the exit code (0, 2, 130 on SIGINT, 143 on SIGTERM).

    The console script (``projkin.cli.entry.main``) installs the signal handlers before this module
    is imported; called directly, SIGINT arrives as Python's KeyboardInterrupt.
    """
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            raise CommandError(
                "missing command (calibrate, predict, plan, servo, check-target, metric, export, report, detect, "
                "trials-from-images, trials-from-bag or reregister); see projkin --help"
            )
        return args.func(args)
    except SystemExit as e:  # --help / --version
        return e.code if isinstance(e.code, int) else EXIT_OK
    except (CommandError, ValueError) as e:
        _error(str(e))
    except OSError as e:
        if isinstance(e, BrokenPipeError):  # the reader went away (`| head`): not our failure
            _silence_stdout()
            return EXIT_OK
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        _error(f"{where}{e.strerror or e}")
    except KeyboardInterrupt:
        _error("interrupted")
        return EXIT_INTERRUPTED
    except _Terminated:
        _error("terminated")
        return EXIT_TERMINATED
    except Exception as e:  # a bug: still one line and exit 2, never a traceback
        _error(f"internal: {type(e).__name__}: {e}")
    return EXIT_ERROR


def _silence_stdout() -> None:
    # After EPIPE, Python would complain again when flushing stdout at exit.
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


if __name__ == "__main__":
    raise SystemExit(main())
