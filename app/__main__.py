"""projkin lab: visual servoing with projective kinematics and two uncalibrated cameras.

``python -m app`` serves the lab at http://127.0.0.1:8080; ``python -m app --headless --out DIR``
runs trial motions → fit → servo without a browser and writes a report.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal


@dataclass
class Args:
    """Command-line options of the lab."""

    host: str = "127.0.0.1"
    """Address to listen on (0.0.0.0 shares the lab on the network: it warns, prints the addresses
    that reach it, and asks for an access token)."""
    port: int = 8080
    """Port to listen on."""
    robot: Literal["rx90", "ur5", "panda", "xarm7", "ur3", "ur10", "z1", "kinova", "bravo7", "talos_arm"] = "rx90"
    """Simulated arm (the shipped RX90-like arm, or an example-robot-data arm)."""
    headless: bool = False
    """Run trial motions, fit and servo without a browser, then exit (needs --out)."""
    out: Path | None = None
    """Directory for the headless report (report.json, left.png, right.png, convergence.png)."""
    seed: int = 0
    """Seed of the rig, marker plate, noise and targets."""
    sigma: float = 0.1
    """The markers' image noise as the detector finds it, pixels per coordinate (flat and realistic
    images alike; realistic ones cannot go below their detector's own ~0.03 px)."""
    real_camera: bool = False
    """See the arm through a real camera (Setup ▸ Real camera): lens, off-centre principal points,
    sensor noise, vignetting; while servoing motion blur and commands one period late."""
    third_camera: bool = False
    """A third camera beside the stereo pair (Setup ▸ Third camera): in the trial motions, the fit
    and the servo; headless writes third.png too. Not with --real-camera."""
    renderer: Literal["realistic", "flat"] = "realistic"
    """Camera images: realistic (MuJoCo: shaded arm, occlusion, blur, noise) or flat (discs on black)."""
    max_labs: int = 32
    """Labs at most (one per browser, kept a while after it leaves); more browsers are told it is full."""
    presenter: bool = False
    """One lab for a lecture: the first browser drives it, every other browser watches read-only."""
    token: str | None = None
    """Access token every browser's websocket must carry (the printed join URL does). Default:
    one is generated when --host is not this machine's loopback; "none": no token at all."""
    allow_origin: tuple[str, ...] = ()
    """Web page origins (http://host:port) allowed to open the lab's websocket besides the page it
    serves itself (a reverse proxy's); "*" allows any."""
    worker_processes: int | None = None
    """Processes that run the labs' servo periods (flat images, detection, the controller's step,
    display JPEGs) beside the server; 0 runs them in the server process. Default: one per core."""


def parse_args(argv: list[str] | None = None) -> Args:
    """Typed arguments (tyro reads the field docstrings as help)."""
    import tyro

    return tyro.cli(Args, args=argv, description=__doc__)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from app.lab_state import LabSettings

    settings = LabSettings(
        robot=args.robot,
        seed=args.seed,
        sigma_px=args.sigma,
        real_camera=args.real_camera,
        third_camera=args.third_camera,
    )
    try:
        settings.check()
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2

    if args.headless:
        if args.out is None:
            print("--headless needs --out DIR", file=sys.stderr)
            return 2
        from app.headless import run_headless

        report = run_headless(settings, args.out, renderer=args.renderer)
        servo = report["servo"]
        cal = report["calibration"] or {}
        reach = (servo.get("periods_to_px") or {}).get("0.5")
        camera = ""
        if args.real_camera:
            limit = (servo.get("camera") or {}).get("image_speed_px")
            camera = ", real camera: image speed " + (
                "never limited" if limit is None else f"limited to {limit:.0f} px per period"
            )
        print(
            f"{args.robot}: residual {cal.get('residual_rms_px', float('nan')):.3f} px, "
            f"held-out {cal.get('held_out_median_px', float('nan')):.3f} px, "
            f"servo {'converged' if servo['converged'] else 'NOT converged'} in "
            f"{servo['iterations']} servo periods ({'–' if reach is None else reach} to 0.5 px{camera}; "
            f"{report['seconds']:.1f} s) -> {args.out}"
        )
        return 0 if servo["converged"] else 1

    from app.access import access_token, parse_origins, warn_shared
    from app.server import LabServer

    if args.max_labs < 1:
        print(f"--max-labs must be >= 1, got {args.max_labs}", file=sys.stderr)
        return 2
    if args.worker_processes is not None and args.worker_processes < 0:
        print(f"--worker-processes must be >= 0, got {args.worker_processes}", file=sys.stderr)
        return 2
    try:
        token = access_token(args.host, args.token)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    lab = LabServer(
        args.host,
        args.port,
        settings,
        max_labs=args.max_labs,
        presenter=args.presenter,
        renderer=args.renderer,
        worker_processes=args.worker_processes,
        token=token,
        allowed_origins=parse_origins(args.allow_origin),
    )
    mode = "presenter mode: the first browser drives" if args.presenter else f"a lab per browser, up to {args.max_labs}"
    warn_shared(args.host, lab.port, lab.access.join_url, token is not None)
    print(f"projkin lab at {lab.join_url}  ({mode}; Ctrl-C to stop)")
    try:
        lab.run()
    finally:
        lab.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
