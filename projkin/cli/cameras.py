"""``projkin reregister`` (docs/interface.md, "Cameras that move"): a moved, bumped or added
camera fitted anew from samples taken anywhere, the arm's model kept (`projkin.estimation.resection`)."""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from projkin import io as pio
from projkin.cli.common import EXIT_OK, CommandError, check_output, info_stream, module, write_line


def add_parser(sub) -> None:
    """The ``reregister`` subcommand on the ``projkin`` parser's subparsers ``sub``."""
    r = sub.add_parser(
        "reregister",
        help="fit a moved, bumped or added camera anew from samples taken anywhere",
        description="Resect every camera named in OBSERVATIONS.json from the model's markers at the samples' "
        "readings (at least two configurations whose markers do not all lie in one plane); cameras whose "
        'residual shows they did not move are kept. Prints {"moved": [names], "residual_px": '
        '{"<name>": [before, after], ...}} (before is null for an added camera).',
    )
    r.add_argument("model", metavar="MODEL.json", help="the model (projkin-model/1)")
    r.add_argument(
        "observations",
        metavar="OBSERVATIONS.json",
        help='samples taken anywhere (projkin-trials/1; "joint" may be null); a camera it names that '
        "the model has not is added",
    )
    r.add_argument(
        "-o", "--output", metavar="NEW_MODEL.json", required=True, help="model file to write ('-' for stdout)"
    )
    r.set_defaults(func=cmd_reregister)


def cmd_reregister(args: argparse.Namespace) -> int:
    model = pio.load_model(args.model)
    observations = pio.load_observations(args.observations)
    check_output(args.output, args.model, args.observations)
    resection = module("projkin.estimation.resection")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            result = resection.reregister(model, observations)
        except np.linalg.LinAlgError as e:
            raise CommandError(f"reregister: {args.observations}: numerical failure: {e}") from None
        except ValueError as e:
            raise CommandError(f"reregister: {args.observations}: {e}") from None
    pio.save_model(result.model, args.output)
    report = {
        "moved": list(result.moved),
        "residual_px": {name: [before, after] for name, (before, after) in result.residual_px.items()},
    }
    write_line(info_stream(args.output), report)
    return EXIT_OK
