"""Reading and writing the files of ``docs/interface.md``: trial data and projective models.

Every reader validates strictly and raises a ``ValueError`` whose message names the file and the
place in it, e.g. ``trials.json: samples[12].left[3]: expected [u, v] or null, got "abc"``: these
files come from other programs (a robot's logger, a tracker), and a clear message at load time is
worth more than a NaN deep inside a fit. Every writer goes through ``write_output`` (the ``-o``
contract of docs/interface.md): a regular file is replaced atomically (temporary file in the same
directory, then ``os.replace``), so an interrupted run never leaves a half-written file; symlinks
are followed, FIFOs and devices written in place, ``-`` is stdout.

- ``checks``: the checks of single values, with the place in the document for messages
  (``Where``), image points and joint vectors; shared by every reader.
- ``jsonfile``: strict JSON in, plain JSON out.
- ``output``: the ``-o`` contract (``write_output``).
- ``caps``: the joints, markers and samples an input may declare (``Caps``, ``CLI_CAPS``).
- ``trials_file``: trial data (``projkin-trials/1``).
- ``model_file``: models (``projkin-model/1``).

The names below (``__all__``) are re-exported here.
"""

from projkin.io.camera_names import DEFAULT_CAMERAS, check_camera_names, parse_camera_names
from projkin.io.caps import CLI_CAPS, Caps
from projkin.io.checks import JOINT_TYPES, MAX_ABS_ANGLE, MAX_ABS_PIXEL, parse_joint_types, parse_joints, parse_points
from projkin.io.jsonfile import dumps, load_json, loads, parse_json_bytes
from projkin.io.model_file import load_model, model_from_json, model_to_json, save_model
from projkin.io.output import is_stdout, output_target, write_atomic, write_output
from projkin.io.trials_file import (
    MIN_MARKERS,
    MIN_SAMPLES_PER_JOINT,
    load_observations,
    load_trials,
    save_trials,
    trials_from_bytes,
    trials_from_json,
    trials_to_json,
)
from projkin.model import FORMAT_MODEL
from projkin.trials import FORMAT_TRIALS

__all__ = [
    "CLI_CAPS",
    "Caps",
    "DEFAULT_CAMERAS",
    "check_camera_names",
    "parse_camera_names",
    "FORMAT_MODEL",
    "FORMAT_TRIALS",
    "JOINT_TYPES",
    "MAX_ABS_ANGLE",
    "MAX_ABS_PIXEL",
    "MIN_MARKERS",
    "MIN_SAMPLES_PER_JOINT",
    "dumps",
    "load_json",
    "load_model",
    "load_observations",
    "load_trials",
    "loads",
    "model_from_json",
    "model_to_json",
    "parse_joint_types",
    "parse_joints",
    "parse_json_bytes",
    "parse_points",
    "save_model",
    "save_trials",
    "trials_from_bytes",
    "trials_from_json",
    "trials_to_json",
    "is_stdout",
    "output_target",
    "write_atomic",
    "write_output",
]
