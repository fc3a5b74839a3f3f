"""The lab's engine (no GUI): a simulated arm and stereo rig, the camera pipeline, and the state
machine that runs trial motions, fits the projective model and servos.

:class:`Lab` (``app.lab.engine``) is the facade over its parts: ``camera`` (the pipeline),
``trials`` (trial motions and their planning), ``fit`` (fit and metric upgrade), ``servo`` (targets,
servo, race; ``plant``, ``race``, ``readout``), ``transfer`` (uploads, downloads),
``hand_targets``, ``camera_bump`` (a bumped camera, its re-registration), ``drift`` (a camera
drifting during the tracking comparison) and ``more_cameras`` (Setup ▸ Third camera); ``preconditions``
is the one table of what each command needs, read by the command handler and the GUI alike.
``app.server`` draws a lab with Viser, ``app.headless`` scripts it.
"""

from app.lab.engine import Lab
from app.lab.race import RACE_THRESHOLDS_PX, periods_to, race_rows
from app.lab.readout import blur_lag, camera_period, camera_summary, first_motion
from app.lab.servo import MAX_LAG_S, playback_factor
from app.lab.transfer import MAX_UPLOAD_BYTES, check_upload_size
from app.lab.world import VISIBILITY_MARGIN_PX

__all__ = [
    "Lab",
    "MAX_LAG_S",
    "MAX_UPLOAD_BYTES",
    "RACE_THRESHOLDS_PX",
    "VISIBILITY_MARGIN_PX",
    "blur_lag",
    "camera_period",
    "camera_summary",
    "check_upload_size",
    "first_motion",
    "periods_to",
    "playback_factor",
    "race_rows",
]
